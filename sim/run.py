"""A simulated run from a scenario: roughness -> vehicle-track model -> sensor/ADC, and GPS.

    run = simulate_scenario(load_scenario("paper"))
    run.counts            # (N, C) int16 ADC counts
    run.write_mcap(path)  # the raw MCAP v1 the daemon writes (edge.rawlog)
    run.write_truth_csv(path)

`iter_scenario(scenario)` yields the same run in chunks of time, so a long run
(the ~1 km `line`) is simulated and written in bounded memory: each chunk is
simulated by `sim.model.simulate` from a warm-up point `warmup_s` before it (the
model starts at rest; the start transient has died out long before the chunk
begins — see tests/test_runs_sim.py for the stitching error) and only the
chunk's own samples are kept. Sample k is at t_k = k / f_true on the run's clock
(t = 0 at the start of the run: the lead-in, then simulation.start_m), f_true = f_s (1 + clock_error_ppm 1e-6): the ADC's
crystal is off by that much, while the recording states the nominal f_s.

Host clocks of the simulated vehicle computer: UTC = run.start_utc + t (perfect
NTP/GPS time), CLOCK_MONOTONIC = MONOTONIC_BASE_S + t. An accel block is
received `acquisition.latency_s` after its last sample; NMEA lines as sim.gps says.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np

from edge.formats import rawlog
from sim.gps import GpsTrack, build_route, synthesize_gps
from sim.scenario import Scenario, ScenarioError, roughness_spec
from sim.sensor import SensorModel
from sim.speed import SpeedProfile

MONOTONIC_BASE_S = 1000.0  # the simulated computer's CLOCK_MONOTONIC at t = 0 (an uptime)
CHUNK_S = 5.0
WARMUP_S = 1.0
TAIL_SAMPLES = 256


def model_options(scenario: Scenario):
    from sim.model import ModelOptions

    return ModelOptions(contact=scenario.simulation.contact)


@dataclass(frozen=True)
class SimChunk:
    """Consecutive samples of a run (sample indices first_index .. first_index + n - 1)."""

    first_index: int
    time_s: np.ndarray
    accel_mps2: np.ndarray  # true axle-box acceleration before the sensor (n,)
    counts: np.ndarray  # (n, C) int16
    clipped: np.ndarray  # (C,)
    position_m: np.ndarray  # distance travelled from the start of the run (n,)
    speed_mps: np.ndarray


@dataclass
class SimRun:
    """A whole simulated run in memory (see `iter_scenario` for the streaming form).

    Attributes:
        counts: (N, C) int16 ADC counts; acceleration = counts * scale_mps2_per_count.
        scale_mps2_per_count: ADC step [m/s^2 per count].
        sample_rate_hz: nominal rate (as recorded); true_sample_rate_hz the ADC's actual one.
        first_counter: the ADC sample counter of row 0 (row i: first_counter + i).
        time_s, position_m, speed_mps, accel_mps2: per sample, the truth (run clock,
            distance from the start of the run, speed, acceleration before the sensor).
        gps: fixes and NMEA lines (with receive times on the run clock).
        truth_distance_m, truth_roughness_m: the roughness under the wheel (at the
            contact) on the profile's grid, distance from the start of the run.
        lead_in_m: run distance where simulation.start_m of the roughness is (the lead-in).
        start_utc_ns: UTC of t = 0.
    """

    scenario: Scenario
    counts: np.ndarray
    scale_mps2_per_count: float
    sample_rate_hz: float
    true_sample_rate_hz: float
    first_counter: int
    time_s: np.ndarray
    position_m: np.ndarray
    speed_mps: np.ndarray
    accel_mps2: np.ndarray
    clipped: np.ndarray
    gps: GpsTrack
    truth_distance_m: np.ndarray
    truth_roughness_m: np.ndarray
    start_utc_ns: int
    lead_in_m: float = 0.0

    def metadata(self) -> rawlog.RunMetadata:
        return run_metadata(self.scenario, self.scale_mps2_per_count, self.lead_in_m)

    def write_mcap(self, path: str | os.PathLike) -> None:
        """Write as raw MCAP v1 (the same writer the daemon uses)."""
        chunk = SimChunk(0, self.time_s, self.accel_mps2, self.counts, self.clipped, self.position_m, self.speed_mps)
        _write_stream(path, self.metadata(), self.scenario, iter([chunk]), self.gps, self.start_utc_ns)

    def write_truth_csv(self, path: str | os.PathLike) -> None:
        write_truth_csv(path, self.truth_distance_m, self.truth_roughness_m)


def run_metadata(scenario: Scenario, scale: float, lead_in_m: float = 0.0) -> rawlog.RunMetadata:
    acq = scenario.acquisition
    return rawlog.RunMetadata(
        sample_rate_hz=acq.sample_rate_hz,
        scale_mps2_per_count=(scale,) * acq.n_channels,
        vehicle_id=scenario.run.vehicle_id,
        sensor_id=scenario.run.sensor_id,
        run_id=scenario.run.run_id or f"sim-{scenario.run.name}-{scenario.run.seed}",
        source="sim",
        adc_bits=acq.adc_bits,
        adc_range_mps2=acq.adc_range_mps2,
        channels=tuple(rawlog.ChannelInfo(i, c.axle_box, c.rail, c.name) for i, c in enumerate(acq.channels)),
        start_utc=scenario.run.start_utc,
        # lead_in_m: where (run distance) the roughness profile's simulation.start_m is
        extra={"scenario": scenario.to_mapping(), "lead_in_m": float(lead_in_m)},
    )


def write_truth_csv(path: str | os.PathLike, distance_m: np.ndarray, roughness_m: np.ndarray) -> None:
    """CSV `distance_m,roughness_m` (header line, then one row per grid point)."""
    with open(path, "w", encoding="ascii", newline="") as f:
        f.write("distance_m,roughness_m\n")
        step = 200_000
        for i in range(0, len(distance_m), step):
            block = np.column_stack([distance_m[i:i + step], roughness_m[i:i + step]])
            np.savetxt(f, block, fmt=("%.6f", "%.9e"), delimiter=",")


def read_truth_csv(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(distance_m, roughness_m) from a truth CSV; ValueError naming the file if malformed."""
    with open(path, encoding="ascii", errors="replace") as f:
        header = f.readline().strip()
        if header.replace(" ", "") != "distance_m,roughness_m":
            raise ValueError(f"{path}: first line must be 'distance_m,roughness_m', got {header!r}")
        try:
            data = np.loadtxt(f, delimiter=",", ndmin=2)
        except ValueError as exc:
            raise ValueError(f"{path}: malformed truth CSV: {exc}") from None
    if data.shape[0] < 2 or data.shape[1] != 2:
        raise ValueError(f"{path}: needs at least two rows of distance_m,roughness_m")
    d, r = data[:, 0], data[:, 1]
    if not (np.all(np.isfinite(data)) and np.all(np.diff(d) > 0)):
        raise ValueError(f"{path}: distance_m must increase strictly and values be finite")
    return d, r


class ScenarioRun:
    """Everything a scenario needs before its samples: profile, speed, route, GPS, sensor."""

    def __init__(self, scenario: Scenario) -> None:
        from sim.roughness import generate_profile

        self.scenario = scenario
        seed = scenario.run.seed
        rough_seed = scenario.roughness.seed if scenario.roughness.seed is not None else seed
        self.profile = generate_profile(roughness_spec(scenario), seed=rough_seed)
        self.speed = scenario.speed.build()
        self.options = model_options(scenario)
        acq = scenario.acquisition
        self.true_rate_hz = acq.sample_rate_hz * (1.0 + acq.clock_error_ppm * 1e-6)
        self.start_m = scenario.simulation.start_m
        self.end_m = scenario.end_m
        self.t_start = float(self.speed.time_to_distance(self.start_m))
        self.model_duration_s = float(self.speed.time_to_distance(self.end_m)) - self.t_start
        self.n_model = int(math.floor(self.model_duration_s * self.true_rate_hz + 1e-9)) + 1
        # lead-in: the vehicle at its start speed on smooth rail (zero response of the linear
        # model) for a whole number of samples before the roughness begins
        self.n_lead = int(round(scenario.simulation.lead_in_s * self.true_rate_hz))
        self.lead_s = self.n_lead / self.true_rate_hz
        self.v_start = float(self.speed.state(np.asarray(self.t_start))[1])
        self.lead_m = self.v_start * self.lead_s
        self.n_samples = self.n_lead + self.n_model
        self.duration_s = self.lead_s + self.model_duration_s
        self.start_utc_ns = scenario.run.start_utc_ns
        self.route = build_route(scenario.route, self.lead_m + scenario.run_length_m)
        self.run_speed = _RunSpeed(self.speed, self.t_start, self.lead_s, self.v_start)
        self.gps = synthesize_gps(scenario.gps, self.route, self.run_speed, self.duration_s, self.start_utc_ns,
                                  altitude_m=scenario.route.altitude_m, seed=seed)
        self.sensor = SensorModel(acq, seed=seed)

    def truth(self) -> tuple[np.ndarray, np.ndarray]:
        """(distance from the run's start [m], roughness at the contact [m]) on the profile's grid.

        With a lead-in, the smooth rail before the profile is zeros on the same grid.
        """
        x = np.asarray(self.profile.distance_m)
        sel = (x >= self.start_m - 1e-12) & (x <= self.end_m + 1e-12)
        xs = x[sel]
        d = xs - self.start_m + self.lead_m
        r = np.asarray(self.profile.contact_at(xs))
        if self.lead_m > 0:
            dx = float(x[1] - x[0])
            n0 = int(math.floor(self.lead_m / dx + 1e-9))
            d = np.concatenate([d[0] - dx * np.arange(n0, 0, -1), d])
            r = np.concatenate([np.zeros(n0), r])
        return d, r

    def chunks(self, chunk_s: float = CHUNK_S, warmup_s: float = WARMUP_S,
               progress: Callable[[float], None] | None = None) -> Iterator[SimChunk]:
        """The run's samples in chunks of about chunk_s: the lead-in, then the model's."""
        fs = self.true_rate_hz
        per = max(1, int(round(chunk_s * fs)))
        for k in range(0, self.n_lead, per):
            k_end = min(self.n_lead, k + per)
            n = k_end - k
            out = self.sensor.process(np.zeros(n))
            t = np.arange(k, k_end) / fs
            yield SimChunk(k, t, np.zeros(n), out.counts, out.clipped, self.v_start * t, np.full(n, self.v_start))
            if progress is not None:
                progress(n / fs)
        for c in self._model_chunks(chunk_s, warmup_s, progress):
            yield SimChunk(c.first_index + self.n_lead, c.time_s + self.lead_s, c.accel_mps2, c.counts, c.clipped,
                           c.position_m + self.lead_m, c.speed_mps)

    def _model_chunks(self, chunk_s: float, warmup_s: float,
                      progress: Callable[[float], None] | None) -> Iterator[SimChunk]:
        from sim.model import simulate

        sim_cfg = self.scenario.simulation
        if sim_cfg.model == "fast" or (sim_cfg.model == "auto" and sim_cfg.contact == "linear"):
            from sim.route_model import simulate_fast as simulate
        fs = self.true_rate_hz
        per = max(1, int(round(chunk_s * fs)))
        warm = int(round(warmup_s * fs))
        params = self.scenario.vehicle_track
        k = 0
        while k < self.n_model:
            k_end = min(self.n_model, k + per)
            k_w = max(0, k - warm)
            t_w = self.t_start + k_w / fs
            start = self.start_m if k_w == 0 else float(self.speed.state(t_w)[0])
            # past the chunk's end by TAIL_SAMPLES, so the model's decimation filter sees the
            # samples after the chunk's last one (its edge effect falls in the discarded tail)
            k_tail = k_end + TAIL_SAMPLES
            if k_tail >= self.n_model:
                end = self.end_m
            else:
                end = float(self.speed.state(self.t_start + k_tail / fs)[0])
            if end <= start:
                raise ScenarioError("speed: the vehicle stands still across a whole simulation chunk; "
                                    "use a speed table that keeps moving")
            res = simulate(self.profile, self.speed, params, sample_rate_hz=fs, start_m=start, end_m=end,
                           options=self.options)
            if k_w and abs(float(res.time_s[0]) - t_w) > 0.25 / fs:
                raise ScenarioError("speed: a simulation chunk starts inside a standstill (time is ambiguous)")
            lo, hi = k - k_w, k_end - k_w
            if len(res.accel_mps2) < hi:
                if k_end == self.n_model and len(res.accel_mps2) >= hi - 1:
                    hi = len(res.accel_mps2)  # float rounding at the very end
                    k_end = k_w + hi
                else:
                    raise RuntimeError(f"model returned {len(res.accel_mps2)} samples, needed {hi}")
            accel = np.asarray(res.accel_mps2[lo:hi])
            out = self.sensor.process(accel)
            yield SimChunk(k, np.arange(k, k_end) / fs, accel, out.counts, out.clipped,
                           np.asarray(res.position_m[lo:hi]) - self.start_m, np.asarray(res.speed_mps[lo:hi]))
            if progress is not None:
                progress((k_end - k) / fs)
            k = k_end


@dataclass(frozen=True)
class _RunSpeed:
    """The speed profile on the run's clock: t = 0 at the start of the lead-in, distance from there.

    During the lead-in (t < lead_s) the vehicle runs at v_start; then the scenario's
    profile from simulation.start_m on.
    """

    base: SpeedProfile
    t0: float
    lead_s: float
    v_start: float

    def state(self, t_s):
        t = np.asarray(t_s, float)
        s0 = float(np.asarray(self.base.state(np.asarray(self.t0))[0]))
        tb = np.maximum(t - self.lead_s, 0.0) + self.t0
        s, v, a = (np.asarray(x, float) for x in self.base.state(tb))
        lead = t < self.lead_s
        s = np.where(lead, self.v_start * t, self.v_start * self.lead_s + s - s0)
        v = np.where(lead, self.v_start, v)
        a = np.where(lead, 0.0, a)
        return s, v, a


def iter_scenario(scenario: Scenario, progress: Callable[[float], None] | None = None,
                  chunk_s: float = CHUNK_S) -> tuple[ScenarioRun, Iterator[SimChunk]]:
    """(setup, chunks): the run's fixed parts and a generator of its samples in chunks."""
    setup = ScenarioRun(scenario)
    return setup, setup.chunks(chunk_s=chunk_s, progress=progress)


def simulate_scenario(scenario: Scenario, progress: Callable[[float], None] | None = None,
                      chunk_s: float = CHUNK_S) -> SimRun:
    """Simulate the whole run into memory (use `write_scenario` for long runs)."""
    setup, chunks = iter_scenario(scenario, progress, chunk_s)
    parts = list(chunks)
    dist, rough = setup.truth()
    cat = lambda name: np.concatenate([getattr(p, name) for p in parts])  # noqa: E731
    return SimRun(
        scenario=scenario,
        counts=np.concatenate([p.counts for p in parts], axis=0),
        scale_mps2_per_count=setup.sensor.scale_mps2_per_count,
        sample_rate_hz=scenario.acquisition.sample_rate_hz,
        true_sample_rate_hz=setup.true_rate_hz,
        first_counter=scenario.acquisition.counter_start,
        time_s=cat("time_s"),
        position_m=cat("position_m"),
        speed_mps=cat("speed_mps"),
        accel_mps2=cat("accel_mps2"),
        clipped=np.sum([p.clipped for p in parts], axis=0),
        gps=setup.gps,
        truth_distance_m=dist,
        truth_roughness_m=rough,
        start_utc_ns=setup.start_utc_ns,
        lead_in_m=setup.lead_m,
    )


def write_scenario(scenario: Scenario, out_dir: str | os.PathLike,
                   progress: Callable[[float], None] | None = None, chunk_s: float = CHUNK_S) -> dict:
    """Simulate and write DIR/raw.mcap, DIR/truth.csv and DIR/route.geojson, streaming (bounded memory).

    Returns a small report: samples, duration, clipped counts, files.
    """
    import json

    os.makedirs(out_dir, exist_ok=True)
    setup, chunks = iter_scenario(scenario, progress, chunk_s)
    raw = os.path.join(out_dir, "raw.mcap")
    clipped = np.zeros(scenario.acquisition.n_channels, dtype=np.int64)
    n = 0

    def counting():
        nonlocal clipped, n
        for c in chunks:
            clipped = clipped + c.clipped
            n += len(c.counts)
            yield c

    meta = run_metadata(scenario, setup.sensor.scale_mps2_per_count, setup.lead_m)
    _write_stream(raw, meta, scenario, counting(), setup.gps, setup.start_utc_ns)
    truth = os.path.join(out_dir, "truth.csv")
    write_truth_csv(truth, *setup.truth())
    route = os.path.join(out_dir, "route.geojson")
    with open(route, "w", encoding="utf-8") as f:
        json.dump(setup.route.to_geojson(), f)
    return {"raw": raw, "truth": truth, "route": route, "samples": n, "duration_s": setup.duration_s,
            "length_m": setup.lead_m + scenario.run_length_m, "lead_in_m": setup.lead_m, "clipped": clipped.tolist(),
            "fixes": sum(1 for fx in setup.gps.fixes if fx.valid), "nmea_lines": len(setup.gps.lines),
            # when the first sentence of a fix has arrived, after the fix's own time: the
            # timeline places the fix there, so the GPS chainage lags by v x this
            "gps_first_sentence_delay_s": _first_sentence_delay_s(setup.gps)}


def _first_sentence_delay_s(gps: GpsTrack) -> float | None:
    for line in gps.lines:
        return float(line.receive_time_s - gps.fixes[line.fix_index].time_s)
    return None


def _write_stream(path, meta: rawlog.RunMetadata, scenario: Scenario, chunks: Iterator[SimChunk], gps: GpsTrack,
                  start_utc_ns: int) -> None:
    """Write accel blocks and GPS in reception order, as the daemon would have received them."""
    acq = scenario.acquisition
    fs = acq.sample_rate_hz * (1.0 + acq.clock_error_ppm * 1e-6)
    bs = acq.block_samples
    lines = gps.lines
    fixes = gps.fixes
    li = 0
    mono0_ns = int(MONOTONIC_BASE_S * 1e9)
    to_ns = lambda t: int(round(t * 1e9))  # noqa: E731
    # every timestamp of a simulated file on the scenario's clock, the metadata's too
    with rawlog.RawWriter(path, meta, flush_interval_s=None, start_time_ns=start_utc_ns) as w:

        def write_lines_until(t_s: float) -> None:
            nonlocal li
            while li < len(lines) and lines[li].receive_time_s <= t_s:
                line = lines[li]
                rt = to_ns(line.receive_time_s)
                w.write_nmea(line.text, mono0_ns + rt, start_utc_ns + rt, source="sim-gps")
                nxt = lines[li + 1].fix_index if li + 1 < len(lines) else -1
                if nxt != line.fix_index and fixes[line.fix_index].valid:  # the fix's last sentence is in
                    fx = fixes[line.fix_index]
                    w.write_fix(fx.lat_deg, fx.lon_deg, fx.utc_ns, start_utc_ns + rt, altitude_m=fx.altitude_m)
                li += 1

        pending = np.zeros((0, acq.n_channels), dtype=np.int16)
        pending_first = acq.counter_start
        next_index = 0
        for chunk in chunks:
            counts = np.concatenate([pending, chunk.counts]) if len(pending) else chunk.counts
            base = next_index - len(pending)
            next_index = chunk.first_index + len(chunk.counts)
            full = (len(counts) // bs) * bs
            for j in range(0, full, bs):
                k_last = base + j + bs - 1
                t_rx = k_last / fs + acq.latency_s
                write_lines_until(t_rx)
                rx = to_ns(t_rx)
                w.write_accel(acq.counter_start + base + j, counts[j:j + bs], mono0_ns + rx, start_utc_ns + rx)
            pending = counts[full:]
            pending_first = acq.counter_start + base + full
        if len(pending):
            t_rx = (next_index - 1) / fs + acq.latency_s
            write_lines_until(t_rx)
            rx = to_ns(t_rx)
            w.write_accel(pending_first, pending, mono0_ns + rx, start_utc_ns + rx)
        write_lines_until(math.inf)
