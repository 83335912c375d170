"""The HIL harness: a simulated run played to the REAL daemon in its own process.

    report = run_hil(HilOptions(scenario="paper", bus="slcan", speedup=2))
    print(report.format_text()); sys.exit(0 if report.passed else 1)

Steps (`run_hil`):

1. simulate the scenario (`sim.run.simulate_scenario`), or take a `SimRun` given;
2. open the bus rig (`hil.rigs`: slcan adapter on a pty, udp_multicast in a namespace
   of our own, vcan0) and a pseudo-terminal for the GPS receiver;
3. write a daemon configuration (TOML) pointing at them, with the scenario's
   channels and vehicle-track parameters, validated by the daemon's own
   `edge.config.config_from_mapping` first;
4. start ``roughlog run --config FILE`` (`hil.rigs.DaemonProcess`), wait until it has
   opened the bus and answers on its status socket;
5. play the run: `hil.emulators.EmulatedAdc` on the bus, `EmulatedGps` on the pty,
   from one start instant, with the faults asked for (SIGKILL + restart of the
   daemon at the given run times);
6. let the daemon drain, read its final status, stop it with SIGTERM (it must exit 0);
7. read what it wrote — summaries (JSON Lines) and raw MCAP (`edge.rawlog.RawReader`)
   — and check: every sample that reached the daemon is in the raw files at its
   counter with its value; the daemon's loss counters equal what the harness withheld;
   the summaries' bands against the truth (`edge.depot.compare`);
   the fault's expected outcome.

The report lists per section the bands, the errors against the truth and the
segments used and discarded (and why), and the frame and sentence counters of
both sides. `passed` is False with `failures` saying why.
"""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from hil.emulators import EmulatedAdc, EmulatedGps
from hil.faults import HilFaults
from hil.ptypair import PtyPair
from hil.rigs import DaemonProcess, NotifyListener, RigUnavailable, best_bus, bus_availability, open_rig

Log = Callable[[str], None]

#: The daemon's raw-file fsync interval in the HIL configuration, s: what a SIGKILL
#: may lose of what had arrived (docs/operations.md: at most that interval).
FSYNC_INTERVAL_S = 0.5


# --------------------------------------------------------------------------- options


@dataclass(frozen=True)
class HilOptions:
    """What to run.

    Attributes
    ----------
    scenario : str or None
        Built-in scenario name or TOML path (None: the built-in default, "paper").
    length_m : float or None
        Override the roughness length (a longer constant-speed stretch), m.
    bus : str
        "auto" (the best this machine has), "slcan", "udp_multicast", "vcan".
    speedup : float
        Wall-clock speedup of the playback (1 = real time).
    faults : HilFaults
    tolerance_db : float
        Largest |derived - true| band level accepted, dB.
    work_dir : Path or None
        Where the configuration, the daemon's data and logs go (None: a temporary
        directory, removed afterwards unless `keep`).
    fd : bool
        CAN FD frames (else classic CAN, 1-3 channels).
    drain_s : float
        After the playback, how long the daemon may take to finish, s (it is
        stopped earlier once its sections stop coming).
    """

    scenario: str | None = None
    length_m: float | None = None
    bus: str = "auto"
    speedup: float = 1.0
    faults: HilFaults = HilFaults()
    tolerance_db: float = 1.0
    work_dir: Path | None = None
    keep: bool = False
    fd: bool = True
    drain_s: float = 15.0
    ready_timeout_s: float = 60.0
    gps_rate_divisor: int = 1


def load_run_scenario(name: str | None, length_m: float | None = None):
    """The scenario (sim.scenario.Scenario), with the roughness length overridden."""
    from sim.scenario import Scenario, load_scenario

    sc = load_scenario(name)
    if length_m is not None:
        m = sc.to_mapping()
        m["roughness"]["length_m"] = float(length_m)
        if m.get("simulation", {}).get("end_m") is not None:
            m["simulation"]["end_m"] = None
        m["simulation"] = {k: v for k, v in m.get("simulation", {}).items() if v is not None}
        sc = Scenario.from_mapping(_drop_none(m), source=f"{sc.source or name} (length_m={length_m:g})")
    return sc


@dataclass
class LoadedRun:
    """A simulated run read back from `roughlog sim --out DIR` (DIR/raw.mcap + DIR/truth.csv),
    with the attributes of `sim.run.SimRun` the harness uses."""

    scenario: Any
    counts: np.ndarray
    scale_mps2_per_count: float
    sample_rate_hz: float
    true_sample_rate_hz: float
    first_counter: int
    gps: Any
    truth_distance_m: np.ndarray
    truth_roughness_m: np.ndarray


@dataclass
class _Lines:
    lines: list


def load_sim_dir(path: str | Path) -> LoadedRun:
    """Read a run written by `roughlog sim --out DIR` (ValueError naming what is wrong).

    Samples must be contiguous (a simulated recording has no gaps); NMEA receive
    times come back on the run's clock (the simulator's monotonic base subtracted).
    """
    from edge.formats import rawlog
    from sim.run import MONOTONIC_BASE_S, read_truth_csv
    from sim.scenario import Scenario

    d = Path(path)
    raw, truth = d / "raw.mcap", d / "truth.csv"
    for need_file in (raw, truth):
        if not need_file.is_file():
            raise ValueError(f"{d}: no {need_file.name} (expected the output of `roughlog sim --out {d}`)")
    blocks: list[rawlog.AccelBlock] = []
    lines: list[tuple[float, str]] = []
    meta = None
    reader = rawlog.RawReader(raw)
    for item in reader:
        if isinstance(item, rawlog.RunMetadata) and meta is None:
            meta = item
        elif isinstance(item, rawlog.AccelBlock):
            blocks.append(item)
        elif isinstance(item, rawlog.NmeaMessage):
            lines.append((item.receive_monotonic_ns * 1e-9 - MONOTONIC_BASE_S, item.text))
    if meta is None or "scenario" not in (meta.extra or {}):
        raise ValueError(f"{raw}: no scenario in its metadata (not written by `roughlog sim`)")
    if not blocks:
        raise ValueError(f"{raw}: no accelerometer samples")
    blocks.sort(key=lambda b: b.first_counter)
    for a, b in zip(blocks, blocks[1:]):
        if b.first_counter != a.first_counter + a.n_samples:
            raise ValueError(f"{raw}: samples not contiguous at counter {a.first_counter + a.n_samples}")
    scenario = Scenario.from_mapping(_drop_none(meta.extra["scenario"]), source=str(raw))
    dist, rough = read_truth_csv(truth)
    nominal = float(meta.sample_rate_hz)
    # epochs: a new one whenever a sentence carries a new UTC time (VTG has none)
    epoch, last_time, out = -1, None, []
    for t, text in sorted(lines, key=lambda x: x[0]):
        f = text.split(",")
        kind = f[0][-3:] if f else ""
        tm = f[1] if kind in ("RMC", "GGA", "GNS") and len(f) > 1 else None
        if tm is not None and tm != last_time:
            epoch += 1
            last_time = tm
        out.append(_NmeaLine(text, t, max(epoch, 0)))
    return LoadedRun(scenario=scenario, counts=np.concatenate([b.counts for b in blocks]),
                     scale_mps2_per_count=float(blocks[0].scale_mps2_per_count[0]), sample_rate_hz=nominal,
                     true_sample_rate_hz=nominal * (1 + scenario.acquisition.clock_error_ppm * 1e-6),
                     first_counter=int(blocks[0].first_counter), gps=_Lines(out),
                     truth_distance_m=dist, truth_roughness_m=rough)


@dataclass(frozen=True)
class _NmeaLine:
    text: str
    receive_time_s: float
    fix_index: int


#: sections this close to a change of track (m) are not checked against the truth: the
#: moving mesh (8 m each side), the second axle and the transition reach that far
DAY_TRACK_MARGIN_M = 12.0


def load_day_pass(name: str | Path, pass_number: int) -> Any:
    """Pass `pass_number` (1 = the first) of a service day (sim.day), as a run to play.

    The daemon derives with one vehicle-track (the day's [vehicle_track], as on a tram
    that has not been calibrated), so its sections are checked against the truth only
    where the track under the whole mesh is that one: `checked_spans_m` (run distance),
    DAY_TRACK_MARGIN_M inside each such stretch. Elsewhere the error is what the
    calibration (docs/calibration.md) is for; those sections are reported, not failed.
    """
    from sim.day import DaySimulator, load_day

    day = load_day(name)
    sim = DaySimulator(day)
    if not 1 <= pass_number <= len(sim.plans):
        raise ValueError(f"{day.run.name} has passes 1..{len(sim.plans)}, not {pass_number}")
    plan = sim.plans[pass_number - 1]
    run = sim.pass_run(plan)
    vt = day.vehicle_track
    spans, kinds = [], []
    for st in sim.layout.stretches:
        if not (math.isclose(st.foundation_stiffness_n_per_m2, vt.foundation_stiffness_n_per_m2, rel_tol=1e-9)
                and math.isclose(st.foundation_damping_ns_per_m2, vt.foundation_damping_ns_per_m2, rel_tol=1e-9)):
            continue
        x = sorted(((st.start_m - plan.start_chainage_m) * plan.direction,
                    (st.end_m - plan.start_chainage_m) * plan.direction))
        lo, hi = max(x[0], 0.0) + DAY_TRACK_MARGIN_M, min(x[1], plan.length_m) - DAY_TRACK_MARGIN_M
        if hi > lo:
            spans.append((lo, hi))
            kinds.append(f"{st.name} {min(st.start_m, st.end_m):g}-{max(st.start_m, st.end_m):g} m")
    run.checked_spans_m = spans
    # the bogie's second axle in the derivation's transfer, where the derivation knows it
    # (DerivationConfig.axle_spacing_m, docs/calibration.md): the coupling is not an error
    from edge.core.derivation import DerivationConfig

    if "axle_spacing_m" in {f.name for f in dataclasses.fields(DerivationConfig)} and day.bogie.axle_spacing_m:
        run.derivation_overrides = {"axle_spacing_m": float(day.bogie.axle_spacing_m)}
    run.day_note = (f"service day {day.run.name!r} pass {plan.index} of {len(sim.plans)} "
                    f"({'out' if plan.direction > 0 else 'back'}, {plan.length_m:.0f} m, cruise "
                    f"{'/'.join(f'{v:.1f}' for v in plan.cruise_mps)} m/s): checked against the truth where the "
                    f"track is the configured one ({', '.join(kinds) or 'nowhere'}, {DAY_TRACK_MARGIN_M:g} m inside); "
                    f"elsewhere reported, not checked (the track differs: docs/calibration.md)")
    return run


def _drop_none(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _drop_none(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, (list, tuple)):
        return [_drop_none(v) for v in obj]
    return obj


# --------------------------------------------------------------------------- TOML out


def to_toml(mapping: dict) -> str:
    """A TOML document for a mapping of tables (str/int/float/bool/list values,
    nested dicts as tables, lists of dicts as arrays of tables)."""
    lines: list[str] = []

    def value(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, np.integer)):
            return str(int(v))
        if isinstance(v, (float, np.floating)):
            v = float(v)
            if not math.isfinite(v):
                raise ValueError(f"TOML has no {v}")
            return repr(v)
        if isinstance(v, (str, Path)):
            return json.dumps(str(v))
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        raise ValueError(f"cannot write {v!r} as TOML")

    def table(prefix: str, m: dict) -> None:
        scalars = {k: v for k, v in m.items() if not isinstance(v, dict) and not _is_aot(v) and v is not None}
        subs = {k: v for k, v in m.items() if isinstance(v, dict)}
        aots = {k: v for k, v in m.items() if _is_aot(v)}
        if prefix and (scalars or not (subs or aots)):
            lines.append(f"[{prefix}]")
        for k, v in scalars.items():
            lines.append(f"{k} = {value(v)}")
        if scalars:
            lines.append("")
        for k, v in subs.items():
            table(f"{prefix}.{k}" if prefix else k, v)
        for k, items in aots.items():
            for it in items:
                lines.append(f"[[{prefix + '.' if prefix else ''}{k}]]")
                for kk, vv in it.items():
                    if vv is not None:
                        lines.append(f"{kk} = {value(vv)}")
                lines.append("")

    table("", mapping)
    return "\n".join(lines) + "\n"


def _is_aot(v: Any) -> bool:
    return isinstance(v, (list, tuple)) and bool(v) and all(isinstance(x, dict) for x in v)


# --------------------------------------------------------------------------- report


@dataclass
class SectionReport:
    section: int
    channel: int
    chainage_start_m: float
    chainage_end_m: float
    bands_m: list[float]
    levels_db: list[float | None]
    truth_db: list[float | None]
    errors_db: list[float | None]
    segments_used: int
    segments_discarded: dict[str, int]
    quality: list[str]
    checked: bool  # compared against the truth (constant-speed, fully used)
    worst_error_db: float | None = None


@dataclass
class HilReport:
    scenario: str
    bus: str
    speedup: float
    faults: str
    passed: bool = False
    failures: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    played_s: float = 0.0
    wall_s: float = 0.0
    samples_sent: int = 0
    samples_withheld: int = 0
    samples_in_raw: int = 0
    samples_lost_unexpected: int = 0
    # linkdown only: frames whose send() the kernel accepted while `ip link set down` ran
    # and then dropped (hil.vm.check_link_flap; docs/hil.md, "The link flap")
    samples_dropped_at_link_down: int = 0
    samples_wrong: int = 0
    samples_after_restart: int = 0
    adc: dict = field(default_factory=dict)
    gps: dict = field(default_factory=dict)
    rig: dict = field(default_factory=dict)
    daemon_status: dict = field(default_factory=dict)
    daemon_exit_codes: list[int] = field(default_factory=list)
    daemon_starts: int = 0
    daemon_log_tail: str = ""
    sections: list[SectionReport] = field(default_factory=list)
    discarded_total: dict[str, int] = field(default_factory=dict)
    nmea_in_raw: int = 0
    work_dir: str = ""
    #: the same samples and sentences offline, with the simulator's receive times
    #: (`hil.offline`, clean runs): worst checked band error there, and the largest
    #: difference of a checked band between the live run and that (docs/timing.md)
    offline_worst_error_db: float | None = None
    live_offline_diff_db: float | None = None
    load_average: float | None = None
    phases_s: dict[str, float] = field(default_factory=dict)  # wall time of each step of the run, s

    def fail(self, why: str) -> None:
        self.failures.append(why)

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        return d

    def format_text(self) -> str:
        out = [f"roughlog hil: scenario {self.scenario}, bus {self.bus}, speedup {self.speedup:g}, "
               f"faults: {self.faults}",
               f"  played {self.played_s:.1f} s of run in {self.wall_s:.1f} s; daemon started {self.daemon_starts}x, "
               f"exit codes {self.daemon_exit_codes}"]
        a = self.adc
        if a:
            out.append(f"  ADC emulator: {a.get('frames_sent', 0)} frames sent ({a.get('config_frames', 0)} config), "
                       f"dropped {a.get('frames_dropped', 0)}, duplicated {a.get('frames_duplicated', 0)}, "
                       f"reordered {a.get('frames_reordered', 0)}, bus-off {a.get('frames_bus_off', 0)}, "
                       f"send errors {a.get('send_errors', 0)}")
        g = self.gps
        if g:
            out.append(f"  GPS emulator: {g.get('sentences_written', 0)} sentences written, void {g.get('sentences_void', 0)}, "
                       f"silenced {g.get('sentences_silenced', 0)}, bad checksums {g.get('bad_checksums', 0)}")
        if self.rig:
            out.append(f"  bus rig: {json.dumps(self.rig, default=str)}")
        ds = self.daemon_status
        if ds:
            out.append(f"  daemon status: {json.dumps(_status_digest(ds), default=str)}")
        out.append(f"  samples: sent {self.samples_sent}, withheld by the harness {self.samples_withheld}, "
                   f"in the daemon's raw files {self.samples_in_raw}, lost unexpectedly "
                   f"{self.samples_lost_unexpected}, wrong values {self.samples_wrong}; NMEA lines in raw "
                   f"{self.nmea_in_raw}"
                   + (f"; dropped by the kernel as the link went down {self.samples_dropped_at_link_down}"
                      if self.samples_dropped_at_link_down else ""))
        if self.discarded_total:
            out.append(f"  segments discarded: {self.discarded_total}")
        for s in self.sections:
            worst = "n/a" if s.worst_error_db is None else f"{s.worst_error_db:+.2f} dB"
            out.append(f"  section {s.section} ch {s.channel} [{s.chainage_start_m:.1f}, {s.chainage_end_m:.1f}] m: "
                       f"segments used {s.segments_used}, discarded {s.segments_discarded or {}}, "
                       f"quality {s.quality or []}, {'checked' if s.checked else 'not checked'}, worst error {worst}")
            if s.checked or any(v is not None for v in s.levels_db):
                out.append("    band m   derived dB   true dB   error dB")
                for lam, lv, tv, e in zip(s.bands_m, s.levels_db, s.truth_db, s.errors_db):
                    out.append(f"    {lam:6.3f}   {_f(lv):>9}   {_f(tv):>7}   {_f(e, '+.2f'):>8}")
        out.append("  " + self.timing_line())
        for n in self.notes:
            out.append(f"  note: {n}")
        if self.passed:
            out.append("PASS")
        else:
            out.append("FAIL")
            for f in self.failures:
                out.append(f"  - {f}")
            if self.daemon_log_tail:
                out.append("  daemon log (tail):")
                out += ["    " + line for line in self.daemon_log_tail.splitlines()[-15:]]
        return "\n".join(out)

    def timing_line(self) -> str:
        """Live beside offline, the mapping's uncertainty, whether the emulators kept pace."""
        checked = [s.worst_error_db for s in self.sections if s.checked and s.worst_error_db is not None]
        live = max(checked, key=abs) if checked else None
        tl = (self.daemon_status.get("pipeline") or {}).get("timeline") or {}
        unc = tl.get("mapping_uncertainty_ms")
        late_adc, late_gps = self.adc.get("late_s_max"), self.gps.get("late_s_max")
        lates = [v for v in (late_adc, late_gps) if isinstance(v, (int, float))]
        pace = "n/a" if not lates else ("yes" if max(lates) <= PACE_LATE_S else "no")
        return (f"timing: worst checked band error live {_f(live, '+.2f')} dB, offline {_f(self.offline_worst_error_db, '+.2f')} dB "
                f"(same samples and sentences, the simulator's receive times), largest live - offline band difference "
                f"{_f(self.live_offline_diff_db)} dB; mapping uncertainty {_f(unc)} ms; emulators kept pace: {pace} "
                f"(ADC {_f(None if late_adc is None else late_adc * 1e3, '.0f')} ms, GPS "
                f"{_f(None if late_gps is None else late_gps * 1e3, '.0f')} ms late at most); load average {_f(self.load_average)}")


#: an emulator later than this (wall s) did not keep pace: the daemon saw a stall of the
#: emulated hardware, not of its own host
PACE_LATE_S = 0.05


def _f(v: Any, spec: str = ".2f") -> str:
    return "-" if v is None else format(v, spec)


def _status_digest(s: dict) -> dict:
    """The counters of a daemon status worth printing (the whole status is in the JSON report)."""
    out: dict[str, Any] = {k: s.get(k) for k in ("state", "sections_done", "records_written", "records_duplicate",
                                                 "sections_overflow", "errors_total") if k in s}
    keep = {"adc": ("state", "rate_hz", "nominal_rate_hz", "rate_ok", "frames_in", "frames_lost", "samples_lost",
                    "bus_errors", "reopens", "silences", "link_downs", "driver_overflow", "queue_dropped"),
            "gps": ("state", "sentences", "malformed", "fixes", "valid_fixes", "queue_dropped")}
    for src in s.get("sources") or []:
        if isinstance(src, dict) and src.get("name") in keep:
            out[src["name"]] = {k: (round(v, 1) if isinstance(v, float) else v)
                                for k, v in src.items() if k in keep[src["name"]]}
    tl = (s.get("pipeline") or {}).get("timeline") or {}
    if tl:
        out["timeline"] = {k: (round(v, 2) if isinstance(v, float) else v) for k, v in tl.items()
                           if k in ("rate_offset_ppm", "below_min_rate", "clock_residual_ms", "samples_unpositioned",
                                    "mapping_uncertainty_ms", "clock_steps")}
    if s.get("last_errors"):
        out["last_errors"] = s["last_errors"][-3:]
    return out


# --------------------------------------------------------------------------- the run


def daemon_config(run: Any, rig, gps_port: str, work: Path, faults: HilFaults) -> dict:
    """The daemon's configuration mapping for this HIL run (see docs/config.md)."""
    sc = run.scenario
    acq = sc.acquisition
    can_table = dict(rig.daemon_can_table())
    rate = faults.daemon_rate_hz if faults.daemon_rate_hz is not None else float(run.sample_rate_hz)
    cfg: dict[str, Any] = {
        "vehicle": {"id": sc.run.vehicle_id},
        "sources": {
            "adc": {"kind": "can", "sample_rate_hz": rate, "adc_id": 0, "can": can_table},
            "gps": {"port": gps_port, "baud": int(sc.gps.baud)},
        },
        "channels": [{"id": i, "axle_box": ch.axle_box, "side": ch.rail, "sensor_id": sc.run.sensor_id}
                     for i, ch in enumerate(acq.channels)],
        "vehicle_track": dataclasses.asdict(sc.vehicle_track),
        "storage": {"data_dir": str(work / "data"), "fsync_interval_s": FSYNC_INTERVAL_S},
        "status": {"socket": str(work / "status.sock")},
    }
    derivation = getattr(run, "derivation_overrides", None)  # a service-day pass: its bogie (load_day_pass)
    if derivation:
        cfg["derivation"] = dict(derivation)
    return cfg


def _validate_config(cfg: dict) -> list[str]:
    """The daemon's own verdict on the configuration (empty = valid)."""
    from edge.service.config import ConfigError, config_from_mapping

    try:
        config_from_mapping(cfg, source="hil")
        return []
    except ConfigError as exc:
        return list(exc.problems)


def _query(sock: Path) -> dict | None:
    from edge.service.status import query_status

    try:
        return query_status(sock, timeout_s=2.0)
    except (OSError, ValueError):
        return None


def _wait_ready(daemon: DaemonProcess, rig, sock: Path, timeout_s: float,
                notify: "NotifyListener | None" = None) -> tuple[bool, str]:
    """Ready = READY=1 on the notify socket (as systemd sees it) and the bus opened by
    the daemon where the rig can tell; the status socket, when it answers, must
    also say both sources are open."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if not daemon.alive():
            return False, f"the daemon exited with code {daemon.proc.returncode if daemon.proc else '?'} before it was ready"
        if (notify is None or notify.ready.is_set()) and rig.wait_host_ready(0.05):
            st = _query(sock)
            if st is None and notify is not None:
                return True, ""
            if st is not None and _sources_open(st):
                return True, ""
        time.sleep(0.1)
    return False, f"the daemon was not ready within {timeout_s:g} s" + (
        f" (last STATUS= {notify.last_status!r})" if notify is not None and notify.last_status else "")


def _sources_open(status: dict) -> bool:
    """True when the daemon's status says its ADC and GPS sources are open
    (docs/operations.md: ``sources`` is a list of {"name", "state", ...})."""
    srcs = status.get("sources")
    if isinstance(srcs, list):
        states = {str(x.get("name")): str(x.get("state")) for x in srcs if isinstance(x, dict)}
        return bool(states) and all(v == "open" for v in states.values())
    return False


def source_status(status: dict, name: str) -> dict:
    """The entry of source `name` ("adc", "gps") in a daemon status, {} if absent."""
    for x in status.get("sources") or []:
        if isinstance(x, dict) and x.get("name") == name:
            return x
    return {}


def run_hil(opts: HilOptions, run: Any = None, log: Log = lambda s: None, cleanup: bool = True) -> HilReport:
    """Run one HIL scenario (see the module doc); never raises for what the daemon does.

    A temporary work directory is removed when the run passed (unless `opts.keep` or
    not `cleanup`, then `report.work_dir` names it)."""
    from sim.run import simulate_scenario

    t_wall0 = time.monotonic()
    bus = best_bus() if opts.bus == "auto" else opts.bus
    ok, why = bus_availability().get(bus, (True, ""))
    if not ok:  # said before the simulation, which takes seconds to minutes
        report = HilReport(scenario=Path(opts.scenario).name if opts.scenario else "default", bus=bus,
                           speedup=opts.speedup,
                           faults=opts.faults.describe())
        hint = " (`roughlog hil --bus vcan --vm` runs it in a qemu guest)" if bus == "vcan" else ""
        report.fail(f"bus {bus} is not available here: {why}{hint}")
        report.wall_s = time.monotonic() - t_wall0
        report.passed = False
        return report
    if run is None and opts.scenario is not None and Path(opts.scenario).is_dir():
        log(f"loading the simulated run in {opts.scenario} ...")
        run = load_sim_dir(opts.scenario)
    if run is None:
        sc = load_run_scenario(opts.scenario, opts.length_m)
        log(f"simulating {sc.run.name} ({sc.run_length_m:g} m, {sc.duration_s:.1f} s) ...")
        run = simulate_scenario(sc)
    report = HilReport(scenario=run.scenario.run.name, bus=bus, speedup=opts.speedup,
                       faults=opts.faults.describe())
    if getattr(run, "day_note", None):
        report.notes.append(run.day_note)
    tmp = None
    work = opts.work_dir
    if work is None:
        tmp = tempfile.mkdtemp(prefix="roughlog-hil-")
        work = Path(tmp)
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    report.work_dir = str(work)
    try:
        if opts.faults.link_down is not None and bus != "vcan":
            report.fail(f"the linkdown fault sets a SocketCAN interface down: it needs --bus vcan, not {bus}")
            return report
        try:
            rig = open_rig(bus, fd=opts.fd)
        except RigUnavailable as exc:
            report.fail(f"bus {bus} is not available here: {exc}")
            return report
        with rig, PtyPair() as gps_pty:
            _run_with(opts, run, rig, gps_pty, work, report, log)
            report.rig = rig.counters()
    finally:
        report.wall_s = time.monotonic() - t_wall0
        report.passed = not report.failures
        if tmp is not None and not opts.keep and report.passed and cleanup:
            shutil.rmtree(tmp, ignore_errors=True)
        elif tmp is not None and (opts.keep or not report.passed):
            report.notes.append(f"work directory kept: {tmp}")
    return report


def _run_with(opts: HilOptions, run: Any, rig, gps_pty: PtyPair, work: Path, report: HilReport, log: Log,
              check: bool = True, daemon: DaemonProcess | None = None, notify: NotifyListener | None = None,
              ) -> tuple[EmulatedAdc, EmulatedGps, list[tuple[float, float]]] | None:
    """Configure, start and play to the daemon (`_play`); then, with `check`, the checks of
    what it wrote (`_check_outputs`). Returns the emulators and the spans the daemon was
    down (None when the run stopped before playing). `hil.vm` gives a `daemon` already
    started on its configuration (validated on the host; ``work/status.sock``) with its
    `notify` listener, and checks on the host what the guest played."""
    faults = opts.faults
    expect_refusal = False
    if daemon is None:
        cfg = daemon_config(run, rig, gps_pty.slave_path, work, faults)
        cfg_path = work / "roughlog.toml"
        cfg_path.write_text(to_toml(cfg))
        problems = _validate_config(cfg)
        expect_refusal = faults.daemon_rate_hz is not None and faults.daemon_rate_hz < _min_rate(cfg)
        if problems and not expect_refusal:
            report.fail("the daemon's configuration written by the harness is invalid: " + "; ".join(problems))
            return None
    else:
        cfg_path = daemon.config_path
    sock = work / "status.sock"
    notify = notify if notify is not None else NotifyListener(work / "notify.sock")
    try:
        played = _play(opts, run, rig, gps_pty, work, report, log, cfg_path, sock, notify, expect_refusal, daemon)
    finally:
        notify.close()
    if played is not None and check:
        _check_outputs(run, played[0], played[1], work / "data", report, rig, played[2], opts)
    return played


def _play(opts: HilOptions, run: Any, rig, gps_pty: PtyPair, work: Path, report: HilReport, log: Log,
          cfg_path: Path, sock: Path, notify: NotifyListener, expect_refusal: bool,
          daemon: DaemonProcess | None = None) -> tuple[EmulatedAdc, EmulatedGps, list[tuple[float, float]]] | None:
    faults = opts.faults
    if daemon is None:
        daemon = DaemonProcess(cfg_path, work / "daemon.log", wrap=rig.wrap, speedup=opts.speedup,
                               notify_socket=notify.path)
        daemon.start()
    report.daemon_starts = 1
    if expect_refusal:
        _check_refusal(daemon, report)
        return None
    t_phase = time.monotonic()
    ok, why = _wait_ready(daemon, rig, sock, opts.ready_timeout_s, notify)
    report.phases_s["daemon_ready_s"] = round(time.monotonic() - t_phase, 2)
    if not ok:
        report.fail(why)
        daemon.terminate(10)
        report.daemon_exit_codes = daemon.exit_codes
        report.daemon_log_tail = daemon.log_tail()
        return None
    log(f"daemon ready on {rig.name}; playing at speedup {opts.speedup:g}")
    adc = EmulatedAdc.from_run(rig.adc_bus, run, clock=faults.clock, faults=faults.adc,
                               speedup=opts.speedup, fd=opts.fd)
    gps = EmulatedGps.from_run(gps_pty, run, faults=faults.gps, speedup=opts.speedup,
                               rate_divisor=opts.gps_rate_divisor)
    t0 = time.monotonic() + 0.2
    gps.start(t0)
    adc.start(t0)
    if faults.link_down is not None:
        rig.flap_link(*faults.link_down, adc.wall_of)
    kills = list(faults.kill_at_s)
    down_intervals: list[tuple[float, float]] = []  # run-time spans with no daemon listening
    try:
        while not (adc.finished.is_set() and gps.finished.is_set()):
            if kills and adc.run_time_now() >= kills[0]:
                t_kill = adc.run_time_now()
                kills.pop(0)
                log(f"SIGKILL to the daemon at run time {t_kill:.2f} s")
                daemon.kill()
                rig.host_closed()
                notify.expect_restart()
                daemon.start()
                report.daemon_starts += 1
                ok, why = _wait_ready(daemon, rig, sock, opts.ready_timeout_s, notify)
                down_intervals.append((t_kill, adc.run_time_now()))
                if not ok:
                    report.fail(f"after SIGKILL at {t_kill:.2f} s: {why}")
                    break
            if not daemon.alive():
                report.fail(f"the daemon died during the run (exit code "
                            f"{daemon.proc.returncode if daemon.proc is not None else '-'})")
                break
            time.sleep(0.05)
    finally:
        adc.stop()
        gps.stop()
        adc.join(5)
        gps.join(5)
    report.played_s = min(adc.duration_s, adc.run_time_now())
    report.phases_s["play_s"] = round(time.monotonic() - t_phase - report.phases_s["daemon_ready_s"], 2)
    t_phase = time.monotonic()
    for name, emu in (("ADC", adc), ("GPS", gps)):
        if emu.error is not None:
            report.fail(f"the {name} emulator failed: {type(emu.error).__name__}: {emu.error}")
    status = _drain(daemon, sock, opts.drain_s)
    report.daemon_status = status or {}
    if daemon.alive():
        rc = daemon.terminate(30)
        if rc != 0:
            report.fail(f"the daemon exited with code {rc} on SIGTERM (expected 0)")
    elif not report.failures:
        report.fail(f"the daemon was not running at the end (exit code {daemon.exit_codes[-1:] or '?'})")
    report.daemon_exit_codes = daemon.exit_codes
    report.daemon_log_tail = daemon.log_tail()
    report.phases_s["drain_and_stop_s"] = round(time.monotonic() - t_phase, 2)
    resid = [v for v in find_values(report.daemon_status, "clock_residual_ms") if isinstance(v, (int, float))]
    if resid and resid[-1] > 50.0:
        report.notes.append(f"the daemon's reception lagged behind the ADC (clock residual {resid[-1]:.0f} ms): "
                            f"the bus or the CPU did not keep up at speedup {opts.speedup:g}; try a lower --speedup")
    report.adc = adc.counters.as_dict()
    if adc.counters.late_s_max > 0.1:
        report.notes.append(f"the emulated ADC was up to {adc.counters.late_s_max:.2f} s late (the machine was "
                            f"overloaded): the daemon saw that as a burst after a stall")
    report.gps = gps.counters.as_dict()
    report.samples_sent = adc.counters.samples_sent
    report.samples_withheld = sum(n for _, n in adc.counters.samples_withheld)
    return adc, gps, down_intervals


def _min_rate(cfg: dict) -> float:
    from edge.service.config import config_from_mapping

    c = dict(cfg)
    c["sources"] = json.loads(json.dumps(cfg["sources"]))
    c["sources"]["adc"]["sample_rate_hz"] = 65535.0
    try:
        return config_from_mapping(c).min_sample_rate_hz
    except Exception:  # noqa: BLE001 - fall back to the method's default rule
        return 2 * 20.0 / 0.03


def _check_refusal(daemon: DaemonProcess, report: HilReport) -> None:
    """A daemon configured below the minimum rate must refuse to start, saying why."""
    try:
        assert daemon.proc is not None  # started by _run_with
        rc = daemon.proc.wait(30)
    except Exception:  # noqa: BLE001 - still running: that is the failure
        rc = None
    if rc is None:
        report.fail("the daemon started although its sample rate is below the method's minimum")
        daemon.terminate(10)
    else:
        daemon.exit_codes.append(rc)
        daemon.proc = None
    text = daemon.log_tail(80)
    report.daemon_exit_codes = daemon.exit_codes
    report.daemon_log_tail = text
    if rc == 0:
        report.fail("the daemon exited 0 for a configuration below the minimum rate (expected a refusal)")
    if "sample_rate_hz" not in text:
        report.fail("the daemon's refusal does not name sources.adc.sample_rate_hz")
    else:
        report.notes.append("the daemon refused the configuration: " +
                            next((ln.strip() for ln in text.splitlines() if "sample_rate_hz" in ln), ""))


def _drain(daemon: DaemonProcess, sock: Path, drain_s: float) -> dict | None:
    """Wait until the daemon's counters stop moving (or `drain_s`); its last status."""
    t_end = time.monotonic() + drain_s
    last = None
    stable_since = time.monotonic()
    status = None
    while time.monotonic() < t_end and daemon.alive():
        s = _query(sock)
        if s is not None:
            status = s
            key = json.dumps(_progress_key(s), sort_keys=True, default=str)
            if key != last:
                last = key
                stable_since = time.monotonic()
            elif time.monotonic() - stable_since > 2.0:
                break
        time.sleep(0.25)
    return status


def _progress_key(s: dict) -> Any:
    """The parts of a status that move while the daemon still works on data."""
    keys = ("sections_done", "sections", "samples", "samples_ok", "pending_blocks", "frames_in")
    found = {}

    def walk(prefix: str, d: Any) -> None:
        if isinstance(d, dict):
            for k, v in d.items():
                if k in keys and isinstance(v, (int, float)):
                    found[prefix + k] = v
                walk(prefix + k + ".", v)

    walk("", s)
    return found


# --------------------------------------------------------------------------- checks


def read_summaries(data_dir: Path) -> tuple[list[dict], list[str]]:
    """Every summary record the daemon wrote (all files), and the lines that did not parse."""
    records, bad = [], []
    for p in sorted((data_dir / "summaries").glob("*.jsonl")) if (data_dir / "summaries").exists() else []:
        for i, line in enumerate(p.read_text(errors="replace").splitlines(), 1):
            if not line.strip():
                continue
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                bad.append(f"{p.name}:{i}")
    return records, bad


def read_raw(data_dir: Path, n_channels: int) -> tuple[dict[int, np.ndarray], int, list[str], int]:
    """Samples in the daemon's raw MCAP files: counter -> counts row; NMEA lines; problems; duplicates."""
    from edge.formats import rawlog

    samples: dict[int, np.ndarray] = {}
    nmea = 0
    problems: list[str] = []
    dup = 0
    raw_dir = data_dir / "raw"
    files = sorted(raw_dir.glob("*.mcap")) if raw_dir.exists() else []
    for p in files:
        reader = rawlog.RawReader(p)
        try:
            for item in reader:
                if isinstance(item, rawlog.AccelBlock):
                    for i in range(item.n_samples):
                        c = item.first_counter + i
                        if c in samples:
                            dup += 1
                        samples[c] = item.counts[i]
                elif isinstance(item, rawlog.NmeaMessage):
                    nmea += 1
        except rawlog.RawFormatError as exc:
            problems.append(f"{p.name}: {exc}")
        if reader.torn:
            problems.append(f"{p.name}: torn ({reader.error})")
    return samples, nmea, problems, dup


def take_link_down_drops(absent: np.ndarray, refused_from: Sequence[int], max_slots: int) -> int:
    """Of the sample slots `absent` from the raw files (not withheld), those the kernel
    dropped as a SocketCAN interface went down; clears them in `absent`, returns how many.

    `ip link set down` takes the interface's queue away before sends are refused: the
    frames accepted in that moment never arrive (measured in the guest by
    bench/vcan_link_flap.py, docs/hil.md "The link-flap fault": after most flaps a run
    of frames, every run just before the first refused send). They are lost on the
    wire, not by the daemon, which must count them (hil.vm.check_link_flap). Taken only
    as a run of slots ending right before a refused run's first slot (`refused_from`),
    at most `max_slots` long (1 s).
    """
    taken = 0
    for start in refused_from:
        j = start - 1
        while j >= 0 and absent[j] and start - j <= max_slots:
            absent[j] = False
            taken += 1
            j -= 1
    return taken


def _check_outputs(run: Any, adc: EmulatedAdc, gps: EmulatedGps, data_dir: Path, report: HilReport, rig,
                   down: list[tuple[float, float]], opts: HilOptions) -> None:
    # 1. raw files: every delivered sample at its counter with its value
    samples, nmea, problems, dup = read_raw(data_dir, adc.counts.shape[1])
    report.nmea_in_raw = nmea
    report.samples_in_raw = len(samples)
    killed = bool(opts.faults.kill_at_s)
    for p in problems:
        # a file torn by our own SIGKILL is recovered by the daemon at its next start;
        # after a clean stop none may be torn
        report.fail(f"raw file problem: {p}")
    if dup:
        report.fail(f"{dup} samples appear twice in the raw files")
    first = adc.first_counter
    sent_counts = adc.counts
    k = adc.encoder.k
    n_frames_slots = (sent_counts.shape[0] // k) * k
    withheld = np.zeros(n_frames_slots, bool)
    for c0, n in adc.counters.samples_withheld:
        withheld[c0 - first:c0 - first + n] = True
    # slots sent while the daemon was down (SIGKILL → restart) never reached it
    in_down = np.zeros(n_frames_slots, bool)
    rate = adc.true_rate_hz
    # what the killed daemon had received but not yet flushed is lost by design (a
    # power cut loses at most storage.fsync_interval_s): the window starts that early
    in_flight_s = FSYNC_INTERVAL_S + 0.25
    for a, b in down:
        lo = max(0, int((a - in_flight_s) * rate) - 2 * k)
        hi = min(n_frames_slots, int(math.ceil(b * rate)) + 2 * k)
        in_down[lo:hi] = True
    overrun = int(report.rig.get("adapter", {}).get("frames_overrun", 0)) if report.rig else 0
    wrong = 0
    absent = np.zeros(n_frames_slots, bool)  # not in the raw files, not withheld, not while down
    for idx in range(n_frames_slots):
        c = first + idx
        row = samples.get(c)
        if row is None:
            if not withheld[idx] and not in_down[idx]:
                absent[idx] = True
        elif not np.array_equal(row, sent_counts[idx]):
            wrong += 1
    if opts.faults.link_down is not None:
        report.samples_dropped_at_link_down = take_link_down_drops(
            absent, [c0 - first for c0, _ in adc.counters.samples_withheld], max_slots=int(rate))
    missing = int(absent.sum())
    if down:
        after = first + int(math.ceil(down[-1][1] * rate))
        report.samples_after_restart = sum(1 for c in samples if c >= after)
    report.samples_lost_unexpected = missing
    report.samples_wrong = wrong
    if wrong:
        report.fail(f"{wrong} samples in the raw files differ from what the ADC sent")
    if missing:
        report.fail(f"{missing} samples that the harness did not withhold are missing from the raw files"
                    + (f" (adapter overrun: {overrun} frames)" if overrun else ""))
    extra = [c for c in samples if not (first <= c < first + n_frames_slots) or withheld[c - first]]
    if extra:
        report.fail(f"{len(extra)} samples in the raw files the ADC never sent (first counter {min(extra)})")
    # 2. summaries: parse, no duplicates, compare with the truth
    records, bad = read_summaries(data_dir)
    if bad:
        report.fail(f"summary lines that do not parse: {bad[:5]}")
    keys = [(r.get("run_id"), r.get("channel"), r.get("section")) for r in records]
    if len(set(keys)) != len(keys):
        report.fail(f"{len(keys) - len(set(keys))} sections written more than once")
    report.sections, report.discarded_total = _compare(records, run, opts.tolerance_db)
    if opts.faults.none:
        _offline_beside(run, report)
    if killed:
        # after a restart the daemon's run chainage starts again from where it was
        # restarted: the truth is not at that chainage, so only completeness is checked
        for s in report.sections:
            s.checked = False
    if opts.faults.none and not any(s.checked for s in report.sections):
        report.fail("no section of the clean run could be compared with the truth (none used every "
                    "segment the truth has in its span)")
    for s in report.sections:
        if s.checked and s.worst_error_db is not None and abs(s.worst_error_db) > opts.tolerance_db:
            report.fail(f"section {s.section} ch {s.channel}: a band is {s.worst_error_db:+.2f} dB off the truth "
                        f"(tolerance ±{opts.tolerance_db:g} dB)")


def _offline_beside(run: Any, report: HilReport) -> None:
    """The same samples and sentences through the pipeline offline (`hil.offline`), with
    the simulator's receive times: its worst checked band error, and the largest
    difference of a band checked in both from the live run's (docs/timing.md)."""
    import os

    from hil.offline import offline_records

    try:
        report.load_average = round(os.getloadavg()[0], 2)
        off, _ = _compare(offline_records(run), run, 1.0)
    except (ValueError, OSError) as exc:
        report.notes.append(f"no offline comparison: {type(exc).__name__}: {exc}")
        return
    by_key = {(s.section, s.channel): s for s in off if s.checked}
    worst = [s.worst_error_db for s in by_key.values() if s.worst_error_db is not None]
    report.offline_worst_error_db = max(worst, key=abs) if worst else None
    diffs = [abs(a - b) for s in report.sections if s.checked and (s.section, s.channel) in by_key
             for a, b in zip(s.levels_db, by_key[(s.section, s.channel)].levels_db) if a is not None and b is not None]
    report.live_offline_diff_db = round(max(diffs), 3) if diffs else None


def _compare(records: list[dict], run: Any, tolerance_db: float, segment_length_m: float = 4.0,
             overlap: float = 0.5) -> tuple[list[SectionReport], dict[str, int]]:
    """Per section: the daemon's bands against the truth, by engineer R's comparison
    (`edge.depot.compare.compare_records`: the truth profile through the same
    segments and Welch average). A section is checked when it is comparable there
    (the derivation used as many segments as the truth has in its span), on the bands
    its record does not flag `uncertain-bands` (listed with their error, not judged)."""
    from edge.depot.compare import compare_records

    out: list[SectionReport] = []
    total: dict[str, int] = {}
    usable = [r for r in records if all(k in r for k in ("section", "chainage_start_m", "chainage_end_m",
                                                         "bands_m", "levels_db", "segments_used"))]
    comps = compare_records(usable, run.truth_distance_m, run.truth_roughness_m, segment_length_m, overlap)
    spans = getattr(run, "checked_spans_m", None)  # a service-day pass: only where its track is the configured one
    if spans is None and getattr(run, "lead_in_m", None) is not None:
        # a single run: where the roughness is (after the lead-in, which has none). A
        # section across its start holds a few metres of it, and its level follows the
        # few centimetres of positioning error at that edge: no measure of the bands
        lead = float(run.lead_in_m)
        spans = [(lead - 1e-6, lead + float(run.scenario.run_length_m) + 1e-6)]
    for rec, c in zip(usable, comps):
        disc = {k: int(v) for k, v in (rec.get("segments_discarded") or {}).items() if v}
        for k, v in disc.items():
            total[k] = total.get(k, 0) + v
        errs = c.error_db
        # a band the record itself flags as uncertain beyond the tolerance (edge.core.quality,
        # `uncertain-bands:`) makes no claim to be within it: listed, not judged
        unsure = [float(x) for q in (rec.get("quality") or []) if isinstance(q, str)
                  and q.startswith("uncertain-bands:") for x in q.split(":", 1)[1].split(",") if x]
        fin = [e for e, b in zip(errs, c.bands_m)
               if e is not None and not any(math.isclose(float(b), u, rel_tol=1e-3) for u in unsure)]
        worst = max(fin, key=abs) if fin else None
        out.append(SectionReport(
            section=c.section, channel=c.channel, chainage_start_m=c.chainage_start_m,
            chainage_end_m=c.chainage_end_m, bands_m=list(c.bands_m), levels_db=list(c.derived_db),
            truth_db=list(c.actual_db), errors_db=list(errs), segments_used=c.segments_used,
            segments_discarded=disc, quality=list(rec.get("quality") or []),
            checked=bool(c.comparable and fin) and (spans is None or any(
                lo <= c.chainage_start_m and c.chainage_end_m <= hi for lo, hi in spans)),
            worst_error_db=worst))
    return out, total


__all__ = ["HilOptions", "HilReport", "SectionReport", "run_hil", "daemon_config", "to_toml", "load_sim_dir",
           "read_summaries", "read_raw", "load_run_scenario", "load_day_pass"]


# --------------------------------------------------------------------------- the fault matrix


def find_values(status: Any, *names: str) -> list[Any]:
    """Every value in the (nested) status whose key is one of `names`."""
    found: list[Any] = []

    def walk(d: Any) -> None:
        if isinstance(d, dict):
            for k, v in d.items():
                if k in names and not isinstance(v, (dict, list)):
                    found.append(v)
                walk(v)
        elif isinstance(d, list):
            for v in d:
                walk(v)

    walk(status)
    return found


def _counter(status: dict, *names: str) -> int | None:
    vals = [v for v in find_values(status, *names) if isinstance(v, (int, float)) and not isinstance(v, bool)]
    return int(max(vals)) if vals else None


def check_expectation(case: str, report: HilReport, alone: bool = True) -> None:
    """Assert the expected outcome of fault `case` on `report` (adds failures).

    `alone`: the fault was the only one of the run (then the sections must also be
    comparable with the truth where the fault leaves them whole); in a combined run
    each fault's own counters are checked and the bands wherever comparable."""
    st = report.daemon_status
    a = report.adc
    g = report.gps
    disc = report.discarded_total
    checked = [s for s in report.sections if s.checked]
    any_valid = [s for s in report.sections if any(v is not None for v in s.levels_db)]
    withheld_frames = int(a.get("frames_dropped", 0)) + int(a.get("frames_bus_off", 0))

    def need(cond: object, why: str) -> None:  # cond: anything with a truth value
        if not cond:
            report.fail(f"[{case}] expected: {why}")

    def daemon_counter_equals(names: tuple[str, ...], want: int, what: str) -> None:
        got = _counter(st, *names)
        need(got is not None, f"the daemon's status reports {what} ({'/'.join(names)})")
        if got is not None:
            need(got == want, f"the daemon counts {want} {what}, it says {got}")

    if case == "clean":
        need(report.samples_withheld == 0 and report.samples_lost_unexpected == 0, "no sample lost")
        need(bool(checked), "at least one section compared with the truth")
    elif case == "frames-lost":
        need(a.get("frames_dropped", 0) > 0, "the harness dropped frames")
        daemon_counter_equals(("frames_lost",), withheld_frames, "frames lost (all the harness withheld)")
    elif case == "frames-duplicated":
        need(a.get("frames_duplicated", 0) > 0, "the harness duplicated frames")
        # the daemon's status has no duplicate counter: the effect is checked instead
        # (no sample twice in the raw files — see _check_outputs — and frames_lost
        # exactly what the harness withheld, so no duplicate was taken for a gap)
        daemon_counter_equals(("frames_lost",), withheld_frames, "frames lost (only those withheld)")
        need(report.samples_lost_unexpected == 0, "nothing else lost")
        need(checked or not alone, "sections compared with the truth")
    elif case == "frames-reordered":
        need(a.get("frames_reordered", 0) > 0, "the harness reordered frames")
        daemon_counter_equals(("frames_lost",), withheld_frames, "frames lost (every swap repaired)")
        need(report.samples_lost_unexpected == 0, "nothing else lost")
        need(checked or not alone, "sections compared with the truth")
    elif case == "bus-off":
        need(a.get("frames_bus_off", 0) > 0, "the ADC was bus-off for a while")
        daemon_counter_equals(("frames_lost",), withheld_frames, "frames lost (those of the bus-off)")
        need(disc.get("missing-samples", 0) > 0, "segments over the gap discarded 'missing-samples'")
    elif case == "clock-200ppm":
        ppm = [v for v in find_values(st, "rate_offset_ppm") if isinstance(v, (int, float))]
        need(bool(ppm), "the daemon's status reports the ADC's rate offset (rate_offset_ppm)")
        if ppm:
            # ±80 ppm: what a fit over a ~9 s run resolves with ms scheduling jitter (clean
            # runs printed 6 to 53 ppm); still far from 0, so a daemon assuming the nominal rate fails
            need(abs(ppm[-1] - 200.0) < 80.0, f"the daemon measures the ADC 200 ppm fast (±80), it says {ppm[-1]:.1f} ppm")
        need(checked or not alone, "sections compared with the truth")
    elif case == "adc-below-min-rate":
        errors = " ".join(str(e) for e in (st.get("last_errors") or []))
        refused = "below the minimum" in errors or "below-min-rate" in errors
        flagged = ("below-min-rate" in disc) or any("below-min-rate" in (s.quality or []) for s in report.sections) \
            or any(v is True for v in find_values(st, "below_min_rate"))
        need(flagged or refused, "the low rate refused or flagged 'below-min-rate' (status, errors or sections)")
        if refused:
            report.notes.append("the daemon refused to derive: " + next(
                (str(e) for e in st.get("last_errors") or [] if "below" in str(e)), ""))
        need(not any_valid, "no section with valid band levels from a rate below the minimum")
    elif case == "daemon-configured-below-min-rate":
        pass  # asserted by the refusal check in _run_with
    elif case == "gps-outage":
        need(g.get("sentences_void", 0) + g.get("sentences_silenced", 0) > 0, "the tunnel happened")
        need(disc.get("gps-gap", 0) > 0, "segments in the tunnel discarded 'gps-gap'")
    elif case == "bad-nmea-checksums":
        need(g.get("bad_checksums", 0) > 0, "the harness sent bad checksums")
        got = source_status(st, "gps").get("malformed")
        need(got is not None, "the daemon's status counts malformed NMEA sentences")
        if got is not None:
            need(int(got) == int(g.get("bad_checksums", 0)),
                 f"the daemon counts {g.get('bad_checksums')} malformed sentences (the bad checksums), it says {got}")
        need(checked or not alone, "sections compared with the truth")
    elif case == "daemon-killed-restarted":
        need(report.daemon_starts >= 2, "the daemon was restarted")
        need(report.samples_after_restart > 0, "the restarted daemon recorded the samples that came after it")
        need(report.daemon_exit_codes[-1:] == [0], "the restarted daemon stopped cleanly")
    else:
        raise ValueError(f"no expectation for fault case {case!r}")


@dataclass
class MatrixRow:
    case: str
    injected: str
    expected: str
    reported: dict
    passed: bool
    failures: list[str]


def run_matrix(opts: HilOptions, short: bool = False, log: Log = lambda s: None,
               only: Iterable[str] | None = None, run: Any = None) -> tuple[list[MatrixRow], list[HilReport]]:
    """Every fault of `hil.faults.fault_matrix` on one simulated run; rows and reports.

    `run`: that scenario already simulated (`sim.run.simulate_scenario` of `opts`'
    scenario), else it is simulated here."""
    from hil.faults import fault_matrix
    from sim.run import simulate_scenario

    sc = load_run_scenario(opts.scenario, opts.length_m)
    if run is None:
        log(f"simulating {sc.run.name} ({sc.run_length_m:g} m, {sc.duration_s:.1f} s) once for the matrix ...")
        run = simulate_scenario(sc)
    rows, reports = [], []
    wanted = set(only) if only else None
    longer: dict[float, Any] = {}
    for case in fault_matrix(sc.duration_s, short=short):
        if wanted is not None and case.name not in wanted:
            continue
        case_run = run
        if case.min_duration_s is not None and sc.duration_s < case.min_duration_s:
            if case.min_duration_s not in longer:
                extra_m = (case.min_duration_s - sc.duration_s) * _cruise_speed_mps(sc)
                sc2 = load_run_scenario(opts.scenario, sc.roughness.length_m + extra_m)
                log(f"simulating {sc2.run.name} ({sc2.run_length_m:g} m, {sc2.duration_s:.1f} s) for {case.name} ...")
                longer[case.min_duration_s] = simulate_scenario(sc2)
            case_run = longer[case.min_duration_s]
        log(f"fault case {case.name}: {case.faults.describe()}")
        speedup = opts.speedup if case.max_speedup is None else min(opts.speedup, case.max_speedup)
        o = dataclasses.replace(opts, faults=case.faults, speedup=speedup,
                                work_dir=None if opts.work_dir is None else Path(opts.work_dir) / case.name)
        rep = run_hil(o, run=case_run, log=log, cleanup=False)
        if not any(f.startswith("bus ") for f in rep.failures):
            for name in case.expectations:
                check_expectation(name, rep, alone=len(case.expectations) == 1)
        rep.passed = not rep.failures
        if o.work_dir is None and not opts.keep and rep.work_dir:
            if rep.passed:
                shutil.rmtree(rep.work_dir, ignore_errors=True)
            elif not any(n.startswith("work directory kept") for n in rep.notes):
                rep.notes.append(f"work directory kept: {rep.work_dir}")
        reports.append(rep)
        rows.append(MatrixRow(case.name, case.faults.describe(), case.expect, _reported(rep), rep.passed,
                              list(rep.failures)))
    return rows, reports


def _cruise_speed_mps(sc: Any) -> float:
    """The scenario's speed at its end (constant-speed scenarios: that speed), m/s."""
    v = float(np.asarray(sc.speed.build().state(np.asarray(sc.duration_s)))[1]) if hasattr(sc.speed, "build") else 10.0
    return v if v > 0 else 10.0


def _reported(rep: HilReport) -> dict:
    st = rep.daemon_status
    out = {
        "frames_lost": _counter(st, "frames_lost"),
        "frames_duplicated": _counter(st, "frames_duplicated"),
        "frames_reordered": _counter(st, "frames_reordered"),
        "gps_malformed": source_status(st, "gps").get("malformed"),
        "gps_valid_fixes": source_status(st, "gps").get("valid_fixes"),
        "rate_offset_ppm": next(iter([round(v, 1) for v in find_values(st, "rate_offset_ppm")
                                      if isinstance(v, (int, float))][-1:]), None),
        "below_min_rate": any(v is True for v in find_values(st, "below_min_rate")),
        "segments_discarded": rep.discarded_total,
        "sections": len(rep.sections),
        "daemon_exit_codes": rep.daemon_exit_codes,
        "samples_lost_unexpectedly": rep.samples_lost_unexpected,
        "samples_dropped_at_link_down": rep.samples_dropped_at_link_down,
        "samples_after_restart": rep.samples_after_restart,
        "wall_s": round(rep.wall_s, 1),
    }
    if rep.notes:
        out["notes"] = rep.notes
    return out


def format_matrix(rows: list[MatrixRow]) -> str:
    out = ["roughlog hil fault matrix"]
    for r in rows:
        out.append(f"{'PASS' if r.passed else 'FAIL'}  {r.case}")
        out.append(f"      injected: {r.injected}")
        out.append(f"      expected: {r.expected}")
        rep = {k: v for k, v in r.reported.items() if v not in (None, {}, [], False)}
        out.append(f"      daemon reported: {json.dumps(rep, default=str)}")
        for f in r.failures:
            out.append(f"      - {f}")
    n_ok = sum(r.passed for r in rows)
    out.append(f"{n_ok}/{len(rows)} fault cases passed")
    return "\n".join(out)


__all__ += ["check_expectation", "run_matrix", "format_matrix", "MatrixRow", "find_values"]
