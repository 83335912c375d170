"""`roughlog check`: the self-test a field engineer runs before leaving the vehicle.

One PASS/FAIL line per check, exit status 1 if any check fails:

- config: the configuration is valid (every problem listed);
- disk: the data directory is writable (a probe file written, fsynced, removed)
  and the filesystem has more free space than the reserve;
- clock: the host's UTC is plausible, and within 2 s of the GPS's when a fix has a date;
- adc: the ADC is present and its measured sample rate is at least the method's
  minimum and within 5 % of its nominal rate;
- gps: a valid fix (satellites, HDOP shown).

Sources: when the daemon is running (its status socket answers) the ADC and GPS
checks use what it measures live, since it holds the devices; otherwise the
devices are opened here for ``--duration`` seconds.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

CLOCK_MIN_YEAR = 2024
CLOCK_MAX_DIFF_S = 2.0
RATE_TOLERANCE = 0.05


def configure(parser: argparse.ArgumentParser) -> None:
    parser.epilog = "exit status: 0 every check passed, 1 a check failed"
    parser.add_argument("--config", metavar="FILE", help="the daemon's TOML (default /etc/roughlog/roughlog.toml)")
    parser.add_argument("--config-only", action="store_true", help="only check the configuration")
    parser.add_argument("--socket", metavar="PATH", help="the running daemon's status socket (default: the config's)")
    parser.add_argument("--data-dir", metavar="DIR", help="data directory to check (default: the running daemon's, "
                                                          "else the config's)")
    parser.add_argument("--duration", type=float, default=5.0,
                        help="seconds to listen to the ADC and GPS when the daemon is not running (default 5)")
    parser.add_argument("--json", action="store_true", help="print the checks as one JSON object")


class Report:
    def __init__(self, out=None, quiet: bool = False) -> None:
        self.out = out if out is not None else sys.stdout
        self.quiet = quiet  # --json: lines are collected, printed once at the end
        self.failed = 0
        self.checks: list[dict] = []

    def line(self, ok: bool | None, name: str, text: str, details: list[str] | None = None) -> None:
        tag = {True: "PASS", False: "FAIL", None: "SKIP"}[ok]
        if ok is False:
            self.failed += 1
        self.checks.append({"check": name, "result": tag, "text": text, "details": list(details or [])})
        if not self.quiet:
            print(f"{tag} {name}: {text}", file=self.out, flush=True)
            for d in details or []:
                print(f"     - {d}", file=self.out, flush=True)

    def finish(self) -> int:
        code = 1 if self.failed else 0
        if self.quiet:
            print(json.dumps({"checks": self.checks, "failed": self.failed, "exit_status": code}), file=self.out)
        return code


def _probe(socket: Path) -> tuple[str, dict | str]:
    """edge.service.status.probe_daemon, asked once more when a daemon may be there but busy."""
    from edge.service.status import probe_daemon

    presence, live = probe_daemon(socket, timeout_s=2.0)
    if presence == "busy":
        presence, live = probe_daemon(socket, timeout_s=5.0)  # loaded, not gone: ask once more
    return presence, live


def run(args: argparse.Namespace) -> int:
    from edge.service.config import DEFAULT_CONFIG_PATH, DEFAULT_SOCKET_PATH, ConfigError, config_from_mapping, \
        load_config

    rep = Report(quiet=args.json)
    presence: str | None = None
    live: dict | str | None = None
    config_path = args.config
    if config_path is None and not args.config_only:
        # no file named: the running daemon's own configuration is the one to check
        presence, live = _probe(Path(args.socket) if args.socket else DEFAULT_SOCKET_PATH)
        src = live.get("config") if isinstance(live, dict) else None
        if isinstance(src, str) and os.path.isfile(src):
            config_path = src
    # the daemon's own loader: `check` passes exactly what `roughlog run` would start with
    cfg = None
    try:
        if config_path is None and presence == "answering" and isinstance(live, dict):
            rep.line(True, "config", f"the running daemon's ({live.get('config')}), validated when it started")
        elif config_path is None and not DEFAULT_CONFIG_PATH.exists():
            raise ConfigError([f"no configuration file at {DEFAULT_CONFIG_PATH} (give --config FILE): the daemon "
                               f"would start on the built-in defaults, with no vehicle id"], "defaults")
        else:
            cfg = load_config(config_path)
            n = len(cfg.channels)
            rep.line(True, "config", f"{cfg.source} is valid (vehicle {cfg.vehicle_id or '-'}, ADC {cfg.adc.kind} "
                                     f"{cfg.adc.sample_rate_hz:g} Hz >= minimum {cfg.min_sample_rate_hz:.1f} Hz, "
                                     f"{n} channel{'' if n == 1 else 's'} configured)")
    except ConfigError as exc:
        rep.line(False, "config", f"{len(exc.problems)} problem(s) in {exc.source}", exc.problems)
    if cfg is not None and cfg.upload is not None:
        # what `run` refuses at start (the token file's mode and content, the CA bundle)
        from edge.upload import Uploader

        try:
            Uploader.preflight(cfg.upload, cfg.vehicle_id or "")
        except Exception as exc:  # noqa: BLE001 - CredentialError, ParameterError: both refuse the start
            rep.line(False, "upload", f"roughlog run would refuse to start: {exc}")
    if args.config_only:
        return rep.finish()
    if cfg is None:
        cfg = config_from_mapping({})  # the remaining checks on the defaults
    if presence is None:
        # never open a device a running daemon holds: only a daemon that cannot be there
        # (no socket, or nobody listening on it) lets us open the ADC and GPS ourselves
        presence, live = _probe(Path(args.socket) if args.socket else cfg.status.socket)
    # the directory the running daemon writes to, not the configuration's guess
    live_dir = ((live.get("disk") or {}).get("data_dir")) if isinstance(live, dict) else None
    data_dir = Path(args.data_dir) if args.data_dir else Path(live_dir) if live_dir else cfg.storage.data_dir
    check_disk(rep, data_dir, cfg.storage.reserve_bytes, "the running daemon's" if live_dir and not args.data_dir
               else None)
    if presence == "answering" and isinstance(live, dict):
        gps_utc = check_sources_live(rep, live, cfg)
    elif presence == "busy":
        rep.line(False, "sources", f"not opening the ADC and GPS: {live}; they may be in use by it "
                                   f"(stop the daemon, or retry)")
        gps_utc = "skip"
    else:
        gps_utc = check_sources_direct(rep, cfg, args.duration)
    if not isinstance(gps_utc, str):  # "skip": the clock is not compared
        check_clock(rep, gps_utc)
    else:
        check_clock(rep, None)
    return rep.finish()


def check_disk(rep: Report, data_dir: Path, reserve_bytes: int, whose: str | None = None) -> None:
    """Write, fsync and remove a probe file in `data_dir`; never creates a directory.

    A data directory that does not exist yet is checked where the daemon would create
    it (the nearest existing parent must be writable), and said so.
    """
    import shutil

    label = f"{whose} {data_dir}" if whose else str(data_dir)
    if not data_dir.is_dir():
        if data_dir.exists():
            rep.line(False, "disk", f"{label} is not a directory")
            return
        parent = data_dir.parent
        while not parent.exists() and parent != parent.parent:
            parent = parent.parent
        ok = os.access(parent, os.W_OK | os.X_OK)
        rep.line(ok, "disk", f"{label} does not exist; the daemon would create it under {parent}, which is "
                             f"{'writable' if ok else 'NOT writable'}")
        return
    probe = data_dir / f".roughlog-check-{os.getpid()}"
    try:
        with open(probe, "wb") as f:
            f.write(b"roughlog check\n" * 64)
            f.flush()
            os.fsync(f.fileno())
        probe.unlink()
        free = shutil.disk_usage(data_dir).free
    except OSError as exc:
        rep.line(False, "disk", f"{label} is not writable: {exc.strerror or exc}")
        return
    ok = free > reserve_bytes
    rep.line(ok, "disk", f"{label} writable, {free / 2**20:.0f} MiB free "
                         f"({'above' if ok else 'BELOW'} the reserve of {reserve_bytes / 2**20:.0f} MiB)")


def check_clock(rep: Report, gps_utc_s: float | None) -> None:
    now = time.time()
    year = time.gmtime(now).tm_year
    if not (CLOCK_MIN_YEAR <= year < 2100):
        rep.line(False, "clock", f"host UTC {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime(now))} is not plausible "
                                 f"(no RTC battery / NTP?)")
        return
    if gps_utc_s is None:
        rep.line(True, "clock", f"host UTC {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime(now))} plausible "
                                f"(no GPS time to compare with)")
        return
    diff = now - gps_utc_s
    rep.line(abs(diff) <= CLOCK_MAX_DIFF_S, "clock",
             f"host UTC is {diff:+.2f} s from the GPS's (allowed ±{CLOCK_MAX_DIFF_S:g} s)")


def _rate_verdict(rate, nominal, minimum) -> tuple[bool, str]:
    if rate is None:
        return False, "no samples received"
    ok = rate >= minimum and abs(rate - nominal) <= RATE_TOLERANCE * nominal
    return ok, (f"measured {rate:.1f} Hz (nominal {nominal:g} Hz, minimum {minimum:.1f} Hz, "
                f"tolerance {RATE_TOLERANCE * 100:g} %)")


def _gps_line(rep: Report, fix: bool | None, sats, hdop, speed, where: str) -> None:
    rep.line(bool(fix), "gps", f"{'valid fix' if fix else 'NO valid fix'} ({where}): satellites "
                               f"{sats if sats is not None else '-'}, HDOP {hdop if hdop is not None else '-'}, "
                               f"speed {f'{speed:.1f} m/s' if speed is not None else '-'}")


def check_sources_live(rep: Report, live: dict, cfg) -> float | str | None:
    speed = live.get("speedup") or 1.0
    for src in live.get("sources", []):
        if src.get("name") == "adc":
            rate = src.get("rate_hz")
            ok, text = _rate_verdict(rate, src.get("nominal_rate_hz") or cfg.adc.sample_rate_hz,
                                     src.get("min_rate_hz") or cfg.min_sample_rate_hz)
            ok = ok and src.get("state") == "open"
            n = src.get("channels")
            rep.line(ok, "adc", f"{src.get('device')} {src.get('state')} (from the running daemon, pid "
                                f"{live.get('pid')}, configuration {live.get('config')}): {text}, "
                                f"{n if n is not None else '-'} channel{'' if n == 1 else 's'}, "
                                f"frames lost {src.get('frames_lost')}")
    gps = live.get("gps") or {}
    if not gps.get("enabled", True):
        rep.line(None, "gps", "disabled in the configuration")
        return None
    _gps_line(rep, gps.get("fix"), gps.get("satellites"), gps.get("hdop"), gps.get("speed_mps"),
              "from the running daemon")
    utc = gps.get("utc")
    if live.get("simulated"):
        rep.line(None, "clock", "the daemon runs the simulated tram: its GPS time is the scenario's, not compared")
        return "skip"
    if utc and speed == 1.0:
        import datetime as _dt

        return _dt.datetime.fromisoformat(utc.replace("Z", "+00:00")).timestamp()
    return None


def measured_rate_hz(end_counters: list[int], receive_s: list[float], nominal_hz: float) -> float | None:
    """The ADC's sample rate [Hz] from its blocks' sample counters against their receive times.

    A block is received some non-negative delay after its last sample, so the receive
    times lie above the line t = t0 + counter / rate: its slope is the lower envelope's
    (`edge.core.timeline.envelope_line`, docs/timing.md), which a backlog read at once
    after opening, or a late burst, does not bias as a count over the first-to-last
    receive span does. None with fewer than two blocks or no counter span.
    """
    import numpy as np

    from edge.core.timeline import envelope_line

    if len(end_counters) < 2 or max(end_counters) <= min(end_counters):
        return None
    x = np.asarray(end_counters, dtype=np.float64)
    x -= x[0]
    _, s_per_sample = envelope_line(x, np.asarray(receive_s, dtype=np.float64), max_slope=10.0 / nominal_hz)
    return 1.0 / s_per_sample if s_per_sample > 0 else None


def check_sources_direct(rep: Report, cfg, duration_s: float) -> float | None:
    """Open the ADC and the GPS here (the daemon is not running) and listen for `duration_s`."""
    from edge.service.daemon import AdcInput, GpsInput, TimeScale

    ts = TimeScale(1.0)
    adc = gps = None
    try:
        adc = AdcInput(cfg, ts)
    except Exception as exc:  # noqa: BLE001 - a missing device is a FAIL line, not a traceback
        rep.line(False, "adc", f"cannot open {cfg.adc.kind} ADC: {type(exc).__name__}: {exc}")
    try:
        gps = GpsInput(cfg, ts) if cfg.gps.enabled else None
    except Exception as exc:  # noqa: BLE001
        rep.line(False, "gps", f"cannot open {cfg.gps.port}: {type(exc).__name__}: {exc}")
    t_start = time.monotonic()
    ends: list[int] = []  # each block's end counter and receive time: the rate's evidence
    rxs: list[float] = []
    fix = None
    try:
        while True:
            # listen `duration_s`; an ADC that has sent nothing yet (a transport that failed
            # at open and is reopening with its backoff) gets up to three times as long, so a
            # passing hiccup at open is not reported as a dead ADC
            waited_s = time.monotonic() - t_start
            if waited_s >= 3.0 * duration_s or (waited_s >= duration_s and (adc is None or len(ends) >= 2)):
                break
            if adc is not None:
                for b in adc.read(0.05):
                    ends.append(int(b.end_counter))
                    rxs.append(float(b.receive_monotonic_s))
            else:
                time.sleep(0.05)
            if gps is not None:
                fixes, _ = gps.read()
                for f in fixes:
                    if fix is None or f.valid or not fix.valid:
                        fix = f
    finally:
        if adc is not None:
            lost = adc.counters.frames_lost
            adc.close()
        if gps is not None:
            gps.close()
    if adc is not None:
        acfg = adc.adc_config
        rate = measured_rate_hz(ends, rxs, float(acfg.sample_rate_hz))
        ok, text = _rate_verdict(rate, float(acfg.sample_rate_hz), cfg.min_sample_rate_hz)
        rep.line(ok, "adc",
                 f"{adc.description} (listened {waited_s:.0f} s): {text}, frames lost {lost}"
                 + (f", last error: {adc.last_error}" if adc.last_error else ""))
    if gps is not None:
        if fix is None:
            rep.line(False, "gps", f"{cfg.gps.port}: no NMEA fix in {duration_s:g} s"
                                   + (f" ({gps.last_error})" if gps.last_error else ""))
            return None
        import math

        _gps_line(rep, fix.valid, fix.sats if fix.sats >= 0 else None,
                  fix.hdop if math.isfinite(fix.hdop) else None,
                  fix.speed_mps if math.isfinite(fix.speed_mps) else None, cfg.gps.port)
        if not (fix.valid and math.isfinite(fix.utc_s)):
            return None
        # the GPS's UTC carried forward to now by the host's monotonic clock: the fix was
        # received up to the whole listening window (and, on a loaded host, more) ago
        return fix.utc_s + max(0.0, time.monotonic() - fix.receive_monotonic_s)
    elif not cfg.gps.enabled:
        rep.line(None, "gps", "disabled in the configuration")
    return None
