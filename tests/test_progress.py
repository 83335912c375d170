"""edge.progress: drawn on a real terminal (a pseudo-terminal), silent on pipes and files."""

from __future__ import annotations

import io
import os
import select

import pytest

from edge.progress import Progress, stream_is_terminal, track


def _read_all(fd: int) -> bytes:
    chunks = []
    while select.select([fd], [], [], 0.2)[0]:
        try:
            data = os.read(fd, 65536)
        except OSError:  # EIO once the slave side is closed (Linux)
            break
        if not data:
            break
        chunks.append(data)
    return b"".join(chunks)


@pytest.fixture
def pty_stream():
    master, slave = os.openpty()
    stream = os.fdopen(slave, "w", encoding="utf-8", buffering=1)
    yield master, stream
    try:
        stream.close()
    except OSError:
        pass
    os.close(master)


def test_draws_on_a_terminal_and_finishes_the_line(pty_stream):
    master, stream = pty_stream
    assert stream_is_terminal(stream)
    with Progress(total=10, label="job", unit="files", stream=stream, min_interval_s=0) as bar:
        assert bar.enabled
        for _ in range(10):
            bar.update(1)
    out = _read_all(master).decode()
    assert "\r" in out
    assert "job [" in out
    assert "100% 10/10 files" in out
    assert " 50% 5/10 files" in out
    # the final draw ends the line (the pty's onlcr turns \n into \r\n)
    assert out.endswith("\n")
    assert out.count("\n") == 1


def test_silent_when_not_a_terminal():
    buf = io.StringIO()
    with Progress(total=3, stream=buf) as bar:
        assert not bar.enabled
        bar.update(3)
    assert buf.getvalue() == ""
    assert bar.count == 3

    r, w = os.pipe()
    with os.fdopen(w, "w") as pipe_stream:
        assert not stream_is_terminal(pipe_stream)
        with Progress(total=3, stream=pipe_stream) as bar:
            bar.update(3)
    with os.fdopen(r, "rb") as pipe_read:
        assert pipe_read.read() == b""


def test_enabled_false_overrides_a_terminal(pty_stream):
    master, stream = pty_stream
    with Progress(total=3, stream=stream, enabled=False) as bar:
        bar.update(3)
    assert _read_all(master) == b""


def test_redraws_are_rate_limited():
    now = [0.0]
    buf = io.StringIO()
    bar = Progress(total=1000, stream=buf, enabled=True, min_interval_s=1.0,
                   clock=lambda: now[0])
    with bar:
        for i in range(1000):
            now[0] = i * 0.01  # 10 s in total, redraw at most once a second
            bar.update(1)
    draws = buf.getvalue().count("\r")
    assert 9 <= draws <= 13, draws
    assert buf.getvalue().endswith("\x1b[K\n")


def test_render_unknown_total_and_eta():
    now = [0.0]
    bar = Progress(total=None, label="sim", unit="s", stream=io.StringIO(), clock=lambda: now[0])
    now[0] = 2.0
    bar.update(10)
    assert bar.render() == "sim 10 s 00:02 5 s/s"
    bar2 = Progress(total=100, stream=io.StringIO(), width=10, clock=lambda: now[0])
    now[0] = 12.0  # 10 s after bar2 started
    bar2.update(25)
    assert bar2.render() == "[##........]  25% 25/100 00:10 ETA 00:30"


def test_closed_stream_switches_the_bar_off_without_raising(pty_stream):
    master, stream = pty_stream
    bar = Progress(total=5, stream=stream, enabled=True, min_interval_s=0)
    stream.close()
    bar.update(1)  # write to a closed file: ValueError inside, caught
    assert not bar.enabled
    bar.update(4)
    bar.close()
    assert bar.count == 5


def test_track_counts_items_and_uses_len(pty_stream):
    master, stream = pty_stream
    items = list(track(["a", "b", "c"], label="t", stream=stream, enabled=True))
    assert items == ["a", "b", "c"]
    out = _read_all(master).decode()
    assert "3/3" in out


def test_bad_arguments():
    with pytest.raises(ValueError, match="total"):
        Progress(total=-1)
    with pytest.raises(ValueError, match="width"):
        Progress(width=0)
