"""The status socket under contention, and the small refusals of issue 16.

- 200 clients connecting at once are all served (none refused), and a client that
  connects and never reads does not delay the others;
- `roughlog check` never opens a device a daemon may hold: a socket that is there
  but does not answer (a daemon busy or stopped in a debugger) makes it refuse, saying why;
- the status socket path: anything there that is not a socket is refused, never deleted;
- `check --config-only` fails a token file that `run` refuses; a refused start creates
  nothing; a depot that accepts and then never answers sets the upload's last_error.
"""

from __future__ import annotations

import os
import socket
import threading
import time
from pathlib import Path

import pytest

from edge.service.status import StatusServer, probe_daemon, query_status


def _cli(capsys, *args: str) -> tuple[int, str]:
    """`roughlog ARGS` in this process (the CLI's own main): exit status, stdout + stderr."""
    from edge.cli import main

    capsys.readouterr()
    try:
        rc = main(list(args))
    except SystemExit as exc:
        rc = int(exc.code or 0)
    out = capsys.readouterr()
    return rc, out.out + out.err


@pytest.mark.load
def test_200_concurrent_clients_all_served_and_a_silent_client_delays_nobody(tmp_path):
    big = {"pad": "x" * 300_000}  # more than a socket buffer: a client that does not read holds it
    srv = StatusServer(tmp_path / "s.sock", lambda: {"ok": True, **big}, log=lambda m: None)
    srv.start()
    try:
        silent = socket.socket(socket.AF_UNIX)
        silent.connect(str(srv.path))  # never reads
        results: list[float | str] = []
        lock = threading.Lock()
        go = threading.Event()

        def client() -> None:
            go.wait()
            t0 = time.monotonic()
            try:
                s = query_status(srv.path, timeout_s=30)
                r: float | str = time.monotonic() - t0 if s.get("ok") else "bad"
            except Exception as exc:  # noqa: BLE001 - counted as refused
                r = f"{type(exc).__name__}: {exc}"
            with lock:
                results.append(r)

        threads = [threading.Thread(target=client) for _ in range(200)]
        for t in threads:
            t.start()
        t_start = time.monotonic()
        go.set()
        for t in threads:
            t.join(60)
        wall_s = time.monotonic() - t_start
        refused = [r for r in results if isinstance(r, str)]
        assert len(results) == 200 and not refused, refused[:5]
        # the silent client holds its connection for CLIENT_TIMEOUT_S; the others were not
        # queued behind it: all 200 done in well under that (adapted to this machine's pace)
        assert max(results) < 2.0 + wall_s / 2, (max(results), wall_s)
        assert srv.served >= 200 and srv.snapshots <= srv.served
        silent.close()
    finally:
        srv.close()


def test_a_socket_path_that_is_not_a_socket_is_refused_and_kept(tmp_path):
    p = tmp_path / "status.sock"
    p.write_text("precious")
    with pytest.raises(RuntimeError, match="not a socket"):
        StatusServer(p, dict).start()
    assert p.read_text() == "precious"
    link = tmp_path / "link.sock"
    link.symlink_to(p)
    with pytest.raises(RuntimeError, match="symlink"):
        StatusServer(link, dict).start()
    assert p.read_text() == "precious" and link.is_symlink()


def test_a_stale_socket_is_replaced_and_a_live_one_refused(tmp_path):
    p = tmp_path / "s.sock"
    stale = socket.socket(socket.AF_UNIX)
    stale.bind(str(p))
    stale.close()  # the file stays, nobody listens: a killed daemon's
    assert probe_daemon(p)[0] == "absent"
    a = StatusServer(p, lambda: {"who": "a"})
    a.start()
    try:
        with pytest.raises(RuntimeError, match="another roughlog daemon"):
            StatusServer(p, lambda: {"who": "b"}).start()
        assert query_status(p)["who"] == "a"
    finally:
        a.close()
    assert not p.exists()


def test_check_does_not_open_the_devices_when_a_daemon_may_hold_them(tmp_path, capsys):
    # a listening socket that never answers: a daemon wedged, or too busy to answer in time
    sock_path = tmp_path / "busy.sock"
    busy = socket.socket(socket.AF_UNIX)
    busy.bind(str(sock_path))
    busy.listen(1)
    cfg = tmp_path / "r.toml"
    cfg.write_text(f'[storage]\ndata_dir = "{tmp_path / "data"}"\n[status]\nsocket = "{sock_path}"\n'
                   f'[sources.adc]\nkind = "serial"\n[sources.adc.serial]\nport = "{tmp_path / "adc-tty"}"\n'
                   f'[sources.gps]\nport = "{tmp_path / "gps-tty"}"\n')
    try:
        rc, out = _cli(capsys, "check", "--config", str(cfg), "--duration", "1")
    finally:
        busy.close()
    assert rc == 1
    assert "not opening the ADC and GPS" in out and "did not answer" in out, out
    assert "Traceback" not in out


def _upload_config(tmp_path: Path, token_mode: int, port: int = 9) -> Path:
    token = tmp_path / "token"
    token.write_text("abc123\n")
    os.chmod(token, token_mode)
    cfg = tmp_path / "u.toml"
    cfg.write_text(f'[vehicle]\nid = "tram-1"\n[storage]\ndata_dir = "{tmp_path / "data"}"\n'
                   f'[status]\nsocket = "{tmp_path / "run" / "s.sock"}"\n'
                   f'[upload]\nbase_url = "http://127.0.0.1:{port}/dav"\ntoken_file = "{token}"\n')
    return cfg


def test_check_config_only_fails_a_token_file_run_refuses_and_run_creates_nothing(tmp_path, capsys):
    from edge.service.config import load_config
    from edge.service.daemon import Daemon

    cfg = _upload_config(tmp_path, 0o644)
    rc, out = _cli(capsys, "check", "--config", str(cfg), "--config-only")
    assert rc == 1 and "token" in out and "refuse" in out, out
    with pytest.raises(Exception, match="token"):
        Daemon(load_config(cfg)).start()  # what `roughlog run` does first
    assert not (tmp_path / "data").exists() and not (tmp_path / "run").exists()
    os.chmod(tmp_path / "token", 0o600)
    rc, out = _cli(capsys, "check", "--config", str(cfg), "--config-only")
    assert rc == 0, out


def test_a_depot_that_accepts_and_never_answers_sets_last_error(tmp_path):
    from edge.upload import Outbox, UploadConfig, Uploader

    mute = socket.socket()
    mute.bind(("127.0.0.1", 0))
    mute.listen(8)  # accepts (the kernel does), never answers
    try:
        cfg = UploadConfig(base_url=f"http://127.0.0.1:{mute.getsockname()[1]}/dav", probe_timeout_s=0.5)
        up = Uploader(cfg, Outbox(tmp_path / "outbox"), "tram-1")
        assert up.probe() is False
        err = up.status()["last_error"]
        assert err and "timed out" in err, up.status()
    finally:
        mute.close()
