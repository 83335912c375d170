"""UploadConfig, token files, URL redaction, backoff, ordering, and the on-disk outbox."""

from __future__ import annotations

import json
import logging
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from edge.core.params import ParameterError
from edge.upload import (CredentialError, Entry, Outbox, OutboxLocked, UploadConfig, Uploader, atomic_write_json,
                         backoff_delay_s, date_for, file_kind, order_pending, read_token, redact_url)


def test_defaults_are_the_documented_ones():
    c = UploadConfig(base_url="https://depot.example/roughlog")
    assert c.enabled is True and c.verify_tls is True and c.send_raw is True
    assert c.raw_order == "newest" and c.retention == "keep" and c.bandwidth_bytes_per_s == 0
    assert c.ca_bundle == "" and c.token_file == ""
    assert (c.backoff_initial_s, c.backoff_factor, c.backoff_max_s, c.backoff_jitter) == (5.0, 2.0, 300.0, 0.5)
    assert (c.probe_timeout_s, c.io_timeout_s) == (3.0, 30.0)
    doc = Path(__file__).resolve().parents[1] / "docs" / "upload.md"
    if doc.exists():  # every key is documented
        text = doc.read_text()
        for name in c.__dataclass_fields__:
            assert f"`{name}`" in text, name


def test_unknown_key_is_refused_by_name():
    with pytest.raises(ParameterError, match=r"unknown key upload\.verify_ssl"):
        UploadConfig.from_mapping({"base_url": "https://d.example", "verify_ssl": False})


@pytest.mark.parametrize("key,value,needle", [
    ("raw_order", "middle", "upload.raw_order"),
    ("retention", "forever", "upload.retention"),
    ("bandwidth_bytes_per_s", -1, "upload.bandwidth_bytes_per_s"),
    ("bandwidth_bytes_per_s", 1.5, "upload.bandwidth_bytes_per_s"),
    ("backoff_initial_s", 0, "upload.backoff_initial_s"),
    ("backoff_factor", 0.5, "upload.backoff_factor"),
    ("backoff_jitter", 2, "upload.backoff_jitter"),
    ("probe_timeout_s", float("nan"), "upload.probe_timeout_s"),
    ("verify_tls", "no", "upload.verify_tls"),
    ("send_raw", 1, "upload.send_raw"),
    ("base_url", "ftp://depot.example", "upload.base_url"),
    ("base_url", "https://depot.example/x?sig=abc", "upload.base_url"),
])
def test_bad_values_are_refused_naming_the_key(key, value, needle):
    m = {"base_url": "https://depot.example"}
    m[key] = value
    with pytest.raises(ParameterError) as info:
        UploadConfig.from_mapping(m)
    assert needle in str(info.value)
    assert all(p.startswith("upload.") for p in info.value.problems)


def test_enabled_needs_a_base_url_but_disabled_does_not():
    with pytest.raises(ParameterError, match="upload.base_url"):
        UploadConfig.from_mapping({})
    assert UploadConfig.from_mapping({"enabled": False}).enabled is False


def test_credentials_never_in_errors_or_redacted_urls():
    url = "https://fleet:s3cr3t@depot.example:8443/roughlog"
    assert redact_url(url) == "https://depot.example:8443/roughlog"
    assert redact_url("https://h.example/p?X-Amz-Signature=abc") == "https://h.example/p"
    with pytest.raises(ParameterError) as info:
        UploadConfig.from_mapping({"base_url": "https://fleet:s3cr3t@depot.example/x?sig=zz"})
    assert "s3cr3t" not in str(info.value) and "zz" not in str(info.value)
    assert "s3cr3t" not in UploadConfig(base_url=url).depot
    assert "s3cr3t" not in repr(UploadConfig(base_url=url)) and "depot.example:8443" in repr(UploadConfig(base_url=url))


def _token(tmp_path, mode, text="abc.DEF-123_456"):
    p = tmp_path / "token"
    p.write_text(text + "\n")
    os.chmod(p, mode)
    return p


def test_token_file_readable_by_others_is_refused(tmp_path):
    assert read_token(_token(tmp_path, 0o600)) == "abc.DEF-123_456"
    assert read_token(_token(tmp_path, 0o400)) == "abc.DEF-123_456"
    for mode in (0o644, 0o640, 0o604, 0o660):
        with pytest.raises(CredentialError, match="chmod 600") as info:
            read_token(_token(tmp_path, mode))
        assert "abc.DEF" not in str(info.value)


def test_bad_token_files(tmp_path):
    with pytest.raises(CredentialError, match="empty"):
        read_token(_token(tmp_path, 0o600, "   "))
    with pytest.raises(CredentialError, match="one line"):
        read_token(_token(tmp_path, 0o600, "abc\r\nX-Injected: 1"))
    with pytest.raises(CredentialError, match="cannot open"):
        read_token(tmp_path / "missing")


def test_uploader_refuses_to_start_with_an_unsafe_token(tmp_path):
    cfg = UploadConfig(base_url="http://127.0.0.1:9", token_file=str(_token(tmp_path, 0o644)))
    with Outbox(tmp_path / "ob") as ob:
        with pytest.raises(CredentialError):
            Uploader(cfg, ob, "tram07")
        with pytest.raises(ParameterError, match="vehicle id"):
            Uploader(UploadConfig(base_url="http://127.0.0.1:9"), ob, "../etc")


def test_verify_off_is_warned_about(tmp_path, caplog):
    cfg = UploadConfig.from_mapping({"base_url": "https://127.0.0.1:9", "verify_tls": False})
    with Outbox(tmp_path / "ob") as ob, caplog.at_level(logging.WARNING, "roughlog.upload"):
        Uploader(cfg, ob, "tram07")
        Uploader(cfg, ob, "tram07")
    assert sum("verification is OFF" in r.getMessage() for r in caplog.records) == 2


def test_backoff_is_exponential_capped_and_jittered():
    cfg = UploadConfig(base_url="http://x.example", backoff_initial_s=1.0, backoff_factor=2.0,
                       backoff_max_s=30.0, backoff_jitter=0.5)
    rng = random.Random(1)
    for n, full in ((1, 1.0), (2, 2.0), (3, 4.0), (5, 16.0), (6, 30.0), (60, 30.0), (10**6, 30.0)):
        ds = [backoff_delay_s(n, cfg, rng) for _ in range(200)]
        assert min(ds) >= 0.5 * full and max(ds) <= full
        assert max(ds) - min(ds) > 0.3 * full  # the jitter spreads a fleet
    nojit = UploadConfig(base_url="http://x.example", backoff_jitter=0.0, backoff_initial_s=3.0)
    assert backoff_delay_s(3, nojit, rng) == 12.0


def _e(name, kind, mtime_ns, state="queued"):
    return Entry(path=f"/d/{name}", kind=kind, date="2026-12-11", name=name, size=1, mtime_ns=mtime_ns,
                 sha256="0" * 64, added_utc="", state=state)


def test_order_summaries_first_then_raw_by_raw_order():
    es = [_e("r1.mcap", "raw", 1), _e("s2.jsonl", "summary", 5), _e("r3.mcap", "raw", 3),
          _e("s1.jsonl", "summary", 2), _e("r2.mcap", "raw", 2), _e("s0.jsonl", "summary", 0, "uploaded")]
    assert [e.name for e in order_pending(es, True, "newest")] == ["s1.jsonl", "s2.jsonl", "r3.mcap", "r2.mcap",
                                                                     "r1.mcap"]
    assert [e.name for e in order_pending(es, True, "oldest")] == ["s1.jsonl", "s2.jsonl", "r1.mcap", "r2.mcap",
                                                                     "r3.mcap"]
    assert [e.name for e in order_pending(es, False, "oldest")] == ["s1.jsonl", "s2.jsonl"]


def test_kinds_and_dates():
    assert file_kind("summaries-2026-12-11T0800Z.jsonl") == "summary"
    assert file_kind("raw-x.mcap") == "raw"
    for skipped in ("raw-x.mcap.open", "raw-x.mcap.part", ".hidden.mcap", "notes.txt", "s.jsonl.tmp"):
        assert file_kind(skipped) is None
    assert date_for("raw-20261211T080000Z.mcap", 0) == "2026-12-11"
    assert date_for("summaries-2026-12-11.jsonl", 0) == "2026-12-11"
    assert date_for("raw-20261399.mcap", 86400 * 3) == "1970-01-04"  # no valid date in it: the mtime's


def test_outbox_state_survives_reopen_and_is_idempotent(tmp_path):
    d = tmp_path / "data"
    d.mkdir()
    (d / "a-2026-12-11.jsonl").write_text("{}\n")
    (d / "b-2026-12-11.mcap").write_bytes(b"\0" * 5000)
    (d / "c-2026-12-11.mcap.open").write_bytes(b"\0" * 10)  # still being written
    with Outbox(tmp_path / "ob") as ob:
        assert ob.scan([d]) == 2
        assert ob.scan([d]) == 0
        e = ob.add(d / "a-2026-12-11.jsonl")
        assert len(ob.entries()) == 2 and e.sha256 == "ca3d163bab055381827226140568f3bef7eaac187cebd76878e0b63e9e442356"
        other = tmp_path / "elsewhere"
        other.mkdir()
        (other / "a-2026-12-11.jsonl").write_text("different\n")
        with pytest.raises(ValueError, match="same remote name"):
            ob.add(other / "a-2026-12-11.jsonl")
        with pytest.raises(OutboxLocked):
            Outbox(tmp_path / "ob")
    with Outbox(tmp_path / "ob") as ob:
        assert sorted(e.name for e in ob.entries()) == ["a-2026-12-11.jsonl", "b-2026-12-11.mcap"]
        ob.mark_uploaded(ob.pending()[0], "keep")
        assert ob.uploaded_paths() == [str(d / "a-2026-12-11.jsonl")]
        ob.mark_uploaded(ob.pending()[0], "delete")
        assert not (d / "b-2026-12-11.mcap").exists()
        assert ob.forget(d / "a-2026-12-11.jsonl") and ob.entries() == []


def test_outbox_recovers_from_leftovers_and_vanished_files(tmp_path, caplog):
    d = tmp_path / "data"
    d.mkdir()
    for n in ("a.jsonl", "b.jsonl"):
        (d / n).write_text(n)
    with Outbox(tmp_path / "ob") as ob:
        ob.scan([d])
    ents = tmp_path / "ob" / "entries"
    (ents / ".x.json.123.tmp").write_text('{"torn')  # a write cut by a power failure
    victim = sorted(ents.glob("*.json"))[0]
    name = json.loads(victim.read_text())["name"]
    victim.write_text("{ not json")  # cannot happen with atomic writes; must still not crash
    (d / "b.jsonl").unlink() if name == "a.jsonl" else (d / "a.jsonl").unlink()
    with caplog.at_level(logging.WARNING, "roughlog.upload"), Outbox(tmp_path / "ob") as ob:
        assert ob.entries() == []
        assert not list(ents.glob("*.tmp"))
        assert list(ents.glob("*.corrupt"))
        assert ob.scan([d]) == 1  # the file whose state was unreadable is queued again
    assert "vanished before it was uploaded" in caplog.text


_WRITER = """
import sys
from pathlib import Path
from edge.upload import atomic_write_json
p = Path(sys.argv[1])
i = 0
print("go", flush=True)
while True:
    i += 1
    atomic_write_json(p, {"i": i, "pad": "x" * (i % 5000)})
"""


def test_state_writes_survive_sigkill(tmp_path):
    """A real process killed at random instants while rewriting its state: the state
    file always parses (old or new), never torn."""
    target = tmp_path / "state.json"
    atomic_write_json(target, {"i": 0, "pad": ""})
    for delay_s in (0.05, 0.11, 0.2):
        proc = subprocess.Popen([sys.executable, "-c", _WRITER, str(target)], stdout=subprocess.PIPE)
        assert proc.stdout.readline().strip() == b"go"
        time.sleep(delay_s)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stdout.close()
        state = json.loads(target.read_text())
        assert state["i"] >= 0 and state["pad"] == "x" * (state["i"] % 5000)
