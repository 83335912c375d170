"""Storage against a failing disk's EIO at fsync, rename, close and write (issue 16).

The data directory is on a real filesystem that fails on command (tests/faultfs.py, a
FUSE passthrough: the kernel hands our errno to the writer's own system call). The
daemon's storage thread writes raw blocks and summary records across file rotations
while one operation fails with EIO on the summary and raw files for a while, then the
disk recovers. Guaranteed afterwards, as for a full disk (tests/test_storage_enospc.py):
no derived record lost or duplicated, no torn line in a closed ``.jsonl``, every closed
``.mcap`` valid, raw recording resumed without a restart, and the status saying so.
"""

from __future__ import annotations

import errno
import threading
import time

import pytest

from edge.service.storage import record_key
from tests.conftest import require_module, require_root, require_tool
from tests.faultfs import FaultFS
from tests.test_storage_enospc import BLOCK, N_CH, Feeder, _closed_records, _counters, _daemon


@pytest.fixture()
def faultfs(tmp_path):
    require_root()
    require_tool("fusermount")
    require_module("fuse")
    with FaultFS(tmp_path / "backing", tmp_path / "mnt") as fs:
        yield fs


@pytest.mark.parametrize("op", ["fsync", "rename", "flush", "write"])
def test_eio_across_a_rotation_loses_and_duplicates_nothing(faultfs, op):
    mnt = faultfs.mountpoint
    d = _daemon(mnt / "data", rotate_s=0.5)
    feeder = Feeder(d)
    storage = threading.Thread(target=d._storage_loop, daemon=True)
    storage.start()
    feeder.thread.start()
    seen = {"pending": 0, "raw_paused": False, "errors": 0}

    def watch(seconds: float) -> None:
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            disk = d.status()["disk"]
            seen["pending"] = max(seen["pending"], disk["records_pending"])
            seen["raw_paused"] |= not disk["raw_recording"]
            seen["errors"] = max(seen["errors"], disk["summary_write_errors"])
            assert disk["records_lost"] == 0
            time.sleep(0.05)

    try:
        watch(1.0)
        # the disk fails this operation on both kinds of file, across at least two rotations
        faultfs.fail(op, ".jsonl", errno.EIO)
        faultfs.fail(op, ".mcap", errno.EIO)
        watch(2.0)
        faultfs.clear()
        t_end = time.monotonic() + 25.0  # resumption waits out the back-off (daemon.RAW_BACKOFF_MAX_S)
        while time.monotonic() < t_end and not (d.status()["disk"]["raw_recording"] and not d.raw.broken
                                                 and d.status()["disk"]["records_pending"] == 0):
            watch(0.2)
        blocks_resumed = feeder.blocks
        watch(1.0)
        resumed = d.status()["disk"]
    finally:
        feeder.stop.set()
        feeder.thread.join(5)
        d._pipeline_done.set()
        storage.join(30)
    assert not storage.is_alive()
    failed = faultfs.failures()
    assert any(f.startswith(op) and ".jsonl" in f for f in failed), failed  # the fault really happened
    assert any(f.startswith(op) and ".mcap" in f for f in failed), failed

    # the status said so, and says the recovery
    assert seen["errors"] > 0 or seen["pending"] > 0 or seen["raw_paused"], seen
    assert resumed["raw_recording"] is True and resumed["records_pending"] == 0, resumed
    # every derived record is in a closed file exactly once, and no line is torn
    recs = _closed_records(d.config.storage.summaries_dir)
    keys = [record_key(r) for r in recs]
    assert len(keys) == len(set(keys)), "a record was written twice"
    assert sorted(r["section"] * N_CH + r["channel"] for r in recs) == list(range(feeder.records))
    assert d.records_lost == 0 and d.records_written == feeder.records
    assert not list(d.config.storage.summaries_dir.glob("*.partial"))
    # raw: every closed file valid; recording resumed; no block twice; every block produced
    # is in a closed file, or counted as skipped while paused, or lost with a chunk given up
    raw_dir = d.config.storage.raw_dir
    on_disk = {p.name: _counters(p) for p in raw_dir.glob("*.mcap")}
    assert set(on_disk) <= set(d.closed_raw)
    firsts = [c for cs in d.closed_raw.values() for c in cs]
    assert len(firsts) == len(set(firsts)), "a raw block was written twice"
    assert max(c for cs in on_disk.values() for c in cs) >= blocks_resumed * BLOCK, "raw did not resume"
    assert not list(raw_dir.glob("*.partial")), "a raw file given up was not salvaged"
    assert len(firsts) + d.raw_skipped_full <= feeder.blocks <= len(firsts) + d.raw_skipped_full + \
        d.raw.messages_lost
