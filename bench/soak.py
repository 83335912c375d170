"""Soak: the daemon's storage, status and wire decoders together, for `--minutes`, under
hostile input and a disk filled and freed twice (issue 16). Prints counters that must add up.

What runs, in real time, in one process:

- the daemon's own storage thread (`Daemon._storage_loop`, its quota, `SummaryStore`,
  `RawStore`) on a tmpfs this script mounts (root) as the data directory;
- the ADC: `AdcEncoder` frames at 4 channels x 10 kHz over CAN FD, FUZZED on the way
  (frames dropped, duplicated, swapped, re-sent with an overlapping counter, random ids and
  lengths and bytes in between) into the real `AdcDecoder`; its blocks go to storage;
- the GPS: RMC+GGA at 10 Hz into the real `NmeaDecoder`, with hostile sentences between
  (impossible dates, checksummed garbage, binary noise, over-long lines);
- summary records at about the rate of 4 channels of 22 m sections at 15 m/s;
- the status server (`StatusServer` on `Daemon.status`) polled by 8 clients every 50 ms;
- the disk filled to 100 % (dd, kept full) at 20 % and 60 % of the run for 10 % of it each,
  then freed.

Not in it: an upload in progress (the uploader's faults are in tests/test_upload_*.py), and
the derivation itself (records are synthetic; `bench/daemon.py` runs the whole daemon).

    python bench/soak.py --minutes 30
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

if __name__ == "__main__" and not __package__:
    # run as a file (`python bench/soak.py`): bench/ would come first on sys.path, where
    # sim.py, hil.py and drivers.py stand for the packages; run as the module instead
    os.execv(sys.executable, [sys.executable, "-m", "bench.soak", *sys.argv[1:]])

import numpy as np
from mcap.reader import make_reader

from drivers.can_adc import SAMPLE_ID_FD, AdcDecoder, AdcEncoder
from drivers.nmea import NmeaDecoder
from drivers.types import AdcConfig
from edge.formats import rawlog
from edge.service.config import MiB, config_from_mapping
from edge.service.daemon import Daemon
from edge.service.status import StatusServer, query_status
from edge.service.storage import Quota, RawStore, SummaryStore, record_key
from tests.fs_helpers import DiskHog, small_tmpfs

RATE_HZ = 10000.0
N_CH = 4


def _sentence(body: str) -> bytes:
    cs = 0
    for ch in body.encode():
        cs ^= ch
    return f"${body}*{cs:02X}\r\n".encode()


def _runs(valid: np.ndarray) -> int:
    """Runs of True in `valid`: the accel messages `RawWriter.write_sample_block` writes for a block."""
    v = np.concatenate(([False], np.asarray(valid, bool)))
    return int(np.count_nonzero(v[1:] & ~v[:-1]))


def _accel_firsts(path: Path) -> list[int]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        return [rawlog.decode_accel_block(m.data).first_counter
                for _, _, m in reader.iter_messages(topics=[rawlog.TOPIC_ACCEL])]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--tmpfs-mib", type=int, default=48)
    args = ap.parse_args(argv)
    run_s = args.minutes * 60.0
    print(f"soak: {args.minutes:g} min, load average at start {os.getloadavg()[0]:.2f} (cores {os.cpu_count()})")
    work = Path(tempfile.mkdtemp(prefix="roughlog-soak-"))
    with small_tmpfs(work / "mnt", args.tmpfs_mib * MiB) as mnt:
        cfg = config_from_mapping({"vehicle": {"id": "soak-tram"}, "storage": {
            "data_dir": str(mnt / "data"), "quota_bytes": 1024 * MiB, "reserve_bytes": 1 * MiB,
            "rotate_interval_s": 60.0, "chunk_size_bytes": 64 * 1024}}, source="soak")
        d = Daemon(cfg, run_id="soak")
        st = cfg.storage
        for p in (st.data_dir, st.raw_dir, st.summaries_dir):
            p.mkdir(parents=True, exist_ok=True)
        closed_blocks: dict[str, int] = {}

        def on_raw_closed(p: Path) -> None:
            closed_blocks[p.name] = len(_accel_firsts(p))

        d.quota = Quota(st, log=lambda m: None)
        d.summaries = SummaryStore(st.summaries_dir, d.run_id)
        d.raw = RawStore(st, d.run_id, rawlog.RunMetadata(sample_rate_hz=RATE_HZ,
                                                          scale_mps2_per_count=(0.01,) * N_CH, run_id=d.run_id),
                         on_closed=on_raw_closed)
        storage = threading.Thread(target=d._storage_loop, name="storage", daemon=True)
        storage.start()
        status = StatusServer(work / "status.sock", d.status, log=lambda m: None)
        status.start()
        stop = threading.Event()
        polls = collections.Counter()

        def poller() -> None:
            while not stop.is_set():
                try:
                    s = query_status(status.path, timeout_s=5.0)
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
        dec = AdcDecoder(0, acfg)
        nmea = NmeaDecoder()
        rng = np.random.default_rng(16)
        fuzz = collections.Counter()
        n = collections.Counter()
        t0 = time.monotonic()
        tick_s = 0.02
        k = 0
        rec_i = 0
        full_now = False
        epoch_ds = 0
        while (now := time.monotonic()) - t0 < run_s:
            el = now - t0
            want_full = any(a <= el < b for a, b in fills)
            if want_full != full_now:
                (hog.fill if want_full else hog.free)()
                full_now = want_full
                n["fills" if want_full else "frees"] += 1
            # ADC: tick_s of samples, frames fuzzed
            counts = rng.integers(-2000, 2000, size=(int(RATE_HZ * tick_s), N_CH)).astype(np.int16)
            msgs = enc.feed(counts)
            ids = [SAMPLE_ID_FD] * len(msgs)
            datas = [bytes(m.data) for m in msgs]
            out_ids, out_datas = [], []
            for i, data in enumerate(datas):
                r = rng.random()
                if r < 0.002:
                    fuzz["dropped"] += 1
                    continue
                out_ids.append(ids[i])
                out_datas.append(data)
                if r < 0.004:
                    fuzz["duplicated"] += 1
                    out_ids.append(ids[i])
                    out_datas.append(data)
                elif r < 0.006:
                    fuzz["overlapping"] += 1
                    c = int.from_bytes(data[:4], "little") + int(rng.integers(1, enc.k))
                    out_ids.append(ids[i])
                    out_datas.append(c.to_bytes(4, "little") + data[4:])
                elif r < 0.010:
                    fuzz["garbage"] += 1
                    out_ids.append(int(rng.integers(-1, 0x800)))
                    out_datas.append(rng.bytes(int(rng.integers(0, 65))))
            if len(out_ids) > 2 and rng.random() < 0.05:
                fuzz["swapped"] += 1
                out_ids[0], out_ids[1] = out_ids[1], out_ids[0]
                out_datas[0], out_datas[1] = out_datas[1], out_datas[0]
            blocks = dec.decode_frames(np.array(out_ids, np.int64), out_datas, np.full(len(out_ids), now))
            blocks += dec.poll(now)
            for b in blocks:
                n["blocks"] += _runs(b.valid)  # the raw file holds one accel message per run of valid rows
                if not d.store_q.put(("block", b, time.time_ns())):
                    n["blocks_queue_dropped"] += 1
            # GPS at 10 Hz, hostile sentences between
            if k % 5 == 0:
                epoch_ds = (epoch_ds + 1) % 864000  # tenths of a second: no float drift to "60.00"
                hh, rem = divmod(epoch_ds, 36000)
                mm, ds = divmod(rem, 600)
                tod = f"{hh:02d}{mm:02d}{ds // 10:02d}.{ds % 10}0"
                good = (_sentence(f"GPRMC,{tod},A,4807.038,N,01131.000,E,10.0,84.4,160126,,,A")
                        + _sentence(f"GPGGA,{tod},4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"))
                n["gps_epochs_sent"] += 1
                hostile = [_sentence("GPRMC,123519,A,4807.038,N,01131.000,E,022.4,084.4,310299,003.1,W"),
                           _sentence(f"GPZDA,{tod},32,13,20{int(rng.integers(0, 99)):02d},00,00"),
                           rng.bytes(int(rng.integers(1, 80))),
                           b"$GPGGA," + b"9" * 400 + b"\r\n",
                           _sentence("".join(chr(int(c)) for c in rng.integers(32, 127, 40)))]
                h = hostile[int(rng.integers(0, len(hostile)))]
                n["gps_hostile_sent"] += 1
                for f in nmea.feed(h + b"\r\n" + good, now):
                    n["gps_fixes_valid" if f.valid else "gps_fixes_void"] += 1
            # records: ~11 per second (4 channels, a 22 m section every 1.5 s at 15 m/s)
            while rec_i < int(el * 11):
                d.store_q.put_always(("record", {"run_id": "soak", "vehicle_id": "soak-tram", "channel": rec_i % 4,
                                                 "section": rec_i // 4, "time_start_utc": f"t{rec_i}",
                                                 "bands_db": [round(float(x), 2) for x in rng.normal(0, 5, 40)]}))
                rec_i += 1
            k += 1
            time.sleep(max(0.0, t0 + k * tick_s - time.monotonic()))
        fuzz_s = time.monotonic() - t0
        hog.close()
        blocks = dec.flush()
        for b in blocks:
            n["blocks"] += _runs(b.valid)
            d.store_q.put_always(("block", b, time.time_ns()))
        for f in nmea.flush(time.monotonic()):
            n["gps_fixes_valid" if f.valid else "gps_fixes_void"] += 1
        time.sleep(3.0)  # storage drains, the quota sees the space, raw files given up are salvaged
        stop.set()
        for t in pollers:
            t.join(10)
        final = d.status()["disk"]
        d._pipeline_done.set()
        storage.join(60)
        status.close()

        # count what is on disk
        on_disk = {p.name: len(_accel_firsts(p)) for p in st.raw_dir.glob("*.mcap")}
        recs = []
        torn = 0
        for p in st.summaries_dir.glob("*.jsonl"):
            for line in p.read_bytes().splitlines():
                try:
                    recs.append(json.loads(line))
                except ValueError:
                    torn += 1
        keys = {record_key(r) for r in recs}
        c = dec.counters
        slots_sent = enc.counter
        blocks_in_files = sum(on_disk.values())
        blocks_in_deleted = sum(v for name, v in closed_blocks.items() if name not in on_disk)

        print(f"run {fuzz_s:.0f} s; disk filled {n['fills']} times, freed {n['frees']}; "
              f"load average at end {os.getloadavg()[0]:.2f}")
        print(f"adc fuzz: {dict(fuzz)}")
        print(f"adc slots sent {slots_sent} = decoded valid {c.samples_ok} + flagged lost {c.samples_lost} "
              f"(+ {slots_sent - c.samples_ok - c.samples_lost} unaccounted); frames in {c.frames_in}: "
              f"consistent {c.consistent()} (ok {c.frames_ok}, duplicated {c.frames_duplicated}, late {c.frames_late},"
              f" unknown id {c.unknown_id}, bad length {c.bad_length})")
        print(f"raw accel messages {n['blocks']} = in closed files {blocks_in_files} + in files the quota deleted "
              f"{blocks_in_deleted} (raw_deleted {final['raw_deleted']}) + skipped while paused "
              f"{d.raw_skipped_full} (blocks) + queue dropped {n['blocks_queue_dropped']} + lost with a given-up chunk "
              f"<= {d.raw.messages_lost} (difference {n['blocks'] - blocks_in_files - blocks_in_deleted - d.raw_skipped_full - n['blocks_queue_dropped']})")
        print(f"records produced {rec_i} = unique in closed files {len(keys)} + pending {len(d.records_pending)} + "
              f"lost {d.records_lost} (difference {rec_i - len(keys) - len(d.records_pending) - d.records_lost}); "
              f"lines {len(recs)} (duplicates {len(recs) - len(keys)}), torn {torn}; write errors "
              f"summaries {d.summary_write_errors}, raw {d.raw_write_errors}; .partial left "
              f"{len(list(st.summaries_dir.glob('*.partial')) + list(st.raw_dir.glob('*.partial')))}")
        print(f"gps: epochs sent {n['gps_epochs_sent']}, valid fixes out {n['gps_fixes_valid']}, void "
              f"{n['gps_fixes_void']}; hostile sent {n['gps_hostile_sent']}; malformed {dict(nmea.stats.malformed)};"
              f" consistent {nmea.stats.consistent()}")
        print(f"status: polls ok {polls['ok']}, failed {polls['failed']}, bad {polls['bad']}; served {status.served}, "
              f"dropped slow {status.dropped_slow}, errors {status.errors}")
        accounted = blocks_in_files + blocks_in_deleted + d.raw_skipped_full + n["blocks_queue_dropped"]
        ok = (c.consistent() and slots_sent == c.samples_ok + c.samples_lost and torn == 0
              and blocks_in_files + blocks_in_deleted <= n["blocks"]
              # raw_skipped_full counts blocks, a block split by gaps is several messages: at most
              # one more per frame the fuzzer dropped or moved (an upper bound, not an equality)
              <= accounted + d.raw.messages_lost + fuzz["dropped"] + fuzz["swapped"] + fuzz["overlapping"]
              and len(recs) == len(keys) and rec_i == len(keys) + len(d.records_pending) + d.records_lost
              and polls["failed"] == 0 and nmea.stats.consistent())
        print("soak: PASS" if ok else "soak: FAIL")
        return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
