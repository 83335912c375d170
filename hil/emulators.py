"""Emulated hardware for the HIL harness: an accelerometer ADC on CAN or a serial line, and a GPS receiver.

`EmulatedAdc` plays a simulated run's int16 ADC counts onto ANY python-can bus
object (virtual, slcan adapter, udp_multicast, socketcan), framed by the drivers'
own CAN ADC encoder (`drivers.can_adc`, the protocol of docs/protocols/can-adc.md),
and paced by the ADC's OWN sample clock: sample k is taken at true time
``k / (f_nom (1 + drift_ppm 1e-6))`` and the frame that completes it is sent then
(plus a random, order-keeping jitter), divided by `speedup` on the wall clock.

`EmulatedSerialAdc` writes the same counts in the serial ADC framing
(`drivers.serial_adc`, docs/protocols/serial-adc.md) to a pseudo-terminal.

`EmulatedGps` writes the run's NMEA sentences (RMC, GGA, VTG, ..., with their
times) to a pseudo-terminal at the run's pace, as a receiver's serial port does.

Both run as threads (`start()`, `stop()`, `join()`, `wait()`), share a start
instant so that the two streams stay in step, and keep counters of what they sent
and what their fault hooks did (`AdcFaults`, `GpsFaults`) so the harness can tell
apart the loss it injected from loss the system under test caused.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Sequence

import numpy as np

import can

from drivers.can_adc import AdcEncoder
from drivers.types import AdcConfig
from hil.ptypair import PtyPair
from sim.gps import nmea_checksum, nmea_sentence

# --------------------------------------------------------------------------
# The ADC


@dataclass(frozen=True)
class AdcClock:
    """The ADC's own clock.

    Attributes
    ----------
    drift_ppm : float
        Rate error of the ADC's crystal, parts per million (+: the ADC samples
        faster than nominal). The emulator resamples the simulated signal at the
        drifted instants, so the physics stays right and only the clock is off.
    jitter_s : float
        Standard deviation of the delay between a frame's last sample and its
        send time, s (true time; delays only, frames never overtake each other).
    seed : int
        Seed of the jitter's random generator.
    """

    drift_ppm: float = 0.0
    jitter_s: float = 0.0
    seed: int = 1

    def __post_init__(self) -> None:
        if not (abs(self.drift_ppm) < 1e5):
            raise ValueError(f"AdcClock.drift_ppm must be within ±1e5 ppm, got {self.drift_ppm!r}")
        if not (self.jitter_s >= 0 and math.isfinite(self.jitter_s)):
            raise ValueError(f"AdcClock.jitter_s must be >= 0 s, got {self.jitter_s!r}")


@dataclass(frozen=True)
class AdcFaults:
    """Faults the ADC emulator injects (all off by default).

    Attributes
    ----------
    drop_prob, duplicate_prob, reorder_prob : float
        Per sample frame probability of not sending it, sending it twice, or
        swapping it with the next frame.
    drop_frames : tuple of int
        Sample-frame indices (0 = the first sample frame) never sent.
    bus_off_at_s, bus_off_s : float
        From run time `bus_off_at_s` (s) for `bus_off_s` seconds the ADC is
        bus-off: nothing it samples in that time is sent.
    rate_divisor : int
        The ADC configured to a rate `rate_divisor` times below the run's: the
        counts are decimated by it and the configuration frame says so (the
        "configured below the minimum rate" fault).
    seed : int
        Seed of the random faults.
    """

    drop_prob: float = 0.0
    duplicate_prob: float = 0.0
    reorder_prob: float = 0.0
    drop_frames: tuple[int, ...] = ()
    bus_off_at_s: float = math.inf
    bus_off_s: float = 0.0
    rate_divisor: int = 1
    seed: int = 7

    def __post_init__(self) -> None:
        for name in ("drop_prob", "duplicate_prob", "reorder_prob"):
            p = getattr(self, name)
            if not (0.0 <= p <= 1.0):
                raise ValueError(f"AdcFaults.{name} must be in [0, 1], got {p!r}")
        if not (self.bus_off_s >= 0):
            raise ValueError(f"AdcFaults.bus_off_s must be >= 0 s, got {self.bus_off_s!r}")
        if int(self.rate_divisor) < 1:
            raise ValueError(f"AdcFaults.rate_divisor must be >= 1, got {self.rate_divisor!r}")
        object.__setattr__(self, "drop_frames", tuple(int(i) for i in self.drop_frames))

    @property
    def any(self) -> bool:
        return self != AdcFaults(seed=self.seed)


@dataclass
class AdcCounters:
    """What the ADC emulator did. Plain ints written by its one thread only.

    `frames_sent` counts every frame put on the bus (config and duplicates
    included); `sample_frames` the distinct sample frames the run produced;
    `frames_dropped` / `frames_bus_off` those deliberately not sent;
    `send_errors` the sends the bus refused (counted, never fatal; the samples of a
    refused sample frame are withheld: they never reached the daemon).
    `samples_withheld` lists (first_counter, n) of every sample run not sent.
    """

    sample_frames: int = 0
    frames_sent: int = 0
    config_frames: int = 0
    frames_dropped: int = 0
    frames_duplicated: int = 0
    frames_reordered: int = 0
    frames_bus_off: int = 0
    send_errors: int = 0
    samples_sent: int = 0
    samples_total: int = 0
    late_s_max: float = 0.0
    samples_withheld: list[tuple[int, int]] = field(default_factory=list)

    def snapshot(self) -> "AdcCounters":
        c = dataclasses.replace(self)
        c.samples_withheld = list(self.samples_withheld)
        return c

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["samples_withheld"] = [list(x) for x in self.samples_withheld]
        return d

    @property
    def frames_withheld(self) -> int:
        return self.frames_dropped + self.frames_bus_off


def resample_for_clock(counts: np.ndarray, drift_ppm: float) -> np.ndarray:
    """Counts as an ADC whose clock runs `drift_ppm` fast would have sampled them.

    Parameters
    ----------
    counts : ndarray of int16, shape (N, C)
        The signal sampled at the nominal instants k / f.
    drift_ppm : float
        Clock error, ppm. The drifted ADC takes sample k at k / (f (1 + e)),
        e = drift_ppm 1e-6, i.e. at nominal index k / (1 + e).

    Returns
    -------
    ndarray of int16, shape (N', C)
        Linear interpolation of `counts` at nominal indices k / (1 + e), for all k
        with k / (1 + e) <= N - 1 (so N' = floor((N - 1)(1 + e)) + 1).
    """
    counts = np.asarray(counts)
    if drift_ppm == 0.0 or counts.shape[0] < 2:
        return counts
    e = drift_ppm * 1e-6
    n_out = int(math.floor((counts.shape[0] - 1) * (1.0 + e))) + 1
    x = np.arange(n_out, dtype=np.float64) / (1.0 + e)
    xp = np.arange(counts.shape[0], dtype=np.float64)
    out = np.empty((n_out, counts.shape[1]), dtype=np.int16)
    for c in range(counts.shape[1]):
        y = np.interp(x, xp, counts[:, c].astype(np.float64))
        out[:, c] = np.clip(np.rint(y), -32768, 32767).astype(np.int16)
    return out


def boost_thread_priority(nice: int) -> bool:
    """Give the calling thread nice value `nice` (Linux: per thread id); False if not allowed."""
    import os

    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
        return True
    except (OSError, AttributeError):
        return False


class PacedThread:
    """Thread plumbing shared by the emulators: a start instant, speedup, clean stop."""

    def __init__(self, name: str, speedup: float) -> None:
        if not (speedup > 0 and math.isfinite(speedup)):
            raise ValueError(f"speedup must be > 0, got {speedup!r}")
        self.speedup = float(speedup)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run_guarded, name=name, daemon=True)
        self.start_monotonic_s: float | None = None
        self.error: BaseException | None = None
        self.finished = threading.Event()

    def start(self, start_monotonic_s: float | None = None) -> None:
        """Start playing; run time 0 is at `start_monotonic_s` (default: now)."""
        self.start_monotonic_s = time.monotonic() if start_monotonic_s is None else start_monotonic_s
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()

    def join(self, timeout: float | None = None) -> None:
        self._thread.join(timeout)

    def wait(self, timeout: float | None = None) -> bool:
        """Wait until the run has been played (or stopped); True if finished."""
        return self.finished.wait(timeout)

    @property
    def stopped(self) -> bool:
        return self._stop.is_set()

    def wall_of(self, run_time_s: float) -> float:
        assert self.start_monotonic_s is not None
        return self.start_monotonic_s + run_time_s / self.speedup

    def run_time_now(self) -> float:
        assert self.start_monotonic_s is not None
        return (time.monotonic() - self.start_monotonic_s) * self.speedup

    def sleep_until(self, wall_s: float) -> bool:
        """Sleep until monotonic `wall_s`; False if stopped meanwhile."""
        while True:
            left = wall_s - time.monotonic()
            if left <= 0:
                return not self._stop.is_set()
            if self._stop.wait(min(left, 0.5)):
                return False

    #: nice value asked for the emulator threads (root only): a late emulator is a
    #: fault of the harness, not of the system under test, so on a shared machine the
    #: emulated hardware gets the CPU first, as real hardware has its own.
    NICE = -10

    def _run_guarded(self) -> None:
        boost_thread_priority(self.NICE)
        try:
            self._run()
        except BaseException as exc:  # noqa: BLE001 - reported to the harness, never silent
            self.error = exc
        finally:
            self.finished.set()

    def _run(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
        if self._thread.is_alive():
            self.join(5.0)


class EmulatedAdc(PacedThread):
    """An accelerometer ADC sending its samples as CAN frames, paced by its own clock.

    Parameters
    ----------
    bus : can.BusABC
        Where the frames go (any python-can bus; the emulator only calls `send`).
    counts : ndarray of int16, shape (N, C)
        The run's ADC counts at the nominal rate.
    sample_rate_hz : float
        The run's (nominal) sample rate, Hz.
    scale_mps2_per_count : float
        m/s² per count, announced in the configuration frame.
    adc_id : int
        The ADC's number on the bus (0..15, docs/protocols/can-adc.md).
    fd : bool
        CAN FD 64-byte sample frames (True) or classic 8-byte frames (False).
    clock : AdcClock
        Drift and jitter of the ADC's clock.
    faults : AdcFaults
        Frame faults to inject.
    speedup : float
        Wall-clock speedup (1 = real time).
    heartbeat_s : float
        Interval of the configuration/heartbeat frame in run time, s.
    batch_s : float
        Frames due within this wall time are sent together (bounds wake-ups).
    """

    def __init__(self, bus: can.BusABC, counts: np.ndarray, sample_rate_hz: float,
                 scale_mps2_per_count: float, *, adc_id: int = 0, fd: bool = True,
                 clock: AdcClock = AdcClock(), faults: AdcFaults = AdcFaults(),
                 speedup: float = 1.0, heartbeat_s: float = 1.0,
                 batch_s: float = 0.002, send_timeout_s: float = 0.2, first_counter: int = 0,
                 signal_drift_ppm: float = 0.0,
                 on_frame: Callable[[can.Message], None] | None = None) -> None:
        super().__init__("hil-adc", speedup)
        counts = np.asarray(counts)
        if counts.ndim == 1:
            counts = counts[:, None]
        if counts.ndim != 2 or counts.dtype != np.int16:
            raise ValueError(f"counts must be int16 (N, C), got {counts.dtype} {counts.shape}")
        if not (sample_rate_hz > 0):
            raise ValueError(f"sample_rate_hz must be > 0, got {sample_rate_hz!r}")
        if not (heartbeat_s > 0):
            raise ValueError(f"heartbeat_s must be > 0, got {heartbeat_s!r}")
        self.bus = bus
        self.clock = clock
        self.faults = faults
        div = int(faults.rate_divisor)
        self.configured_rate_hz = float(sample_rate_hz) / div
        signal = counts[::div] if div > 1 else counts
        self.counts = resample_for_clock(signal, clock.drift_ppm)
        # The counts may already carry a clock error (a scenario's clock_error_ppm:
        # sampled at f (1 + e)); pacing follows both that and the emulated drift.
        self.true_rate_hz = self.configured_rate_hz * (1.0 + signal_drift_ppm * 1e-6) * (1.0 + clock.drift_ppm * 1e-6)
        self.first_counter = int(first_counter)
        # The drivers' own encoder, so the wire is exactly what the daemon decodes.
        self.adc_config = AdcConfig(adc_id=int(adc_id), sample_rate_hz=self.configured_rate_hz,
                                    n_channels=int(self.counts.shape[1]),
                                    scale_mps2_per_count=float(scale_mps2_per_count))
        self.encoder = AdcEncoder(self.adc_config, fd=fd, first_counter=self.first_counter)
        self.heartbeat_s = float(heartbeat_s)
        self.batch_s = float(batch_s)
        self.send_timeout_s = float(send_timeout_s)
        self.on_frame = on_frame
        self.counters = AdcCounters(samples_total=int(self.counts.shape[0]))

    @classmethod
    def from_run(cls, bus: can.BusABC, run: Any, **kwargs: Any) -> "EmulatedAdc":
        """The ADC of a simulated run (`sim.run.SimRun`: counts, scale, nominal and true
        rate, first counter); keyword arguments as for the constructor."""
        drift = (run.true_sample_rate_hz / run.sample_rate_hz - 1.0) * 1e6
        return cls(bus, run.counts, run.sample_rate_hz, run.scale_mps2_per_count,
                   first_counter=run.first_counter, signal_drift_ppm=drift, **kwargs)

    @property
    def duration_s(self) -> float:
        """Run time of the last sample, s (true time)."""
        return self.counts.shape[0] / self.true_rate_hz

    def _send(self, msg: can.Message) -> bool:
        try:
            self.bus.send(msg, timeout=self.send_timeout_s)
            self.counters.frames_sent += 1
            if self.on_frame is not None:
                self.on_frame(msg)
            return True
        except (can.CanError, OSError, ValueError):
            # A refusing bus (e.g. a SocketCAN interface set down) is the bus's problem;
            # the ADC keeps sampling.
            self.counters.send_errors += 1
            return False

    def _run(self) -> None:
        enc = self.encoder
        spf = int(enc.k)
        n = self.counts.shape[0]
        n_frames = n // spf  # a partial last frame is never sent (a real ADC waits)
        c = self.counters
        c.sample_frames = n_frames
        rng = np.random.default_rng(self.faults.seed)
        jit = np.random.default_rng(self.clock.seed)
        f = self.faults
        drop_set = set(f.drop_frames)
        rate = self.true_rate_hz
        next_heartbeat_s = 0.0
        last_send_s = 0.0
        pending_swap: list[can.Message] | None = None
        j = 0
        chunk = max(1, int(round(0.05 * rate / spf)))  # encode ~50 ms at a time
        while j < n_frames and not self.stopped:
            j_end = min(n_frames, j + chunk)
            frames = enc.feed(self.counts[j * spf:j_end * spf])
            if len(frames) != j_end - j:
                raise ValueError(f"encoder returned {len(frames)} frames for {j_end - j} frame slots")
            # Random decisions for the whole chunk at once (vectorised, reproducible).
            u_drop = rng.random(j_end - j)
            u_dup = rng.random(j_end - j)
            u_reo = rng.random(j_end - j)
            delays = np.abs(jit.normal(0.0, self.clock.jitter_s, j_end - j)) if self.clock.jitter_s > 0 \
                else np.zeros(j_end - j)
            for i, msg in enumerate(frames):
                k = j + i
                sample_done_s = (k + 1) * spf / rate
                send_s = max(last_send_s, sample_done_s + delays[i])
                last_send_s = send_s
                # heartbeats due before this frame
                while next_heartbeat_s <= sample_done_s:
                    if not (f.bus_off_at_s <= next_heartbeat_s < f.bus_off_at_s + f.bus_off_s):
                        if not self._wait_due(next_heartbeat_s):
                            return
                        self._send(enc.config_message())
                        c.config_frames += 1
                    next_heartbeat_s += self.heartbeat_s
                if not self._wait_due(send_s):
                    return
                if f.bus_off_at_s <= sample_done_s < f.bus_off_at_s + f.bus_off_s:
                    c.frames_bus_off += 1
                    self._withhold(self.first_counter + k * spf, spf)
                    continue
                if k in drop_set or u_drop[i] < f.drop_prob:
                    c.frames_dropped += 1
                    self._withhold(self.first_counter + k * spf, spf)
                    continue
                if pending_swap is not None:
                    # the held-back frame goes after this one: a reordered pair
                    self._send(msg)
                    for m in pending_swap:
                        self._send(m)
                    c.samples_sent += spf * 2
                    pending_swap = None
                    continue
                if u_reo[i] < f.reorder_prob and k + 1 < n_frames:
                    pending_swap = [msg]
                    c.frames_reordered += 1
                    continue
                if not self._send(msg):
                    # refused by the bus: these samples never reached the daemon
                    self._withhold(self.first_counter + k * spf, spf)
                    continue
                c.samples_sent += spf
                if u_dup[i] < f.duplicate_prob:
                    self._send(msg)
                    c.frames_duplicated += 1
            j = j_end
        if pending_swap is not None and not self.stopped:
            for m in pending_swap:
                self._send(m)
            c.samples_sent += spf
        if not self.stopped:
            # a last heartbeat carrying the final counter, as the ADC keeps beating
            self._send(enc.config_message())
            c.config_frames += 1

    def _withhold(self, first: int, n: int) -> None:
        w = self.counters.samples_withheld
        if w and w[-1][0] + w[-1][1] == first:
            w[-1] = (w[-1][0], w[-1][1] + n)
        else:
            w.append((first, n))

    def _wait_due(self, run_time_s: float) -> bool:
        due = self.wall_of(run_time_s)
        now = time.monotonic()
        if due > now:
            # never before it is due (an ADC cannot send a sample it has not taken: the
            # daemon's clock fit rests on the least-delayed frames); waking batch_s after
            # it, the frames due by then go together, none early, at most batch_s late
            return self.sleep_until(due + self.batch_s)
        late = now - due
        if late > self.counters.late_s_max:
            self.counters.late_s_max = late
        return not self.stopped


class EmulatedSerialAdc(PacedThread):
    """The accelerometer ADC on a serial line (docs/protocols/serial-adc.md), paced by its own clock.

    Writes the drivers' own serial framing (`drivers.serial_adc.SerialAdcEncoder`) to
    a pseudo-terminal, so the daemon reads it through its real serial ADC source in a
    process of its own. Sample k is taken at true time ``k / f_true`` and the frame that
    completes it is written then (divided by `speedup` on the wall clock); a
    configuration frame goes out every `heartbeat_s` of run time. No fault hooks: this
    is the clean reference load (the CAN emulator has the faults).

    Parameters
    ----------
    port : PtyPair
        The pseudo-terminal; the daemon opens ``port.slave_path``.
    counts : ndarray of int16, shape (N, C)
        The run's ADC counts.
    sample_rate_hz : float
        The nominal rate announced in the configuration frame, Hz.
    scale_mps2_per_count : float
        m/s² per count, announced in the configuration frame.
    true_rate_hz : float or None
        The rate the counts were really taken at (a clock error), Hz; default nominal.
    first_counter : int
        Counter of the first sample (a later lap continues the count).
    slots_per_frame : int
        Sample slots per frame (50 at 4 channels: 416-byte frames).
    batch_s : float
        Frames due within this wall time are written together (bounds wake-ups).
    """

    def __init__(self, port: PtyPair, counts: np.ndarray, sample_rate_hz: float,
                 scale_mps2_per_count: float, *, true_rate_hz: float | None = None, adc_id: int = 0,
                 first_counter: int = 0, slots_per_frame: int = 50, speedup: float = 1.0,
                 heartbeat_s: float = 1.0, batch_s: float = 0.01) -> None:
        from drivers.serial_adc import SerialAdcEncoder

        super().__init__("hil-serial-adc", speedup)
        counts = np.asarray(counts)
        if counts.ndim != 2 or counts.dtype != np.int16:
            raise ValueError(f"counts must be int16 (N, C), got {counts.dtype} {counts.shape}")
        for name, value in (("sample_rate_hz", sample_rate_hz), ("heartbeat_s", heartbeat_s), ("batch_s", batch_s)):
            if not (value > 0):
                raise ValueError(f"{name} must be > 0, got {value!r}")
        self.port = port
        self.counts = counts
        self.true_rate_hz = float(true_rate_hz or sample_rate_hz)
        self.adc_config = AdcConfig(adc_id=int(adc_id), sample_rate_hz=float(sample_rate_hz),
                                    n_channels=int(counts.shape[1]),
                                    scale_mps2_per_count=float(scale_mps2_per_count))
        self.encoder = SerialAdcEncoder(self.adc_config, slots_per_frame=slots_per_frame,
                                        first_counter=int(first_counter))
        self.heartbeat_s = float(heartbeat_s)
        self.batch_s = float(batch_s)
        self.counters = AdcCounters(samples_total=int(counts.shape[0]))

    @classmethod
    def from_run(cls, port: PtyPair, run: Any, **kwargs: Any) -> "EmulatedSerialAdc":
        """The ADC of a simulated run (`sim.run.SimRun`), on a serial line."""
        kwargs.setdefault("first_counter", run.first_counter)
        return cls(port, run.counts, run.sample_rate_hz, run.scale_mps2_per_count,
                   true_rate_hz=run.true_sample_rate_hz, **kwargs)

    @property
    def duration_s(self) -> float:
        """Run time of the last sample, s (true time)."""
        return self.counts.shape[0] / self.true_rate_hz

    def _write(self, data: bytes, n_frames: int, n_samples: int) -> None:
        if self.port.write(data) == 0:
            self.counters.frames_sent += n_frames
            self.counters.samples_sent += n_samples
        else:  # the reader did not keep up: the line overran (counted, as a UART would lose it)
            self.counters.send_errors += 1

    def _run(self) -> None:
        enc = self.encoder
        spf = enc.k
        n_frames = self.counts.shape[0] // spf  # a partial last frame is never sent
        self.counters.sample_frames = n_frames
        per_batch = max(1, int(round(self.batch_s * self.speedup * self.true_rate_hz / spf)))
        next_heartbeat_s = 0.0
        j = 0
        while j < n_frames and not self.stopped:
            j_end = min(n_frames, j + per_batch)
            done_s = j_end * spf / self.true_rate_hz  # the batch's last sample is taken then
            if not self.sleep_until(self.wall_of(done_s)):
                return
            out = []
            while next_heartbeat_s <= done_s:
                out.append(enc.config_frame())
                self.counters.config_frames += 1
                next_heartbeat_s += self.heartbeat_s
            n_config = len(out)
            out.append(enc.feed(self.counts[j * spf:j_end * spf]))
            self._write(b"".join(out), n_config + j_end - j, (j_end - j) * spf)
            late = time.monotonic() - self.wall_of(done_s)
            if late > self.counters.late_s_max:
                self.counters.late_s_max = late
            j = j_end
        if not self.stopped:
            self._write(enc.config_frame(), 1, 0)  # the last heartbeat carries the final counter
            self.counters.config_frames += 1


# --------------------------------------------------------------------------
# The GPS receiver


def _split_sentence(line: str) -> tuple[str, str | None]:
    """('GPRMC,...' body, checksum or None) of a '$...*hh' line."""
    s = line.strip()
    if s.startswith("$"):
        s = s[1:]
    if "*" in s:
        body, cs = s.rsplit("*", 1)
        return body, cs
    return s, None


def void_sentence(line: str) -> str | None:
    """The sentence a receiver sends instead of `line` when it has no fix (a tunnel).

    RMC: status V, position/speed/course empty, mode N; GGA: quality 0, no
    position, satellites 00; VTG: empty, mode N; GNS: mode NN. Times and dates are
    kept, as receivers keep their clock running. Other sentences are returned as
    they are; None if `line` is not a sentence.
    """
    body, _ = _split_sentence(line)
    f = body.split(",")
    if len(f[0]) < 5:
        return None
    kind = f[0][-3:]
    if kind == "RMC" and len(f) >= 10:
        g = [f[0], f[1], "V", "", "", "", "", "", "", f[9], "", ""]
        if len(f) >= 13:
            g.append("N")
        if len(f) >= 14:
            g.append("V")
        return nmea_sentence(",".join(g))
    if kind == "GGA" and len(f) >= 15:
        g = [f[0], f[1], "", "", "", "", "0", "00", "", "", "M", "", "M", "", ""]
        return nmea_sentence(",".join(g))
    if kind == "VTG" and len(f) >= 9:
        g = [f[0], "", "T", "", "M", "", "N", "", "K"]
        if len(f) >= 10:
            g.append("N")
        return nmea_sentence(",".join(g))
    if kind == "GNS" and len(f) >= 7:
        g = [f[0], f[1], "", "", "", "", "NN", "00", "", "", "", "", ""]
        return nmea_sentence(",".join(g[:len(f)]))
    return nmea_sentence(body)


@dataclass(frozen=True)
class GpsFaults:
    """Faults the GPS emulator injects.

    Attributes
    ----------
    outage_at_s, outage_s : float
        A tunnel: from run time `outage_at_s` for `outage_s` seconds the receiver
        has no fix.
    outage_mode : str
        "void": it keeps sending sentences without a fix (RMC status V, GGA
        quality 0), as receivers do; "silent": it sends nothing.
    bad_checksum_prob : float
        Probability that a sentence goes out with a wrong checksum.
    bad_checksum_every : int
        Every n-th sentence goes out with a wrong checksum (0 = off).
    seed : int
    """

    outage_at_s: float = math.inf
    outage_s: float = 0.0
    outage_mode: str = "void"
    bad_checksum_prob: float = 0.0
    bad_checksum_every: int = 0
    seed: int = 11

    def __post_init__(self) -> None:
        if self.outage_mode not in ("void", "silent"):
            raise ValueError(f"GpsFaults.outage_mode must be 'void' or 'silent', got {self.outage_mode!r}")
        if not (self.outage_s >= 0):
            raise ValueError(f"GpsFaults.outage_s must be >= 0 s, got {self.outage_s!r}")
        if not (0 <= self.bad_checksum_prob <= 1):
            raise ValueError(f"GpsFaults.bad_checksum_prob must be in [0, 1], got {self.bad_checksum_prob!r}")
        if int(self.bad_checksum_every) < 0:
            raise ValueError(f"GpsFaults.bad_checksum_every must be >= 0, got {self.bad_checksum_every!r}")


@dataclass
class GpsCounters:
    sentences: int = 0
    sentences_written: int = 0
    late_s_max: float = 0.0      # the latest a sentence was written after its time, s (wall)
    sentences_void: int = 0
    sentences_silenced: int = 0
    bad_checksums: int = 0
    bytes_overrun: int = 0
    epochs: int = 0

    def snapshot(self) -> "GpsCounters":
        return dataclasses.replace(self)

    def as_dict(self) -> dict[str, int]:
        return dataclasses.asdict(self)


class EmulatedGps(PacedThread):
    """A GPS receiver writing NMEA 0183 to a pseudo-terminal at the run's pace.

    Parameters
    ----------
    port : PtyPair
        The pseudo-terminal; the daemon opens ``port.slave_path``.
    sentences : sequence of (time_s, line) or (time_s, line, epoch)
        The run's sentences with the run time at which each is complete on the
        line, s, and optionally the epoch (fix index) it belongs to (default:
        sentences with equal times form one epoch). Lines without line ends.
    faults : GpsFaults
    speedup : float
    latency_s : float
        Delay between an epoch and its output, s (run time), as receivers need
        some tens of ms to compute a fix.
    rate_divisor : int
        Send only every n-th epoch (a 10 Hz run played by a 5 Hz receiver: 2).
    """

    def __init__(self, port: PtyPair, sentences: Sequence[tuple[float, str] | tuple[float, str, int]], *,
                 faults: GpsFaults = GpsFaults(), speedup: float = 1.0,
                 latency_s: float = 0.0, rate_divisor: int = 1) -> None:
        super().__init__("hil-gps", speedup)
        if int(rate_divisor) < 1:
            raise ValueError(f"rate_divisor must be >= 1, got {rate_divisor!r}")
        self.port = port
        self.faults = faults
        self.latency_s = float(latency_s)
        self.epochs = _epochs(sentences, int(rate_divisor))
        self.counters = GpsCounters()

    @classmethod
    def from_run(cls, port: PtyPair, run: Any, **kwargs: Any) -> "EmulatedGps":
        """The GPS receiver of a simulated run (`run.gps.lines`: `sim.gps.NmeaLine`)."""
        return cls(port, gps_sentences_from_lines(run.gps.lines), **kwargs)

    @property
    def duration_s(self) -> float:
        return self.epochs[-1][-1][0] if self.epochs else 0.0

    def _run(self) -> None:
        f = self.faults
        rng = np.random.default_rng(f.seed)
        c = self.counters
        n = 0
        for epoch in self.epochs:
            t_epoch = epoch[0][0]
            in_outage = f.outage_at_s <= t_epoch < f.outage_at_s + f.outage_s
            c.epochs += 1
            for t_s, line in epoch:
                if not self.sleep_until(self.wall_of(t_s + self.latency_s)):
                    return
                c.late_s_max = max(c.late_s_max, time.monotonic() - self.wall_of(t_s + self.latency_s))
                c.sentences += 1
                if in_outage:
                    if f.outage_mode == "silent":
                        c.sentences_silenced += 1
                        continue
                    v = void_sentence(line)
                    if v is None:
                        continue
                    line = v
                    c.sentences_void += 1
                n += 1
                if (f.bad_checksum_every and n % f.bad_checksum_every == 0) or \
                        (f.bad_checksum_prob and rng.random() < f.bad_checksum_prob):
                    line = corrupt_checksum(line)
                    c.bad_checksums += 1
                lost = self.port.write((line + "\r\n").encode("ascii", "replace"), timeout_s=0.5)
                c.bytes_overrun += lost
                if lost == 0:
                    c.sentences_written += 1


def corrupt_checksum(line: str) -> str:
    """`line` with its checksum made wrong (or a wrong one added)."""
    body, _ = _split_sentence(line)
    good = int(nmea_checksum(body), 16)
    return f"${body}*{good ^ 0x5A:02X}"


def _epochs(sentences: Iterable[tuple], divisor: int) -> list[list[tuple[float, str]]]:
    """Group (time_s, line[, epoch]) into epochs, keep every `divisor`-th epoch."""
    epochs: list[list[tuple[float, str]]] = []
    last_key: Any = None
    last_t = -math.inf
    for item in sentences:
        t_s, line = float(item[0]), str(item[1]).rstrip("\r\n")
        key = item[2] if len(item) > 2 else round(t_s, 6)
        if not line:
            continue
        if t_s < last_t - 1e-9:
            raise ValueError(f"NMEA sentence times must not decrease ({t_s} after {last_t})")
        last_t = t_s
        if epochs and key == last_key:
            epochs[-1].append((t_s, line))
        else:
            epochs.append([(t_s, line)])
            last_key = key
    return epochs[::divisor]


def gps_sentences_from_lines(lines: Iterable[Any]) -> list[tuple[float, str, int]]:
    """(time_s, text, epoch) from the simulator's `sim.gps.NmeaLine`s (or anything
    with `receive_time_s`, `text` and `fix_index`)."""
    return [(float(x.receive_time_s), str(x.text), int(x.fix_index)) for x in lines]


__all__ = [
    "AdcClock", "AdcFaults", "AdcCounters", "EmulatedAdc", "resample_for_clock", "GpsFaults", "GpsCounters", "EmulatedGps", "void_sentence",
    "corrupt_checksum", "PacedThread", "gps_sentences_from_lines",
]
