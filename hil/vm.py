"""`roughlog hil --bus vcan --vm`: the HIL run on real SocketCAN inside the guest of `hil.guest`.

    report = run_hil_in_guest(HilOptions(scenario="paper", bus="vcan", speedup=1.0))

Only what needs SocketCAN runs in the guest: the real daemon (``roughlog run
--config FILE``, its own process) and the emulated ADC on the guest's ``vcan0``
(python-can's ``socketcan`` interface, a raw CAN FD socket), the GPS on a
pseudo-terminal there (`play_in_guest`, ``python3 -m hil.vm --play DIR``). The
host simulates the scenario before (or takes the run given) and checks after,
natively, what the guest's daemon wrote: the same checks and report as every
other rig (`hil.harness._check_outputs`: every sample that reached the daemon in
its raw files, the daemon's loss counters against what was withheld, the summaries
against the truth, the offline pipeline beside them) plus the fault's expected
outcome (`check_link_flap` for ``linkdown=AT:FOR``).

Why the split (docs/hil.md, "Where the time goes"): under software emulation
(TCG) Python runs about 13 times slower than on the host, and importing scipy.signal
alone costs a minute there on a loaded machine. The guest's player imports numpy and
python-can only; the daemon imports what it needs; the simulation, the raw-file
reading and the offline derivation stay native.

The files between them, in the shared work directory: ``play/`` (the samples as
``counts.npy``, the NMEA lines, the scenario and the options, JSON), written by the
host; ``played.json`` (the daemon's status, the emulators' counters, exit codes,
the link changes) and ``data/`` (the daemon's raw files and summaries, copied from
the guest's RAM: its Unix sockets and its writes stay off the 9p share), written
by the guest.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from hil.harness import HilOptions, HilReport

# numpy, python-can and hil.harness are imported where used: in the guest the player
# starts the daemon first and imports them while the daemon imports its own (both cost
# tens of seconds under emulation, docs/hil.md)

Log = Callable[[str], None]

#: The player's and the daemon's directory in the guest (its RAM: Unix sockets work there).
GUEST_WORK = Path("/tmp/roughlog-play")

#: The fault only SocketCAN shows: vcan0 set down for 1 s in the run's lead-in.
LINK_FLAP = "linkdown=2:1"


def report_from_json(d: dict) -> HilReport:
    """A `HilReport` from its `to_json` form (``roughlog hil --json``)."""
    from hil.harness import HilReport, SectionReport

    d = dict(d)
    sections = [SectionReport(**s) for s in d.pop("sections", [])]
    rep = HilReport(**{k: v for k, v in d.items() if k in HilReport.__dataclass_fields__})
    rep.sections = sections
    return rep


# --------------------------------------------------------------------------- host side


def write_play_dir(run: Any, opts: HilOptions, faults_spec: str | None, out: Path) -> None:
    """What the guest's player needs of `run` (a `sim.run.SimRun` or `hil.harness.LoadedRun`):
    the counts (``counts.npy``), the NMEA lines with their receive times, the scenario
    (its mapping) and the run's options, in `out`."""
    import numpy as np

    from hil.harness import _validate_config, daemon_config, to_toml
    from hil.rigs import VcanRig

    cfg = daemon_config(run, SimpleNamespace(daemon_can_table=lambda: VcanRig.can_table("vcan0", opts.fd)),
                        str(GUEST_WORK / "gps"), GUEST_WORK, opts.faults)
    problems = _validate_config(cfg)
    if problems:
        raise ValueError("the daemon's configuration written by the harness is invalid: " + "; ".join(problems))
    out.mkdir(parents=True, exist_ok=True)
    (out / "roughlog.toml").write_text(to_toml(cfg))
    np.save(out / "counts.npy", np.ascontiguousarray(run.counts, dtype=np.int16))
    meta = {"sample_rate_hz": float(run.sample_rate_hz), "true_sample_rate_hz": float(run.true_sample_rate_hz),
            "scale_mps2_per_count": float(run.scale_mps2_per_count), "first_counter": int(run.first_counter),
            "gps_lines": [[x.text, float(x.receive_time_s), int(x.fix_index)] for x in run.gps.lines],
            "scenario": run.scenario.to_mapping(),
            "options": {"speedup": opts.speedup, "fd": opts.fd, "faults": faults_spec or "none",
                        "tolerance_db": opts.tolerance_db, "drain_s": opts.drain_s,
                        "ready_timeout_s": opts.ready_timeout_s, "gps_rate_divisor": opts.gps_rate_divisor}}
    (out / "run.json").write_text(json.dumps(meta, default=str))


def run_hil_in_guest(opts: HilOptions, faults_spec: str | None = None, log: Log = lambda s: None,
                     timeout_s: float = 900.0, vcpus: int = 2, verbose: bool = False,
                     run: Any = None) -> HilReport:
    """One HIL run in the guest (see the module doc). `faults_spec` is the ``--faults``
    text (the matrix is not run in the guest); `run` a simulated run to play (else the
    scenario of `opts` is simulated, or loaded when it names a ``roughlog sim --out``
    directory). Never raises for what the guest or the daemon does: a failure is in
    the report."""
    import numpy as np

    from hil.faults import HilFaults
    from hil.guest import GuestError, GuestTimeout, build_image, run_in_guest
    from hil.harness import HilOptions, HilReport, _check_outputs, load_run_scenario, load_sim_dir

    t0 = time.monotonic()
    tmp = None
    work = opts.work_dir
    if work is None:
        tmp = tempfile.mkdtemp(prefix="roughlog-hil-vm-")
        work = Path(tmp)
    work = Path(work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    faults = HilFaults.parse(faults_spec) if faults_spec else opts.faults
    # the daemon's start under emulation (its imports: docs/hil.md) takes a minute or more
    opts = HilOptions(**{**opts.__dict__, "faults": faults, "ready_timeout_s": max(opts.ready_timeout_s, 600.0),
                         "drain_s": max(opts.drain_s, 60.0)})
    report = HilReport(scenario=str(opts.scenario or "paper"), bus="vcan", speedup=opts.speedup,
                       faults=faults.describe(), work_dir=str(work))
    cost: dict[str, float] = {}
    try:
        t = time.monotonic()
        if run is None and opts.scenario is not None and Path(opts.scenario).is_dir():
            run = load_sim_dir(opts.scenario)
        if run is None:
            from sim.run import simulate_scenario

            sc = load_run_scenario(opts.scenario, opts.length_m)
            log(f"simulating {sc.run.name} ({sc.run_length_m:g} m, {sc.duration_s:.1f} s) on the host ...")
            run = simulate_scenario(sc)
        report.scenario = run.scenario.run.name
        write_play_dir(run, opts, faults_spec, work / "play")
        cost["host_prepare_s"] = time.monotonic() - t
        log("building or checking the guest image ...")
        img = build_image(log=log)
        argv = ["python3", "-m", "hil.vm", "--play", str(work)]
        log(f"playing to the daemon in the guest (TCG, {vcpus} vCPU): {faults.describe()}")
        res = run_in_guest(argv, shares=[work], image=img, timeout_s=timeout_s, vcpus=vcpus,
                           verbose=verbose, log=log)
    except BaseException as exc:  # interrupted (SIGTERM, Ctrl-C) or failed: see below
        if not isinstance(exc, (GuestError, OSError, ValueError)):
            if tmp is not None:
                shutil.rmtree(tmp, ignore_errors=True)
            raise
        if isinstance(exc, GuestTimeout):
            report.fail(f"the guest did not finish within {timeout_s:g} s: {exc.result.stderr.strip()[-500:]}")
        else:
            report.fail(f"the guest could not run the HIL: {exc}")
        return _done(report, tmp, opts, t0)
    try:
        played = json.loads((work / "played.json").read_text())
    except (OSError, ValueError) as exc:
        report.fail(f"the guest's player left no report (exit {res.returncode}, {exc}): "
                    f"{res.stderr.strip()[-800:]}")
        return _done(report, tmp, opts, t0)
    inner = report_from_json(played["report"])
    inner.work_dir = str(work)
    inner.notes = [n for n in inner.notes if not n.startswith("work directory kept")]
    if res.returncode != 0:
        inner.fail(f"the guest's player exited {res.returncode}: {res.stderr.strip()[-500:]}")
    t = time.monotonic()
    if played.get("checkable"):
        a = played["adc"]
        adc = SimpleNamespace(counts=np.asarray(run.counts), first_counter=int(a["first_counter"]),
                              encoder=SimpleNamespace(k=int(a["samples_per_frame"])),
                              true_rate_hz=float(a["true_rate_hz"]),
                              counters=SimpleNamespace(samples_withheld=[tuple(x) for x in
                                                                         inner.adc.get("samples_withheld", [])]))
        down = [tuple(x) for x in played.get("down_intervals", [])]
        # the checks of every rig, natively, on what the guest's daemon wrote
        _check_outputs(run, adc, None, work / "data", inner, None, down, opts)  # type: ignore[arg-type]
    cost["host_check_s"] = time.monotonic() - t
    guest_phases = {**(played.get("phases_s") or {}), **inner.phases_s}
    inner.phases_s = {k: round(float(v), 2) for k, v in {**guest_phases, **cost}.items()}
    inner.rig = dict(inner.rig, guest={"accel": res.accel, "vcpus": res.vcpus, "memory_mb": res.memory_mb,
                                      "kernel": img.kernel_version, "guest_wall_s": round(res.wall_s, 1),
                                      "phases_s": {**{k: round(v, 1) for k, v in guest_phases.items()},
                                                   **{k: round(v, 1) for k, v in cost.items()}}})
    inner.notes.append(
        f"ran inside a qemu guest (software emulation, TCG, {res.vcpus} vCPU, Debian kernel {img.kernel_version}, "
        f"no network device): the emulated ADC and the real daemon on the guest's vcan0 (python-can socketcan, "
        f"CAN {'FD' if opts.fd else 'classic'}), the GPS on a pty there; checks on the host; guest boot to "
        f"power-off {res.wall_s:.1f} s (" + ", ".join(f"{k} {v:.1f} s" for k, v in guest_phases.items()) + ")")
    if faults.link_down is not None:
        check_link_flap(inner)
    inner.passed = not inner.failures
    return _done(inner, tmp, opts, t0)


# --------------------------------------------------------------------------- guest side


def play_in_guest(work: Path) -> int:
    """In the guest: the daemon and the emulators on vcan0, as `hil.harness` plays them
    (`_run_with` without its checks); ``played.json`` and ``data/`` into `work`.

    The daemon is started first, on the configuration the host wrote and validated
    (its GPS port a symlink to the pty made here): its imports and the player's run
    side by side on the guest's two vCPUs."""
    from hil.ptypair import PtyPair
    from hil.rigs import DaemonProcess, NotifyListener

    phases: dict[str, float] = {"boot_s": _uptime_s()}
    t0 = time.monotonic()
    meta = json.loads((work / "play" / "run.json").read_text())
    o = meta["options"]
    local = GUEST_WORK
    shutil.rmtree(local, ignore_errors=True)
    local.mkdir(parents=True)
    shutil.copy2(work / "play" / "roughlog.toml", local / "roughlog.toml")
    played: dict[str, Any] = {"checkable": False}
    daemon = None
    try:
        with PtyPair() as gps_pty:
            os.symlink(gps_pty.slave_path, local / "gps")
            notify = NotifyListener(local / "notify.sock")
            daemon = DaemonProcess(local / "roughlog.toml", local / "daemon.log", speedup=float(o["speedup"]),
                                   notify_socket=notify.path)
            daemon.start()
            t_daemon = time.monotonic()
            report = _play_started(work, meta, daemon, notify, gps_pty, played, phases)
            phases["player_imports_s"] = phases.pop("_imports_s", 0.0)
            phases["daemon_start_to_stop_s"] = time.monotonic() - t_daemon
    finally:
        if daemon is not None and daemon.alive():
            daemon.terminate(10)
    if (local / "data").exists():
        shutil.copytree(local / "data", work / "data", dirs_exist_ok=True)
    for name in ("daemon.log",):
        if (local / name).exists():
            shutil.copy2(local / name, work / name)
    shutil.rmtree(local, ignore_errors=True)
    phases["player_s"] = time.monotonic() - t0
    played["report"] = report.to_json()
    played["phases_s"] = phases
    (work / "played.json").write_text(json.dumps(played, default=str))
    return 0


def _play_started(work: Path, meta: dict, daemon: Any, notify: Any, gps_pty: Any, played: dict,
                  phases: dict) -> HilReport:
    """The player's part after the daemon's start: its imports, then `_run_with`."""
    t = time.monotonic()
    import numpy as np

    from hil.faults import HilFaults
    from hil.harness import HilOptions, HilReport, _NmeaLine, _run_with
    from hil.rigs import RigUnavailable, open_rig
    from sim.scenario import Scenario

    o = meta["options"]
    faults = HilFaults.parse(o["faults"])
    opts = HilOptions(scenario=None, bus="vcan", speedup=float(o["speedup"]), faults=faults,
                      tolerance_db=float(o["tolerance_db"]), fd=bool(o["fd"]), drain_s=float(o["drain_s"]),
                      ready_timeout_s=float(o["ready_timeout_s"]), gps_rate_divisor=int(o["gps_rate_divisor"]))
    run = SimpleNamespace(scenario=Scenario.from_mapping(_drop_none(meta["scenario"]), source="hil.vm"),
                          counts=np.load(work / "play" / "counts.npy"), sample_rate_hz=meta["sample_rate_hz"],
                          true_sample_rate_hz=meta["true_sample_rate_hz"],
                          scale_mps2_per_count=meta["scale_mps2_per_count"], first_counter=meta["first_counter"],
                          gps=SimpleNamespace(lines=[_NmeaLine(x[0], x[1], x[2]) for x in meta["gps_lines"]]))
    report = HilReport(scenario=run.scenario.run.name, bus="vcan", speedup=opts.speedup, faults=faults.describe())
    try:
        rig = open_rig("vcan", fd=opts.fd)
    except RigUnavailable as exc:
        report.fail(f"bus vcan is not available in the guest: {exc}")
        return report
    phases["_imports_s"] = time.monotonic() - t
    with rig:
        got = _run_with(opts, run, rig, gps_pty, GUEST_WORK, report, lambda s: None, check=False, daemon=daemon,
                        notify=notify)
        report.rig = rig.counters()
    if got is not None:
        adc, _gps, down = got
        played.update(checkable=True, down_intervals=[list(x) for x in down],
                      adc={"first_counter": int(adc.first_counter), "samples_per_frame": int(adc.encoder.k),
                           "true_rate_hz": float(adc.true_rate_hz)})
    report.passed = not report.failures
    return report


def _uptime_s() -> float:
    try:
        return float(Path("/proc/uptime").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return float("nan")


def _drop_none(obj: Any) -> Any:
    from hil.harness import _drop_none as drop

    return drop(obj)


def _done(report: HilReport, tmp: str | None, opts: HilOptions, t0: float) -> HilReport:
    report.wall_s = time.monotonic() - t0
    report.passed = not report.failures
    if tmp is not None and not opts.keep and report.passed:
        shutil.rmtree(tmp, ignore_errors=True)
    elif tmp is not None:
        report.notes.append(f"work directory kept: {tmp}")
    return report


def check_link_flap(report: HilReport) -> None:
    """The expected outcome of ``linkdown=AT:FOR`` (adds failures): the interface went
    down and up; the ADC's sends were refused meanwhile (those samples withheld); the
    daemon lived through it (its socket's ENETDOWN seen as a bus error, the link counted
    down, its state not 'link down' at the end), counted exactly the samples that never
    came as lost, recorded every sample that did, before and after, and stopped cleanly.

    "Never came" includes the frames the kernel accepted from the ADC's send() while
    `ip link set down` ran and then dropped (`samples_dropped_at_link_down`: a run of
    frames just before the first refused send; `hil.harness._check_outputs`)."""
    from hil.harness import find_values, source_status

    def need(cond: bool, why: str) -> None:
        if not cond:
            report.fail(f"[link-down] expected: {why}")

    changes = report.rig.get("link_changes") or []
    need([c.get("state") for c in changes] == ["down", "up"] and all(c.get("rc") == 0 for c in changes),
         f"vcan0 set down then up by ip link (got {changes})")
    need(int(report.adc.get("send_errors", 0)) > 0, "the ADC's sends refused while the interface was down")
    need(report.samples_withheld > 0, "samples that never reached the daemon (refused by the down interface)")
    adc = source_status(report.daemon_status, "adc")
    lost = adc.get("samples_lost")
    edge = report.samples_dropped_at_link_down
    need(lost == report.samples_withheld + edge,
         f"the daemon counts {report.samples_withheld + edge} samples lost (the {report.samples_withheld} refused "
         f"and the {edge} the kernel dropped as the link went down), it says {lost}")
    errors = [v for v in find_values(report.daemon_status, "reopens", "bus_errors") if isinstance(v, int)]
    need(bool(errors) and max(errors) > 0, f"the daemon saw the interface go (reopens/bus_errors {adc.get('reopens')}"
                                           f"/{adc.get('bus_errors')})")
    need(int(adc.get("link_downs") or 0) >= 1,
         f"the daemon counted the interface down (link_downs {adc.get('link_downs')})")
    # at the end the ADC has stopped: 'silent' is right then, 'link down' or 'not open' is not
    need(adc.get("state") in ("open", "silent"),
         f"the daemon's ADC state not 'link down' at the end (it says {adc.get('state')!r})")
    need(report.samples_lost_unexpected == 0 and report.samples_in_raw == report.samples_sent - edge > 0,
         "every sample sent, before and after the interface was down, in the raw files (but those the kernel "
         "dropped as the link went down)")
    need(report.daemon_exit_codes == [0] and report.daemon_starts == 1, "the daemon ran through it and exited 0")


def guest_summary(report: HilReport) -> dict[str, Any]:
    """The guest's part of a report (for printing)."""
    return dict(report.rig.get("guest") or {})


def main(argv: list[str] | None = None) -> int:
    """``python3 -m hil.vm --play DIR`` (in the guest; see `play_in_guest`)."""
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 2 or args[0] != "--play":
        print("usage: python3 -m hil.vm --play WORK_DIR (run by hil.vm.run_hil_in_guest inside the guest)",
              file=sys.stderr)
        return 2
    if not os.environ.get("ROUGHLOG_IN_GUEST"):
        print("hil.vm --play runs inside the guest of hil/guest.py (ROUGHLOG_IN_GUEST is not set)", file=sys.stderr)
        return 2
    return play_in_guest(Path(args[1]))


__all__ = ["LINK_FLAP", "check_link_flap", "play_in_guest", "report_from_json", "run_hil_in_guest",
           "write_play_dir"]

if __name__ == "__main__":
    sys.exit(main())
