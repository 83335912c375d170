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
import socket
import stat
import threading
from pathlib import Path
from typing import Any, Callable

SOCKET_MODE = 0o660


class StatusServer:
    """Serves `snapshot()` (a JSON-serialisable dict) to every client of `path`.

    A stale socket file left by a killed daemon is removed at start; a live one
    (another daemon answering) is refused, so two daemons never share a data dir
    unnoticed.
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

    def start(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() or self.path.is_symlink():
            if _answers(self.path):
                raise RuntimeError(f"another roughlog daemon is answering on {self.path}")
            self.path.unlink()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        # Bind under a umask that leaves no access for others, then set the exact mode:
        # there is no instant at which the socket is reachable by everyone.
        old = os.umask(0o117)
        try:
            sock.bind(str(self.path))
        finally:
            os.umask(old)
        os.chmod(self.path, SOCKET_MODE)
        sock.listen(8)
        sock.settimeout(0.2)
        self._sock = sock
        self._thread = threading.Thread(target=self._serve, name="status", daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        assert self._sock is not None
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except socket.timeout:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                self.errors += 1
                continue
            try:
                conn.settimeout(2.0)
                payload = json.dumps(json_safe(self._snapshot()), allow_nan=False)
                conn.sendall(payload.encode() + b"\n")
                self.served += 1
            except Exception as exc:  # a client that hangs up, or a snapshot that fails: keep serving
                self.errors += 1
                self._log(f"status: could not serve a client: {exc}")
            finally:
                conn.close()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        try:
            if self.path.exists() and stat.S_ISSOCK(self.path.stat().st_mode):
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
    try:
        query_status(path, timeout_s=1.0)
        return True
    except (OSError, ValueError):
        return False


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
