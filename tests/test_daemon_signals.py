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
