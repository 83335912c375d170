"""The uploader against a real nginx (Debian package, dav module) on 127.0.0.1, plain
and TLS with a CA the test makes; and the `roughlog upload` command as a process."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from conftest import require_tool
from upload_helpers import Nginx, expected_remote, free_port, make_files, make_test_ca, wait_for
from edge.upload import Outbox, UploadConfig, Uploader

VEHICLE = "tram07"
FAST = dict(backoff_initial_s=0.05, backoff_max_s=0.2, probe_timeout_s=1.0, io_timeout_s=5.0)


@pytest.fixture
def nginx(tmp_path):
    require_tool("nginx")
    with Nginx(tmp_path / "nginx") as ng:
        yield ng


def _put_order(ng: Nginx) -> list[str]:
    lines = (ng.prefix / "access.log").read_text().splitlines()
    return [ln.split('"PUT ')[1].split()[0].rsplit("/", 1)[1] for ln in lines if '"PUT ' in ln]


def test_uploads_every_file_once_summaries_first(tmp_path, nginx):
    files = make_files(tmp_path / "data")
    cfg = UploadConfig(base_url=nginx.url + "/depot/", **FAST)
    with Outbox(tmp_path / "ob") as ob:
        assert ob.scan([tmp_path / "data"]) == len(files)
        up = Uploader(cfg, ob, VEHICLE)
        r = up.run_pass()
        assert (r.reachable, r.uploaded, r.failed, r.remaining) == (True, len(files), 0, 0)
        assert nginx.files() == expected_remote(files, VEHICLE, "depot")
        order = _put_order(nginx)
        assert [n.startswith("summaries") for n in order] == [True] * 3 + [False] * 2
        assert order[3:] == ["raw-2026-12-11T080100Z.mcap", "raw-2026-12-11T080000Z.mcap"]  # newest first
        # retention = keep: all still here, all known to the quota as uploaded
        assert all(p.exists() for p in files)
        assert sorted(ob.uploaded_paths()) == sorted(str(p) for p in files)
        st = up.status()
        assert st["queue_files"] == 0 and st["last_error"] is None
        assert st["last_success_name"].startswith(f"{VEHICLE}/2026-12-11/")

        # The same file again (forgotten, re-queued): put again, still once, same name.
        raw = next(p for p in files if p.suffix == ".mcap")
        ob.forget(raw)
        ob.add(raw)
        assert up.run_pass().uploaded == 1
        assert nginx.files() == expected_remote(files, VEHICLE, "depot")
        assert len(_put_order(nginx)) == len(files) + 1


def test_raw_oldest_first_summaries_only_and_retention_delete(tmp_path, nginx):
    files = make_files(tmp_path / "data", raw_sizes=(1000, 2000, 3000))
    with Outbox(tmp_path / "ob") as ob:
        ob.scan([tmp_path / "data"])
        only_summaries = UploadConfig(base_url=nginx.url, send_raw=False, retention="delete", **FAST)
        up = Uploader(only_summaries, ob, VEHICLE)
        assert up.run(until_empty=True, max_time_s=20)
        summaries = {p: s for p, s in files.items() if p.suffix == ".jsonl"}
        assert nginx.files() == expected_remote(summaries, VEHICLE)
        assert not any(p.exists() for p in summaries) and all(p.exists() for p in files if p not in summaries)
        assert up.status()["raw_not_sent_files"] == 3
        up = Uploader(UploadConfig(base_url=nginx.url, raw_order="oldest", retention="delete", **FAST), ob, VEHICLE)
        assert up.run(until_empty=True, max_time_s=20)
    assert _put_order(nginx)[3:] == [f"raw-2026-12-11T08{i:02d}00Z.mcap" for i in range(3)]
    assert nginx.files() == {k: v for k, v in expected_remote(files, VEHICLE).items()}
    assert not any(p.exists() for p in files)


def test_unreachable_depot_gets_only_a_probe(tmp_path):
    files = make_files(tmp_path / "data", raw_sizes=(1000,))
    # A listener that never answers HTTP stands for "something on the port": count connections.
    import socket

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(16)
    port = srv.getsockname()[1]
    cfg = UploadConfig(base_url=f"http://127.0.0.1:{port}", **{**FAST, "probe_timeout_s": 0.3})
    with Outbox(tmp_path / "ob") as ob:
        ob.scan([tmp_path / "data"])
        up = Uploader(cfg, ob, VEHICLE)
        r = up.run_pass()
        srv.settimeout(0.1)
        conns = []
        try:
            while True:
                conns.append(srv.accept()[0])
        except OSError:
            pass
        assert not r.reachable and r.remaining == len(files)
        assert len(conns) == 1  # the probe, nothing else
        request = conns[0].recv(4096)
        assert request.startswith(b"HEAD / HTTP/1.1")
        assert all(e.attempts == 0 for e in ob.entries())
        for c in conns:
            c.close()
        srv.close()
        # Nothing listening at all: unreachable at once, nothing touched.
        cfg2 = UploadConfig(base_url=f"http://127.0.0.1:{free_port()}", **FAST)
        assert not Uploader(cfg2, ob, VEHICLE).run_pass().reachable
        assert up.status()["state"] == "unreachable" and up.status()["queue_files"] == len(files)
    assert all(p.exists() for p in files)


def test_bearer_token_is_sent_and_never_shown(tmp_path, caplog):
    require_tool("nginx")
    token = "rl-4f1c2b9e8d7a6f5e4d3c2b1a"
    files = make_files(tmp_path / "data", raw_sizes=(5000,))
    tok = tmp_path / "token"
    tok.write_text(token + "\n")
    os.chmod(tok, 0o600)
    wrong = tmp_path / "wrong"
    wrong.write_text("rl-not-the-token\n")
    os.chmod(wrong, 0o600)
    with Nginx(tmp_path / "nginx", auth_token=token) as ng, Outbox(tmp_path / "ob") as ob, \
            caplog.at_level(logging.DEBUG):
        ob.scan([tmp_path / "data"])
        bad = Uploader(UploadConfig(base_url=ng.url, token_file=str(wrong), **FAST), ob, VEHICLE)
        r = bad.run_pass()
        assert r.uploaded == 0 and r.failed == len(files) and "HTTP 401" in r.errors[0]
        assert ng.files() == {} and all(p.exists() for p in files)
        good = Uploader(UploadConfig(base_url=ng.url, token_file=str(tok), retention="delete", **FAST), ob, VEHICLE)
        assert good.run(until_empty=True, max_time_s=20)
        assert ng.files() == expected_remote(files, VEHICLE)
        shown = caplog.text + json.dumps(good.status()) + json.dumps(bad.status()) + \
            (tmp_path / "ob" / "status.json").read_text() + \
            "".join(p.read_text() for p in (tmp_path / "ob" / "entries").glob("*"))
    assert token not in shown and "rl-not-the-token" not in shown


def test_basic_credentials_in_url_are_used_and_never_shown(tmp_path, nginx, caplog):
    files = make_files(tmp_path / "data", raw_sizes=(1000,))
    url = nginx.url.replace("http://", "http://fleet:pa55w0rd@") + "/nope/"
    with Outbox(tmp_path / "ob") as ob, caplog.at_level(logging.DEBUG):
        ob.scan([tmp_path / "data"])
        up = Uploader(UploadConfig(base_url=url, **FAST), ob, VEHICLE)
        r = up.run_pass()
        blob = caplog.text + json.dumps(up.status())
    assert r.uploaded == len(files) and r.failed == 0
    assert nginx.files() == expected_remote(files, VEHICLE, "/nope")
    # used: every request carried them (nginx's combined log: "addr - remote_user [time] ...")
    requests = (nginx.prefix / "access.log").read_text().splitlines()
    assert requests and all(ln.split()[2] == "fleet" for ln in requests), requests
    assert "pa55w0rd" not in blob and "fleet" not in blob


def test_bandwidth_cap_holds(tmp_path, nginx):
    files = make_files(tmp_path / "data", raw_sizes=(1_500_000,), n_summaries=0)
    rate = 1_000_000
    with Outbox(tmp_path / "ob") as ob:
        ob.scan([tmp_path / "data"])
        up = Uploader(UploadConfig(base_url=nginx.url, bandwidth_bytes_per_s=rate, **FAST), ob, VEHICLE)
        assert up.run_pass().uploaded == 1
    # Lower bounds only (a slow machine is slower, never faster): PUT and read-back each capped.
    assert up.last_transfer["put_s"] >= 0.95 * 1_500_000 / rate
    assert up.last_transfer["verify_s"] >= 0.95 * 1_500_000 / rate
    assert nginx.files() == expected_remote(files, VEHICLE)


def test_stop_event_interrupts_a_capped_transfer_promptly(tmp_path, nginx):
    make_files(tmp_path / "data", raw_sizes=(5_000_000,), n_summaries=0)
    with Outbox(tmp_path / "ob") as ob:
        ob.scan([tmp_path / "data"])
        up = Uploader(UploadConfig(base_url=nginx.url, bandwidth_bytes_per_s=500_000, **FAST), ob, VEHICLE)
        stop = threading.Event()
        t = threading.Thread(target=up.run, args=(stop,))
        t.start()
        assert nginx.files() == {}
        time.sleep(0.5)
        t0 = time.monotonic()
        stop.set()
        t.join(5)
        assert not t.is_alive() and time.monotonic() - t0 < 2.0  # promptly, not after the 10 s transfer
        assert len(ob.pending()) == 1 and nginx.files() == {}


# ---------------------------------------------------------------------------
# TLS with a CA the test makes


@pytest.fixture(scope="module")
def test_ca(tmp_path_factory):
    require_tool("openssl")
    return make_test_ca(tmp_path_factory.mktemp("ca"))


def test_tls_verified_with_the_ca_bundle(tmp_path, test_ca):
    require_tool("nginx")
    files = make_files(tmp_path / "data")
    with Nginx(tmp_path / "nginx", tls=(test_ca["cert"], test_ca["key"])) as ng, Outbox(tmp_path / "ob") as ob:
        assert ng.url.startswith("https://")
        ob.scan([tmp_path / "data"])
        # System CAs only: the test CA is unknown -> nothing goes, nothing deleted, error says why.
        untrusted = Uploader(UploadConfig(base_url=ng.url, retention="delete", **FAST), ob, VEHICLE)
        r = untrusted.run_pass()
        assert not r.reachable and ng.files() == {} and all(p.exists() for p in files)
        assert "certificate verification failed" in untrusted.status()["last_error"]
        up = Uploader(UploadConfig(base_url=ng.url, ca_bundle=str(test_ca["ca"]), retention="delete", **FAST),
                      ob, VEHICLE)
        assert up.status()["tls_verify"] is True
        assert up.run(until_empty=True, max_time_s=30)
        assert ng.files() == expected_remote(files, VEHICLE)
    assert not any(p.exists() for p in files)


def test_tls_host_name_is_checked(tmp_path, test_ca):
    """The certificate is for 127.0.0.1; reaching the same server as "localhost" fails."""
    require_tool("nginx")
    make_files(tmp_path / "data", raw_sizes=(100,))
    with Nginx(tmp_path / "nginx", tls=(test_ca["cert"], test_ca["key"])) as ng, Outbox(tmp_path / "ob") as ob:
        ob.scan([tmp_path / "data"])
        up = Uploader(UploadConfig(base_url=f"https://localhost:{ng.port}", ca_bundle=str(test_ca["ca"]), **FAST),
                      ob, VEHICLE)
        assert not up.run_pass().reachable
        assert "certificate verification failed" in up.status()["last_error"]
        assert ng.files() == {}


def test_tls_verification_off_works_and_warns_every_pass(tmp_path, test_ca, caplog):
    require_tool("nginx")
    files = make_files(tmp_path / "data", raw_sizes=(1000,))
    with Nginx(tmp_path / "nginx", tls=(test_ca["cert"], test_ca["key"])) as ng, Outbox(tmp_path / "ob") as ob, \
            caplog.at_level(logging.WARNING, "roughlog.upload"):
        ob.scan([tmp_path / "data"])
        up = Uploader(UploadConfig(base_url=ng.url, verify_tls=False, **FAST), ob, VEHICLE)
        first = list(files)[0]
        ob.forget(first)
        up.run_pass()
        ob.add(first)
        up.run_pass()
        assert ng.files() == expected_remote(files, VEHICLE)
        assert up.status()["tls_verify"] is False
    # once at start, once per pass that reached the depot
    assert sum("verification is OFF" in r.getMessage() for r in caplog.records) == 3


# ---------------------------------------------------------------------------
# The command


def _roughlog(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    """`roughlog upload ARGS` as a real process."""
    return subprocess.run([sys.executable, "-m", "edge.cli", "upload", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=Path(__file__).resolve().parents[1])


def _cli(capsys, *args: str) -> subprocess.CompletedProcess:
    """`roughlog upload ARGS` through edge.cli.main in this process (the same code, no
    interpreter start: the suite runs on 2 shared cores)."""
    from edge.cli import main

    capsys.readouterr()
    rc = main(["upload", *args])
    out = capsys.readouterr()
    return subprocess.CompletedProcess(args, rc, out.out, out.err)


def test_command_uploads_a_directory(tmp_path, nginx, capsys):
    files = make_files(tmp_path / "data")
    tok = tmp_path / "token"
    tok.write_text("t0ken-xyz\n")
    os.chmod(tok, 0o644)
    common = ["--url", nginx.url, "--vehicle", VEHICLE, "--dir", str(tmp_path / "data")]
    p = _roughlog(*common, "--token-file", str(tok))
    assert p.returncode == 2 and "chmod 600" in p.stderr and "t0ken" not in p.stderr + p.stdout
    os.chmod(tok, 0o600)
    p = _cli(capsys, *common, "--token-file", str(tok), "--no-raw", "--status")
    assert p.returncode == 0 and json.loads(p.stdout)["queue_files"] == 0  # status only: nothing queued yet
    p = _cli(capsys, *common, "--token-file", str(tok), "--no-raw", "--once")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["raw_not_sent_files"] == 0  # --no-raw: raw never queued
    assert set(nginx.files()) == {k for k in expected_remote(files, VEHICLE) if "summaries" in k}
    p = _cli(capsys, *common, "--token-file", str(tok), "--retention", "delete", "--set", "backoff_initial_s=0.1")
    assert p.returncode == 0, p.stderr
    assert nginx.files() == expected_remote(files, VEHICLE)
    assert not any(p.exists() for p in files if p.suffix == ".mcap")
    assert all(p.exists() for p in files if p.suffix == ".jsonl")  # sent earlier with retention keep
    p = _cli(capsys, "--url", "http://127.0.0.1:1", "--vehicle", VEHICLE, "--dir", str(tmp_path / "data"),
             "--set", "no_such_key=1")
    assert p.returncode == 2 and "upload.no_such_key" in p.stderr
    # Depot unreachable: one pass, exit 1, the queue reported, nothing touched.
    other = make_files(tmp_path / "other", raw_sizes=(1000,), n_summaries=1)
    p = _cli(capsys, "--url", f"http://127.0.0.1:{free_port()}", "--vehicle", VEHICLE,
             "--dir", str(tmp_path / "other"), "--once", "--retention", "delete")
    st = json.loads(p.stdout)
    assert p.returncode == 1 and st["state"] == "unreachable" and st["queue_files"] == 2
    assert st["oldest"].endswith("Z") and all(x.exists() for x in other)


def test_command_with_daemon_config(tmp_path, nginx, capsys):
    data = tmp_path / "var"
    files = make_files(data)
    cfg = tmp_path / "roughlog.toml"
    cfg.write_text(f'[vehicle]\nid = "{VEHICLE}"\n\n[storage]\ndata_dir = "{data}"\n\n'
                   f'[upload]\nbase_url = "{nginx.url}/fleet"\nretention = "delete"\nbackoff_initial_s = 0.1\n')
    p = _roughlog("--config", str(cfg))
    assert p.returncode == 0, p.stderr
    assert nginx.files() == expected_remote(files, VEHICLE, "fleet")
    assert (data / "outbox" / "entries").is_dir()
    # While another process holds the outbox (the daemon), the command refuses.
    with Outbox(data / "outbox"):
        p = _cli(capsys, "--config", str(cfg))
    assert p.returncode == 3 and "in use" in p.stderr


def test_the_documented_depot_nginx_block_works(tmp_path, test_ca):
    """docs/upload.md's nginx block, with paths, port and token substituted, run for real."""
    require_tool("nginx")
    import http.client
    import re
    import ssl

    doc = (Path(__file__).resolve().parents[1] / "docs" / "upload.md").read_text()
    block = re.search(r"```nginx\n(.*?)```", doc, re.S).group(1)
    token = "fleet-token-9f8e7d"
    port = free_port()
    srv = tmp_path / "srv"
    (srv / "roughlog").mkdir(parents=True)
    (srv / "roughlog-incoming").mkdir()
    for old, new in (("listen 443 ssl;", f"listen 127.0.0.1:{port} ssl;"),
                     ("/etc/nginx/roughlog/depot.crt", str(test_ca["cert"])),
                     ("/etc/nginx/roughlog/depot.key", str(test_ca["key"])),
                     ("/srv/roughlog-incoming", str(srv / "roughlog-incoming")),
                     ("root /srv;", f"root {srv};"),
                     ("REPLACE-WITH-THE-FLEET-TOKEN", token)):
        assert old in block, old
        block = block.replace(old, new)
    tok = tmp_path / "token"
    tok.write_text(token + "\n")
    os.chmod(tok, 0o600)
    files = make_files(tmp_path / "data", raw_sizes=(200_000,))
    ng = Nginx(tmp_path / "nginx", port=port, tls=(test_ca["cert"], test_ca["key"]), root=srv,
               body_tmp=srv / "roughlog-incoming", server_block=block)
    with ng, Outbox(tmp_path / "ob") as ob:
        ob.scan([tmp_path / "data"])
        cfg = dict(base_url=f"{ng.url}/roughlog", ca_bundle=str(test_ca["ca"]), **FAST)
        assert Uploader(UploadConfig(**cfg), ob, VEHICLE).run_pass().uploaded == 0  # no token: 401
        up = Uploader(UploadConfig(token_file=str(tok), **cfg), ob, VEHICLE)
        assert up.run(until_empty=True, max_time_s=20)
        got = {k: v for k, v in ng.files().items() if not k.startswith("roughlog-incoming")}
        assert got == expected_remote(files, VEHICLE, "roughlog")
        conn = http.client.HTTPSConnection("127.0.0.1", port, context=ssl.create_default_context(
            cafile=str(test_ca["ca"])))
        conn.request("DELETE", f"/roughlog/{next(iter(got)).split('/', 1)[1]}",
                     headers={"Authorization": f"Bearer {token}"})
        assert conn.getresponse().status == 403  # vehicles never delete
        conn.close()


def test_summary_closed_during_a_raw_transfer_goes_next(tmp_path, nginx):
    make_files(tmp_path / "data", raw_sizes=(1_000_000, 1_000_000), n_summaries=0)
    with Outbox(tmp_path / "ob") as ob:
        ob.scan([tmp_path / "data"])
        up = Uploader(UploadConfig(base_url=nginx.url, bandwidth_bytes_per_s=2_000_000, **FAST), ob, VEHICLE)
        stop = threading.Event()
        t = threading.Thread(target=up.run, args=(stop,), kwargs={"until_empty": True, "max_time_s": 30})
        t.start()
        try:
            assert wait_for(nginx.body_in_progress, 10)
            late = tmp_path / "data" / "summaries" / "summaries-2026-12-11T090000Z.jsonl"
            late.write_text('{"section": 1}\n')
            ob.add(late)
        finally:
            t.join(30)
            stop.set()
        assert not ob.pending()
    assert _put_order(nginx) == ["raw-2026-12-11T080100Z.mcap", "summaries-2026-12-11T090000Z.jsonl",
                                 "raw-2026-12-11T080000Z.mcap"]


def test_local_bytes_changed_in_place_are_hashed_again(tmp_path, nginx):
    """Same size and mtime but other bytes (rot, or a writer that restores the mtime):
    the read-back disagrees with the recorded hash, the file is hashed again and sent
    as it is, and the server ends up with exactly the local bytes."""
    files = make_files(tmp_path / "data", raw_sizes=(100_000,), n_summaries=0)
    raw = next(iter(files))
    with Outbox(tmp_path / "ob") as ob:
        ob.scan([tmp_path / "data"])
        st = raw.stat()
        data = bytearray(raw.read_bytes())
        data[5000] ^= 0xFF
        raw.write_bytes(bytes(data))
        os.utime(raw, ns=(st.st_atime_ns, st.st_mtime_ns))
        up = Uploader(UploadConfig(base_url=nginx.url, **FAST), ob, VEHICLE)
        assert up.run(until_empty=True, max_time_s=20)
        assert "content changed since it was queued" in up.status()["last_error"]
    import hashlib

    assert list(nginx.files().values()) == [hashlib.sha256(bytes(data)).hexdigest()]
