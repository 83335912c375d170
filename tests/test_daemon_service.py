"""The daemon as systemd runs it: sd_notify on a real datagram socket, the status socket,
`roughlog status` / `roughlog check` against it, SIGTERM; and the full-disk behaviour."""

from __future__ import annotations

import json
import os
import socket
import stat
import threading
import time

import pytest
from mcap.reader import make_reader

from tests.daemon_helpers import env_with_cache, roughlog, short_scenario, start_roughlog, stop, wait_for


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.getbasetemp() / "simcache"


class NotifyListener:
    """What systemd does: a datagram socket at $NOTIFY_SOCKET, every message kept with its arrival time."""

    def __init__(self, path) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.2)
        self.messages: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data = self.sock.recv(4096)
            except socket.timeout:
                continue
            self.messages.append((time.monotonic(), data.decode()))

    def has(self, text: str) -> bool:
        return any(text in m for _, m in self.messages)

    def close(self) -> None:
        self._stop.set()
        self._t.join(2)
        self.sock.close()


@pytest.mark.load  # the daemon end to end of the load step (CI runs it again with four CPU hogs)
def test_notify_status_check_and_sigterm(tmp_path, cache):
    data = tmp_path / "data"
    listener = NotifyListener(tmp_path / "notify")
    env = env_with_cache(cache, NOTIFY_SOCKET=str(tmp_path / "notify"), WATCHDOG_USEC="1000000")
    proc = start_roughlog("run", "--simulate", str(short_scenario(tmp_path)), "--data-dir", str(data),
                          "--speedup", "1", "--loop", env=env, log=tmp_path / "daemon.log")
    sock = data / "status.sock"
    try:
        wait_for(lambda: listener.has("READY=1"), 180, "READY=1")
        assert stat.S_IMODE(os.stat(sock).st_mode) == 0o660

        def status():
            r = roughlog("status", "--socket", str(sock), "--json")
            return json.loads(r.stdout) if r.returncode == 0 else None

        st = wait_for(lambda: (s := status()) and s["sections_done"] >= 2 and s, 60, "two sections")
        adc = next(s for s in st["sources"] if s["name"] == "adc")
        assert adc["state"] == "open" and adc["rate_hz"] == pytest.approx(10000, rel=0.03)
        assert adc["min_rate_hz"] == pytest.approx(1333.33, abs=0.01) and adc["frames_lost"] == 0
        assert st["gps"]["fix"] is True and st["gps"]["satellites"] == 12 and st["gps"]["hdop"] == 0.8
        assert st["gps"]["speed_mps"] == pytest.approx(15.0, abs=0.1)
        assert st["chainage_m"] > 0 and st["disk"]["raw_recording"] is True and st["upload"] is None

        text = roughlog("status", "--socket", str(sock))
        assert text.returncode == 0 and "satellites 12" in text.stdout and "sections done" in text.stdout

        chk = roughlog("check", "--socket", str(sock), "--data-dir", str(data))
        assert chk.returncode == 0, chk.stdout + chk.stderr
        for name in ("config", "disk", "adc", "gps"):
            assert f"PASS {name}:" in chk.stdout, chk.stdout

        # WATCHDOG=1 from the pipeline loop at half of WATCHDOG_USEC; what must hold is
        # systemd's rule, a ping within every WATCHDOG_USEC (1 s): with four CPU hogs at load
        # 14-16 the gaps reached 0.93 s, which a bound of 0.9 s failed and systemd survives
        dogs = [t for t, m in listener.messages if "WATCHDOG=1" in m]
        assert len(dogs) >= 3
        gaps = [b - a for a, b in zip(dogs, dogs[1:])]
        assert max(gaps[-5:]) < 1.0, gaps
        assert any(m.startswith("STATUS=") or "\nSTATUS=" in m for _, m in listener.messages)
    finally:
        t0 = time.monotonic()
        rc = stop(proc, timeout_s=30)
        stop_s = time.monotonic() - t0
        listener.close()
    assert rc == 0, (tmp_path / "daemon.log").read_text()[-3000:]
    assert stop_s < 30
    assert listener.has("STOPPING=1")
    assert not list(data.rglob("*.partial")), "SIGTERM closes every file"
    assert not sock.exists()
    for p in (data / "raw").glob("*.mcap"):
        with open(p, "rb") as f:
            assert make_reader(f).get_summary() is not None
    lines = [json.loads(l) for p in (data / "summaries").glob("*.jsonl") for l in p.read_text().splitlines()]
    assert len(lines) >= 2
    # after the daemon has gone, `status` says so and `check` fails its source checks
    assert roughlog("status", "--socket", str(sock)).returncode == 1


def test_check_fails_without_sources_and_with_a_bad_config(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[storage]\nfsync_interval_s = 0\n")
    r = roughlog("check", "--config", str(bad), "--config-only")
    assert r.returncode == 1 and "FAIL config: 1 problem(s)" in r.stdout and "storage.fsync_interval_s = 0" in r.stdout
    cfg = tmp_path / "missing-devices.toml"
    cfg.write_text(f'[sources.adc]\nkind = "serial"\n[sources.adc.serial]\nport = "{tmp_path}/no-adc"\n'
                   f'[sources.gps]\nport = "{tmp_path}/no-gps"\n[status]\nsocket = "{tmp_path}/none.sock"\n')
    r = roughlog("check", "--config", str(cfg), "--data-dir", str(tmp_path / "d"), "--duration", "1")
    assert r.returncode == 1
    assert "PASS config:" in r.stdout and "PASS disk:" in r.stdout
    assert "FAIL adc:" in r.stdout and "FAIL gps:" in r.stdout


def test_full_disk_keeps_deriving_and_keeping_summaries(tmp_path, cache):
    data = tmp_path / "data"
    (data / "summaries").mkdir(parents=True)
    # summaries not yet uploaded (never deleted by the quota) fill most of the quota
    ballast = data / "summaries" / "earlier-20260101T000000Z-00000.jsonl"
    ballast.write_text("".join(json.dumps({"ballast": i, "pad": "x" * 100}) + "\n" for i in range(8000)))
    size0 = ballast.stat().st_size
    cfg = tmp_path / "small.toml"
    cfg.write_text(f"[storage]\nquota_bytes = {size0 + 200_000}\nreserve_bytes = 100000\n"
                   "rotate_interval_s = 2.0\nchunk_size_bytes = 4096\ncompression = \"none\"\n")
    r = roughlog("run", "--simulate", str(short_scenario(tmp_path)), "--data-dir", str(data), "--config", str(cfg),
                 "--speedup", "2", env=env_with_cache(cache), timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "DISK FULL" in r.stderr and "raw recording paused; derivation and summaries go on" in r.stderr
    assert "deleted raw file" in r.stderr
    assert ballast.stat().st_size == size0
    records = [json.loads(l) for p in (data / "summaries").glob("sim-tram-*.jsonl") for l in p.read_text().splitlines()]
    # 300 m: sections 0..13 complete, 14 cut by the end; every one derived although the disk was full
    # (the first ~60 m have no valid segment whatever the disk: `roughlog replay` of a normal run
    # gives the same, it is the derivation's start, not the quota)
    assert sorted({rec["section"] for rec in records}) == list(range(15))
    assert sum(rec["segments_used"] == 10 for rec in records) >= 9
    used = sum(p.stat().st_size for p in data.rglob("*") if p.is_file() and ".simcache" not in p.parts
               and "truth" not in p.parts)
    assert used <= size0 + 200_000 + 64 * 1024  # within the quota (plus the chunk being written)
    for p in (data / "raw").glob("*.mcap"):
        with open(p, "rb") as f:
            assert make_reader(f).get_summary() is not None
