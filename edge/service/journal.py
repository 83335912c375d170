"""Log priorities journald understands: the ``<N>`` syslog prefix on every stderr line.

systemd connects a service's stderr to the journal and sets ``JOURNAL_STREAM`` to
"<device>:<inode>" of that stream (systemd.exec(5)); journald reads a leading ``<N>``
on each line as the line's syslog priority (``SyslogLevelPrefix=`` is on by default), so
``journalctl -p warning`` can filter. The prefix is written only when stderr really is
that stream (a terminal or a file the user redirected to gets plain lines).

Priorities (syslog(3)): CRITICAL 2, ERROR 3, WARNING 4, INFO 6, DEBUG 7.
"""

from __future__ import annotations

import logging
import os
from typing import IO

PRIORITIES = {logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4, logging.INFO: 6, logging.DEBUG: 7}


def syslog_priority(levelno: int) -> int:
    """The syslog priority of a logging level (a level between two takes the lower one's: 25 -> 6)."""
    for level in sorted(PRIORITIES, reverse=True):
        if levelno >= level:
            return PRIORITIES[level]
    return 7


def stream_is_journal(stream: IO[str], environ: dict | None = None) -> bool:
    """True when `stream` is the journal stream named by ``JOURNAL_STREAM`` ("dev:inode")."""
    env = os.environ if environ is None else environ
    value = env.get("JOURNAL_STREAM", "")
    try:
        dev, ino = (int(x) for x in value.split(":", 1))
        st = os.fstat(stream.fileno())
    except (ValueError, OSError, AttributeError):
        return False
    return st.st_dev == dev and st.st_ino == ino


class JournalPrefixFormatter(logging.Formatter):
    """Prefix every line of a record (tracebacks too) with ``<N>``, N its syslog priority."""

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        prefix = f"<{syslog_priority(record.levelno)}>"
        return "\n".join(prefix + line for line in text.split("\n"))


def formatter_for(stream: IO[str], fmt: str) -> logging.Formatter:
    """The journal's prefixing formatter when `stream` is the journal stream, else a plain one."""
    return JournalPrefixFormatter(fmt) if stream_is_journal(stream) else logging.Formatter(fmt)
