"""Faults during upload, each against a real server (nginx, or a fake server whose
name says so) and each ending with every file on the server exactly once with the
right hash, and no file deleted locally before that (retention = "delete", watched
every 5 ms by `LossWatch`).

Network faults use a network namespace of the test's own joined by a veth pair
(link down/up, iptables random drop inside the namespace only); the full disk is a
tiny tmpfs under nginx's root; the killed uploader is a real `roughlog upload`
process. Nothing leaves this machine.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Callable

import pytest

from conftest import missing, require_root, require_tool
from upload_helpers import (HashCorruptingFakeServer, LossWatch, Nginx, VethNamespace, expected_remote, make_files,
                            make_test_ca, wait_for)
from edge.upload import Outbox, UploadConfig, Uploader

VEHICLE = "tram07"
FAST = dict(backoff_initial_s=0.1, backoff_max_s=0.5, probe_timeout_s=0.5, io_timeout_s=2.0, retention="delete")
REPO = Path(__file__).resolve().parents[1]


class Run:
    """Files, the loss watch and an uploader thread running until the outbox is empty."""

    def __init__(self, tmp_path: Path, server_root: Path, base_path: str = "",
                 raw_sizes: tuple[int, ...] = (3_000_000, 2_000_000)) -> None:
        self.files = make_files(tmp_path / "data", raw_sizes=raw_sizes)
        self.expected = expected_remote(self.files, VEHICLE, base_path)
        remote = {p: server_root / rel for p, rel in zip(self.files, self.expected)}
        self.watch = LossWatch(self.files, remote)
        self.watch.start()
        self.outbox = Outbox(tmp_path / "outbox")
        self.outbox.scan([tmp_path / "data"])
        self.stop = threading.Event()
        self.result: dict = {}
        self.thread: threading.Thread | None = None

    def start(self, config: UploadConfig) -> "Run":
        self.uploader = Uploader(config, self.outbox, VEHICLE)

        def body() -> None:
            self.result["empty"] = self.uploader.run(self.stop, until_empty=True, max_time_s=60)

        self.thread = threading.Thread(target=body, daemon=True)
        self.thread.start()
        return self

    def errors(self) -> str:
        return str(self.outbox.read_status().get("last_error"))

    def finish(self, server_files: Callable[[], dict[str, str]], timeout_s: float = 60) -> None:
        assert self.thread is not None
        self.thread.join(timeout_s)
        assert not self.thread.is_alive(), "uploader did not finish"
        violations = self.watch.stop()
        self.outbox.close()
        assert self.result.get("empty") is True
        assert violations == []
        assert server_files() == self.expected  # every file, once, right hash, nothing else
        assert not any(p.exists() for p in self.files)  # retention = delete, after verification

    def abort(self) -> None:
        self.stop.set()
        if self.thread is not None:
            self.thread.join(10)
        self.watch.stop()
        self.outbox.close()


@pytest.fixture
def run_box():
    runs: list[Run] = []
    yield runs
    for r in runs:
        r.abort()


def _some_not_on_server(run: Run, server_files: dict[str, str]) -> bool:
    return any(rel not in server_files for rel in run.expected)


@pytest.fixture(scope="module")
def test_ca(tmp_path_factory):
    require_tool("openssl")
    return make_test_ca(tmp_path_factory.mktemp("ca"))


@pytest.mark.parametrize("scheme", ["http", "https"])
def test_server_stopped_mid_transfer_and_restarted(tmp_path, run_box, scheme, request):
    require_tool("nginx")
    tls, extra = None, {}
    if scheme == "https":
        ca = request.getfixturevalue("test_ca")
        tls, extra = (ca["cert"], ca["key"]), {"ca_bundle": str(ca["ca"])}
    with Nginx(tmp_path / "nginx", tls=tls) as ng:
        run = Run(tmp_path, ng.root)
        run_box.append(run)
        run.start(UploadConfig(base_url=ng.url, bandwidth_bytes_per_s=2_000_000, **FAST, **extra))
        assert wait_for(ng.body_in_progress, 15), "no transfer seen"
        ng.stop()
        assert wait_for(lambda: "PUT" in run.errors() or "verify" in run.errors(), 10)
        time.sleep(0.5)  # a few probes against the stopped server
        assert _some_not_on_server(run, ng.files())
        assert run.thread.is_alive()
        ng.start()
        run.finish(ng.files)


def test_link_down_and_up(tmp_path, run_box):
    require_root()
    require_tool("ip")
    require_tool("nginx")
    with VethNamespace("link") as ns, Nginx(tmp_path / "nginx", host=ns.ns_ip, netns=ns.name) as ng:
        run = Run(tmp_path, ng.root)
        run_box.append(run)
        run.start(UploadConfig(base_url=ng.url, bandwidth_bytes_per_s=2_000_000, **{**FAST, "io_timeout_s": 1.0}))
        assert wait_for(ng.body_in_progress, 15), "no transfer seen"
        ns.link(False)
        assert wait_for(lambda: run.uploader.status()["reachable"] is False, 10)
        time.sleep(0.5)
        assert _some_not_on_server(run, ng.files())
        ns.link(True)
        run.finish(ng.files)


def test_random_packet_drop(tmp_path, run_box):
    require_root()
    require_tool("ip")
    require_tool("iptables")
    require_tool("nginx")
    with VethNamespace("drop") as ns, Nginx(tmp_path / "nginx", host=ns.ns_ip, netns=ns.name) as ng:
        # Inside the namespace only: its own tables, gone with it.
        for chain, flag in (("INPUT", "-i"), ("OUTPUT", "-o")):
            ns.iptables("-A", chain, flag, ns.ns_if, "-m", "statistic", "--mode", "random",
                        "--probability", "0.1", "-j", "DROP")
        run = Run(tmp_path, ng.root, raw_sizes=(1_500_000, 1_000_000))
        run_box.append(run)
        run.start(UploadConfig(base_url=ng.url, **FAST))
        run.finish(ng.files, timeout_s=90)
        out = subprocess.run(["ip", "netns", "exec", ns.name, "iptables", "-L", "-v", "-x", "-n"],
                             capture_output=True, text=True, check=True).stdout
        dropped = sum(int(line.split()[0]) for line in out.splitlines() if "DROP" in line and "statistic" in line)
        assert dropped > 20  # the fault really happened


@pytest.mark.parametrize("hash_header", [None, "x-content-sha256", "repr-digest"])
def test_wrong_hash_from_the_server(tmp_path, run_box, hash_header):
    """None: read back by GET and hashed (as with nginx); otherwise the server's own
    hash in the HEAD answer is used and no GET is made."""
    with HashCorruptingFakeServer(tmp_path / "fake-root", corrupt_reads=3, hash_header=hash_header) as fake:
        run = Run(tmp_path, fake.root, raw_sizes=(500_000, 300_000))
        run_box.append(run)
        run.start(UploadConfig(base_url=fake.url, **FAST))
        run.finish(fake.files)
        assert fake.corrupt_left == 0
        assert fake.puts == len(run.files) + 3  # each corrupted read-back led to exactly one re-send
        assert fake.gets == (0 if hash_header else len(run.files) + 3)
        assert "SHA-256 on the server" in run.errors()


def test_full_server_disk_then_space_freed(tmp_path, run_box):
    require_root()
    require_tool("nginx")
    disk = tmp_path / "disk"
    disk.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(disk)], capture_output=True,
                             text=True)
    if mounted.returncode != 0:
        missing(f"cannot mount a tmpfs for the full-disk test: {mounted.stderr.strip()}")
    try:
        (disk / "root").mkdir()
        (disk / "tmp").mkdir()
        with Nginx(tmp_path / "nginx", root=disk / "root", body_tmp=disk / "tmp") as ng:
            run = Run(tmp_path, ng.root)  # 3 MB + 2 MB raw: cannot both fit in 4 MB
            run_box.append(run)
            run.start(UploadConfig(base_url=ng.url, **FAST))
            assert wait_for(lambda: "HTTP 500" in run.errors() or "HTTP 507" in run.errors(), 20), run.errors()
            time.sleep(0.5)
            assert _some_not_on_server(run, ng.files())
            subprocess.run(["mount", "-o", "remount,size=32m", str(disk)], check=True)
            run.finish(ng.files)
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


def test_server_answering_507(tmp_path, run_box):
    require_tool("nginx")
    with Nginx(tmp_path / "nginx") as ng:
        run = Run(tmp_path, ng.root)
        run_box.append(run)
        up = Uploader(UploadConfig(base_url=ng.url + "/full", **FAST), run.outbox, VEHICLE)
        r = up.run_pass()
        assert r.reachable and r.transport_error and r.uploaded == 0
        assert "HTTP 507" in up.status()["last_error"]
        assert ng.files() == {} and all(p.exists() for p in run.files)
        run.start(UploadConfig(base_url=ng.url, **FAST))  # the depot has space again
        run.finish(ng.files)


def test_uploader_killed_mid_transfer_and_restarted(tmp_path):
    require_tool("nginx")
    with Nginx(tmp_path / "nginx") as ng:
        files = make_files(tmp_path / "data")
        expected = expected_remote(files, VEHICLE)
        watch = LossWatch(files, {p: ng.root / rel for p, rel in zip(files, expected)})
        watch.start()
        cmd = [sys.executable, "-m", "edge.cli", "upload", "--url", ng.url, "--vehicle", VEHICLE,
               "--dir", str(tmp_path / "data"), "--retention", "delete", "-q",
               "--set", "backoff_initial_s=0.1", "--set", "backoff_max_s=0.5"]
        proc = subprocess.Popen(cmd + ["--bwlimit", "1000000"], cwd=REPO, stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE)
        try:
            seen = wait_for(lambda: ng.body_in_progress() or proc.poll() is not None, 20)
            assert seen and proc.poll() is None, f"no transfer seen: {proc.stderr.read().decode()[-2000:]}" \
                if proc.poll() is not None else "no transfer seen"
            proc.send_signal(signal.SIGKILL)
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait(10)
            proc.stderr.close()
        assert proc.returncode == -signal.SIGKILL
        entries = list((tmp_path / "data" / ".outbox" / "entries").glob("*.json"))
        assert entries and all(json.loads(p.read_text())["sha256"] for p in entries)  # none torn
        assert any(rel not in ng.files() for rel in expected)
        p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=60)
        assert p.returncode == 0, p.stderr
        violations = watch.stop()
        assert violations == []
        assert ng.files() == expected
        assert not any(x.exists() for x in files)
