"""Storage: raw files cut by SIGKILL are recovered into valid MCAP; torn summaries lines set aside."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
from mcap.exceptions import McapError
from mcap.reader import make_reader

from edge.formats import rawlog
from edge.service.config import StorageConfig
from edge.service.storage import (RawStore, SummaryStore, recover_data_dir, recover_summaries_file)

WRITER = textwrap.dedent("""
    import sys, time
    import numpy as np
    from pathlib import Path
    from edge.formats import rawlog
    from edge.service.config import StorageConfig
    from edge.service.storage import RawStore
    cfg = StorageConfig(data_dir=Path(sys.argv[1]), chunk_size_bytes=16384, fsync_interval_s=0.05)
    meta = rawlog.RunMetadata(sample_rate_hz=10000.0, scale_mps2_per_count=(0.01,) * 4, run_id="cut")
    store = RawStore(cfg, "cut", meta)
    rng = np.random.default_rng(0)
    counter = 0
    while True:
        counts = rng.integers(-2000, 2000, size=(250, 4)).astype(np.int16)
        store.writer().write_accel(counter, counts, time.monotonic_ns(), time.time_ns())
        counter += 250
        if counter % 25000 == 0:
            print(counter, flush=True)
        time.sleep(0.001)
""")


def _standard_reader_counters(path: Path) -> list[int]:
    firsts = []
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        for schema, channel, message in reader.iter_messages(topics=[rawlog.TOPIC_ACCEL]):
            firsts.append(rawlog.decode_accel_block(message.data).first_counter)
    return firsts


def test_raw_file_cut_by_sigkill_is_recovered_into_valid_mcap(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    try:
        reached = 0
        while reached < 75000:
            line = proc.stdout.readline()
            assert line, "writer died"
            reached = int(line)
        time.sleep(0.2)  # past at least one more fsync interval
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    partial = list((tmp_path / "raw").glob("*.mcap.partial"))
    assert len(partial) == 1
    with open(partial[0], "rb") as f:  # the standard reader refuses the torn file...
        try:
            list(make_reader(f).iter_messages())
            refused = False
        except McapError:
            refused = True
    assert refused

    reports = recover_data_dir(StorageConfig(data_dir=tmp_path))
    assert [r.result for r in reports] == ["recovered"]
    assert not list((tmp_path / "raw").glob("*.partial"))
    final = tmp_path / "raw" / "cut-00000.mcap"
    firsts = _standard_reader_counters(final)  # ...and opens the recovered one
    # Everything that had been flushed before the kill is there, contiguous from 0.
    assert firsts[0] == 0
    assert firsts == list(range(0, 250 * len(firsts), 250))
    assert 250 * len(firsts) >= reached
    meta = rawlog.read_metadata(final)
    assert meta.extra["recovered"]["from"] == "cut-00000.mcap.partial"


def test_recovery_cut_midway_is_redone_from_the_original(tmp_path):
    cfg = StorageConfig(data_dir=tmp_path, chunk_size_bytes=4096)
    meta = rawlog.RunMetadata(sample_rate_hz=1000.0, scale_mps2_per_count=(0.01,), run_id="r")
    store = RawStore(cfg, "r", meta)
    for k in range(20):
        store.writer().write_accel(k * 100, np.full((100, 1), k, np.int16), 0, 0)
    store.writer().flush(fsync=True)
    partial = store.path
    os.close(os.open(partial, os.O_RDONLY))  # writer left open: as after a kill
    # a half-written .recovering file from an earlier, interrupted recovery
    (tmp_path / "raw" / "r-00000.mcap.recovering").write_bytes(b"\x89MCAP0\r\n garbage")
    reports = recover_data_dir(cfg)
    assert [r.result for r in reports] == ["recovered"]
    assert not list((tmp_path / "raw").glob("*.recovering"))
    assert len(_standard_reader_counters(tmp_path / "raw" / "r-00000.mcap")) == 20


def test_raw_file_torn_before_any_chunk_is_removed_and_reported(tmp_path):
    (tmp_path / "raw").mkdir()
    p = tmp_path / "raw" / "x-00000.mcap.partial"
    p.write_bytes(b"\x89MCAP0\r")
    reports = recover_data_dir(StorageConfig(data_dir=tmp_path))
    assert reports[0].result == "empty" and "no complete chunk" in reports[0].describe()
    assert not p.exists()


def test_rotation_by_size_gives_closed_valid_files(tmp_path):
    cfg = StorageConfig(data_dir=tmp_path, chunk_size_bytes=4096, rotate_size_bytes=1024 * 1024,
                        compression="none")
    closed = []
    meta = rawlog.RunMetadata(sample_rate_hz=1000.0, scale_mps2_per_count=(0.01,) * 4, run_id="rot")
    store = RawStore(cfg, "rot", meta, on_closed=closed.append)
    for k in range(1200):  # 1200 x 2 KiB = 2.3 MiB uncompressed -> 3 files
        store.writer().write_accel(k * 256, np.zeros((256, 4), np.int16), 0, 0)
    store.close()
    assert len(closed) == 3
    total = sum(len(_standard_reader_counters(p)) for p in closed)
    assert total == 1200
    assert [rawlog.read_metadata(p).file_index for p in closed] == [0, 1, 2]


def test_rotation_by_time(tmp_path):
    now = [0.0]
    cfg = StorageConfig(data_dir=tmp_path, rotate_interval_s=10.0)
    meta = rawlog.RunMetadata(sample_rate_hz=1000.0, scale_mps2_per_count=(0.01,), run_id="t")
    closed = []
    store = RawStore(cfg, "t", meta, on_closed=closed.append, clock=lambda: now[0])
    for k in range(30):
        now[0] = float(k)
        store.writer().write_accel(k * 10, np.zeros((10, 1), np.int16), 0, 0)
    store.close()
    assert len(closed) == 3


def test_torn_summaries_line_is_set_aside_and_reported(tmp_path):
    d = tmp_path / "summaries"
    d.mkdir()
    p = d / "run-00000.jsonl.partial"
    recs = [{"run_id": "run", "vehicle_id": "v", "channel": 0, "section": i, "time_start_utc": f"t{i}"}
            for i in range(3)]
    p.write_bytes(b"".join(json.dumps(r).encode() + b"\n" for r in recs) + b'{"run_id": "run", "sect')
    report = recover_summaries_file(p, d / "torn")
    assert report.result == "closed" and report.lines == 3 and report.torn
    final = d / "run-00000.jsonl"
    assert [json.loads(l) for l in final.read_text().splitlines()] == recs
    torn = list((d / "torn").iterdir())
    assert len(torn) == 1 and torn[0].read_bytes() == b'{"run_id": "run", "sect\n'
    assert "torn last line set aside" in report.describe()


def test_no_section_written_twice_across_restarts(tmp_path):
    d = tmp_path / "summaries"
    rec = {"run_id": "r", "vehicle_id": "v", "channel": 1, "section": 7, "time_start_utc": "2026-01-01T00:00:00Z",
           "levels_db": [1.0]}
    s1 = SummaryStore(d, "r")
    assert s1.append(rec) is True
    assert s1.append(dict(rec)) is False
    # the daemon is killed: the file stays .partial; recovery closes it; a new store starts
    recover_data_dir(StorageConfig(data_dir=tmp_path))
    s2 = SummaryStore(d, "r")
    assert s2.append(dict(rec)) is False
    assert s2.append({**rec, "section": 8}) is True
    s2.close()
    lines = [json.loads(l) for f in sorted(d.glob("*.jsonl")) for l in f.read_text().splitlines()]
    assert [r["section"] for r in lines] == [7, 8]
    assert sorted(p.name for p in d.glob("*.jsonl")) == ["r-00000.jsonl", "r-00001.jsonl"]
