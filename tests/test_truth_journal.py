"""Issue 17: log lines reach journald with their priority. Under systemd, JOURNAL_STREAM
names the service's stderr (device:inode); the real daemon then starts every stderr line
with the syslog prefix <N> (journald's SyslogLevelPrefix), so `journalctl -p warning`
filters. Without it (a terminal, a redirected file) the lines stay plain."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

from edge.service.journal import syslog_priority

ROOT = Path(__file__).resolve().parents[1]


def _daemon(tmp_path: Path, journal: bool) -> list[str]:
    data = tmp_path / "data"
    (data / "summaries").mkdir(parents=True)
    # summaries files left by a "power cut": the daemon's recovery logs a WARNING for the
    # torn one and INFO for the whole one, at once (before the 10 s wait for the sources)
    (data / "summaries" / "cut-20260101T000000Z-00000.jsonl.partial").write_text('{"section": 1}\n{"sect')
    (data / "summaries" / "cut-20260101T000000Z-00001.jsonl.partial").write_text('{"section": 2}\n')
    conf = tmp_path / "r.toml"
    conf.write_text(f'[sources.adc]\nkind = "serial"\n[sources.adc.serial]\nport = "{tmp_path}/no-adc"\n'
                    f'[sources.gps]\nport = "{tmp_path}/no-gps"\n[status]\nsocket = "{tmp_path}/s.sock"\n'
                    f'[storage]\ndata_dir = "{data}"\n')
    log = tmp_path / "stderr.log"
    log.touch()
    env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "JOURNAL_STREAM")}
    with open(log, "a") as err:
        if journal:
            st = os.fstat(err.fileno())
            env["JOURNAL_STREAM"] = f"{st.st_dev}:{st.st_ino}"
        proc = subprocess.Popen([sys.executable, "-m", "edge.cli", "run", "--config", str(conf)], cwd=ROOT,
                                env=env, stdout=subprocess.DEVNULL, stderr=err)
        t_end = time.monotonic() + 120
        while time.monotonic() < t_end and log.read_text().count("recovery") < 2:
            time.sleep(0.1)
        proc.terminate()
        proc.wait(60)
    return log.read_text().splitlines()


def test_daemon_lines_carry_their_syslog_priority_under_journal_stream(tmp_path):
    lines = _daemon(tmp_path, journal=True)
    assert lines, "the daemon wrote nothing"
    parsed = [re.match(r"^<([0-7])>(\w+) ", line) for line in lines]
    assert all(parsed), [line for line, m in zip(lines, parsed) if not m]
    names = {"CRITICAL": 2, "ERROR": 3, "WARNING": 4, "INFO": 6, "DEBUG": 7}
    for m in parsed:
        assert int(m.group(1)) == names[m.group(2)]  # the prefix is the line's own level
    got = {int(m.group(1)) for m in parsed}
    assert {4, 6} <= got  # the recovery's warning and its information
    warning = [line for line in lines if line.startswith("<4>")]
    assert any("recovery" in line for line in warning)


def test_plain_lines_when_stderr_is_not_the_journal(tmp_path):
    import logging

    from edge.service.journal import JournalPrefixFormatter, formatter_for

    with open(tmp_path / "f.log", "w") as f:
        assert not isinstance(formatter_for(f, "%(message)s"), JournalPrefixFormatter)  # no JOURNAL_STREAM
        st = os.fstat(f.fileno())
        os.environ["JOURNAL_STREAM"] = f"{st.st_dev}:{st.st_ino + 1}"  # another stream: not ours
        try:
            assert not isinstance(formatter_for(f, "%(message)s"), JournalPrefixFormatter)
            os.environ["JOURNAL_STREAM"] = f"{st.st_dev}:{st.st_ino}"
            fmt = formatter_for(f, "%(message)s")
        finally:
            del os.environ["JOURNAL_STREAM"]
    rec = logging.LogRecord("x", logging.ERROR, __file__, 1, "two\nlines", None, None)
    assert fmt.format(rec) == "<3>two\n<3>lines"  # every line of a record carries the prefix
    assert syslog_priority(25) == 6 and syslog_priority(45) == 3 and syslog_priority(5) == 7
