"""Test helpers for the upload tests: a real nginx dav server, a test CA, a network
namespace with a veth link, and a fake server that corrupts what it returns.

Everything listens on 127.0.0.1 or inside a namespace the test creates; nothing
goes off this machine. Used by tests/test_upload_*.py and bench/upload.py.
"""

from __future__ import annotations

import hashlib
import http.server
import os
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

SERVER_BLOCK = """\
    server {{
        listen {listen}{ssl};
        {tls}
        root {root};
        location / {{
            {auth}
            dav_methods PUT DELETE;
            create_full_put_path on;
            dav_access user:rw group:r all:r;
            client_max_body_size 0;
        }}
        location /full/ {{
            return 507;
        }}
    }}
"""

NGINX_CONF = """\
daemon off;
master_process on;
worker_processes 1;
user root;
pid {prefix}/nginx.pid;
error_log {prefix}/error.log warn;
events {{ worker_connections 64; }}
http {{
    access_log {prefix}/access.log;
    client_body_temp_path {body_tmp};
    proxy_temp_path {prefix}/proxy_tmp;
    fastcgi_temp_path {prefix}/fastcgi_tmp;
    uwsgi_temp_path {prefix}/uwsgi_tmp;
    scgi_temp_path {prefix}/scgi_tmp;
    sendfile on;
{server}
}}
"""


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


class Nginx:
    """A real nginx (Debian package) serving a dav root; started/stopped by the test.

    Args:
        prefix: a temporary directory for conf, logs, pid, root.
        host: address to listen on (127.0.0.1, or the namespace's veth address).
        netns: run it inside this network namespace (``ip netns exec``).
        tls: (cert, key) paths for an https listener.
        root / body_tmp: override the dav root and body temp dir (a tmpfs for
            the full-disk test: both on one filesystem, nginx renames the body).
        auth_token: if given, every request without ``Authorization: Bearer TOKEN``
            gets 401.
        server_block: the ``server { }`` text (and anything else inside ``http { }``)
            instead of the built-in one (e.g. docs/upload.md's depot block).
    """

    def __init__(self, prefix: Path, host: str = "127.0.0.1", port: int | None = None,
                 netns: str | None = None, tls: tuple[Path, Path] | None = None,
                 root: Path | None = None, body_tmp: Path | None = None,
                 auth_token: str | None = None, server_block: str | None = None) -> None:
        self.prefix = Path(prefix)
        self.prefix.mkdir(parents=True, exist_ok=True)
        self.host = host
        self.port = port or free_port("127.0.0.1")
        self.netns = netns
        self.tls = tls
        self.root = Path(root) if root else self.prefix / "root"
        self.body_tmp = Path(body_tmp) if body_tmp else self.prefix / "body_tmp"
        self.root.mkdir(parents=True, exist_ok=True)
        self.body_tmp.mkdir(parents=True, exist_ok=True)
        self.conf = self.prefix / "nginx.conf"
        tls_lines = ""
        if tls:
            tls_lines = f"ssl_certificate {tls[0]}; ssl_certificate_key {tls[1]};"
        if server_block is None:
            server_block = SERVER_BLOCK.format(
                root=self.root, listen=f"{host}:{self.port}", ssl=" ssl" if tls else "", tls=tls_lines,
                auth=(f'if ($http_authorization != "Bearer {auth_token}") {{ return 401; }}' if auth_token else ""))
        self.conf.write_text(NGINX_CONF.format(prefix=self.prefix, body_tmp=self.body_tmp, server=server_block))
        self.proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"{'https' if self.tls else 'http'}://{self.host}:{self.port}"

    def _cmd(self) -> list[str]:
        cmd = ["nginx", "-c", str(self.conf), "-p", str(self.prefix)]
        if self.netns:
            cmd = ["ip", "netns", "exec", self.netns] + cmd
        return cmd

    def start(self, timeout_s: float = 10.0) -> "Nginx":
        self.proc = subprocess.Popen(self._cmd(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                err = self.proc.stderr.read().decode(errors="replace") if self.proc.stderr else ""
                log = (self.prefix / "error.log").read_text() if (self.prefix / "error.log").exists() else ""
                raise RuntimeError(f"nginx exited with {self.proc.returncode}: {err} {log}")
            if self._listening():
                return self
            time.sleep(0.05)
        self.stop()
        raise RuntimeError("nginx did not start listening")

    def _listening(self) -> bool:
        if self.netns:
            out = subprocess.run(["ip", "netns", "exec", self.netns, "ss", "-ltnH"], capture_output=True,
                                 text=True).stdout
            return f"{self.host}:{self.port}" in out
        try:
            with socket.create_connection((self.host, self.port), timeout=0.2):
                return True
        except OSError:
            return False

    def stop(self) -> None:
        """Fast shutdown (SIGTERM: open connections are cut, as a server restart does)."""
        if self.proc is None:
            return
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if self.proc.stderr:
            self.proc.stderr.close()
        self.proc = None

    def __enter__(self) -> "Nginx":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def files(self) -> dict[str, str]:
        """Every regular file under the dav root: relative path -> SHA-256."""
        return {str(p.relative_to(self.root)): sha256_file(p) for p in sorted(self.root.rglob("*")) if p.is_file()}

    def body_in_progress(self) -> bool:
        """True while nginx is receiving a request body (a temp file exists)."""
        return any(p.is_file() and p.stat().st_size > 0 for p in self.body_tmp.rglob("*"))


def make_test_ca(directory: Path, host_ip: str = "127.0.0.1") -> dict[str, Path]:
    """A throw-away CA and a server certificate for ``host_ip`` (IP SAN), with openssl."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    ca_key, ca_crt = d / "ca.key", d / "ca.crt"
    srv_key, srv_csr, srv_crt = d / "server.key", d / "server.csr", d / "server.crt"
    ext = d / "server.ext"
    ext.write_text(f"subjectAltName=IP:{host_ip}\nbasicConstraints=CA:FALSE\n"
                   "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\n")

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(ca_key), "-out", str(ca_crt),
        "-days", "2", "-subj", "/CN=roughlog test CA")
    run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", str(srv_key), "-out", str(srv_csr),
        "-subj", "/CN=depot test server")
    run("x509", "-req", "-in", str(srv_csr), "-CA", str(ca_crt), "-CAkey", str(ca_key), "-CAcreateserial",
        "-out", str(srv_crt), "-days", "2", "-extfile", str(ext))
    return {"ca": ca_crt, "cert": srv_crt, "key": srv_key}


class VethNamespace:
    """A network namespace of the test's own, joined to this host by a veth pair.

    host side ``10.213.N.1/30`` (N from the pid, so parallel runs differ), namespace
    side ``10.213.N.2/30``. Removed (with its iptables rules) by `close()`.
    """

    def __init__(self, tag: str) -> None:
        n = os.getpid() % 200 + 20
        self.name = f"rlup-{tag}-{os.getpid()}"
        self.host_if = f"rlu{os.getpid() % 100000}h"
        self.ns_if = f"rlu{os.getpid() % 100000}n"
        self.host_ip = f"10.213.{n}.1"
        self.ns_ip = f"10.213.{n}.2"
        self._up = False

    def _ip(self, *args: str, ns: bool = False) -> None:
        cmd = (["ip", "netns", "exec", self.name] if ns else []) + ["ip", *args]
        subprocess.run(cmd, check=True, capture_output=True)

    def open(self) -> "VethNamespace":
        subprocess.run(["ip", "netns", "add", self.name], check=True, capture_output=True)
        self._up = True
        try:
            self._ip("link", "add", self.host_if, "type", "veth", "peer", "name", self.ns_if)
            self._ip("link", "set", self.ns_if, "netns", self.name)
            self._ip("addr", "add", f"{self.host_ip}/30", "dev", self.host_if)
            self._ip("link", "set", self.host_if, "up")
            self._ip("addr", "add", f"{self.ns_ip}/30", "dev", self.ns_if, ns=True)
            self._ip("link", "set", self.ns_if, "up", ns=True)
            self._ip("link", "set", "lo", "up", ns=True)
        except BaseException:
            self.close()  # never leave a half-made namespace or veth behind
            raise
        return self

    def link(self, up: bool) -> None:
        self._ip("link", "set", self.host_if, "up" if up else "down")

    def iptables(self, *args: str) -> None:
        """iptables inside the namespace (its own tables: nothing on the host changes)."""
        subprocess.run(["ip", "netns", "exec", self.name, "iptables", *args], check=True, capture_output=True)

    def close(self) -> None:
        if not self._up:
            return
        subprocess.run(["ip", "link", "del", self.host_if], capture_output=True)
        subprocess.run(["ip", "netns", "del", self.name], capture_output=True)
        self._up = False

    def __enter__(self) -> "VethNamespace":
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()


class HashCorruptingFakeServer:
    """A FAKE depot (http.server, not nginx) that stores PUTs faithfully but, for the
    first ``corrupt_reads`` read-backs, reports the content with one byte flipped: what
    a server with a bad disk or a broken proxy does. Used to test the hash check.

    ``hash_header``: None (like nginx: no hash, the client must GET), or
    "x-content-sha256" / "repr-digest": HEAD answers with the SHA-256 of what the
    server holds (of the flipped content while corrupting) in that header.
    """

    def __init__(self, root: Path, corrupt_reads: int, hash_header: str | None = None) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.corrupt_left = corrupt_reads
        self.hash_header = hash_header
        self.puts = 0
        self.gets = 0
        self.lock = threading.Lock()
        outer = self

        class Handler(http.server.BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args: object) -> None:
                pass

            def _file(self) -> Path:
                rel = self.path.lstrip("/")
                p = (outer.root / rel).resolve()
                assert str(p).startswith(str(outer.root.resolve()))
                return p

            def _take_corruption(self, data: bytes) -> bytes:
                with outer.lock:
                    corrupt = outer.corrupt_left > 0 and len(data) > 0
                    if corrupt:
                        outer.corrupt_left -= 1
                if not corrupt:
                    return data
                flipped = bytearray(data)
                flipped[len(flipped) // 2] ^= 0x01
                return bytes(flipped)

            def do_HEAD(self) -> None:
                p = self._file()
                if p.is_file():
                    self.send_response(200)
                    self.send_header("Content-Length", str(p.stat().st_size))
                    if outer.hash_header:
                        digest = hashlib.sha256(self._take_corruption(p.read_bytes())).digest()
                        if outer.hash_header == "repr-digest":
                            import base64

                            self.send_header("Repr-Digest", f"sha-256=:{base64.b64encode(digest).decode()}:")
                        else:
                            self.send_header("X-Content-SHA256", digest.hex())
                else:
                    self.send_response(404)
                    self.send_header("Content-Length", "0")
                self.end_headers()

            def do_GET(self) -> None:
                p = self._file()
                if not p.is_file():
                    self.send_response(404)
                    self.send_header("Content-Length", "0")
                    self.end_headers()
                    return
                with outer.lock:
                    outer.gets += 1
                data = p.read_bytes() if outer.hash_header else self._take_corruption(p.read_bytes())
                self.send_response(200)
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def do_PUT(self) -> None:
                n = int(self.headers["Content-Length"])
                p = self._file()
                p.parent.mkdir(parents=True, exist_ok=True)
                tmp = p.with_name(p.name + ".incoming")
                with open(tmp, "wb") as f:
                    left = n
                    while left:
                        chunk = self.rfile.read(min(left, 1 << 16))
                        if not chunk:
                            return
                        f.write(chunk)
                        left -= len(chunk)
                os.replace(tmp, p)
                with outer.lock:
                    outer.puts += 1
                self.send_response(201)
                self.send_header("Content-Length", "0")
                self.end_headers()

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.port = self.server.server_address[1]
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self) -> "HashCorruptingFakeServer":
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.shutdown()
        self.server.server_close()

    def files(self) -> dict[str, str]:
        return {str(p.relative_to(self.root)): sha256_file(p) for p in sorted(self.root.rglob("*")) if p.is_file()}


def make_files(directory: Path, raw_sizes: tuple[int, ...] = (3_000_000, 2_000_000), n_summaries: int = 3,
               seed: int = 0) -> dict[Path, str]:
    """Closed files as the daemon leaves them: small JSONL summaries and raw MCAP-named
    blobs (random bytes: the uploader does not look inside). Returns path -> SHA-256."""
    import random

    rng = random.Random(seed)
    d = Path(directory)
    (d / "summaries").mkdir(parents=True, exist_ok=True)
    (d / "raw").mkdir(parents=True, exist_ok=True)
    out: dict[Path, str] = {}
    t0 = time.time() - 3600
    for i in range(n_summaries):
        p = d / "summaries" / f"summaries-2026-12-11T08{i:02d}00Z.jsonl"
        p.write_bytes(b"".join(b'{"section": %d, "x": "%s"}\n' % (k, rng.randbytes(8).hex().encode())
                               for k in range(200 + 50 * i)))
        os.utime(p, (t0 + 10 * i, t0 + 10 * i))
        out[p] = sha256_file(p)
    for i, size in enumerate(raw_sizes):
        p = d / "raw" / f"raw-2026-12-11T08{i:02d}00Z.mcap"
        p.write_bytes(rng.randbytes(size))
        os.utime(p, (t0 + 10 * i, t0 + 10 * i))
        out[p] = sha256_file(p)
    return out


def expected_remote(files: dict[Path, str], vehicle: str, base_path: str = "") -> dict[str, str]:
    """Where each file must end up under the server's root: relative path -> SHA-256."""
    from edge.upload import date_for

    base = base_path.strip("/")
    return {"/".join(x for x in (base, vehicle, date_for(p.name, p.stat().st_mtime if p.exists() else 0.0), p.name) if x): sha
            for p, sha in files.items()}


def wait_for(predicate, timeout_s: float, interval_s: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval_s)
    return bool(predicate())


class LossWatch(threading.Thread):
    """Watches, every few ms, that no local file disappears before the server holds
    it with the right hash (the "nothing deleted locally before that" rule)."""

    def __init__(self, files: dict[Path, str], remote: dict[Path, Path]) -> None:
        super().__init__(daemon=True)
        self.files = files
        self.remote = remote  # local path -> server-side file path
        self.violations: list[str] = []
        self.deleted: set[Path] = set()
        self._stop_event = threading.Event()

    def check(self) -> None:
        for p, sha in self.files.items():
            if p in self.deleted or p.exists():
                continue
            r = self.remote[p]
            if not r.is_file():
                self.violations.append(f"{p.name} deleted locally but not on the server")
            elif sha256_file(r) != sha:
                self.violations.append(f"{p.name} deleted locally but the server's copy has another hash")
            self.deleted.add(p)

    def run(self) -> None:
        while not self._stop_event.wait(0.005):
            self.check()

    def stop(self) -> list[str]:
        self._stop_event.set()
        self.join(5)
        self.check()
        return self.violations
