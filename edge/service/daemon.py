"""The edge daemon: sources -> pipeline -> storage (+ upload), supervised, for months.

Threads (each loop body guarded: nothing a sensor, a file or the network sends can
end a thread; errors are counted, logged and shown in the status):

- ``adc``: the ADC source (`drivers.adc_source.AdcSource`, opened by kind through
  its registry: CAN on any python-can bus, or the serial line) into the
  bounded ADC queue. When the queue is full the newest block is dropped; its
  counter range is remembered, the sections it falls in are flagged
  ``queue-overflow`` and the count is in the status and the log.
- ``gps``: `drivers.nmea.NmeaReader` (its own bounded queues).
- ``pipeline``: `edge.pipeline` (timeline -> derivation -> records); it sends
  WATCHDOG=1 from its own loop, so a wedged pipeline stops the heartbeats and
  systemd restarts the service.
- ``storage``: raw MCAP, summaries, quota (`edge.storage`), fed by a bounded queue:
  a slow disk fills that queue (raw blocks then dropped and counted) but never
  stalls the readers. Summary records are never dropped.
- ``upload``: `edge.upload.Uploader.run` when ``[upload]`` is configured.
- ``status``: `edge.status.StatusServer`.

Time: every receive time given to the pipeline and the raw file passes through
`TimeScale`; outside the simulator it is the identity. The simulated tram plays
its run `speedup` times faster than real time, so the daemon sees its clock run
`speedup` times faster: the recording and the derivation look exactly as if the
run had been played in real time.
"""

from __future__ import annotations

import collections
import dataclasses
import datetime as _dt
import logging
import os
import signal
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from edge.core.utc import utc_iso
from edge.formats import rawlog
from edge.service import memory
from edge.service.config import DaemonConfig, check_identifier
from edge.service.sdnotify import Notifier
from edge.service.status import StatusServer
from edge.service.storage import Quota, RawStore, SummaryStore, recover_data_dir

if TYPE_CHECKING:  # types only: the uploader is imported when one is configured, the NMEA reader at open
    from drivers.nmea import Fix
    from edge.upload import Outbox, Uploader

LOG = logging.getLogger("roughlog.daemon")

MAX_ERRORS_KEPT = 20
STATUS_EVERY_S = 10.0
RAW_STATUS_EVERY_S = 30.0
QUOTA_EVERY_S = 2.0
#: longest pause of raw recording after repeated write errors while the quota sees room (s)
RAW_BACKOFF_MAX_S = 8.0
READY_WAIT_S = 10.0
#: how often the storage loop gives malloc's free pages back to the system (see edge.memory)
TRIM_EVERY_S = 5.0


class SignalFlag:
    """SIGTERM/SIGINT noted for the main loop, with no lock taken in the handler.

    A handler runs on the main thread between two bytecodes, and the main thread may then
    be inside ``threading.Event.wait`` holding that Event's lock: a handler that calls
    ``Event.set()`` waits for a lock its own thread holds, for ever (seen: a daemon that
    ignored SIGTERM until SIGKILL). The handler only records the signal; the loops that
    wait poll `signum` at their timeout. Use as a context manager (restores the old handlers).
    """

    def __init__(self, signals: tuple = (signal.SIGTERM, signal.SIGINT)) -> None:
        self.signals = signals
        self.signum: int | None = None
        self._old: dict = {}

    def handler(self, signum: int, frame: Any) -> None:
        self.signum = signum  # a plain store: no lock, no allocation beyond the int

    def __bool__(self) -> bool:
        return self.signum is not None

    def install(self) -> "SignalFlag":
        self._old = {s: signal.signal(s, self.handler) for s in self.signals}
        return self

    def restore(self) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)
        self._old = {}

    def __enter__(self) -> "SignalFlag":
        return self.install()

    def __exit__(self, *exc: Any) -> None:
        self.restore()


class TimeScale:
    """Maps host monotonic time to the daemon's time: t0 + (t - t0) * speedup."""

    def __init__(self, speedup: float = 1.0, t0_s: float | None = None) -> None:
        self.speedup = float(speedup)
        self.t0_s = time.monotonic() if t0_s is None else float(t0_s)

    def __call__(self, t_s: float) -> float:
        if self.speedup == 1.0:
            return t_s
        return self.t0_s + (t_s - self.t0_s) * self.speedup

    def array(self, t_s) -> np.ndarray:
        t = np.asarray(t_s, dtype=np.float64)
        return t if self.speedup == 1.0 else self.t0_s + (t - self.t0_s) * self.speedup

    def now(self) -> float:
        return self(time.monotonic())


class BoundedQueue:
    """A FIFO of fixed capacity: `put` refuses (and counts) when full; `put_always` never refuses."""

    def __init__(self, capacity: int) -> None:
        self.capacity = int(capacity)
        self._q: collections.deque = collections.deque()
        self._cond = threading.Condition()
        self.dropped = 0
        self.high_water = 0

    def put(self, item: Any) -> bool:
        with self._cond:
            if len(self._q) >= self.capacity:
                self.dropped += 1
                return False
            self._q.append(item)
            self.high_water = max(self.high_water, len(self._q))
            self._cond.notify()
            return True

    def put_always(self, item: Any) -> None:
        # for the rare, small, precious items (summary records): bounded by the
        # section rate, not by the sample rate
        with self._cond:
            self._q.append(item)
            self._cond.notify()

    def get_all(self, timeout_s: float, max_items: int = 1 << 30) -> list:
        with self._cond:
            if not self._q and timeout_s > 0:
                self._cond.wait(timeout_s)
            n = min(len(self._q), max_items)
            return [self._q.popleft() for _ in range(n)]

    def __len__(self) -> int:
        return len(self._q)


def _utc_iso(t_s: float | None) -> str | None:
    return utc_iso(t_s, 3)


def default_run_id(vehicle_id: str | None) -> str:
    """``<vehicle>-<UTC start>``: unique per start, and carrying the date the uploader files it under."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    # 2 random bytes, as uuid4().hex[:4] gave, without uuid's import (start-up: docs/performance.md)
    return f"{vehicle_id or 'roughlog'}-{stamp}-{os.urandom(2).hex()}"


# ---------------------------------------------------------------------------
# Sources


class AdcInput:
    """The configured ADC: a `drivers.adc_source.AdcSource` opened by kind through the
    registry (``[sources.adc] kind``), on the daemon's time base; `read(timeout) ->
    [SampleBlock]`, `close()`, counters (`totals()`), `last_error`."""

    def __init__(self, config: DaemonConfig, timescale: TimeScale, bus: Any = None) -> None:
        from drivers.adc_source import AdcSource, open_adc_source
        from drivers.types import AdcConfig as WireAdcConfig

        a = config.adc
        self.kind = a.kind
        self.timescale = timescale
        n_channels = max(c.id for c in config.channels) + 1
        scale = next((c.scale_mps2_per_count for c in config.channels if c.scale_mps2_per_count), None)
        # What the configuration says the ADC is. The decoder is given it only when the
        # scale is configured too: otherwise it waits for the ADC's own configuration frame
        # (its heartbeat) rather than decode counts with a guessed scale.
        expected = WireAdcConfig(adc_id=a.adc_id, sample_rate_hz=a.sample_rate_hz, n_channels=n_channels,
                                 scale_mps2_per_count=scale or 1.0)
        self.expected = expected
        self.source: AdcSource = open_adc_source(a.kind, adc_id=a.adc_id, config=expected if scale else None,
                                                 time_map=timescale.array, **_adc_transport(a, bus))
        self.description = self.source.description
        self.counters = self.source.counters
        self.source.start()

    @property
    def is_open(self) -> bool:
        return self.source.is_open

    @property
    def state(self) -> str:
        """The transport's state for the status: ``open``, ``not open``, ``silent``, ``link down``."""
        return self.source.transport_state

    @property
    def last_error(self) -> str | None:
        return self.source.last_error

    def totals(self) -> Any:
        """The decoder's and the transport's counters together (`DriverCounters`)."""
        return self.source.totals()

    @property
    def source_overflow(self) -> int:
        return int(self.source.totals().buffer_overflow)

    @property
    def adc_config(self):
        return self.source.config or self.expected

    def read(self, timeout_s: float) -> list:
        return self.source.read(timeout_s)

    def close(self) -> list:
        """Stop the driver; return the blocks its decoder still held."""
        return self.source.close()


def _adc_transport(adc: Any, bus: Any) -> dict:
    """The registry's transport options for the ``[sources.adc]`` table (docs/config.md)."""
    if adc.kind == "serial":
        return {"port": adc.serial.port, "baud": adc.serial.baud}
    options = dict(adc.can.options)
    options.setdefault("fd", adc.can.fd)
    if adc.can.bitrate is not None:
        options.setdefault("bitrate", adc.can.bitrate)
    return {"interface": adc.can.interface, "channel": adc.can.channel, "bus_options": options, "bus": bus}


class GpsInput:
    def __init__(self, config: DaemonConfig, timescale: TimeScale) -> None:
        from drivers.nmea import NmeaReader

        self.port = config.gps.port
        self.timescale = timescale
        self.reader = NmeaReader(config.gps.port, config.gps.baud, capacity=config.queues.gps_fixes * 8)
        self.reader.start()
        self.last_fix: Fix | None = None

    @property
    def is_open(self) -> bool:
        return bool(self.reader.reader.is_open)

    @property
    def last_error(self) -> str | None:
        return self.reader.reader.last_error

    def read(self) -> tuple[list, list]:
        fixes = self.reader.get_fixes()
        sentences = self.reader.get_sentences()
        if self.timescale.speedup != 1.0:
            fixes = [dataclasses.replace(f, receive_monotonic_s=self.timescale(f.receive_monotonic_s)) for f in fixes]
            sentences = [(self.timescale(t), s) for t, s in sentences]
        if fixes:
            self.last_fix = fixes[-1]
        return fixes, sentences

    def close(self) -> None:
        self.reader.stop()


# ---------------------------------------------------------------------------


class Daemon:
    """The daemon, built from a validated `DaemonConfig`.

    Parameters:
        config: the configuration (`edge.config.load_config`).
        run_id: identifies this start's files and records (default `default_run_id`).
        speedup: >1 only for the simulated tram (see `TimeScale`).
        adc_bus: an already-open python-can bus for the ADC (the simulator's
            in-process virtual bus); None opens the configured one.
        notifier: the sd_notify channel (default from the environment).
        metadata_extra: stored in every raw file's metadata (e.g. the scenario).
        stop_when: optional callable polled by the pipeline; True means the
            sources are finished (the simulated run has been played), so the
            daemon drains and stops by itself.
    """

    def __init__(self, config: DaemonConfig, *, run_id: str | None = None, speedup: float = 1.0,
                 adc_bus: Any = None, notifier: Notifier | None = None,
                 metadata_extra: dict | None = None, stop_when: Callable[[], bool] | None = None,
                 source_label: str = "daemon") -> None:
        self.config = config
        # checked before anything is created: it becomes file names and log lines
        self.run_id = check_identifier("run_id", run_id or default_run_id(config.vehicle_id))
        self.timescale = TimeScale(speedup)
        self.notifier = notifier or Notifier()
        self._adc_bus = adc_bus
        self._metadata_extra = dict(metadata_extra or {})
        self._stop_when = stop_when
        self._source_label = source_label
        self.stop_event = threading.Event()
        self.signalled: SignalFlag | None = None  # set by run_until_signal
        self._sources_done = threading.Event()
        self._pipeline_done = threading.Event()
        self._storage_done = threading.Event()
        self._errors: collections.deque = collections.deque(maxlen=MAX_ERRORS_KEPT)
        self._error_count = 0
        self._lock = threading.Lock()
        self.started_monotonic_s = time.monotonic()
        self.state = "starting"
        self.adc_q = BoundedQueue(config.queues.adc_blocks)
        self.store_q = BoundedQueue(config.queues.storage_items)
        # counter ranges dropped on the ADC queue (bounded), to flag their sections
        self._overflow_ranges: collections.deque = collections.deque(maxlen=4096)
        self._overflow_utc: collections.deque = collections.deque(maxlen=4096)
        self.samples_dropped_queue = 0
        self.raw_dropped = 0
        self.raw_skipped_full = 0
        # valid ADC samples of the blocks counted in raw_dropped or raw_skipped_full: what the
        # raw files miss, in samples (bench/soak.py adds the decoded samples up with it)
        self.raw_samples_not_recorded = 0
        # closed files the outbox could not take (its state is on the data disk), to retry
        self._unqueued: collections.deque = collections.deque(maxlen=4096)
        self.sections_done = 0
        self.sections_overflow = 0
        self.records_written = 0
        self.records_duplicate = 0
        self.records_pending: collections.deque = collections.deque(maxlen=100000)
        self.records_lost = 0
        self.summary_write_errors = 0
        self.raw_write_errors = 0
        self._raw_hold_until = 0.0  # monotonic s: raw recording paused after a write error until then
        self._raw_backoff_s = 0.0
        self._raw_key: tuple | None = None
        self._raw_early: collections.deque = collections.deque(maxlen=4096)
        self._scale_override = next((c.scale_mps2_per_count for c in config.channels
                                     if c.scale_mps2_per_count is not None), None)
        self._rate_hist: collections.deque = collections.deque(maxlen=512)  # > 10 s of blocks
        self._chainage_m: float | None = None
        self._threads: list[threading.Thread] = []
        self.adc: AdcInput | None = None
        self.gps: GpsInput | None = None
        self.pipeline = None
        # set by the pipeline thread once it has built the first pipeline (or refused it):
        # READY does not wait for it (docs/performance.md, start-up)
        self.pipeline_built = threading.Event()
        self._pipeline_key: tuple | None = None
        self._pipeline_refused: tuple | None = None
        self._utc_offset_s: float | None = None
        self._utc_offsets: collections.deque = collections.deque(maxlen=64)
        self.raw: RawStore | None = None
        self.summaries: SummaryStore | None = None
        self.quota: Quota | None = None
        self.outbox: Outbox | None = None
        self.uploader: Uploader | None = None
        self.status_server: StatusServer | None = None
        self.recovery: list = []
        self.last_records: collections.deque = collections.deque(maxlen=64)
        self.on_record: Callable[[dict], None] | None = None
        self.malloc_tuned = False
        self.pipeline_resident_bytes = 0
        self.trims = 0
        self.trim_cpu_s = 0.0

    # -- errors -------------------------------------------------------------
    def error(self, text: str) -> None:
        with self._lock:
            self._error_count += 1
            self._errors.append(f"{time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())} {text}")
        LOG.error("%s", text)

    # -- start --------------------------------------------------------------
    def start(self) -> None:
        cfg = self.config
        st = cfg.storage
        # before any thread of ours exists: fixed malloc tunables, whatever the environment
        # (a flat RSS for months; edge.memory says why). No glibc: nothing to tune.
        self.malloc_tuned = memory.tune_malloc()
        # 0. what would refuse the start, checked before anything is created on disk
        if cfg.upload is not None:
            from edge.upload import Uploader

            Uploader.preflight(cfg.upload, cfg.vehicle_id or "")
        StatusServer(cfg.status.socket, self.status).preflight()
        for d in (st.data_dir, st.raw_dir, st.summaries_dir):
            d.mkdir(parents=True, exist_ok=True)
        # 1. recover what a power cut left unfinished, before anything new is written
        self.recovery = recover_data_dir(st)
        for r in self.recovery:
            (LOG.warning if r.torn or r.result == "failed" else LOG.info)("%s", r.describe())
            if r.result == "failed":
                self.error(r.describe())
        # 2. the outbox and uploader (a bad token file refuses the start: see edge.upload)
        if cfg.upload is not None:
            from edge.upload import DEFAULT_OUTBOX_DIRNAME, Outbox, Uploader

            self.outbox = Outbox(st.data_dir / DEFAULT_OUTBOX_DIRNAME)
            try:
                self.uploader = Uploader(cfg.upload, self.outbox, cfg.vehicle_id or "")
            except Exception:
                self.outbox.close()
                raise
            self.outbox.scan([st.summaries_dir, st.raw_dir], send_raw=cfg.upload.send_raw)
        self.quota = Quota(st, is_uploaded=self._is_uploaded, log=LOG.warning, on_deleted=self._forget)
        self.quota.enforce()
        # 3. storage
        self.summaries = SummaryStore(st.summaries_dir, self.run_id, on_closed=self._closed_file)
        # 4. status socket
        self.status_server = StatusServer(cfg.status.socket, self.status, log=LOG.warning)
        self.status_server.start()
        # 5. sources
        self.adc = AdcInput(cfg, self.timescale, bus=self._adc_bus)
        self.gps = GpsInput(cfg, self.timescale) if cfg.gps.enabled else None
        self.raw = RawStore(st, self.run_id, self._raw_metadata(self.adc.adc_config), on_closed=self._closed_file)
        # the pipeline is built by the pipeline thread, after READY, while the ADC thread
        # already receives: its blocks wait in adc_q (bounded; ~0.1 s of numpy work, no
        # heavy import since edge.core.dsp: the frames do not outlive the receive-time
        # window, which a 1 s scipy.signal import there once made them do at load 20);
        # docs/performance.md, start-up
        # 6. threads
        for name, target in (("adc", self._adc_loop), ("pipeline", self._pipeline_loop),
                             ("storage", self._storage_loop)):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        if self.uploader is not None:
            t = threading.Thread(target=self._upload_loop, name="upload", daemon=True)
            t.start()
            self._threads.append(t)
        # READY once the sources are open (or after READY_WAIT_S, saying which is not:
        # the drivers keep retrying, and a missing sensor must not make systemd kill us)
        t_end = time.monotonic() + READY_WAIT_S
        while time.monotonic() < t_end and not self._sources_open() and not self.stop_event.is_set() \
                and not self.signalled:
            time.sleep(0.02)
        self.state = "running"
        self.notifier.ready(self._status_line())
        LOG.info("roughlog daemon running: run %s, ADC %s (%s), GPS %s (%s), data %s", self.run_id,
                 self.adc.description, "open" if self.adc.is_open else "NOT open",
                 cfg.gps.port if self.gps else "disabled",
                 ("open" if self.gps.is_open else "NOT open") if self.gps else "-", st.data_dir)

    def _sources_open(self) -> bool:
        return bool(self.adc and self.adc.is_open and (self.gps is None or self.gps.is_open))

    def _raw_metadata(self, adc_config) -> rawlog.RunMetadata:
        from edge.core.provenance import vehicle_track_values

        cfg = self.config
        chans = {c.id: c for c in cfg.channels}
        per_channel = {i: c.scale_mps2_per_count for i, c in chans.items()}  # None: the ADC's own scale
        n = int(adc_config.n_channels)
        scales = tuple(float(per_channel.get(i) or adc_config.scale_mps2_per_count) for i in range(n))
        return rawlog.RunMetadata(
            sample_rate_hz=float(adc_config.sample_rate_hz), scale_mps2_per_count=scales,
            vehicle_id=cfg.vehicle_id, sensor_id=None, run_id=self.run_id, source=self._source_label,
            channels=tuple(rawlog.ChannelInfo(i, chans[i].axle_box if i in chans else None,
                                              chans[i].side if i in chans else None,
                                              chans[i].sensor_id if i in chans else None) for i in range(n)),
            accel_encoding=cfg.storage.accel_encoding,
            # the vehicle-track it derives with, so that a replay uses the same (edge.core.provenance)
            extra={"config": cfg.source, "vehicle_track": vehicle_track_values(cfg.derivation.vehicle_track),
                   **({"anti_alias": cfg.adc.anti_alias.to_mapping()} if cfg.adc.anti_alias is not None else {}),
                   **self._metadata_extra})

    def _make_pipeline(self, sample_rate_hz: float, n_channels: int):
        from edge.core.pipeline import ChannelMeta, Pipeline, PipelineConfig, PipelineMeta
        from edge.core.timeline import TimelineConfig

        cfg = self.config
        sensor = next((c.sensor_id for c in cfg.channels if c.sensor_id), None)
        meta = PipelineMeta(vehicle_id=cfg.vehicle_id, sensor_id=sensor, run_id=self.run_id,
                            channels=tuple(ChannelMeta(c.id, c.axle_box, c.side) for c in cfg.channels))
        pcfg = PipelineConfig(derivation=cfg.derivation,
                              timeline=TimelineConfig(min_rate_hz=cfg.min_sample_rate_hz),
                              anti_alias=cfg.adc.anti_alias)
        return Pipeline(meta, sample_rate_hz, n_channels, pcfg, route=cfg.route)

    def _pipeline_for(self, block):
        """The pipeline for this block's (or ADC config's) rate and channel count, rebuilt when they change."""
        key = (float(block.sample_rate_hz), int(block.n_channels))
        if self.pipeline is not None and self._pipeline_key == key:
            return self.pipeline
        if self._pipeline_refused == key:
            return None
        if self.pipeline is not None:
            LOG.warning("the ADC now says %g Hz x %d channels (was %g Hz x %d): sections in progress are "
                        "closed and a new derivation starts", key[0], key[1], *self._pipeline_key)
            self._take(self.pipeline.flush())
        try:
            self.pipeline = self._make_pipeline(*key)
            # its buffers resident now, not as the run first reaches into them (a slow RSS
            # creep of up to their size otherwise: edge.service.memory.prefault)
            self.pipeline_resident_bytes = memory.prefault(self.pipeline)
            self._pipeline_key = key
            self._pipeline_refused = None
        except ValueError as exc:
            # e.g. an ADC configured below the method's minimum rate: keep recording
            # the raw data, derive nothing from it, say why (once per configuration)
            self.pipeline = None
            self._pipeline_refused = key
            self.error(f"derivation refused for the ADC's {key[0]:g} Hz x {key[1]} channels: {exc}; "
                       f"raw data is still recorded")
        return self.pipeline

    # -- outbox hooks --------------------------------------------------------
    def _closed_file(self, path: Path) -> None:
        if self.outbox is not None:
            try:
                self.outbox.add(path)
            except Exception as exc:  # noqa: BLE001 - retried from the storage loop (_queue_unqueued)
                # the outbox's state lives on the data disk: full, it cannot take the file
                # (found by bench/soak.py: every summaries file closed while the disk was
                # full waited for the next start's scan, not uploaded for the rest of the run)
                if len(self._unqueued) == self._unqueued.maxlen:
                    LOG.warning("outbox: %s waits for the next start's scan (more than %d files to queue)",
                                self._unqueued[0].name, self._unqueued.maxlen)
                self._unqueued.append(path)
                self.error(f"outbox: could not queue {path.name}: {exc}; retried when there is room")

    def _queue_unqueued(self) -> None:
        """Queue the closed files the outbox could not take (a full disk), oldest first, until
        one fails again."""
        while self._unqueued and self.outbox is not None:
            path = self._unqueued[0]
            if path.exists():
                try:
                    self.outbox.add(path)
                except Exception:  # noqa: BLE001 - still no room: the next pass tries again
                    return
                LOG.info("outbox: %s queued after the disk had room again", path.name)
            self._unqueued.popleft()  # queued, or gone (a raw file the quota deleted)

    def _is_uploaded(self, path: Path) -> bool:
        return bool(self.outbox is not None and self.outbox.is_uploaded(path))

    def _forget(self, path: Path) -> None:
        if self.outbox is not None:
            self.outbox.forget(path)

    # -- threads --------------------------------------------------------------
    def _adc_loop(self) -> None:
        assert self.adc is not None
        while not self.stop_event.is_set():
            try:
                for b in self.adc.read(0.05):
                    self._offer_block(b)
            except Exception as exc:  # noqa: BLE001 - never die of what the bus sent
                self.error(f"adc: {type(exc).__name__}: {exc}")
                time.sleep(0.1)
        try:
            # what the driver has received is in flight: take it before closing
            for _ in range(1000):
                blocks = self.adc.read(0.0)
                if not blocks:
                    break
                for b in blocks:
                    self._offer_block(b)
            for b in self.adc.close():
                self._offer_block(b)
        except Exception as exc:  # noqa: BLE001
            self.error(f"adc: closing: {exc}")
        if self.gps is not None:
            try:
                self.gps.close()
            except Exception as exc:  # noqa: BLE001
                self.error(f"gps: closing: {exc}")
        self._sources_done.set()

    def _offer_block(self, block) -> None:
        if self._scale_override is not None and block.scale_mps2_per_count != self._scale_override:
            # the sensor's own calibration (channels[].scale_mps2_per_count) replaces the ADC's
            block = dataclasses.replace(block, scale_mps2_per_count=self._scale_override)
        if not self.adc_q.put(block):
            self._overflow_ranges.append((block.first_counter, block.end_counter))
            self.samples_dropped_queue += block.n_samples
            if self.adc_q.dropped in (1, 10, 100, 1000) or self.adc_q.dropped % 10000 == 0:
                self.error(f"adc queue overflow: {self.adc_q.dropped} blocks ({self.samples_dropped_queue} samples) "
                           f"dropped so far; the sections they fall in are flagged queue-overflow")

    def _pipeline_loop(self) -> None:
        assert self.adc is not None
        # first the pipeline for the ADC's configuration (rebuilt if its blocks say otherwise),
        # before any fix or block is taken: they wait in their queues meanwhile
        try:
            self._pipeline_for(self.adc.adc_config)
        except Exception as exc:  # noqa: BLE001 - the raw data is still recorded
            self.error(f"pipeline: building: {type(exc).__name__}: {exc}")
        self.pipeline_built.set()
        next_dog = 0.0
        next_status = time.monotonic() + STATUS_EVERY_S
        dog_every = self.notifier.watchdog_interval_s or 5.0
        finishing = False
        while True:
            now = time.monotonic()
            if now >= next_dog:
                self.notifier.watchdog()
                next_dog = now + dog_every
            if now >= next_status:
                self.notifier.status(self._status_line())
                self.store_q.put(("status", self.status()))
                next_status = now + STATUS_EVERY_S
            try:
                blocks = self.adc_q.get_all(0.05)
                fixes, sentences = self.gps.read() if self.gps is not None else ([], [])
                log_ns = time.time_ns()
                for t_s, text in sentences:
                    if not self.store_q.put(("nmea", t_s, text, log_ns)):
                        self.raw_dropped += 1
                for f in fixes:
                    self._note_fix(f)
                    if self.pipeline is not None:
                        self._guarded(self.pipeline.push_fix, f)
                    if f.valid and np.isfinite(f.lat_deg) and np.isfinite(f.lon_deg):
                        if not self.store_q.put(("fix", f, log_ns)):
                            self.raw_dropped += 1
                for b in blocks:
                    self._note_rate(b)
                    self._note_overflow(b)
                    pipeline = self._pipeline_for(b)
                    if pipeline is not None:
                        self._guarded(pipeline.push_block, b)
                    if not self.store_q.put(("block", b, log_ns)):
                        self.raw_dropped += 1
                        self.raw_samples_not_recorded += int(np.count_nonzero(b.valid))
            except Exception as exc:  # noqa: BLE001 - a bad block must not end the measurement
                self.error(f"pipeline: {type(exc).__name__}: {exc}")
            if not self.stop_event.is_set() and self._stop_when is not None and self._stop_when():
                LOG.info("the sources have finished: draining and stopping")
                self.stop_event.set()
            if self.stop_event.is_set() and self._sources_done.is_set() and not len(self.adc_q):
                if finishing:
                    break
                finishing = True  # one more pass for what the readers flushed at close
        if self.pipeline is not None:
            self._guarded(self.pipeline.flush)
        self._pipeline_done.set()

    def _guarded(self, fn, *args) -> None:
        """Call a pipeline input; take its records; an exception is counted, logged, survived."""
        try:
            self._take(fn(*args))
        except Exception as exc:  # noqa: BLE001 - what one block or fix holds must not end the measurement
            self.error(f"pipeline: {getattr(fn, '__name__', 'call')}: {type(exc).__name__}: {exc}")

    def _note_fix(self, fix) -> None:
        # UTC <-> daemon monotonic offset, as the timeline takes it (least-delayed fix)
        if fix.valid and np.isfinite(fix.utc_s) and np.isfinite(fix.receive_monotonic_s):
            self._utc_offsets.append(float(fix.utc_s) - float(fix.receive_monotonic_s))
            self._utc_offset_s = max(self._utc_offsets)

    def _note_rate(self, block) -> None:
        self._rate_hist.append((block.receive_monotonic_s, int(np.count_nonzero(block.valid))))

    def measured_rate_hz(self) -> float | None:
        h = list(self._rate_hist)
        if len(h) < 3:
            return None
        t_end = h[-1][0]
        window = [x for x in h if x[0] >= t_end - 10.0]
        if len(window) < 3 or window[-1][0] <= window[0][0]:
            return None
        return sum(n for _, n in window[1:]) / (window[-1][0] - window[0][0])

    def _note_overflow(self, block) -> None:
        # A dropped range ends where a later block starts: at that point the pipeline
        # knows the host time of the gap; remember it to flag the sections over it.
        while self._overflow_ranges and self._overflow_ranges[0][1] <= block.first_counter:
            c0, c1 = self._overflow_ranges.popleft()
            if self._utc_offset_s is not None:
                # the gap ends at this block's first sample and is at most the dropped
                # samples long before it (in UTC, via the GPS offset)
                t1 = block.receive_monotonic_s - block.n_samples / block.sample_rate_hz + self._utc_offset_s
                t0 = t1 - (c1 - c0) / block.sample_rate_hz - 0.5
                self._overflow_utc.append((t0, t1 + 0.5))

    def _take(self, records: list[dict]) -> None:
        for rec in records:
            self._flag_overflow(rec)
            self.store_q.put_always(("record", rec))
            self.sections_done += 1
            self.last_records.append(rec)
            if rec.get("chainage_end_m") is not None:
                self._chainage_m = rec["chainage_end_m"]
            if self.on_record is not None:
                try:
                    self.on_record(rec)
                except Exception:  # noqa: BLE001 - a progress printer must not stop the pipeline
                    pass

    def _flag_overflow(self, rec: dict) -> None:
        if not self._overflow_utc:
            return
        t0, t1 = _parse_utc(rec.get("time_start_utc")), _parse_utc(rec.get("time_end_utc"))
        if t0 is None or t1 is None:
            return
        if any(a <= t1 and b >= t0 for a, b in self._overflow_utc):
            q = list(rec.get("quality") or [])
            if "queue-overflow" not in q:
                q.append("queue-overflow")
            rec["quality"] = q
            disc = dict(rec.get("segments_discarded") or {})
            missing = disc.pop("missing-samples", 0)
            if missing:
                disc["queue-overflow"] = disc.get("queue-overflow", 0) + missing
            rec["segments_discarded"] = disc
            self.sections_overflow += 1

    def _storage_loop(self) -> None:
        assert self.raw is not None and self.summaries is not None and self.quota is not None  # made by start() before the storage thread
        next_quota = 0.0
        next_trim = time.monotonic() + TRIM_EVERY_S
        summary_opened = time.monotonic()
        while True:
            items = self.store_q.get_all(0.2, max_items=4096)
            for item in items:
                try:
                    self._store(item)
                except Exception as exc:  # noqa: BLE001 - a failing disk must not end the daemon
                    self.error(f"storage: {item[0]}: {type(exc).__name__}: {exc}")
            now = time.monotonic()
            try:
                if self.records_pending:
                    self._retry_pending()
                if now >= next_quota:
                    self.quota.enforce(open_raw=self.raw.path, margin_bytes=self.config.storage.chunk_size_bytes)
                    next_quota = now + QUOTA_EVERY_S
                try:
                    if self.raw.path is not None and not self._raw_recording():
                        self.raw.rotate()  # close the file cleanly while recording is paused
                    self.raw.sync()
                except OSError as exc:
                    self._raw_write_failed(exc)
                self._storage_repair(now)
                if now - summary_opened >= self.config.storage.rotate_interval_s:
                    self.summaries.rotate()
                    summary_opened = now
                if now >= next_trim:
                    # the threads' freed fragments back to the system, so they do not
                    # add up in the RSS over hours (its CPU is counted: status memory.trim_cpu_s)
                    t_cpu = time.thread_time()
                    memory.trim()
                    self.trim_cpu_s += time.thread_time() - t_cpu
                    self.trims += 1
                    next_trim = now + TRIM_EVERY_S
            except Exception as exc:  # noqa: BLE001
                self.error(f"storage: {type(exc).__name__}: {exc}")
                time.sleep(0.2)
            if self._pipeline_done.is_set() and not len(self.store_q) and not items:
                break
        for closer, what in ((self.raw.close, "raw file"), (self.summaries.close, "summaries file")):
            try:
                closer()
            except Exception as exc:  # noqa: BLE001
                self.error(f"storage: closing the {what}: {exc}")
        if self.records_pending:
            self._retry_pending()
        if self.records_pending:
            self.records_lost += len(self.records_pending)  # the status and the log say it as it is
            self.error(f"storage: {len(self.records_pending)} summary records could not be written at stop: LOST")
        self._storage_done.set()

    def _storage_repair(self, now: float) -> None:
        """After a write error: resume raw recording once the quota sees space and the back-off
        has passed, rewrite the raw files given up into valid MCAP, close set-aside summaries."""
        assert self.raw is not None and self.summaries is not None and self.quota is not None  # made by start() before the storage thread
        if self._raw_hold_until and now >= self._raw_hold_until and self.quota.state.raw_recording:
            self._raw_hold_until = 0.0
            LOG.warning("storage: raw recording resumes after the write error")
        if self.raw.broken and self.quota.state.raw_recording and not self._raw_hold_until:
            for r in self.raw.salvage():
                (LOG.info if r.result != "failed" else LOG.warning)("storage: %s", r.describe())
        if self.summaries.damaged:
            self.summaries.repair()
        if self._unqueued:
            self._queue_unqueued()

    def _raw_recording(self) -> bool:
        assert self.quota is not None  # made by start() before the storage thread
        return self.quota.state.raw_recording and not self._raw_hold_until

    def _raw_write_failed(self, exc: OSError) -> None:
        """A raw write failed (ENOSPC, EIO): give the file up (kept for salvage), pause raw recording."""
        assert self.raw is not None and self.quota is not None  # made by start() before the storage thread
        self.raw_write_errors += 1
        self.raw.abandon()
        now = time.monotonic()
        self._raw_backoff_s = min(RAW_BACKOFF_MAX_S, max(QUOTA_EVERY_S, self._raw_backoff_s * 2))
        self._raw_hold_until = now + self._raw_backoff_s
        self.quota.state.raw_recording = False  # until the quota sees space again (enforce)
        self.quota.state.full_events += 1
        self.error(f"storage: raw write failed ({exc.strerror or exc}): raw recording paused for at least "
                   f"{self._raw_backoff_s:g} s, the file is kept and rewritten when space is back; "
                   f"derivation and summaries go on")

    def _store(self, item: tuple) -> None:
        assert self.raw is not None  # made by start() before the storage thread
        kind = item[0]
        if kind == "record":
            self._append_record(item[1])
            return
        if not self._raw_recording():
            self._skipped(item)
            return
        taken = self.raw.messages_accepted
        try:
            self._store_raw(kind, item)
        except OSError as exc:
            # skipped only if no writer took it: a failed fsync or close comes after the
            # writer took the message, and the given-up file accounts for it (salvage)
            if self.raw.messages_accepted == taken:
                self._skipped(item)
            self._raw_write_failed(exc)
        else:
            self._raw_backoff_s = 0.0

    def _skipped(self, item: tuple) -> None:
        self.raw_skipped_full += 1
        if item[0] == "block":
            self.raw_samples_not_recorded += int(np.count_nonzero(item[1].valid))

    def _store_raw(self, kind: str, item: tuple) -> None:
        assert self.raw is not None  # made by start() before the storage thread
        if kind == "block":
            b = item[1]
            key = (float(b.sample_rate_hz), int(b.n_channels), float(b.scale_mps2_per_count))
            if key != self._raw_key:
                # the file's metadata says what the ADC says (its configuration frame):
                # a change starts a new file
                first = self._raw_key is None
                self._raw_key = key
                self.raw.metadata = self._raw_metadata(b)
                if self.raw.path is not None:
                    self.raw.rotate()
                if first:  # what came before the ADC's first block goes into the first file
                    while self._raw_early:
                        self._store(self._raw_early.popleft())
            self.raw.writer().write_sample_block(b, item[2])
            return
        if self._raw_key is None:
            # no file before the ADC has said what it is (rate, channels, scale)
            self._raw_early.append(item)
            return
        w = self.raw.writer()
        if kind == "nmea":
            w.write_nmea(item[2], int(item[1] * 1e9), item[3], source=self.config.gps.port)
        elif kind == "fix":
            f = item[1]
            utc_ns = int(f.utc_s * 1e9) if np.isfinite(f.utc_s) else item[2]
            var = (float(f.hdop) * 2.5) ** 2 if np.isfinite(f.hdop) else None
            w.write_fix(f.lat_deg, f.lon_deg, utc_ns, item[2], horizontal_variance_m2=var)
        elif kind == "status":
            w.write_status(item[1], time.time_ns())

    def _append_record(self, rec: dict) -> None:
        assert self.summaries is not None  # made by start() before the storage thread
        if self.records_pending:
            # keep the order: behind those already waiting (retried by the storage loop)
            self._keep_pending(rec, None)
            return
        try:
            stored = self.summaries.append(rec)
        except OSError as exc:
            # disk full or failing: `append` left no partial line; keep the record (bounded), retry
            self._keep_pending(rec, exc)
            return
        if stored:
            self.records_written += 1
        else:
            self.records_duplicate += 1
        self._mirror_record(rec)

    def _mirror_record(self, rec: dict) -> None:
        # the raw file's copy of the record (convenience; the summaries file is the record of truth)
        if self.raw is not None and self._raw_recording() and self._raw_key is not None:
            try:
                self.raw.writer().write_summary(rec, time.time_ns())
            except OSError as exc:
                self._raw_write_failed(exc)

    def _keep_pending(self, rec: dict, exc: OSError | None) -> None:
        if exc is not None:
            self.summary_write_errors += 1
        if len(self.records_pending) == self.records_pending.maxlen:
            self.records_lost += 1  # the deque drops its oldest to take this one
            self.error(f"storage: {self.records_lost} summary record(s) LOST: {self.records_pending.maxlen} "
                       f"already waiting for a writable disk")
        self.records_pending.append(rec)
        if exc is not None and (len(self.records_pending) == 1 or self.summary_write_errors % 100 == 0):
            self.error(f"storage: summary record kept in memory ({len(self.records_pending)} waiting, "
                       f"{self.summary_write_errors} write errors): {exc.strerror or exc}")

    def _retry_pending(self) -> None:
        assert self.summaries is not None  # made by start() before the storage thread
        while self.records_pending:
            rec = self.records_pending[0]
            try:
                stored = self.summaries.append(rec)
            except OSError as exc:
                self.summary_write_errors += 1
                if self.summary_write_errors % 100 == 0:
                    self.error(f"storage: {len(self.records_pending)} summary records waiting, "
                               f"{self.summary_write_errors} write errors: {exc.strerror or exc}")
                return
            self.records_pending.popleft()
            if stored:
                self.records_written += 1
            else:
                self.records_duplicate += 1
            self._mirror_record(rec)
        LOG.warning("storage: the summary records kept in memory are written (%d write errors so far)",
                    self.summary_write_errors)

    def _upload_loop(self) -> None:
        assert self.uploader is not None  # the thread runs only with an uploader
        while not self.stop_event.is_set():
            try:
                self.uploader.run(self.stop_event, idle_poll_s=30.0)
            except Exception as exc:  # noqa: BLE001 - the network must not end the daemon
                self.error(f"upload: {type(exc).__name__}: {exc}")
                self.stop_event.wait(5.0)

    # -- stop ---------------------------------------------------------------
    def request_stop(self) -> None:
        self.stop_event.set()

    def wait(self, timeout_s: float | None = None) -> bool:
        return self._storage_done.wait(timeout_s)

    def stop(self, timeout_s: float = 25.0) -> bool:
        """Finish what is in flight, close every file; True if all finished within `timeout_s`."""
        if self.state != "stopping":
            self.state = "stopping"
            self.notifier.stopping("stopping: finishing sections in flight, closing files")
        self.stop_event.set()
        done = self._storage_done.wait(timeout_s)
        for t in self._threads:
            t.join(timeout=max(0.1, timeout_s / 10))
        if self.status_server is not None:
            self.status_server.close()
        if self.outbox is not None:
            self.outbox.close()
        self.notifier.close()
        self.state = "stopped"
        LOG.info("roughlog daemon stopped: %d sections, %d records written, %d duplicates refused, "
                 "%d ADC blocks dropped on the queue, %d raw items dropped", self.sections_done,
                 self.records_written, self.records_duplicate, self.adc_q.dropped, self.raw_dropped)
        return done

    def run_until_signal(self) -> int:
        """Start, run until SIGTERM/SIGINT (or the sources finish), stop; the exit status."""
        with SignalFlag() as self.signalled:
            self.start()
            # the flag is read here, at most 0.2 s after the signal (SignalFlag says why
            # the handler cannot set the Event itself)
            while not self.signalled and not self.stop_event.wait(0.2):
                pass
            return 0 if self.stop() else 1

    # -- status ---------------------------------------------------------------
    def _status_line(self) -> str:
        rate = self.measured_rate_hz()
        fix = self.gps.last_fix if self.gps is not None else None
        disk = self.quota.state if self.quota is not None else None
        return (f"{self.state}: {self.sections_done} sections, ADC "
                f"{'%.0f Hz' % rate if rate and self.adc and self.adc.state == 'open' else (self.adc.state if self.adc else 'not open')}, "
                f"GPS {'fix' if fix is not None and fix.valid else 'no fix'}, "
                f"disk {disk.used_bytes // (1024 * 1024) if disk else 0} MiB"
                f"{'' if disk is None or disk.raw_recording else ' FULL (raw paused)'}")

    def status(self) -> dict:
        """The status object served on the socket (see docs/operations.md)."""
        cfg = self.config
        min_rate = cfg.min_sample_rate_hz
        rate = self.measured_rate_hz()
        sources = []
        if self.adc is not None:
            c = self.adc.totals()
            acfg = self.adc.adc_config
            sources.append({
                "name": "adc", "kind": cfg.adc.kind, "device": self.adc.description,
                "state": self.adc.state,
                "rate_hz": rate,
                "nominal_rate_hz": float(acfg.sample_rate_hz), "min_rate_hz": min_rate,
                "rate_ok": None if rate is None else bool(rate >= min_rate),
                "channels": int(acfg.n_channels),
                "frames_in": int(c.frames_in), "frames_lost": int(c.frames_lost),
                "samples_lost": int(c.samples_lost), "crc_errors": int(c.crc_errors),
                "bus_errors": int(c.bus_errors), "reopens": int(c.reopens),
                "silences": int(c.silences), "link_downs": int(c.link_downs),
                "driver_overflow": self.adc.source_overflow,
                "queue_dropped": int(self.adc_q.dropped), "queue_samples_dropped": int(self.samples_dropped_queue),
                "error": self.adc.last_error,
            })
        gps: dict[str, Any] = {"enabled": self.gps is not None}
        if self.gps is not None:
            s = self.gps.reader.stats
            f = self.gps.last_fix
            sources.append({"name": "gps", "kind": "nmea", "device": cfg.gps.port,
                            "state": "open" if self.gps.is_open else "not open",
                            "sentences": int(s.sentences), "malformed": int(sum(s.malformed.values())),
                            "fixes": int(s.fixes), "valid_fixes": int(s.valid_fixes),
                            "queue_dropped": int(self.gps.reader.overflow), "error": self.gps.last_error})
            if f is not None:
                gps.update({"fix": bool(f.valid), "satellites": int(f.sats) if f.sats >= 0 else None,
                            "hdop": _finite(f.hdop), "speed_mps": _finite(f.speed_mps),
                            "lat_deg": _finite(f.lat_deg), "lon_deg": _finite(f.lon_deg),
                            "utc": _utc_iso(f.utc_s), "quality": int(f.quality)})
            else:
                gps["fix"] = False
        disk = dataclasses.asdict(self.quota.state) if self.quota is not None else {}
        disk.update({"data_dir": str(cfg.storage.data_dir), "quota_bytes": cfg.storage.quota_bytes,
                     "reserve_bytes": cfg.storage.reserve_bytes, "raw_dropped": self.raw_dropped,
                     "raw_skipped_full": self.raw_skipped_full,
                     "raw_samples_not_recorded": self.raw_samples_not_recorded,
                     "files_not_queued_for_upload": len(self._unqueued),
                     "raw_file": self.raw.path.name if self.raw and self.raw.path else None,
                     "summaries_file": self.summaries.path.name if self.summaries and self.summaries.path else None,
                     "records_pending": len(self.records_pending), "records_lost": self.records_lost,
                     "summary_write_errors": self.summary_write_errors, "raw_write_errors": self.raw_write_errors,
                     "raw_recording": bool(self.quota is not None and self._raw_recording()),
                     "raw_files_set_aside": [p.name for p in self.raw.broken] if self.raw else [],
                     "raw_files_abandoned": self.raw.files_abandoned if self.raw else 0,
                     "raw_messages_lost": self.raw.messages_lost if self.raw else 0,
                     "summaries_files_set_aside": [p.name for p in self.summaries.damaged]
                     if self.summaries else []})
        upload = None
        if self.uploader is not None:
            try:
                upload = self.uploader.status()
            except Exception as exc:  # noqa: BLE001
                upload = {"state": "error", "last_error": str(exc)}
        with self._lock:
            errors = list(self._errors)
        pipeline_status: dict = {}
        if self.pipeline is not None:
            try:
                pipeline_status = self.pipeline.status()
            except Exception:  # noqa: BLE001
                pipeline_status = {}
        return {
            "state": self.state, "pid": os.getpid(), "vehicle_id": cfg.vehicle_id, "run_id": self.run_id,
            "uptime_s": time.monotonic() - self.started_monotonic_s, "config": cfg.source,
            "speedup": self.timescale.speedup, "simulated": self._source_label == "sim",
            "sources": sources, "gps": gps,
            "chainage_m": pipeline_status.get("position_m", self._chainage_m),
            "sections_done": self.sections_done, "records_written": self.records_written,
            "records_duplicate": self.records_duplicate, "sections_overflow": self.sections_overflow,
            "queues": {"adc": len(self.adc_q), "adc_high_water": self.adc_q.high_water,
                       "storage": len(self.store_q), "storage_high_water": self.store_q.high_water},
            "pipeline": pipeline_status, "disk": disk, "upload": upload,
            "recovery": [r.describe() for r in self.recovery],
            "memory": {**memory.process_memory(), "malloc_tuned": self.malloc_tuned,
                       "pipeline_resident_bytes": self.pipeline_resident_bytes, "trims": self.trims,
                       "trim_cpu_s": self.trim_cpu_s},
            "errors_total": self._error_count, "last_errors": errors,
        }


def _parse_utc(text: str | None) -> float | None:
    if not text:
        return None
    try:
        return _dt.datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()
    except ValueError:
        return None


def _finite(x: float) -> float | None:
    return float(x) if x is not None and np.isfinite(x) else None
