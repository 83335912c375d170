"""The daemon runs the uploader: closed files reach a real nginx (dav) during the run, the rest
with `roughlog upload` afterwards; every closed file on the server once, with its hash."""

from __future__ import annotations

import hashlib
import json
import os

from conftest import require_tool
from upload_helpers import Nginx

from tests.daemon_helpers import env_with_cache, roughlog, short_scenario


def _sha(p):
    return hashlib.sha256(p.read_bytes()).hexdigest()


def test_daemon_uploads_closed_files_to_the_depot(tmp_path, tmp_path_factory):
    require_tool("nginx")
    data = tmp_path / "data"
    with Nginx(tmp_path / "nginx") as ng:
        cfg = tmp_path / "up.toml"
        cfg.write_text(f'[storage]\ndata_dir = "{data}"\nrotate_interval_s = 2.0\n'
                       f'[upload]\nbase_url = "{ng.url}/depot"\nbackoff_initial_s = 0.5\nbackoff_max_s = 1.0\n')
        r = roughlog("run", "--simulate", str(short_scenario(tmp_path)), "--data-dir", str(data), "--config",
                     str(cfg), "--speedup", "2", env=env_with_cache(tmp_path_factory.getbasetemp() / "simcache"),
                     timeout=300)
        assert r.returncode == 0, r.stderr[-3000:]
        during = ng.files()
        assert any(k.endswith(".jsonl") for k in during), "summaries went up while the tram ran"
        # the files closed at the stop are in the outbox: sent by hand (the daemon is not running)
        cfg2 = tmp_path / "up2.toml"
        cfg2.write_text(cfg.read_text().replace("[upload]", '[vehicle]\nid = "sim-tram"\n[upload]'))
        u = roughlog("upload", "--config", str(cfg2), "--max-time", "60", timeout=120)
        assert u.returncode == 0, u.stdout + u.stderr
        remote = ng.files()
    local = [p for d in ("summaries", "raw") for p in (data / d).glob("*") if p.is_file()
             and p.name.endswith((".jsonl", ".mcap"))]
    assert local
    by_name = {os.path.basename(k): v for k, v in remote.items()}
    assert len(by_name) == len(remote), "each file once"
    for p in local:
        assert by_name.get(p.name) == _sha(p), p.name
    assert all(k.startswith("depot/sim-tram/") for k in remote)
    n = sum(len(p.read_text().splitlines()) for p in local if p.suffix == ".jsonl")
    assert n >= 14
    assert json.loads((data / "summaries").glob("*.jsonl").__next__().read_text().splitlines()[0])["vehicle_id"] == "sim-tram"
