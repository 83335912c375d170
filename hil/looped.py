"""The real daemon in a process of its own, fed lap after lap by the simulated tram.

    with LoopedDaemon(run, work_dir, speedup=10.0) as d:   # the ADC on a serial pty
        ...                                                 # d.played_s, d.status(), rss_and_cpu(d.pid)
    d.exit_code                                             # 0: it stopped cleanly on SIGTERM

This is the daemon as deployed — ``roughlog run --config FILE`` (`hil.rigs.DaemonProcess`,
its monotonic clock scaled by `hil.timewarp` when `speedup` != 1, so its periodic work
comes at its run-time pace) — with the emulators (`hil.tram.SimulatedTram`) in
the caller's process. The ADC reaches it on a serial pty (`hil.emulators.EmulatedSerialAdc`,
the serial ADC framing) or, given a HIL `rig` (`hil.rigs.open_rig`), as CAN FD frames on
that rig's bus. What is read off /proc for the daemon's pid is the daemon's alone.
Used by ``bench/daemon.py`` (its default measurement) and the memory test.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path
from typing import Any, Callable

from hil.rigs import DaemonProcess


def rss_and_cpu(pid: int) -> tuple[int, float]:
    """Resident set, bytes, and CPU time, s (user + system of all its threads), of process `pid`."""
    rss = 0
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                rss = int(line.split()[1]) * 1024
                break
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return rss, (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class LoopedDaemon:
    """The daemon process and the simulated tram playing `run` to it, looping.

    Parameters
    ----------
    run : a simulated run (`hil.tram.load_simulated_run`)
    work_dir : Path
        Holds the daemon's configuration (``daemon.toml``), its log (``daemon.log``)
        and its data directory (``data``).
    speedup : float
        Playback speed, times real time.
    rig : hil.rigs.Rig or None
        None: the ADC on a serial pty. A rig: CAN FD frames on its bus (the caller
        closes the rig).
    lap_lines : callable or None
        lap -> that lap's NMEA lines (`SimulatedTram`'s default: synthesised while
        the previous lap plays).
    config_path : str or None
        A daemon TOML whose other tables ([storage], [derivation], ...) apply.
    """

    def __init__(self, run: Any, work_dir: Path, speedup: float = 10.0, rig: Any = None,
                 lap_lines: Callable[[int], Any] | None = None, config_path: str | None = None) -> None:
        from hil.tram import SimulatedTram, simulated_mapping
        from hil.harness import to_toml

        self.work_dir = Path(work_dir)
        self.data_dir = self.work_dir / "data"
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.rig = rig
        self.tram = SimulatedTram(run, speedup, loop=True, lap_lines=lap_lines,
                                  adc="serial" if rig is None else "can",
                                  bus=None if rig is None else rig.adc_bus)
        mapping = simulated_mapping(run.scenario, run, self.data_dir, self.tram, config_path)
        if rig is not None:
            mapping["sources"]["adc"]["can"] = rig.daemon_can_table()
        self.socket = Path(mapping["status"]["socket"])
        self.config_file = self.work_dir / "daemon.toml"
        self.config_file.write_text(to_toml(mapping))
        self.log_file = self.work_dir / "daemon.log"
        self.daemon = DaemonProcess(self.config_file, self.log_file, speedup=speedup,
                                    wrap=(lambda argv: list(argv)) if rig is None else rig.wrap)
        self.exit_code: int | None = None

    @property
    def adc_link(self) -> str:
        return "serial ADC on a pty" if self.rig is None else f"CAN FD ADC on {self.rig.name}"

    @property
    def pid(self) -> int:
        proc = self.daemon.proc
        if proc is None:
            raise RuntimeError("the daemon has not been started")
        return proc.pid

    @property
    def played_s(self) -> float:
        """Run time the emulators have played so far, s."""
        return self.tram.played_s

    def status(self) -> dict | None:
        """The daemon's status (its socket), None when it does not answer."""
        from hil.harness import _query

        return _query(self.socket)

    def problems(self) -> list[str]:
        """What has gone wrong so far: an emulator error, the daemon gone."""
        out = list(self.tram.errors())
        if self.daemon.proc is not None and self.daemon.proc.poll() is not None:
            out.append(f"the daemon exited with {self.daemon.proc.returncode} (log: {self.log_file})")
        return out

    def start(self, timeout_s: float = 60.0) -> "LoopedDaemon":
        """Start the daemon, wait until its status says both sources are open, start the tram."""
        from hil.harness import _sources_open

        self.daemon.start()
        t_end = time.monotonic() + timeout_s
        while True:
            st = self.status()
            if st is not None and _sources_open(st):
                break
            if self.problems():
                raise RuntimeError("; ".join(self.problems()))
            if time.monotonic() > t_end:
                raise RuntimeError(f"the daemon's sources were not open within {timeout_s:g} s (log: {self.log_file})")
            time.sleep(0.2)
        self.tram.start()
        return self

    def stop(self, timeout_s: float = 60.0) -> int | None:
        """Stop the tram, then the daemon with SIGTERM; its exit code (None if it had to be killed)."""
        self.tram.stop()
        proc = self.daemon.proc
        if proc is None:
            return None
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout_s)
            except Exception:  # noqa: BLE001 - a daemon that does not stop is killed, and says so
                proc.kill()
                proc.wait(10.0)
                return None
        self.exit_code = proc.returncode
        return self.exit_code

    def __enter__(self) -> "LoopedDaemon":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
