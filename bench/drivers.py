"""Benchmark of the drivers' receive path.

Prints:
1. CAN ADC frames decoded per second (classic 1-channel and CAN FD 4-channel
   frames, in batches as a bus reader hands them over), from `can.Message`s;
2. NMEA sentences per second through splitter + parser (the real captures);
3. the CPU share of the whole receive path at the reference load — 4 channels at
   10 kHz over CAN FD (1428.6 frames/s) plus a GPS at 10 Hz (RMC+GGA+VTG+GSA+GSV
   each epoch) on a pseudo-terminal — for `--seconds` of real time: the bus
   reader thread, the NMEA reader thread and the consumer (decode + timeline)
   are timed with `time.thread_time()` in their own threads; the emulated ADC
   and GPS (the senders) are not counted. Over python-can's `virtual` bus, and
   over `udp_multicast` in a private network namespace when run as root (a real
   socket per frame, closer to SocketCAN). Goal: under 5 % of one core.
   Baseline in the same run: the bus reader alone (frames received, nothing
   decoded), and the whole path with batching switched off (`linger_s=0`: the
   consumer wakes for every frame or two).

    python bench/drivers.py [--seconds 10] [--no-netns]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import termios
import threading
import time
import tty
from pathlib import Path

import numpy as np

if __name__ == "__main__" and not __package__:
    # run as a file (`python bench/drivers.py`): bench/ would come first on sys.path, where
    # sim.py, hil.py and drivers.py stand for the packages; run as the module instead
    os.execv(sys.executable, [sys.executable, "-m", "bench.drivers", *sys.argv[1:]])

import can

from drivers.can_adc import AdcDecoder, AdcEncoder
from drivers.can_source import BusConfig, CanSource
from drivers.nmea import NmeaDecoder, NmeaReader
from drivers.types import AdcConfig
from edge.core.timeline import Timeline

CAPTURES = Path("/work/shared/data/nmea")


def bench_decode(fd: bool, n_ch: int, n_frames: int, batch: int, repeat: int = 5) -> str:
    """Frames decoded per CPU second (process time: a loaded machine's waiting is not
    counted), median and spread over `repeat` runs after one warm-up run."""
    enc = AdcEncoder(AdcConfig(0, 10000.0, n_ch, 0.002), fd=fd)
    x = np.random.default_rng(0).integers(-3000, 3000, (enc.k * n_frames, n_ch)).astype(np.int16)
    msgs = [enc.config_message()] + enc.feed(x)
    rx = np.arange(len(msgs)) * 1e-4
    rates = []
    for i in range(repeat + 1):
        dec = AdcDecoder(0)
        t0 = time.process_time()
        for a in range(0, len(msgs), batch):
            dec.decode_messages(msgs[a:a + batch], rx[a:a + batch])
        dec.flush()
        cpu = time.process_time() - t0
        assert dec.counters.frames_ok == n_frames
        if i:  # the first run warms up (imports, allocator), reported apart from the figure
            rates.append(n_frames / cpu)
    rates.sort()
    return (f"{rates[len(rates) // 2]:10.0f} frames/s per CPU second (median of {repeat}; "
            f"{rates[0]:.0f}-{rates[-1]:.0f})")


def bench_nmea() -> tuple[float, int, float]:
    """Sentences/s through the drivers, and pynmea2.parse alone on the same
    checksummed sentences (the baseline: the parsing the drivers cannot avoid)."""
    import re

    import pynmea2
    data = b"".join(b"".join(l for l in f.read_bytes().splitlines(keepends=True) if not l.startswith(b"#"))
                    for f in sorted(CAPTURES.glob("*.log")))
    sentences = [m.group(0).decode() for m in re.finditer(rb"\$[A-Z]{5},[ -)+-~]*\*[0-9A-F]{2}", data)]
    base = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        for s in sentences:
            try:
                pynmea2.parse(s, check=True)
            except pynmea2.ParseError:
                pass
        base = min(base, time.perf_counter() - t0)
    best, n = math.inf, 0
    for _ in range(3):
        dec = NmeaDecoder()
        t0 = time.perf_counter()
        for a in range(0, len(data), 4096):
            dec.feed(data[a:a + 4096], 0.0)
        dec.flush()
        best = min(best, time.perf_counter() - t0)
        n = dec.stats.sentences
    return n / best, n, len(sentences) / base


def _gps_epoch_lines(k: int) -> list[bytes]:
    import pynmea2
    tod = 36000.0 + k / 10.0
    hh, rem = divmod(tod, 3600)
    mm, ss = divmod(rem, 60)
    t = f"{int(hh):02d}{int(mm):02d}{ss:05.2f}"
    lat = f"{4807.038 + k * 1e-4:.4f}"
    s = [pynmea2.RMC("GN", "RMC", (t, "A", lat, "N", "01131.000", "E", "19.4", "84.4", "120526", "", "", "A")),
         pynmea2.GGA("GN", "GGA", (t, lat, "N", "01131.000", "E", "1", "12", "0.8", "545.4", "M", "46.9", "M", "", "")),
         pynmea2.VTG("GN", "VTG", ("84.4", "T", "", "M", "19.4", "N", "35.9", "K", "A")),
         pynmea2.GSA("GN", "GSA", ("A", "3", "04", "05", "09", "12", "24", "", "", "", "", "", "", "", "1.6", "0.8", "1.4")),
         pynmea2.GSV("GP", "GSV", ("1", "1", "04", "04", "40", "083", "46", "05", "17", "308", "41", "09", "07", "144", "36", "12", "62", "065", "42"))]
    return [(str(x) + "\r\n").encode() for x in s]


def reference_load(seconds: float, make_buses, label: str, decode: bool = True,
                   linger_s: float = 0.05) -> dict:
    """Run the reference load for `seconds`; CPU of the receive threads / wall."""
    tx_bus, rx_bus = make_buses()
    src = CanSource(BusConfig("virtual", "unused"), bus=rx_bus)
    master, slave = os.openpty()
    tty.setraw(slave, termios.TCSANOW)
    gps = NmeaReader(os.ttyname(slave), 115200)
    stop = threading.Event()
    cfg = AdcConfig(0, 10000.0, 4, 0.002)
    res: dict = {"frames": 0, "fixes": 0, "samples": 0}

    def adc_sender():
        # like the ADC: each frame when it is full (every 0.7 ms), sent in the groups a
        # 1 ms sleep granularity allows
        enc = AdcEncoder(cfg, fd=True)
        rng = np.random.default_rng(1)
        x = rng.integers(-3000, 3000, (7, 4)).astype(np.int16)
        t0, n = time.monotonic(), 0
        while not stop.is_set():
            if n % 10000 < 7:
                tx_bus.send(enc.config_message())
            due = int((time.monotonic() - t0) * 10000) // 7
            while n // 7 < due:
                for m in enc.feed(x):
                    tx_bus.send(m)
                n += 7
            time.sleep(0.001)

    def gps_sender():
        t0, k = time.monotonic(), 0
        while not stop.is_set():
            for line in _gps_epoch_lines(k):
                os.write(master, line)
            k += 1
            d = t0 + k / 10.0 - time.monotonic()
            if d > 0:
                time.sleep(d)

    def consumer():
        c0 = time.thread_time()
        dec = AdcDecoder(0)
        tl = Timeline()
        while not stop.is_set():
            msgs, ts = src.get_batch(timeout_s=0.05, linger_s=linger_s)
            if not decode:
                res["frames"] += len(msgs)
                continue
            blocks = dec.decode_messages(msgs, ts) if msgs else dec.poll(time.monotonic())
            res["frames"] += len(msgs)
            for b in blocks:
                tl.push_block(b)
                res["samples"] += int(b.valid.sum())
            for f in gps.get_fixes():
                tl.push_fix(f)
                res["fixes"] += 1
            tl.pop()
        res["consumer_cpu_s"] = time.thread_time() - c0
        res["lost"] = dec.counters.frames_lost
        res["rate_hz"] = tl.rate_hz

    src.start()
    gps.start()
    time.sleep(0.3)
    threads = [threading.Thread(target=f, daemon=True) for f in (adc_sender, gps_sender, consumer)]
    wall0 = time.monotonic()
    for t in threads:
        t.start()
    time.sleep(seconds)
    stop.set()
    for t in threads:
        t.join(5)
    wall = time.monotonic() - wall0
    src_cpu = src.cpu_s
    gps_cpu = gps.reader.cpu_s
    src.stop()
    gps.stop()
    tx_bus.shutdown()
    os.close(master)
    os.close(slave)
    cpu = src_cpu + gps_cpu + res["consumer_cpu_s"]
    res.update(label=label, wall_s=wall, cpu_s=cpu, share_pct=100 * cpu / wall,
               bus_reader_pct=100 * src_cpu / wall, gps_pct=100 * gps_cpu / wall,
               consumer_pct=100 * res["consumer_cpu_s"] / wall,
               overflow=src.counters.buffer_overflow)
    return res


def _virtual_buses():
    name = f"bench-{os.getpid()}-{time.monotonic_ns()}"
    return (can.Bus(interface="virtual", channel=name, receive_own_messages=False),
            can.Bus(interface="virtual", channel=name, receive_own_messages=False))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="real time of each reference-load run")
    ap.add_argument("--no-netns", action="store_true", help="skip the udp_multicast run")
    args = ap.parse_args()
    load = os.getloadavg()
    print(f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    print(f"decode classic 1 ch  : {bench_decode(False, 1, 60000, 64)} (batches of 64)")
    print(f"decode CAN FD 4 ch   : {bench_decode(True, 4, 30000, 64)} (batches of 64)")
    print(f"decode CAN FD 4 ch   : {bench_decode(True, 4, 30000, 8)} (batches of 8)")
    rate, n, base = bench_nmea()
    print(f"NMEA split+parse     : {rate:10.0f} sentences/s ({n} sentences of the real captures); "
          f"pynmea2.parse alone {base:.0f}/s, ratio {rate / base:.2f}")
    print("reference load: 4 ch x 10 kHz over CAN FD (1428.6 frames/s) + GPS 10 Hz (5 sentences/epoch) on a pty")
    runs = [("virtual, bus reader only (baseline)", _virtual_buses, False, 0.05),
            ("virtual, whole receive path, no linger", _virtual_buses, True, 0.0),
            ("virtual, whole receive path", _virtual_buses, True, 0.05)]
    ns = None
    if not args.no_netns and os.geteuid() == 0:
        try:
            from hil.netns import NetNamespace
            ns = NetNamespace().create()

            def mc():
                tx = ns.udp_multicast_bus(fd=True)
                rx = ns.udp_multicast_bus(fd=True)
                return tx, rx
            runs.append(("udp_multicast in netns, whole receive path", mc, True, 0.05))
        except Exception as exc:  # noqa: BLE001 - the benchmark reports why it skipped a run
            print(f"(udp_multicast run skipped: {exc})")
    try:
        for label, mk, dec, linger in runs:
            r = reference_load(args.seconds, mk, label, decode=dec, linger_s=linger)
            fps = r["frames"] / r["wall_s"]
            extra = (f", {r['samples'] / r['wall_s']:.0f} samples/s, {r['fixes'] / r['wall_s']:.1f} fixes/s, "
                     f"lost {r['lost']}, ADC rate {r['rate_hz']:.1f} Hz" if dec else "")
            print(f"{label:45s}: {r['share_pct']:5.2f} % of one core "
                  f"(bus reader {r['bus_reader_pct']:.2f} %, GPS reader {r['gps_pct']:.2f} %, "
                  f"consumer {r['consumer_pct']:.2f} %) at {fps:.0f} frames/s{extra}, overflow {r['overflow']}")
    finally:
        if ns is not None:
            ns.destroy()
    return 0


if __name__ == "__main__":
    sys.exit(main())
