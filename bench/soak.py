"""Soak: the whole daemon, in real time, for `--minutes`, under hostile input, a disk filled and
freed twice and an upload in progress (issue 16). Prints counters that must add up.

What runs, in one process:

- the real daemon (`edge.service.daemon.Daemon.start`: its ADC, pipeline, storage and upload
  threads, its status server, its quota) with its data directory on a tmpfs this script
  mounts (root), deriving sections from what it receives and writing summary records;
- the ADC: `AdcEncoder` frames at 4 channels x 10 kHz over CAN FD on a python-can
  ``virtual`` bus into the daemon's CAN source, FUZZED on the way (frames dropped,
  duplicated, swapped, re-sent with an overlapping counter; frames of random id, length
  and bytes in between);
- the GPS: RMC+GGA at 10 Hz on a real pty, the tram moving north at 15 m/s, with a hostile
  sentence in every epoch (impossible dates, checksummed garbage, binary noise, over-long
  lines);
- the depot: a real nginx on loopback (`tests.upload_helpers.Nginx`, as the upload tests
  use); the daemon uploads its closed summaries and raw files to it, raw files at a capped
  rate (`--upload-bps`) so that a transfer is in progress most of the time, also while the
  disk is full;
- the status socket polled by 8 clients every 50 ms;
- the disk filled to 100 % (dd, kept full) at 20 % and 60 % of the run for 10 % of it each,
  then freed.

Afterwards it counts what is on the disk and on the depot: ADC slots sent = decoded +
flagged lost; raw messages (accel, NMEA, fixes) the daemon's raw store took = in its files (counted as each
closed, before the quota could delete it) + lost with a given-up chunk; samples decoded =
samples in raw files + those of the blocks flagged as not recorded (status
``disk.raw_samples_not_recorded``) + those of the messages lost with a given-up chunk (none
unless some were); sections derived = unique
records in the summaries + pending + flagged lost, none duplicated, no torn line; every
closed summaries file on the depot with the same SHA-256 (but the one closed at the stop,
which waits for the next start). The figures are in the issue's note and CHANGELOG.

    python bench/soak.py --minutes 30
"""

from __future__ import annotations

import argparse
import collections
import datetime as _dt
import hashlib
import json
import logging
import os
import queue
import sys
import tempfile
import threading
import time
from pathlib import Path

if __name__ == "__main__" and not __package__:
    # run as a file (`python bench/soak.py`): bench/ would come first on sys.path, where
    # sim.py, hil.py and drivers.py stand for the packages; run as the module instead
    os.execv(sys.executable, [sys.executable, "-m", "bench.soak", *sys.argv[1:]])

import can
import numpy as np

from drivers.can_adc import AdcEncoder
from drivers.types import AdcConfig
from edge.formats import rawlog
from edge.service.config import MiB, config_from_mapping
from edge.service.daemon import Daemon
from edge.service.status import query_status
from edge.service.storage import record_key
from hil.ptypair import PtyPair
from tests.fs_helpers import DiskHog, small_tmpfs
from tests.upload_helpers import Nginx

RATE_HZ = 10000.0
N_CH = 4
SPEED_MPS = 15.0
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)  # what a CAN FD frame can carry


def _sentence(body: str) -> bytes:
    cs = 0
    for ch in body.encode():
        cs ^= ch
    return f"${body}*{cs:02X}\r\n".encode()


def _nmea_epoch(t_utc_s: float, north_m: float) -> bytes:
    """RMC + GGA for UTC `t_utc_s` (to 0.1 s), `north_m` north of 48 07.038 N 11 31.000 E, at 15 m/s."""
    tenths = int(round(t_utc_s * 10))
    d = _dt.datetime.fromtimestamp(tenths // 10, _dt.timezone.utc)
    tod = f"{d:%H%M%S}.{tenths % 10}0"
    lat_min = 7.038 + north_m / 1852.0  # one minute of latitude is 1852 m
    lat = f"48{lat_min:08.5f}"
    knots = SPEED_MPS * 3600.0 / 1852.0
    return (_sentence(f"GPRMC,{tod},A,{lat},N,01131.000,E,{knots:.2f},0.0,{d:%d%m%y},,,A")
            + _sentence(f"GPGGA,{tod},{lat},N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"))


def _raw_counts(path: Path) -> tuple[int, int]:
    """(messages but the metadata, samples) in a raw file, read with the project's reader."""
    n_msg = n_samples = 0
    for item in rawlog.RawReader(path):
        if not isinstance(item, rawlog.RunMetadata):
            n_msg += 1
        if isinstance(item, rawlog.AccelBlock):
            n_samples += int(item.counts.shape[0])
    return n_msg, n_samples


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--tmpfs-mib", type=int, default=48)
    ap.add_argument("--upload-bps", type=int, default=250_000, help="the uploader's bandwidth cap, bytes/s")
    args = ap.parse_args(argv)
    run_s = args.minutes * 60.0
    print(f"soak: {args.minutes:g} min, load average at start {os.getloadavg()[0]:.2f} (cores {os.cpu_count()})")
    work = Path(tempfile.mkdtemp(prefix="roughlog-soak-"))
    logging.basicConfig(filename=str(work / "daemon.log"), level=logging.INFO,
                        format="%(asctime)s %(levelname)s %(message)s")
    channel = f"soak-adc-{os.getpid()}"
    with small_tmpfs(work / "mnt", args.tmpfs_mib * MiB) as mnt, Nginx(work / "depot") as depot, \
            PtyPair() as gps_pty, \
            can.Bus(interface="virtual", channel=channel, receive_own_messages=False) as tx_bus:
        cfg = config_from_mapping({
            "vehicle": {"id": "soak-tram"},
            "sources": {"adc": {"kind": "can", "sample_rate_hz": RATE_HZ, "adc_id": 0,
                                "can": {"interface": "virtual", "channel": channel, "fd": True}},
                        "gps": {"port": gps_pty.slave_path, "baud": 115200}},
            "channels": [{"id": i, "axle_box": box, "side": side, "scale_mps2_per_count": 0.01}
                         for i, (box, side) in enumerate((("1L", "left"), ("1R", "right"),
                                                          ("2L", "left"), ("2R", "right")))],
            "storage": {"data_dir": str(mnt / "data"), "quota_bytes": 1024 * MiB, "reserve_bytes": 1 * MiB,
                        "rotate_interval_s": 60.0, "chunk_size_bytes": 64 * 1024},
            "status": {"socket": str(work / "status.sock")},
            "upload": {"base_url": depot.url, "send_raw": True, "bandwidth_bytes_per_s": args.upload_bps,
                       "backoff_initial_s": 2.0, "backoff_max_s": 30.0}}, source="soak")
        st = cfg.storage
        d = Daemon(cfg, run_id="soak")
        # Each closed raw file is counted (in a thread of ours, promptly) before the quota may
        # delete it: the daemon's own hook, called as it is, then the path noted.
        closed_raw: "queue.Queue[Path]" = queue.Queue()
        counted: dict[str, tuple[int, int]] = {}
        gone_before_counted: list[str] = []
        hook = d._closed_file

        def on_closed(p: Path) -> None:
            hook(p)
            if p.suffix == ".mcap":
                closed_raw.put(p)

        d._closed_file = on_closed  # type: ignore[method-assign]

        def counter() -> None:
            while True:
                p = closed_raw.get()
                if p is None:
                    return
                try:
                    counted[p.name] = _raw_counts(p)
                except FileNotFoundError:
                    gone_before_counted.append(p.name)

        counting = threading.Thread(target=counter, name="raw-counter", daemon=True)
        counting.start()
        d.start()
        stop = threading.Event()
        polls: collections.Counter = collections.Counter()

        def poller() -> None:
            while not stop.is_set():
                try:
                    s = query_status(cfg.status.socket, timeout_s=5.0)
                    polls["ok" if "disk" in s else "bad"] += 1
                except Exception:  # noqa: BLE001 - counted
                    polls["failed"] += 1
                time.sleep(0.05)

        pollers = [threading.Thread(target=poller, daemon=True) for _ in range(8)]
        for t in pollers:
            t.start()
        hog = DiskHog(mnt)
        fills = [(0.2 * run_s, 0.3 * run_s), (0.6 * run_s, 0.7 * run_s)]

        acfg = AdcConfig(adc_id=0, sample_rate_hz=RATE_HZ, n_channels=N_CH, scale_mps2_per_count=0.01)
        enc = AdcEncoder(acfg, fd=True)
        rng = np.random.default_rng(16)
        fuzz: collections.Counter = collections.Counter()
        n: collections.Counter = collections.Counter()
        upload_busy = 0
        t0 = time.monotonic()
        tick_s = 0.02
        k = 0
        full_now = False
        while (now := time.monotonic()) - t0 < run_s:
            el = now - t0
            want_full = any(a <= el < b for a, b in fills)
            if want_full != full_now:
                (hog.fill if want_full else hog.free)()
                full_now = want_full
                n["fills" if want_full else "frees"] += 1
            # ADC: tick_s of samples, frames fuzzed
            counts = rng.integers(-2000, 2000, size=(int(RATE_HZ * tick_s), N_CH)).astype(np.int16)
            out: list[can.Message] = []
            for m in enc.feed(counts):
                r = rng.random()
                if r < 0.002:
                    fuzz["dropped"] += 1
                    continue
                out.append(m)
                if r < 0.004:
                    fuzz["duplicated"] += 1
                    out.append(m)
                elif r < 0.006:
                    fuzz["overlapping"] += 1
                    c = int.from_bytes(m.data[:4], "little") + int(rng.integers(1, enc.k))
                    out.append(can.Message(arbitration_id=m.arbitration_id, is_extended_id=False, is_fd=True,
                                           bitrate_switch=True, data=c.to_bytes(4, "little") + bytes(m.data[4:])))
                elif r < 0.010:
                    fuzz["garbage"] += 1
                    out.append(can.Message(arbitration_id=int(rng.integers(0, 0x800)), is_extended_id=False,
                                           is_fd=True, data=rng.bytes(FD_LENGTHS[int(rng.integers(0, 16))])))
            if len(out) > 2 and rng.random() < 0.05:
                fuzz["swapped"] += 1
                out[0], out[1] = out[1], out[0]
            for m in out:
                tx_bus.send(m)
            # GPS at 10 Hz, a hostile sentence before each epoch
            if k % 5 == 0:
                n["gps_epochs_sent"] += 1
                good = _nmea_epoch(time.time(), SPEED_MPS * el)
                hostile = [_sentence("GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,310299,003.1,W"),
                           _sentence(f"GPZDA,123519.00,32,13,20{int(rng.integers(0, 99)):02d},00,00"),
                           rng.bytes(int(rng.integers(1, 80))),
                           b"$GPGGA," + b"9" * 400 + b"\r\n",
                           _sentence("".join(chr(int(c)) for c in rng.integers(32, 127, 40)))]
                n["gps_hostile_sent"] += 1
                gps_pty.write(hostile[int(rng.integers(0, len(hostile)))] + b"\r\n" + good, timeout_s=0.05)
            if k % 50 == 0:  # once a second: is a transfer in progress?
                n["upload_samples"] += 1
                upload_busy += depot.body_in_progress()
            k += 1
            time.sleep(max(0.0, t0 + k * tick_s - time.monotonic()))
        fuzz_s = time.monotonic() - t0
        hog.close()
        # the summaries files closed so far reach the depot (the uploader's idle poll is 30 s)
        t_wait = time.monotonic()
        while time.monotonic() - t_wait < 240.0:
            up = d.status()["upload"] or {}
            if up.get("queue_summary_files") == 0 and time.monotonic() - t_wait > 5.0:
                break
            time.sleep(1.0)
        wait_s = time.monotonic() - t_wait
        stop.set()
        for t in pollers:
            t.join(10)
        status_served = d.status_server.served if d.status_server else -1
        status_dropped = d.status_server.dropped_slow if d.status_server else -1
        final = d.status()
        stopped = d.stop()
        closed_raw.put(None)  # type: ignore[arg-type]
        counting.join(120)
        c = d.adc.totals() if d.adc else None
        gstats = d.gps.reader.stats if d.gps else None

        # count what is on disk and on the depot
        recs = []
        torn = 0
        for p in st.summaries_dir.glob("*.jsonl"):
            for line in p.read_bytes().splitlines():
                try:
                    recs.append(json.loads(line))
                except ValueError:
                    torn += 1
        keys = {record_key(r) for r in recs}
        on_depot = {Path(rel).name: sha for rel, sha in depot.files().items()}
        summaries = sorted(st.summaries_dir.glob("*.jsonl"))
        last_summary = max(summaries, key=lambda p: p.stat().st_mtime_ns, default=None)
        sum_up = [p for p in summaries if on_depot.get(p.name) == _sha256(p)]
        sum_not = [p for p in summaries if p not in sum_up]
        recs_up = sum(len(p.read_bytes().splitlines()) for p in sum_up)
        raw_files = sorted(st.raw_dir.glob("*.mcap"))
        raw_up = [p for p in raw_files if on_depot.get(p.name) == _sha256(p)]
        raw_up_deleted = [name for name in counted if name not in {p.name for p in raw_files} and name in on_depot]
        assert c is not None and gstats is not None
        slots_sent = enc.counter
        msgs_counted = sum(v[0] for v in counted.values())
        samples_counted = sum(v[1] for v in counted.values())
        disk = final["disk"]
        raw = d.raw
        assert raw is not None
        not_recorded = d.raw_samples_not_recorded
        in_lost_chunks = c.samples_ok - samples_counted - not_recorded

        print(f"run {fuzz_s:.0f} s (+ {wait_s:.0f} s for the uploads); disk filled {n['fills']} times, freed "
              f"{n['frees']}; load average at end {os.getloadavg()[0]:.2f}")
        print(f"adc fuzz: {dict(fuzz)}")
        print(f"adc slots sent {slots_sent} = decoded valid {c.samples_ok} + flagged lost {c.samples_lost} "
              f"(+ {slots_sent - c.samples_ok - c.samples_lost} unaccounted); frames in {c.frames_in}: "
              f"consistent {c.consistent()} (ok {c.frames_ok}, duplicated {c.frames_duplicated}, late {c.frames_late},"
              f" unknown id {c.unknown_id}, bad length {c.bad_length}, bad config {c.bad_config})")
        print(f"raw messages taken {raw.messages_accepted} = in files counted at close {msgs_counted} + lost with a "
              f"given-up chunk {raw.messages_lost} + in files deleted before counted ({len(gone_before_counted)} files) "
              f"(difference {raw.messages_accepted - msgs_counted - raw.messages_lost}); raw files closed "
              f"{len(counted)}, deleted by the quota {disk['raw_deleted']}, abandoned {raw.files_abandoned}")
        print(f"samples decoded {c.samples_ok} = in raw files {samples_counted} + in blocks not recorded "
              f"{not_recorded} (raw items skipped while full {disk['raw_skipped_full']}, queue dropped "
              f"{disk['raw_dropped']}) + in the {raw.messages_lost} messages lost with given-up chunks "
              f"{in_lost_chunks}")
        print(f"sections derived {d.sections_done} = unique records on disk {len(keys)} + pending "
              f"{len(d.records_pending)} + lost {d.records_lost} (difference "
              f"{d.sections_done - len(keys) - len(d.records_pending) - d.records_lost}); lines {len(recs)} "
              f"(duplicates {len(recs) - len(keys)}), torn {torn}; write errors summaries {d.summary_write_errors}, "
              f"raw {d.raw_write_errors}; .partial left "
              f"{len(list(st.summaries_dir.glob('*.partial')) + list(st.raw_dir.glob('*.partial')))}")
        print(f"upload: summaries files {len(summaries)}, on the depot identical {len(sum_up)} ({recs_up} records), "
              f"not {len(sum_not)} ({', '.join(p.name for p in sum_not) or '-'}; closed at the stop: "
              f"{last_summary.name if last_summary else '-'}); raw files on disk {len(raw_files)}, of them on the "
              f"depot identical {len(raw_up)}, deleted by the quota after upload {len(raw_up_deleted)}; a transfer "
              f"in progress at {upload_busy} of {n['upload_samples']} one-second samples; last error "
              f"{(final['upload'] or {}).get('last_error')!r}")
        print(f"gps: epochs sent {n['gps_epochs_sent']}, hostile sent {n['gps_hostile_sent']}; daemon: sentences "
              f"{gstats.sentences}, malformed {dict(gstats.malformed)}, fixes {gstats.fixes} (valid "
              f"{gstats.valid_fixes}); consistent {gstats.consistent()}")
        print(f"status: polls ok {polls['ok']}, failed {polls['failed']}, bad {polls['bad']}; served {status_served}, "
              f"dropped slow {status_dropped}; daemon errors {final['errors_total']}, stopped cleanly {stopped}; "
              f"RSS {final['memory']['rss_bytes'] / 2**20:.1f} MiB")
        ok = (c.consistent() and slots_sent >= c.samples_ok + c.samples_lost
              and slots_sent - c.samples_ok - c.samples_lost <= fuzz["dropped"] * enc.k  # the trailing drops only
              and raw.messages_accepted >= msgs_counted + raw.messages_lost
              and (raw.messages_accepted == msgs_counted + raw.messages_lost or gone_before_counted)
              and in_lost_chunks >= 0 and (in_lost_chunks == 0 or raw.messages_lost > 0)
              and torn == 0 and len(recs) == len(keys) and d.sections_done > 0
              and d.sections_done == len(keys) + len(d.records_pending) + d.records_lost
              and len(sum_up) >= 1 and all(p == last_summary for p in sum_not)
              and polls["failed"] == 0 and gstats.consistent() and stopped)
        print("soak: PASS" if ok else "soak: FAIL")
        return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
