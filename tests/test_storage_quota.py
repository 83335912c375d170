"""Storage quota: raw files go oldest first, uploaded ones first; summaries stay; full disk pauses raw only."""

from __future__ import annotations

import os
import time
from pathlib import Path

from edge.service.config import MiB, StorageConfig
from edge.service.storage import Quota


def _file(path: Path, size: int, mtime: float) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"\0" * size)
    os.utime(path, (mtime, mtime))
    return path


def test_uploaded_raw_files_go_first_then_oldest_and_summaries_stay(tmp_path):
    cfg = StorageConfig(data_dir=tmp_path, quota_bytes=10 * MiB, reserve_bytes=2 * MiB)
    t0 = time.time() - 1000
    raw = [_file(tmp_path / "raw" / f"r-{i:05d}.mcap", 2 * MiB, t0 + i) for i in range(5)]  # 10 MiB
    summaries = _file(tmp_path / "summaries" / "r-00000.jsonl", 100_000, t0)
    uploaded = {raw[3]}
    log = []
    q = Quota(cfg, is_uploaded=lambda p: p in uploaded, log=log.append)
    # limit for raw+summaries is 8 MiB: ~2.1 MiB must go -> the uploaded one and then the oldest
    assert q.enforce(open_raw=None) is True
    left = sorted(p.name for p in (tmp_path / "raw").iterdir())
    assert left == ["r-00001.mcap", "r-00002.mcap", "r-00004.mcap"]
    assert summaries.exists()
    assert q.state.raw_deleted == 2
    assert any("uploaded" in m and "r-00003" in m for m in log)
    assert any("NOT uploaded" in m and "r-00000" in m for m in log)


def test_full_disk_pauses_raw_recording_and_says_so_then_resumes(tmp_path):
    cfg = StorageConfig(data_dir=tmp_path, quota_bytes=4 * MiB, reserve_bytes=1 * MiB)
    open_raw = _file(tmp_path / "raw" / "r-00000.mcap.partial", 2 * MiB, time.time())
    _file(tmp_path / "summaries" / "r-00000.jsonl", int(1.5 * MiB), time.time())
    log = []
    q = Quota(cfg, log=log.append)
    assert q.enforce(open_raw=open_raw) is False  # only the open file and summaries: nothing to delete
    assert q.state.raw_recording is False
    assert open_raw.exists() and (tmp_path / "summaries" / "r-00000.jsonl").exists()
    assert any("DISK FULL" in m and "summaries go on" in m for m in log)
    (tmp_path / "summaries" / "r-00000.jsonl").unlink()  # e.g. uploaded and removed by the uploader
    assert q.enforce(open_raw=open_raw) is True
    assert any("resumes" in m for m in log)


def test_reserve_on_the_filesystem_counts(tmp_path):
    free = os.statvfs(tmp_path).f_bavail * os.statvfs(tmp_path).f_frsize
    cfg = StorageConfig(data_dir=tmp_path, quota_bytes=free * 4, reserve_bytes=free * 2)
    q = Quota(cfg, log=lambda m: None)
    assert q.enforce() is False  # the filesystem has less free space than the reserve
