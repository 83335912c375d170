"""What the HIL harness injects (`HilFaults`, parsed from ``--faults``) and the fault matrix.

``--faults`` takes comma-separated ``key=value`` items (or ``matrix`` / ``matrix-short``):

    drop=P            sample frames lost with probability P (e.g. 0.01)
    dup=P             sample frames sent twice with probability P
    reorder=P         a frame swapped with the next with probability P
    busoff=AT:FOR     the ADC bus-off from run time AT s for FOR s (nothing sent)
    ppm=E             the ADC's clock E ppm fast (negative: slow)
    jitter=S          send-time jitter, standard deviation S s
    lowrate=K         the ADC configured K times below the run's rate (announced so)
    daemonrate=HZ     the DAEMON configured at HZ (below the minimum: must refuse)
    outage=AT:FOR[:silent]   a tunnel: no GPS fix from AT for FOR s (void sentences,
                      or nothing with :silent)
    badcs=P           NMEA sentences with a wrong checksum, probability P
    kill=AT[:AT...]   SIGKILL the daemon at run time AT s and restart it at once
    linkdown=AT:FOR   (vcan only) ``ip link set vcan0 down`` at run time AT s, up again
                      FOR s later, while the daemon runs

Each matrix case pairs one fault with its expected outcome (`expect` in
`hil.harness`), asserted on what the daemon reported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from hil.emulators import AdcClock, AdcFaults, GpsFaults


@dataclass(frozen=True)
class HilFaults:
    adc: AdcFaults = AdcFaults()
    clock: AdcClock = AdcClock()
    gps: GpsFaults = GpsFaults()
    kill_at_s: tuple[float, ...] = ()
    daemon_rate_hz: float | None = None
    link_down: tuple[float, float] | None = None  # (at, for), run time s: the SocketCAN interface down

    @property
    def none(self) -> bool:
        return self == HilFaults()

    def describe(self) -> str:
        parts = []
        a, c, g = self.adc, self.clock, self.gps
        if a.drop_prob:
            parts.append(f"{a.drop_prob:.3g} of the sample frames dropped")
        if a.drop_frames:
            parts.append(f"sample frames {list(a.drop_frames)} dropped")
        if a.duplicate_prob:
            parts.append(f"{a.duplicate_prob:.3g} of the frames duplicated")
        if a.reorder_prob:
            parts.append(f"{a.reorder_prob:.3g} of the frames swapped with the next")
        if a.bus_off_s:
            parts.append(f"ADC bus-off {a.bus_off_s:g} s from t = {a.bus_off_at_s:g} s")
        if a.rate_divisor > 1:
            parts.append(f"ADC configured {a.rate_divisor}x below the run's rate")
        if c.drift_ppm:
            parts.append(f"ADC clock {c.drift_ppm:+g} ppm")
        if c.jitter_s:
            parts.append(f"send jitter {c.jitter_s * 1e3:g} ms")
        if g.outage_s:
            parts.append(f"GPS outage ({g.outage_mode}) {g.outage_s:g} s from t = {g.outage_at_s:g} s")
        if g.bad_checksum_prob:
            parts.append(f"{g.bad_checksum_prob:.3g} of the NMEA sentences with a bad checksum")
        if g.bad_checksum_every:
            parts.append(f"every {g.bad_checksum_every}th NMEA sentence with a bad checksum")
        if self.kill_at_s:
            parts.append("daemon SIGKILLed and restarted at t = " + ", ".join(f"{t:g}" for t in self.kill_at_s) + " s")
        if self.daemon_rate_hz is not None:
            parts.append(f"daemon configured at {self.daemon_rate_hz:g} Hz")
        if self.link_down is not None:
            parts.append(f"CAN interface set down {self.link_down[1]:g} s from t = {self.link_down[0]:g} s")
        return "; ".join(parts) if parts else "none"

    @classmethod
    def parse(cls, spec: str | None) -> "HilFaults":
        """From ``key=value,...`` (see the module doc); ValueError naming the bad item."""
        f = cls()
        if not spec or spec == "none":
            return f
        adc, clock, gps = f.adc, f.clock, f.gps
        kill: tuple[float, ...] = ()
        daemon_rate = None
        link_down = None
        for item in spec.split(","):
            item = item.strip()
            if not item:
                continue
            if "=" not in item:
                raise ValueError(f"--faults item {item!r}: expected key=value (keys: {', '.join(KEYS)})")
            key, value = (x.strip() for x in item.split("=", 1))
            try:
                if key == "drop":
                    adc = replace(adc, drop_prob=_prob(value))
                elif key == "dup":
                    adc = replace(adc, duplicate_prob=_prob(value))
                elif key == "reorder":
                    adc = replace(adc, reorder_prob=_prob(value))
                elif key == "busoff":
                    at, dur = _span(value)
                    adc = replace(adc, bus_off_at_s=at, bus_off_s=dur)
                elif key == "ppm":
                    clock = replace(clock, drift_ppm=float(value))
                elif key == "jitter":
                    clock = replace(clock, jitter_s=float(value))
                elif key == "lowrate":
                    adc = replace(adc, rate_divisor=int(value))
                elif key == "daemonrate":
                    daemon_rate = float(value)
                elif key == "outage":
                    parts = value.split(":")
                    mode = "void"
                    if len(parts) == 3:
                        mode = parts.pop()
                    at, dur = _span(":".join(parts))
                    gps = replace(gps, outage_at_s=at, outage_s=dur, outage_mode=mode)
                elif key == "badcs":
                    gps = replace(gps, bad_checksum_prob=_prob(value))
                elif key == "linkdown":
                    link_down = _span(value)
                elif key == "kill":
                    kill = tuple(sorted(float(x) for x in value.split(":")))
                else:
                    raise ValueError(f"unknown key (keys: {', '.join(KEYS)})")
            except ValueError as exc:
                raise ValueError(f"--faults item {item!r}: {exc}") from None
        return cls(adc=adc, clock=clock, gps=gps, kill_at_s=kill, daemon_rate_hz=daemon_rate,
                   link_down=link_down)


KEYS = ("drop", "dup", "reorder", "busoff", "ppm", "jitter", "lowrate", "daemonrate", "outage", "badcs", "kill", "linkdown")


def _prob(text: str) -> float:
    p = float(text)
    if not 0 <= p <= 1:
        raise ValueError(f"a probability in [0, 1], got {p}")
    return p


def _span(text: str) -> tuple[float, float]:
    try:
        at, dur = (float(x) for x in text.split(":"))
    except ValueError:
        raise ValueError(f"expected AT:FOR in seconds, got {text!r}") from None
    if at < 0 or dur <= 0 or not math.isfinite(at + dur):
        raise ValueError(f"AT must be >= 0 s and FOR > 0 s, got {text!r}")
    return at, dur


@dataclass(frozen=True)
class FaultCase:
    """One row of the fault matrix: a name, the faults, what must come out."""

    name: str
    faults: HilFaults
    expect: str  # the expected outcome in words (printed; the checks are in hil.harness)
    max_speedup: float | None = None  # cases that need time after an event (a restart) play slower
    checks: tuple[str, ...] = ()  # the expectations asserted (default: the one named like the case)
    min_duration_s: float | None = None  # a longer stretch of the scenario when the case needs it

    @property
    def expectations(self) -> tuple[str, ...]:
        return self.checks or (self.name,)


def fault_matrix(duration_s: float, short: bool = False) -> list[FaultCase]:
    """The fault matrix for a run of `duration_s` seconds (times placed inside it).

    `short`: the suite's version: the same faults and expectations, combined into five
    daemon runs (faults whose effects the daemon reports apart share a run).
    """
    q = 0.3 * duration_s
    cases = [
        FaultCase("clean", HilFaults(), "every frame arrives; bands within tolerance"),
        FaultCase("frames-lost", HilFaults(adc=AdcFaults(drop_prob=0.01, seed=5)),
                  "daemon counts exactly the frames dropped as lost; no other sample missing; no crash"),
        FaultCase("frames-duplicated", HilFaults(adc=AdcFaults(duplicate_prob=0.01, seed=6)),
                  "daemon drops exactly the duplicates; nothing lost; bands as clean"),
        FaultCase("frames-reordered", HilFaults(adc=AdcFaults(reorder_prob=0.01, seed=8)),
                  "daemon repairs every swap; nothing lost; bands as clean"),
        FaultCase("bus-off", HilFaults(adc=AdcFaults(bus_off_at_s=q, bus_off_s=0.5)),
                  "the 0.5 s gap is counted lost; segments over it discarded 'missing-samples'; the rest derived"),
        # the rate is measured on the (timewarped) receive clock: played at 1x so that the
        # scheduler's jitter is not multiplied by the speedup
        FaultCase("clock-200ppm", HilFaults(clock=AdcClock(drift_ppm=200.0, jitter_s=0.001)),
                  "daemon measures the ADC rate 200 ppm fast (±80 ppm); bands within tolerance",
                  max_speedup=1.0),
        FaultCase("adc-below-min-rate", HilFaults(adc=AdcFaults(rate_divisor=10)),
                  "the ADC announces 1 kHz: flagged 'below-min-rate', no section derived from it as valid"),
        FaultCase("daemon-configured-below-min-rate", HilFaults(daemon_rate_hz=1000.0),
                  "the daemon refuses to start, naming sources.adc.sample_rate_hz"),
        FaultCase("gps-outage", HilFaults(gps=GpsFaults(outage_at_s=q, outage_s=max(3.5, 0.25 * duration_s))),
                  "segments in the tunnel discarded 'gps-gap'; no position guessed; no crash"),
        FaultCase("bad-nmea-checksums", HilFaults(gps=GpsFaults(bad_checksum_prob=0.05, seed=12)),
                  "daemon counts the bad checksums and uses the good sentences; bands within tolerance"),
        # a restart takes seconds (Python start-up on a loaded machine): played at 1x on a
        # stretch of at least 30 s so that the restarted daemon gets data
        FaultCase("daemon-killed-restarted", HilFaults(kill_at_s=(min(0.25 * duration_s, 3.0),)),
                  "daemon restarts; every file readable; no section twice; only what was in flight "
                  "(at most the fsync interval) lost; the samples after the restart recorded",
                  max_speedup=1.0, min_duration_s=30.0),
    ]
    if not short:
        return cases
    by = {c.name: c for c in cases}
    mixed = HilFaults(adc=AdcFaults(drop_prob=0.01, duplicate_prob=0.01, reorder_prob=0.01, seed=5),
                      gps=GpsFaults(bad_checksum_prob=0.05, seed=12))
    timing = HilFaults(adc=AdcFaults(bus_off_at_s=q, bus_off_s=0.5),
                       clock=AdcClock(drift_ppm=200.0, jitter_s=0.001),
                       gps=GpsFaults(outage_at_s=0.55 * duration_s, outage_s=3.5))
    return [
        FaultCase("frames-lost+duplicated+reordered+bad-checksums", mixed,
                  "; ".join(by[n].expect for n in ("frames-lost", "frames-duplicated", "frames-reordered",
                                                    "bad-nmea-checksums")),
                  checks=("frames-lost", "frames-duplicated", "frames-reordered", "bad-nmea-checksums")),
        FaultCase("bus-off+clock-200ppm+gps-outage", timing,
                  "; ".join(by[n].expect for n in ("bus-off", "clock-200ppm", "gps-outage")),
                  checks=("bus-off", "clock-200ppm", "gps-outage"), max_speedup=1.0),
        by["adc-below-min-rate"],
        by["daemon-configured-below-min-rate"],
        by["daemon-killed-restarted"],
    ]


__all__ = ["HilFaults", "FaultCase", "fault_matrix", "KEYS"]
