"""`roughlog hil --bus vcan --vm`: the HIL run on real SocketCAN inside the guest of `hil.guest`.

    report = run_hil_in_guest(HilOptions(scenario="paper", bus="vcan", speedup=1.0))

The host simulates the scenario (`sim.run.write_scenario`, as ``roughlog sim --out``
writes it) into the run's work directory; the guest (booted with no network device,
the project tree and the work directory shared at their host paths) runs
``roughlog hil WORK/sim --bus vcan --json`` there: the emulated ADC and the real
daemon on the guest's ``vcan0`` over python-can's ``socketcan`` interface (a raw CAN
FD socket), the GPS on a pseudo-terminal of the guest. The guest's report comes back
as a `HilReport` with the same checks as every other rig, plus a note saying where
it ran and at what cost.

The guest runs under software emulation (TCG): the scenario plays at the speedup
given (default 1: real time; lower is slow motion, the daemon's clock scaled to match,
docs/hil.md "Speedup").
"""

from __future__ import annotations

import json
import shutil
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hil.harness import (
    HilOptions,
    HilReport,
    SectionReport,
    find_values,
    load_run_scenario,
    source_status,
)

Log = Callable[[str], None]

#: The fault only SocketCAN shows: vcan0 set down for 1 s in the paper scenario's lead-in.
LINK_FLAP = "linkdown=2:1"


def report_from_json(d: dict) -> HilReport:
    """A `HilReport` from its `to_json` form (``roughlog hil --json``)."""
    d = dict(d)
    sections = [SectionReport(**s) for s in d.pop("sections", [])]
    rep = HilReport(**{k: v for k, v in d.items() if k in HilReport.__dataclass_fields__})
    rep.sections = sections
    return rep


def run_hil_in_guest(opts: HilOptions, faults_spec: str | None = None, log: Log = lambda s: None,
                     timeout_s: float = 900.0, vcpus: int = 2, verbose: bool = False) -> HilReport:
    """One HIL run in the guest (see the module doc). `faults_spec` is the ``--faults``
    text (the matrix is not run in the guest); never raises for what the guest or the
    daemon does: a failure is in the report."""
    from hil.guest import GuestError, GuestTimeout, build_image, run_in_guest
    from sim.run import write_scenario

    t0 = time.monotonic()
    tmp = None
    work = opts.work_dir
    if work is None:
        tmp = tempfile.mkdtemp(prefix="roughlog-hil-vm-")
        work = Path(tmp)
    work = Path(work).resolve()
    work.mkdir(parents=True, exist_ok=True)
    report = HilReport(scenario=str(opts.scenario or "paper"), bus="vcan", speedup=opts.speedup,
                       faults=faults_spec or "none", work_dir=str(work))
    try:
        if opts.scenario is not None and Path(opts.scenario).is_dir():
            sim_dir = Path(opts.scenario).resolve()
        else:
            sc = load_run_scenario(opts.scenario, opts.length_m)
            sim_dir = work / "sim"
            log(f"simulating {sc.run.name} ({sc.run_length_m:g} m, {sc.duration_s:.1f} s) on the host ...")
            write_scenario(sc, sim_dir)
        log("building or checking the guest image ...")
        img = build_image(log=log)
        # the guest's work directory stays in its own /tmp (RAM): the daemon's status and
        # notify sockets are Unix sockets, which a 9p share does not carry
        argv = ["python3", "-m", "edge.cli", "hil", str(sim_dir), "--bus", "vcan", "--speedup", repr(opts.speedup),
                "--tolerance-db", repr(opts.tolerance_db), "--json"]
        if faults_spec:
            argv += ["--faults", faults_spec]
        if not opts.fd:
            argv.append("--classic")
        log(f"running the HIL in the guest (TCG, {vcpus} vCPU): {' '.join(argv[2:])}")
        res = run_in_guest(argv, shares=[work, sim_dir], image=img, timeout_s=timeout_s, vcpus=vcpus,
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
    lines = [ln for ln in res.stdout.splitlines() if ln.startswith("{")]
    if not lines:
        report.fail(f"the HIL in the guest printed no report (exit {res.returncode}): {res.stderr.strip()[-800:]}")
        return _done(report, tmp, opts, t0)
    inner = report_from_json(json.loads(lines[-1]))
    inner.work_dir = str(work)
    # the guest's own temporary-directory notes name paths under its /tmp: drop them
    inner.notes = [n for n in inner.notes if not n.startswith("work directory kept")]
    inner.rig = dict(inner.rig, guest={"accel": res.accel, "vcpus": res.vcpus, "memory_mb": res.memory_mb,
                                      "kernel": img.kernel_version, "guest_wall_s": round(res.wall_s, 1)})
    inner.notes.append(f"ran inside a qemu guest (software emulation, TCG, {res.vcpus} vCPU, Debian kernel "
                       f"{img.kernel_version}, no network device): the emulated ADC and the real daemon on the "
                       f"guest's vcan0 (python-can socketcan, CAN {'FD' if opts.fd else 'classic'}), the GPS on a "
                       f"pty there; guest boot to power-off {res.wall_s:.1f} s")
    if res.returncode not in (0, 1):
        inner.fail(f"roughlog hil in the guest exited {res.returncode}: {res.stderr.strip()[-500:]}")
    if faults_spec and "linkdown=" in faults_spec:
        check_link_flap(inner)
    inner.passed = not inner.failures
    return _done(inner, tmp, opts, t0)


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
    daemon lived through it (its socket's ENETDOWN seen as a bus error, the bus
    reopened), counted exactly the samples that never came as lost, recorded every
    sample that did, before and after, and stopped cleanly."""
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
    need(lost == report.samples_withheld,
         f"the daemon counts {report.samples_withheld} samples lost (those refused), it says {lost}")
    errors = [v for v in find_values(report.daemon_status, "reopens", "bus_errors") if isinstance(v, int)]
    need(bool(errors) and max(errors) > 0, f"the daemon saw the interface go (reopens/bus_errors {adc.get('reopens')}"
                                           f"/{adc.get('bus_errors')})")
    need(report.samples_lost_unexpected == 0 and report.samples_in_raw == report.samples_sent > 0,
         "every sample sent, before and after the interface was down, in the raw files")
    need(report.daemon_exit_codes == [0] and report.daemon_starts == 1, "the daemon ran through it and exited 0")


def guest_summary(report: HilReport) -> dict[str, Any]:
    """The guest's part of a report (for printing)."""
    return dict(report.rig.get("guest") or {})


__all__ = ["LINK_FLAP", "check_link_flap", "report_from_json", "run_hil_in_guest"]
