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

from tests.conftest import require_module, require_root, require_tool
from tests.faultfs import FaultFS
from tests.test_storage_enospc import Feeder, _daemon, assert_nothing_lost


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
    assert_nothing_lost(d, feeder, blocks_resumed)
