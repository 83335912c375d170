"""GPS NMEA: the real receiver captures through real pseudo-terminals at a paced
rate, every talker and sentence type, line-format faults, mutated sentences."""

from __future__ import annotations

import json
import math
import os
import re
import termios
import threading
import time
import tty
from pathlib import Path

import numpy as np
import pynmea2
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.nmea import KNOT_MPS, TALKERS, NmeaDecoder, NmeaReader

CAPTURES = Path("/work/shared/data/nmea")
if not CAPTURES.is_dir():
    CAPTURES = Path(__file__).resolve().parents[2] / "shared" / "data" / "nmea"
FILES = sorted(CAPTURES.glob("*.log"))


def _receiver_bytes(path: Path) -> bytes:
    """What the receiver sent: the file without its '#' header lines."""
    return b"".join(l for l in path.read_bytes().splitlines(keepends=True) if not l.startswith(b"#"))


def _expected_valid_epochs(data: bytes) -> dict[float, tuple[float, float]]:
    """Independent expectation: pynmea2 on every checksummed sentence found by a plain
    regex (after removing terminal escape codes); an epoch is valid when a
    position sentence says so and none says otherwise."""
    text = re.sub(rb"\x1b\[[0-9;]*[A-Za-z]", b"", data).decode("latin-1")
    says: dict[float, list[bool]] = {}
    pos: dict[float, tuple[float, float]] = {}
    for m in re.finditer(r"\$([A-Z]{2})(RMC|GGA|GNS),[^$*\r\n]*\*[0-9A-F]{2}", text):
        try:
            s = pynmea2.parse(m.group(0), check=True)
        except pynmea2.ParseError:
            continue
        if s.timestamp is None:
            continue
        tod = s.timestamp.hour * 3600 + s.timestamp.minute * 60 + s.timestamp.second + s.timestamp.microsecond / 1e6
        if m.group(2) == "RMC":
            ok = s.status == "A" and (s.mode_indicator or "A")[0] not in "NEMSV"
        elif m.group(2) == "GGA":
            if s.gps_qual in (None, ""):
                ok = None
            else:
                ok = 1 <= int(s.gps_qual) <= 5
        else:
            ok = any(ch in "ADFRP" for ch in s.mode_indicator) if s.mode_indicator else None
        if ok is not None:
            says.setdefault(tod, []).append(ok)
        if s.lat:
            pos[tod] = (s.latitude, s.longitude)
    return {tod: pos[tod] for tod, v in says.items() if any(v) and all(v) and tod in pos}


def _pty():
    master, slave = os.openpty()
    tty.setraw(slave, termios.TCSANOW)
    return master, slave, os.ttyname(slave)


def test_real_captures_through_ptys_at_a_paced_rate_every_valid_fix_out():
    """All captures at once, each on its own pty, 64-byte writes paced at 48 kB/s
    (a 9600-baud receiver sped up 50x): every valid fix out, malformed counted,
    the reader still running at the end."""
    assert len(FILES) >= 10, f"captures missing in {CAPTURES}"
    rate_bps = 48000.0
    runs = []
    for f in FILES:
        master, slave, path = _pty()
        reader = NmeaReader(path, 9600).start()
        runs.append((f, master, slave, reader))
    time.sleep(0.2)

    def feed(master, data):
        t0 = time.monotonic()
        for a in range(0, len(data), 64):
            os.write(master, data[a:a + 64])
            delay = t0 + (a + 64) / rate_bps - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    threads = [threading.Thread(target=feed, args=(m, _receiver_bytes(f))) for f, m, _, _ in runs]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    time.sleep(0.3)
    results = {}
    for f, master, slave, reader in runs:
        assert reader.reader._thread.is_alive(), f"{f.name}: the reader stopped"
        fixes = reader.get_fixes()
        reader.stop()
        fixes += reader.get_fixes()
        os.close(master)
        os.close(slave)
        results[f.name] = (fixes, reader.stats)
    for f in FILES:
        fixes, stats = results[f.name]
        data = _receiver_bytes(f)
        expected = _expected_valid_epochs(data)
        got = {fx.time_of_day_s: fx for fx in fixes if fx.valid}
        assert set(got) == set(expected), f"{f.name}: valid epochs differ"
        for tod, (lat, lon) in expected.items():
            assert got[tod].lat_deg == pytest.approx(lat, abs=1e-9) and got[tod].lon_deg == pytest.approx(lon, abs=1e-9)
        assert stats.consistent(), f.name
        assert stats.bytes_in == len(data), f"{f.name}: bytes lost on the pty"
        # the same stream fed in one piece gives the same tally (chunking does not matter)
        whole = NmeaDecoder()
        whole.feed(data, 0.0)
        whole.flush()
        assert (whole.stats.sentences, whole.stats.parsed, dict(whole.stats.malformed)) == \
            (stats.sentences, stats.parsed, dict(stats.malformed)), f.name
    # the faults the captures are known for are seen and counted
    m = {name: r[1].malformed for name, r in results.items()}
    assert m["firefly-II.log"]["checksum"] > 0 and m["gpsdf.log"]["checksum"] > 0
    assert m["st-teseo-liv4f.log"]["checksum"] == 1
    assert m["triton400.log"]["missing-checksum"] == 1          # the unterminated GGA
    assert results["et-332.log"][1].escape_codes > 0
    assert results["ublox-8.log"][1].noise_bytes > 0
    talkers = {fx.talker for r in results.values() for fx in r[0]}
    assert {"GP", "GN"} <= talkers
    assert sum(r[1].valid_fixes for r in results.values()) > 500


def _sentence(talker, stype, fields):
    return str(getattr(pynmea2, stype)(talker, stype, tuple(fields)))


@pytest.mark.parametrize("talker", ["GP", "GN", "GL", "GA", "BD", "GB", "QZ"])
def test_every_talker_rmc_gga_vtg_gns(talker):
    lines = [
        _sentence(talker, "RMC", ["120001.50", "A", "4807.038", "N", "01131.000", "E", "22.4", "84.4",
                                  "230394", "003.1", "W", "A"]),
        _sentence(talker, "VTG", ["84.4", "T", "", "M", "22.4", "N", "41.5", "K", "A"]),
        _sentence(talker, "GGA", ["120001.50", "4807.038", "N", "01131.000", "E", "2", "08", "0.9",
                                  "545.4", "M", "46.9", "M", "", ""]),
        _sentence(talker, "GNS", ["120002.50", "4807.040", "S", "01131.002", "W", "AN", "11", "1.1",
                                  "545.4", "46.9", "", ""]),
        _sentence(talker, "GNS", ["120003.50", "4807.040", "S", "01131.002", "W", "NN", "11", "1.1",
                                  "545.4", "46.9", "", ""]),
    ]
    dec = NmeaDecoder()
    fixes = dec.feed(("\r\n".join(lines) + "\r\n").encode(), 5.0) + dec.flush()
    assert [f.talker for f in fixes] == [talker] * 3
    a, b, c = fixes
    assert a.valid and a.quality == 2 and a.sats == 8 and a.hdop == 0.9
    assert a.lat_deg == pytest.approx(48 + 7.038 / 60) and a.lon_deg == pytest.approx(11 + 31.0 / 60)
    assert a.speed_mps == pytest.approx(41.5 / 3.6)      # VTG km/h wins over RMC knots (both 22.4 kn)
    assert a.course_deg == 84.4
    from datetime import datetime, timezone
    assert a.utc_s == datetime(1994, 3, 23, 12, 0, 1, 500000, tzinfo=timezone.utc).timestamp()
    assert b.valid and b.lat_deg < 0 and b.lon_deg < 0 and b.sats == 11 and math.isnan(b.speed_mps)
    assert b.utc_s == pytest.approx(a.utc_s + 1.0)       # date carried over from the RMC
    assert not c.valid
    assert dec.stats.consistent() and not dec.stats.malformed


def test_line_format_faults():
    good = _sentence("GP", "RMC", ["010203.00", "A", "5000.000", "N", "00100.000", "E", "10.0", "90.0",
                                   "010120", "", "", "A"])
    good2 = _sentence("GN", "RMC", ["010204.00", "A", "5000.001", "N", "00100.000", "E", "10.0", "90.0",
                                    "010120", "", "", "A"])
    nochk = good2.split("*")[0]
    bad = good[:-2] + ("00" if good[-2:] != "00" else "11")
    esc = good2[:-1] + "\x1b[H\x1b[J" + good2[-1]
    streams = {
        "crlf": f"{good}\r\n{good2}\r\n",
        "lf": f"{good}\n{good2}\n",
        "cr": f"{good}\r{good2}\r",
        "lfcr": f"{good}\n\r{good2}\n\r",
        "run-together": f"{good}{good2}",
        "unterminated-last": f"{good}\r\n{good2}",
        "double-dollar": f"${good}\r\n${good2}\r\n",
        "escape-in-checksum": f"{good}\r\n{esc}\r\n",
        "binary-noise": f"\x00\xff\x13junk{good}\r\n\x81\x82{good2}\r\n",
    }
    for name, s in streams.items():
        dec = NmeaDecoder()
        fixes = dec.feed(s.encode("latin-1"), 1.0) + dec.flush()
        assert [f.time_of_day_s for f in fixes if f.valid] == [3723.0, 3724.0], name
        assert dec.stats.consistent() and not dec.stats.malformed, name
    dec = NmeaDecoder()
    fixes = dec.feed(f"{good}\r\n{nochk}\r\n{bad}\r\n$GPGGA,0102\r\n".encode(), 1.0) + dec.flush()
    assert [f.time_of_day_s for f in fixes] == [3723.0]
    assert dict(dec.stats.malformed) == {"missing-checksum": 2, "checksum": 1}
    dec = NmeaDecoder()
    dec.feed(b"$GPRMC," + b"1" * 500 + b"\r\n" + good.encode() + b"\r\n", 1.0)
    assert dec.stats.malformed["too-long"] == 1 and dec.flush()[0].valid
    dec = NmeaDecoder()
    dec.feed(b"$GPRMC,\x01\x02*00\r\n", 1.0)
    assert dec.stats.malformed["binary"] == 1


def test_split_anywhere_gives_the_same_fixes():
    data = _receiver_bytes(CAPTURES / "et-332.log") + _receiver_bytes(CAPTURES / "triton400.log")
    ref = NmeaDecoder()
    ref_fixes = ref.feed(data, 0.0) + ref.flush()
    rng = np.random.default_rng(0)
    for _ in range(5):
        dec, fixes, pos = NmeaDecoder(), [], 0
        while pos < len(data):
            n = int(rng.integers(1, 40))
            fixes += dec.feed(data[pos:pos + n], 0.0)
            pos += n
        fixes += dec.flush()
        assert [(f.time_of_day_s, f.lat_deg, f.valid) for f in fixes] == \
            [(f.time_of_day_s, f.lat_deg, f.valid) for f in ref_fixes]
        assert dict(dec.stats.malformed) == dict(ref.stats.malformed)


_SAMPLES = [l for l in _receiver_bytes(CAPTURES / "neo-m8n.log").splitlines() if l.startswith(b"$")][:40] \
    if (CAPTURES / "neo-m8n.log").exists() else [b"$GPGGA,,,,,,0,,,,M,,M,,*66"]


@st.composite
def mutated(draw):
    s = bytearray(draw(st.sampled_from(_SAMPLES)))
    for _ in range(draw(st.integers(0, 4))):
        op = draw(st.sampled_from(["del", "ins", "flip", "trunc", "dollar", "cr"]))
        i = draw(st.integers(0, max(0, len(s) - 1)))
        if op == "del" and s:
            del s[i]
        elif op == "ins":
            s.insert(i, draw(st.integers(0, 255)))
        elif op == "flip" and s:
            s[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "trunc":
            del s[i:]
        elif op == "dollar":
            s.insert(i, 0x24)
        else:
            s.insert(i, 0x0D)
    return bytes(s)


@settings(max_examples=300, deadline=None)
@given(st.lists(mutated(), max_size=25), st.sampled_from([b"\r\n", b"\n", b"", b"\r"]), st.integers(1, 50))
def test_mutated_sentences_never_raise_and_tally_adds_up(sentences, sep, chunk):
    data = sep.join(sentences)
    dec = NmeaDecoder()
    fixes = []
    for a in range(0, len(data), chunk):
        fixes += dec.feed(data[a:a + chunk], a * 1e-3)
    fixes += dec.flush()
    st_ = dec.stats
    assert st_.consistent() and st_.bytes_in == len(data)
    for f in fixes:
        assert f.talker in TALKERS
        if f.valid:
            assert -90 <= f.lat_deg <= 90 and -180 <= f.lon_deg <= 180
        assert math.isnan(f.speed_mps) or f.speed_mps >= 0


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=600))
def test_random_bytes_never_raise(data):
    dec = NmeaDecoder()
    dec.feed(data, 0.0)
    dec.flush()
    assert dec.stats.consistent() and len(dec.splitter._buf) <= 160


def test_nmea_command_on_a_capture(capsys):
    from edge.cli import main
    rc = main(["nmea", str(CAPTURES / "triton400.log"), "--json"])
    lines = [json.loads(l) for l in capsys.readouterr().out.splitlines()]
    assert rc == 0
    fixes, summary = lines[:-1], lines[-1]["summary"]
    assert len(fixes) == 4 and all(f["valid"] for f in fixes) and fixes[0]["utc"] == "2013-04-01T03:01:29.000Z"
    assert summary["malformed"] == {"missing-checksum": 1}
    rc = main(["nmea", str(CAPTURES / "firefly-II.log")])
    out = capsys.readouterr().out
    assert rc == 0 and "malformed: checksum 23" in out
    assert main(["nmea", "/nonexistent/gps.log"]) == 2


def test_nmea_command_on_a_live_pty(capsys):
    from edge.cli import main
    master, slave, path = _pty()
    data = _receiver_bytes(CAPTURES / "bu353s4.log")

    def feed():
        time.sleep(0.3)
        for a in range(0, len(data), 128):
            os.write(master, data[a:a + 128])
            time.sleep(0.005)

    th = threading.Thread(target=feed)
    th.start()
    try:
        rc = main(["nmea", path, "--duration", "1.5", "--json", "--valid-only"])
    finally:
        th.join()
        os.close(master)
        os.close(slave)
    lines = [json.loads(l) for l in capsys.readouterr().out.splitlines()]
    assert rc == 0 and len(lines) - 1 == 25 and lines[-1]["summary"]["valid_fixes"] == 25
    assert lines[0]["speed_mps"] == pytest.approx(round(0.69 * KNOT_MPS, 3))


def test_nmea_command_stops_after_count_fixes_file_and_live_pty(capsys):
    from edge.cli import main
    assert main(["nmea", str(CAPTURES / "bu353s4.log"), "--json", "--count", "3"]) == 0
    assert len(capsys.readouterr().out.splitlines()) - 1 == 3
    master, slave, path = _pty()
    data = _receiver_bytes(CAPTURES / "bu353s4.log")

    def feed():
        time.sleep(0.3)
        os.write(master, data)   # all at once: the end-of-stream flush has fixes left to give

    th = threading.Thread(target=feed)
    th.start()
    try:
        rc = main(["nmea", path, "--duration", "1.5", "--json", "--count", "3"])
    finally:
        th.join()
        os.close(master)
        os.close(slave)
    lines = capsys.readouterr().out.splitlines()
    assert rc == 0 and len(lines) - 1 == 3, lines


def _checksummed(body: str) -> str:
    cs = 0
    for ch in body.encode():
        cs ^= ch
    return f"${body}*{cs:02X}\r\n"


def test_roughlog_nmea_names_an_impossible_date_without_a_traceback(tmp_path):
    # issue 16: a valid-checksum RMC dated 31 Feb printed a traceback (and poisoned the parser)
    p = tmp_path / "bad-date.nmea"
    p.write_text(_checksummed("GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,310299,003.1,W")
                 + _checksummed("GPRMC,123520,A,4807.038,N,01131.000,E,022.4,084.4,160126,003.1,W")
                 + _checksummed("GPRMC,123521,A,4807.038,N,01131.000,E,022.4,084.4,160126,003.1,W"))
    import subprocess
    import sys
    r = subprocess.run([sys.executable, "-m", "edge.cli", "nmea", str(p)], capture_output=True, text=True,
                       timeout=60, check=False)
    assert "Traceback" not in r.stderr + r.stdout
    assert "malformed: bad-date 1" in r.stdout
    assert "2 fixes (2 valid)" in r.stdout and r.returncode == 0


_PEAK_OF_NMEA = """
import sys
from edge.cli import main
rc = main(["nmea", sys.argv[1]])
print([x for x in open("/proc/self/status") if x.startswith("VmHWM")][0].strip(), file=sys.stderr)
sys.exit(0 if rc == 0 else 3)
"""


def test_roughlog_nmea_file_memory_does_not_grow_with_the_file(tmp_path):
    # issue 16: the file was read whole and split (~90 bytes of memory per input byte)
    import subprocess
    import sys

    rmc = _checksummed("GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,160126,003.1,W")
    chunk = ("# a capture comment line, skipped\n" + "noise without a sentence start " * 6 + "\n") * 99 + rmc

    def peak_rss_kib(n_chunks: int) -> int:
        path = tmp_path / f"cap{n_chunks}.nmea"
        with open(path, "w") as f:
            for _ in range(n_chunks):
                f.write(chunk)
        # VmHWM of the child's own address space (ru_maxrss would carry the parent's over exec)
        r = subprocess.run([sys.executable, "-c", _PEAK_OF_NMEA, str(path)], capture_output=True, text=True,
                           timeout=120, check=False)
        assert r.returncode == 0, r.stderr
        return int(r.stderr.split()[-2])

    small = peak_rss_kib(20)      # ~0.4 MB
    large = peak_rss_kib(150)     # ~3.2 MB (the whole-file read grew the peak by ~10 MiB here)
    assert large - small < 2 * 1024, f"peak RSS grew by {large - small} KiB for 2.8 MB more input"
