"""The status socket: mode 0660, one JSON object per connection, stale sockets replaced."""

from __future__ import annotations

import os
import socket
import stat

import pytest

from edge.service.status import StatusServer, format_status, query_status


def test_serves_json_with_owner_group_mode(tmp_path):
    path = tmp_path / "s.sock"
    n = [0]

    def snap():
        n[0] += 1
        return {"state": "running", "uptime_s": 1.5, "sections_done": n[0], "gps": {"fix": True, "satellites": 9}}

    srv = StatusServer(path, snap, log=lambda m: None)
    srv.start()
    try:
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o660
        assert query_status(path)["sections_done"] == 1
        assert query_status(path)["sections_done"] == 2
        text = format_status(query_status(path))
        assert "sections done 3" in text and "satellites 9" in text
        with pytest.raises(RuntimeError, match="another roughlog daemon"):
            StatusServer(path, snap).start()
    finally:
        srv.close()
    assert not path.exists()


def test_stale_socket_replaced_and_failing_snapshot_survived(tmp_path):
    path = tmp_path / "s.sock"
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(str(path))
    stale.close()  # a killed daemon's socket file: nobody answers
    calls = [0]

    def snap():
        calls[0] += 1
        if calls[0] == 1:
            raise ValueError("boom")
        return {"ok": True}

    log = []
    srv = StatusServer(path, snap, log=log.append)
    srv.start()
    try:
        with pytest.raises(ValueError, match="without a status"):
            query_status(path)
        assert query_status(path) == {"ok": True}
        assert any("boom" in m for m in log)
    finally:
        srv.close()
    with pytest.raises(OSError):
        query_status(path, timeout_s=0.5)


def test_status_with_unknown_values_is_still_valid_json(tmp_path):
    # a NaN (e.g. no rate estimate yet) must reach the client as null, not break the server
    import json
    import numpy as np

    from edge.service.status import StatusServer, query_status

    snap = {"rate_hz": float("nan"), "ppm": np.float64("inf"), "lost": np.int64(3), "arr": np.array([1.0, np.nan]),
            "path": tmp_path}
    server = StatusServer(tmp_path / "s.sock", lambda: snap, log=lambda m: None)
    server.start()
    try:
        got = query_status(tmp_path / "s.sock", timeout_s=2.0)
    finally:
        server.close()
    assert got == {"rate_hz": None, "ppm": None, "lost": 3, "arr": [1.0, None], "path": str(tmp_path)}
    assert server.errors == 0
    json.dumps(got, allow_nan=False)
