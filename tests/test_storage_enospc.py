"""Storage against the kernel's real ENOSPC: a small tmpfs as the data directory, filled by dd
across a file rotation and freed again, while the daemon's storage thread writes raw blocks and
summary records (issue 16).

Guaranteed afterwards: no derived record lost or duplicated, no torn line in a closed
``.jsonl``, every closed ``.mcap`` valid, raw recording resumed without a restart, and the
status truthful throughout (what was really lost is counted, nothing else).
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from drivers.types import SampleBlock
from edge.formats import rawlog
from edge.service.config import MiB, config_from_mapping
from edge.service.daemon import Daemon
from edge.service.storage import Quota, RawStore, SummaryStore, record_key
from tests.fs_helpers import DiskHog, small_tmpfs

pytestmark = pytest.mark.load  # also run with four CPU hogs (README, Run the tests)

RATE_HZ = 10000.0
N_CH = 4
BLOCK = 250


def _daemon(data_dir: Path, *, rotate_s: float = 1.0, pending_max: int | None = None) -> Daemon:
    cfg = config_from_mapping({"vehicle": {"id": "tram-7"}, "storage": {
        "data_dir": str(data_dir), "quota_bytes": 64 * MiB, "reserve_bytes": 64 * 1024}}, source="test")
    st = cfg.storage.__class__(**{**cfg.storage.__dict__, "rotate_interval_s": rotate_s, "chunk_size_bytes": 16384,
                                  "fsync_interval_s": 0.1})
    cfg = cfg.__class__(**{**cfg.__dict__, "storage": st})
    d = Daemon(cfg, run_id="full")
    for p in (st.data_dir, st.raw_dir, st.summaries_dir):
        p.mkdir(parents=True, exist_ok=True)
    # the storage half of Daemon.start: the same objects, the same thread, no sources
    d.quota = Quota(st, log=lambda m: None)
    d.summaries = SummaryStore(st.summaries_dir, d.run_id)
    meta = rawlog.RunMetadata(sample_rate_hz=RATE_HZ, scale_mps2_per_count=(0.01,) * N_CH, run_id=d.run_id)
    d.raw = RawStore(st, d.run_id, meta, on_closed=lambda p: d.closed_raw.__setitem__(p.name, _counters(p)))
    d.closed_raw = {}  # type: ignore[attr-defined]  # name -> accel counters, read when closed
    if pending_max is not None:
        import collections
        d.records_pending = collections.deque(maxlen=pending_max)
    return d


def _record(i: int) -> dict:
    return {"run_id": "full", "vehicle_id": "tram-7", "channel": i % N_CH, "section": i // N_CH,
            "time_start_utc": f"2026-12-16T10:{i // 600 % 60:02d}:{i // 10 % 60:02d}.{i % 10}Z",
            "bands_db": [round(0.1 * k + i, 3) for k in range(40)]}


class Feeder:
    """The pipeline's side of the storage queue: raw blocks at ~ real rate, a record every 50 ms."""

    def __init__(self, d: Daemon) -> None:
        self.d = d
        self.blocks = 0
        self.records = 0
        self.stop = threading.Event()
        self.rng = np.random.default_rng(1)
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        t_next = time.monotonic()
        while not self.stop.is_set():
            for _ in range(2):
                counts = self.rng.integers(-3000, 3000, size=(BLOCK, N_CH)).astype(np.int16)
                b = SampleBlock(self.blocks * BLOCK, counts, np.ones(BLOCK, bool), time.monotonic(), 0.01, RATE_HZ)
                if self.d.store_q.put(("block", b, time.time_ns())):
                    self.blocks += 1
                else:
                    raise AssertionError("storage queue full: the storage thread stalled")
            self.d.store_q.put_always(("record", _record(self.records)))
            self.records += 1
            t_next += 0.05
            time.sleep(max(0.0, t_next - time.monotonic()))


def _closed_records(summaries_dir: Path) -> list[dict]:
    out = []
    for p in sorted(summaries_dir.glob("*.jsonl")):
        data = p.read_bytes()
        assert data.endswith(b"\n") or not data, f"{p.name}: closed file does not end in a newline"
        for line in data.splitlines():
            out.append(json.loads(line))  # a torn line raises here
    return out


def _counters(path: Path) -> list[int]:
    """The accel blocks' first counters, through the standard mcap reader (a torn file fails here)."""
    firsts = []
    with open(path, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None, f"{path.name}: not a valid closed MCAP"
        for _, _, m in reader.iter_messages(topics=[rawlog.TOPIC_ACCEL]):
            firsts.append(rawlog.decode_accel_block(m.data).first_counter)
    return firsts


def assert_nothing_lost(d: Daemon, feeder: "Feeder", blocks_resumed: int) -> None:
    """What a disk fault must leave behind (a full disk here, a failing one in
    tests/test_storage_eio.py): every derived record in a closed file exactly once, no
    torn line; every closed raw file valid, recording resumed, no block twice, and every
    block produced in a closed file (or in one the quota deleted to make room, counted),
    or counted as skipped while paused, or lost with a chunk given up."""
    recs = _closed_records(d.config.storage.summaries_dir)
    keys = [record_key(r) for r in recs]
    assert len(keys) == len(set(keys)), "a record was written twice"
    assert sorted(r["section"] * N_CH + r["channel"] for r in recs) == list(range(feeder.records))
    assert d.records_lost == 0 and d.records_written == feeder.records
    assert not list(d.config.storage.summaries_dir.glob("*.partial"))
    raw_dir = d.config.storage.raw_dir
    on_disk = {p.name: _counters(p) for p in raw_dir.glob("*.mcap")}
    assert set(on_disk) <= set(d.closed_raw)
    deleted = set(d.closed_raw) - set(on_disk)
    assert len(deleted) == d.quota.state.raw_deleted
    firsts = [c for cs in d.closed_raw.values() for c in cs]
    assert len(firsts) == len(set(firsts)), "a raw block was written twice"
    assert max(c for cs in on_disk.values() for c in cs) >= blocks_resumed * BLOCK, "raw did not resume"
    assert not list(raw_dir.glob("*.partial")), "a raw file given up was not salvaged"
    # messages_lost also counts the records' raw copies: an upper bound on blocks lost
    assert len(firsts) + d.raw_skipped_full <= feeder.blocks <= len(firsts) + d.raw_skipped_full + \
        d.raw.messages_lost
    # the feeder's only raw items are blocks of BLOCK valid samples: the samples the raw files miss
    assert d.raw_samples_not_recorded == d.raw_skipped_full * BLOCK
    assert d.status()["disk"]["raw_samples_not_recorded"] == d.raw_samples_not_recorded


def test_real_full_disk_across_a_rotation_loses_and_duplicates_nothing(tmp_path):
    with small_tmpfs(tmp_path / "mnt", 6 * MiB) as mnt:
        d = _daemon(mnt / "data")
        hog = DiskHog(mnt)
        feeder = Feeder(d)
        storage = threading.Thread(target=d._storage_loop, daemon=True)
        storage.start()
        feeder.thread.start()
        seen = {"pending": 0, "raw_paused": False}

        def watch(seconds: float) -> None:
            t_end = time.monotonic() + seconds
            while time.monotonic() < t_end:
                disk = d.status()["disk"]
                seen["pending"] = max(seen["pending"], disk["records_pending"])
                seen["raw_paused"] |= not disk["raw_recording"]
                assert disk["records_lost"] == 0
                time.sleep(0.05)

        try:
            watch(1.2)
            hog.fill()  # 100 % full: every write now fails with ENOSPC, across >= 2 rotations
            watch(2.5)
            full_status = d.status()["disk"]
            hog.free()
            watch(2.0)
            t_end = time.monotonic() + 20.0  # resumption waits out the back-off (daemon.RAW_BACKOFF_MAX_S)
            while time.monotonic() < t_end and not (d.status()["disk"]["raw_recording"] and not d.raw.broken):
                watch(0.2)
            blocks_resumed = feeder.blocks
            watch(1.0)
            resumed_status = d.status()["disk"]
        finally:
            feeder.stop.set()
            feeder.thread.join(5)
            d._pipeline_done.set()
            storage.join(30)
            hog.close()
        assert not storage.is_alive()

        # the status said the truth during the outage
        assert seen["pending"] > 0 and seen["raw_paused"], seen
        assert full_status["summary_write_errors"] > 0
        assert resumed_status["raw_recording"] is True, resumed_status
        assert resumed_status["records_pending"] == 0
        assert_nothing_lost(d, feeder, blocks_resumed)


def test_a_file_closed_while_the_disk_is_full_is_queued_for_upload_when_room_returns(tmp_path):
    """Found by bench/soak.py: the outbox's state is on the data disk, so a summaries file
    closed while it was full could not be queued and waited for the next start's scan (6 of
    31 files in 30 min). Now it is retried from the storage loop and queued once there is room."""
    from edge.upload import Outbox

    with small_tmpfs(tmp_path / "mnt", 2 * MiB) as mnt:
        d = _daemon(mnt / "data")
        d.outbox = Outbox(d.config.storage.data_dir / "outbox")
        d.summaries = SummaryStore(d.config.storage.summaries_dir, d.run_id, on_closed=d._closed_file)
        hog = DiskHog(mnt)
        try:
            d._append_record(_record(0))
            hog.fill()
            closed = d.summaries.rotate()
            assert closed is not None and closed.exists()
            assert d.outbox.entries() == [] and d.status()["disk"]["files_not_queued_for_upload"] == 1
            d._storage_repair(time.monotonic())  # still full: it stays waiting
            assert d.outbox.entries() == []
            hog.free()
            d._storage_repair(time.monotonic())
        finally:
            hog.close()
            d.outbox.close()
        assert [e.name for e in d.outbox.entries()] == [closed.name]
        assert d.status()["disk"]["files_not_queued_for_upload"] == 0


def test_records_lost_counts_exactly_what_did_not_fit_in_memory(tmp_path):
    with small_tmpfs(tmp_path / "mnt", 2 * MiB) as mnt:
        d = _daemon(mnt / "data", pending_max=5)
        hog = DiskHog(mnt)
        try:
            d._append_record(_record(0))
            hog.fill()
            for i in range(1, 13):  # 12 records while full: 5 fit in memory, 7 are lost
                # (each > a page: tmpfs would still take a small one into the page already allocated)
                d._append_record({**_record(i), "pad": "z" * 5000})
            assert d.status()["disk"]["records_lost"] == 7
            hog.free()
            d._retry_pending()
            d.summaries.close()
        finally:
            hog.close()
        recs = _closed_records(d.config.storage.summaries_dir)
        assert sorted(r["section"] * N_CH + r["channel"] for r in recs) == [0, 8, 9, 10, 11, 12]
        assert d.records_lost == 7


def test_open_fails_with_enospc_when_inodes_run_out_then_recovers(tmp_path):
    # nr_inodes: the filesystem has blocks but no inode for a new file (open(O_CREAT) -> ENOSPC)
    with small_tmpfs(tmp_path / "mnt", 2 * MiB, nr_inodes=6) as mnt:
        s = SummaryStore(mnt, "ino")
        fillers = []
        try:
            while True:
                p = mnt / f"f{len(fillers)}"
                p.touch()
                fillers.append(p)
        except OSError as exc:
            assert exc.errno == 28
        try:
            s.append(_record(0))
            raise AssertionError("open on a filesystem without inodes did not fail")
        except OSError as exc:
            assert exc.errno == 28
        assert not list(mnt.glob("*.partial"))
        fillers[0].unlink()
        assert s.append(_record(0)) and not s.append(_record(0))
        closed = s.rotate()
        assert closed is not None and closed.read_bytes().count(b"\n") == 1


def test_summary_append_is_all_or_nothing_at_the_byte_where_the_disk_fills(tmp_path):
    # the disk fills part-way through a line: the line is cut back, never left torn
    with small_tmpfs(tmp_path / "mnt", 1 * MiB) as mnt:
        s = SummaryStore(mnt / "s", "cut")
        big = {**_record(0), "pad": "x" * 20000}
        assert s.append(big)
        hog = DiskHog(mnt)
        try:
            hog.fill()
            # free less than a line: the next write stops mid-line with ENOSPC
            with open(hog.path, "r+b") as f:
                f.truncate(f.seek(0, 2) - 8192)
            try:
                s.append({**_record(1), "pad": "y" * 20000})
                raise AssertionError("a 20 kB line fitted into 8 kB")
            except OSError as exc:
                assert exc.errno == 28
            assert s.path is not None and s.path.read_bytes().count(b"\n") == 1
            assert s.path.read_bytes().endswith(b"\n")
        finally:
            hog.close()
        assert s.append({**_record(1), "pad": "y" * 20000})
        closed = s.rotate()
        assert [json.loads(x)["section"] for x in closed.read_bytes().splitlines()] == [0, 0]
        assert [json.loads(x)["channel"] for x in closed.read_bytes().splitlines()] == [0, 1]
