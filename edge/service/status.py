"""The daemon's live status on a local Unix socket, and the client `roughlog status` uses.

Protocol: a client connects to the stream socket (mode 0660: the daemon's user and
group only) and reads one JSON object terminated by a newline; the server closes
the connection after writing it. Nothing is read from the client, so a client
cannot wedge or crash the server.

`format_status(status)` turns the object into the plain-text view a field engineer
reads.
"""

from __future__ import annotations

import json
import math
import os
import selectors
import socket
import stat
import threading
import time
from pathlib import Path
from typing import Any, Callable

SOCKET_MODE = 0o660


#: pending connections the kernel keeps for us (capped by net.core.somaxconn)
BACKLOG = 1024
#: connections being written at once; beyond, the newest wait in the kernel's backlog
MAX_CLIENTS = 512
#: a client that has not taken its status after this long is dropped (it cannot delay others)
CLIENT_TIMEOUT_S = 2.0


class StatusServer:
    """Serves `snapshot()` (a JSON-serialisable dict) to every client of `path`.

    One thread, never blocking on a client: the listening socket and every
    connection are non-blocking under one `selectors` loop, so hundreds of clients
    connecting at once are all accepted (backlog `BACKLOG`), each is written as much
    as its socket takes, and a client that does not read is dropped after
    `CLIENT_TIMEOUT_S` without delaying anyone else. The clients accepted together
    (one wake-up of the loop) share one snapshot; a client that comes later gets a new one.

    A stale socket left by a killed daemon is removed at start; a live one (another
    daemon answering) is refused, so two daemons never share a data dir unnoticed;
    anything at `path` that is not a socket is refused (never deleted).
    """

    def __init__(self, path: str | Path, snapshot: Callable[[], dict], log: Callable[[str], None] = print) -> None:
        self.path = Path(path)
        self._snapshot = snapshot
        self._log = log
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.served = 0
        self.errors = 0
        self.dropped_slow = 0
        self.snapshots = 0
        self._last_log_t = -1e9

    def preflight(self) -> None:
        """Raise (naming the path) if the socket cannot be ours: another daemon answers
        there, or something that is not a socket is in the way. Creates nothing."""
        p = self.path
        if p.is_symlink() or p.exists():
            try:
                mode = os.lstat(p).st_mode
            except OSError as exc:
                raise RuntimeError(f"status.socket {str(p)!r}: cannot inspect ({exc.strerror})") from None
            if not stat.S_ISSOCK(mode):
                raise RuntimeError(f"status.socket {str(p)!r}: exists and is not a socket "
                                   f"({'a symlink' if stat.S_ISLNK(mode) else 'a file or directory'}); "
                                   f"refusing to delete it")
            if _answers(p):
                raise RuntimeError(f"another roughlog daemon is answering on {p}")

    def start(self) -> None:
        self.preflight()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.is_symlink() or self.path.exists():
            self.path.unlink()  # a stale socket (preflight: a socket, nobody answering)
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        # Bind under a umask that leaves no access for others, then set the exact mode:
        # there is no instant at which the socket is reachable by everyone.
        old = os.umask(0o117)
        try:
            sock.bind(str(self.path))
        finally:
            os.umask(old)
        os.chmod(self.path, SOCKET_MODE)
        sock.listen(BACKLOG)
        sock.setblocking(False)
        self._sock = sock
        self._thread = threading.Thread(target=self._serve, name="status", daemon=True)
        self._thread.start()

    def _new_payload(self) -> bytes:
        self.snapshots += 1
        return json.dumps(json_safe(self._snapshot()), allow_nan=False).encode() + b"\n"

    def _note_error(self, text: str) -> None:
        self.errors += 1
        now = time.monotonic()
        if now - self._last_log_t >= 10.0:  # a storm of failing clients must not flood the log
            self._last_log_t = now
            self._log(f"status: {text} ({self.errors} errors so far)")

    def _serve(self) -> None:
        assert self._sock is not None
        sel = selectors.DefaultSelector()
        sel.register(self._sock, selectors.EVENT_READ, None)
        clients: dict[socket.socket, list] = {}  # conn -> [memoryview left to send, deadline]
        try:
            while not self._stop.is_set():
                timeout = 0.2
                if clients:
                    timeout = max(0.0, min(timeout, min(d for _, d in clients.values()) - time.monotonic()))
                for key, _ in sel.select(timeout):
                    if key.data is None:
                        self._accept(sel, clients)
                    else:
                        self._write(sel, clients, key.fileobj)
                now = time.monotonic()
                for conn in [c for c, (_, d) in clients.items() if d <= now]:
                    self.dropped_slow += 1
                    self._drop(sel, clients, conn)
        finally:
            for conn in list(clients):
                self._drop(sel, clients, conn)
            sel.close()

    def _accept(self, sel, clients) -> None:
        """Accept every connection waiting, then take one snapshot for them all: taken after
        each of them connected, so no client gets a status older than its request."""
        assert self._sock is not None
        new: list[socket.socket] = []
        while len(clients) + len(new) < MAX_CLIENTS:
            try:
                conn, _ = self._sock.accept()
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:
                if not self._stop.is_set():
                    self._note_error(f"accept failed: {exc}")
                break
            conn.setblocking(False)
            new.append(conn)
        if not new:
            return
        try:
            payload = self._new_payload()
        except Exception as exc:  # noqa: BLE001 - a snapshot that fails: say so, keep serving
            self._note_error(f"the snapshot failed: {type(exc).__name__}: {exc}")
            for conn in new:
                conn.close()
            return
        deadline = time.monotonic() + CLIENT_TIMEOUT_S
        for conn in new:
            clients[conn] = [memoryview(payload), deadline]
            sel.register(conn, selectors.EVENT_WRITE, True)
            self._write(sel, clients, conn)

    def _write(self, sel, clients, conn) -> None:
        entry = clients.get(conn)
        if entry is None:
            return
        try:
            n = conn.send(entry[0])
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:  # the client hung up
            self._note_error(f"could not serve a client: {exc}")
            self._drop(sel, clients, conn)
            return
        entry[0] = entry[0][n:]
        if not entry[0]:
            self.served += 1
            self._drop(sel, clients, conn)

    @staticmethod
    def _drop(sel, clients, conn) -> None:
        clients.pop(conn, None)
        try:
            sel.unregister(conn)
        except (KeyError, ValueError):
            pass
        conn.close()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        try:
            if stat.S_ISSOCK(os.lstat(self.path).st_mode):
                self.path.unlink()
        except OSError:
            pass


def json_safe(obj: Any) -> Any:
    """`obj` with NaN/inf floats as None (JSON has no NaN: an unknown value is null),
    numpy scalars and arrays as Python values, paths and other objects as strings."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, bool) or obj is None or isinstance(obj, (int, str)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if hasattr(obj, "tolist"):  # numpy scalars and arrays
        return json_safe(obj.tolist())
    return str(obj)


def _answers(path: Path) -> bool:
    return probe_daemon(path, timeout_s=1.0)[0] != "absent"


def probe_daemon(path: str | Path, timeout_s: float = 3.0) -> tuple[str, dict | str]:
    """Is a daemon behind the status socket `path`? ``("answering", status)``,
    ``("absent", why)`` when none can be (no socket file, or nobody listening on it:
    connection refused), or ``("busy", why)`` when one may be there but gave no
    status in time (a full backlog, a timeout, a torn reply): then it must be taken
    as running, e.g. its devices are not to be opened by anyone else."""
    try:
        return "answering", query_status(path, timeout_s=timeout_s)
    except (FileNotFoundError, ConnectionRefusedError) as exc:
        return "absent", f"{path}: {exc.strerror or exc}"
    except (OSError, ValueError) as exc:
        return "busy", f"{path}: a daemon may be running but did not answer in {timeout_s:g} s ({exc})"


def query_status(path: str | Path, timeout_s: float = 3.0) -> dict:
    """Read the running daemon's status from its socket; OSError when none answers."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC) as sock:
        sock.settimeout(timeout_s)
        sock.connect(str(path))
        chunks = []
        while True:
            data = sock.recv(65536)
            if not data:
                break
            chunks.append(data)
    text = b"".join(chunks).decode("utf-8")
    if not text.strip():
        raise ValueError(f"{path}: the daemon closed the connection without a status")
    return json.loads(text)


def _fmt(value: Any, spec: str = "", unit: str = "") -> str:
    if value is None:
        return "-"
    if isinstance(value, float) and spec:
        return f"{value:{spec}}{unit}"
    return f"{value}{unit}"


def _bytes(n: Any) -> str:
    if n is None:
        return "-"
    n = float(n)
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n}"


def format_status(s: dict) -> str:
    """Plain-text view of a status object (what `roughlog status` prints)."""
    lines = []
    lines.append(f"roughlog {s.get('state', '?')}  vehicle {s.get('vehicle_id') or '-'}  "
                 f"run {s.get('run_id') or '-'}  pid {s.get('pid', '-')}  uptime {_fmt(s.get('uptime_s'), '.0f', ' s')}")
    for src in s.get("sources", []):
        line = f"  source {src.get('name')}: {src.get('state')}"
        if src.get("rate_hz") is not None or src.get("min_rate_hz") is not None:
            line += (f", rate {_fmt(src.get('rate_hz'), '.1f', ' Hz')} (nominal {_fmt(src.get('nominal_rate_hz'), '.0f', ' Hz')}, "
                     f"minimum {_fmt(src.get('min_rate_hz'), '.0f', ' Hz')})")
        if "frames_lost" in src:
            line += f", frames lost {src.get('frames_lost')}, samples lost {src.get('samples_lost', 0)}"
        if "queue_dropped" in src:
            line += f", queue dropped {src.get('queue_dropped')}"
        if src.get("error"):
            line += f", error: {src['error']}"
        lines.append(line)
    gps = s.get("gps") or {}
    lines.append(f"  gps: fix {gps.get('fix', '-')}, satellites {_fmt(gps.get('satellites'))}, "
                 f"hdop {_fmt(gps.get('hdop'), '.1f')}, speed {_fmt(gps.get('speed_mps'), '.1f', ' m/s')}, "
                 f"lat {_fmt(gps.get('lat_deg'), '.6f')}, lon {_fmt(gps.get('lon_deg'), '.6f')}")
    lines.append(f"  chainage {_fmt(s.get('chainage_m'), '.1f', ' m')}, sections done {s.get('sections_done', 0)}"
                 f" (records {s.get('records_written', 0)}, queue-overflow sections {s.get('sections_overflow', 0)})")
    d = s.get("disk") or {}
    lines.append(f"  disk: {d.get('data_dir', '-')} uses {_bytes(d.get('used_bytes'))} of quota "
                 f"{_bytes(d.get('quota_bytes'))}, filesystem free {_bytes(d.get('fs_free_bytes'))}, "
                 f"raw recording {'ON' if d.get('raw_recording', True) else 'OFF (disk full)'}"
                 f", raw files deleted {d.get('raw_deleted', 0)}")
    u = s.get("upload")
    if u:
        lines.append(f"  upload: {u.get('state', '-')}, queue {u.get('files', u.get('queue_files', '-'))} files "
                     f"{_bytes(u.get('bytes', u.get('queue_bytes')))}, oldest {u.get('oldest') or '-'}, "
                     f"last success {u.get('last_success') or '-'}, last error {u.get('last_error') or '-'}")
    else:
        lines.append("  upload: not configured")
    mem = s.get("memory")
    if mem:
        lines.append(f"  memory: RSS {_bytes(mem.get('rss_bytes'))} (anonymous {_bytes(mem.get('rss_anon_bytes'))}, "
                     f"files {_bytes(mem.get('rss_file_bytes'))}), malloc in use {_bytes(mem.get('malloc_in_use_bytes'))}"
                     f", free held {_bytes(mem.get('malloc_free_bytes'))}")
    errs = s.get("last_errors") or []
    if errs:
        lines.append("  last errors:")
        for e in errs[-10:]:
            lines.append(f"    {e}")
    else:
        lines.append("  last errors: none")
    return "\n".join(lines)
