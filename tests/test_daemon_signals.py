"""SIGTERM never deadlocks the daemon (found this stop: a daemon that ignored SIGTERM).

The handler runs on the main thread, which may be inside ``threading.Event.wait`` holding
that Event's lock when the signal comes. The old handler called ``Event.set()`` and waited
for that lock for ever (py-spy showed the main thread in three nested ``on_signal`` ->
``Event.set`` -> ``Condition.__enter__`` after three SIGTERMs). `SignalFlag` only records.
"""

from __future__ import annotations

import signal
import threading

from edge.service.daemon import Daemon, SignalFlag


def test_the_handler_returns_while_the_events_lock_is_held():
    ev = threading.Event()
    flag = SignalFlag()
    done = threading.Event()

    def handler_inside_wait():
        with ev._cond:  # what the main thread holds inside Event.wait
            flag.handler(signal.SIGTERM, None)
        done.set()

    t = threading.Thread(target=handler_inside_wait, daemon=True)
    t.start()
    t.join(5)
    assert done.is_set() and flag and flag.signum == signal.SIGTERM


def test_the_old_handler_deadlocks_there():
    # the limit case the flag avoids: Event.set() under the Event's own lock never returns
    ev = threading.Event()
    returned = threading.Event()

    def old_handler_inside_wait():
        with ev._cond:
            ev.set()
        returned.set()

    t = threading.Thread(target=old_handler_inside_wait, daemon=True)  # left blocked: a daemon thread
    t.start()
    t.join(0.5)
    assert not returned.is_set()


def test_the_flag_restores_the_handlers_and_the_daemon_uses_it():
    before = signal.getsignal(signal.SIGTERM)
    with SignalFlag() as flag:
        assert signal.getsignal(signal.SIGTERM) == flag.handler
    assert signal.getsignal(signal.SIGTERM) == before
    import inspect

    src = inspect.getsource(Daemon.run_until_signal)
    assert "SignalFlag" in src and "stop_event.set" not in src


def _handlers_that_set_an_event(paths) -> list[str]:
    """Every ``signal.signal(SIG, handler)`` in `paths` whose handler (a lambda, or a function
    of that module by name) calls ``.set()``: the deadlock above."""
    import ast

    bad = []
    for path in paths:
        text = path.read_text()
        if "signal(" not in text:
            continue
        tree = ast.parse(text, str(path))
        funcs = {n.name: n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))}
        for call in ast.walk(tree):
            if not (isinstance(call, ast.Call) and isinstance(call.func, ast.Attribute)
                    and call.func.attr == "signal" and len(call.args) == 2):
                continue
            h = call.args[1]
            body = h if isinstance(h, ast.Lambda) else funcs.get(h.id) if isinstance(h, ast.Name) else None
            if body is not None and any(isinstance(c, ast.Call) and isinstance(c.func, ast.Attribute)
                                        and c.func.attr == "set" for c in ast.walk(body)):
                bad.append(f"{path.name}:{call.lineno}")
    return bad


def test_no_signal_handler_in_the_project_sets_an_event():
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    paths = [p for pkg in ("edge", "drivers", "sim", "hil", "bench") for p in sorted((root / pkg).rglob("*.py"))]
    assert len(paths) > 50
    assert _handlers_that_set_an_event(paths) == []


def test_the_scan_finds_the_receivers_old_handlers(tmp_path):
    # the check above can fail: hil/receiver.py's old handler, and the same as a named function
    old = tmp_path / "old_receiver.py"
    old.write_text("import signal, threading\nstop = threading.Event()\n"
                   "signal.signal(signal.SIGTERM, lambda *_: stop.set())\n")
    named = tmp_path / "named.py"
    named.write_text("import signal\ndef on_term(s, f):\n    stop.set()\n\n"
                     "signal.signal(signal.SIGTERM, on_term)\n")
    assert _handlers_that_set_an_event([old, named]) == ["old_receiver.py:3", "named.py:5"]


def test_the_receiver_stops_on_two_quick_sigterms_and_reports():
    """`python -m hil.receiver` on an emulated slcan adapter: two SIGTERMs 1 ms apart (the
    second may land inside the first handler) and it still prints its report and exits 0."""
    import json
    import subprocess
    import sys
    import time

    from daemon_helpers import ROOT
    from hil.slcan_adapter import SlcanAdapter

    with SlcanAdapter() as adapter:
        p = subprocess.Popen([sys.executable, "-m", "hil.receiver",
                              f"slcan:{adapter.slave_path},bitrate=500000,fd=True"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        try:
            assert p.stdout is not None
            assert p.stdout.readline().strip() == "ready"
            p.send_signal(signal.SIGTERM)
            time.sleep(0.001)
            p.send_signal(signal.SIGTERM)
            out, err = p.communicate(timeout=20)
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert p.returncode == 0, err
    rep = json.loads(out.strip().splitlines()[-1])
    assert rep["samples_lost"] == 0 and rep["frames_received"] == 0
