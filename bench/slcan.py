"""Benchmark of the slcan link: opens against a streaming adapter, and the reader's CPU per frame.

Prints:
1. `--opens` times (default 50): a fresh `CanSource` on interface ``slcan`` opens the
   emulated USB-CAN adapter's pty while the emulated ADC streams 1 channel at 10 kHz
   over CAN FD (~357 frames/s, the `check` test's device), listens `--listen-s`, and
   stops. Counted: opens that got no frame, that lost frames at the adapter
   (overrun), whose stop took over 1 s, or that left a read error. This loop
   reproduced the open-time link failure (CHANGELOG, "Known open defects").
2. The reader thread's CPU per 64-byte CAN FD frame over the same link: python-can's
   own `slcanBus` (byte by byte: the baseline) and `drivers.slcan_bus.SlcanBus`
   (chunked), measured in this run, and their ratio.
The load average is printed with each part: the machine is shared.

    python bench/slcan.py [--opens 50] [--listen-s 1.0]
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time

if __name__ == "__main__" and not __package__:
    # run as a file (`python bench/slcan.py`): bench/ would come first on sys.path, where
    # sim.py, hil.py and drivers.py stand for the packages; run as the module instead
    os.execv(sys.executable, [sys.executable, "-m", "bench.slcan", *sys.argv[1:]])

import can
import numpy as np

from drivers.can_source import BusConfig, CanSource
from hil.emulators import EmulatedAdc
from hil.slcan_adapter import SlcanAdapter, open_host_bus


def _load() -> str:
    return "load average {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def opens(n: int, listen_s: float) -> None:
    counts = np.random.default_rng(5).integers(-2000, 2000, size=(int(600 * 10000), 1)).astype(np.int16)
    bad = {"no frame": 0, "overrun": 0, "slow stop": 0, "read error": 0}
    got_total = 0
    with SlcanAdapter() as adapter:
        adc = EmulatedAdc(adapter.bus, counts, 10000.0, 0.01, adc_id=0, fd=True)
        adc.start()
        try:
            for _ in range(n):
                over0 = adapter.counters.frames_overrun
                src = CanSource(BusConfig("slcan", adapter.slave_path, {"bitrate": 500_000, "fd": True})).start()
                got = 0
                t_end = time.monotonic() + listen_s
                while time.monotonic() < t_end:
                    got += len(src.get_batch(8192, 0.05)[0])
                t0 = time.monotonic()
                src.stop()
                got += len(src.get_batch(src.capacity, 0.0, linger_s=0.0)[0])
                got_total += got
                bad["no frame"] += got == 0
                bad["overrun"] += adapter.counters.frames_overrun > over0
                bad["slow stop"] += time.monotonic() - t0 > 1.0
                bad["read error"] += src.last_error is not None
        finally:
            adc.stop()
            adc.join(3.0)
    failed = ", ".join(f"{k} {v}" for k, v in bad.items())
    print(f"opens: {n} opens of {listen_s:g} s against a streaming adapter, {got_total} frames; {failed} ({_load()})")


def cpu_per_frame(opener, n_frames: int) -> float:
    """CPU of the reading thread per FD frame, s: frames pushed through the adapter as fast as it reads."""
    with SlcanAdapter(buffer_bytes=n_frames * 200) as adapter:
        bus = opener(adapter.slave_path)
        try:
            t_end = time.monotonic() + 5.0
            while not adapter.is_open and time.monotonic() < t_end:
                time.sleep(0.01)
            msg = can.Message(arbitration_id=0x120, is_extended_id=False, is_fd=True, data=bytes(range(64)))
            result: list[float] = []

            def reader() -> None:
                c0 = time.thread_time()
                k = 0
                t_stop = time.monotonic() + 120.0
                while k < n_frames and time.monotonic() < t_stop:
                    if bus.recv(0.5) is not None:
                        k += 1
                result.append((time.thread_time() - c0) / max(k, 1))

            th = threading.Thread(target=reader)
            th.start()
            for _ in range(n_frames):
                adapter.bus.send(msg)
            th.join()
            return result[0]
        finally:
            bus.shutdown()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--opens", type=int, default=50)
    ap.add_argument("--listen-s", type=float, default=1.0)
    ap.add_argument("--frames", type=int, default=3000)
    args = ap.parse_args()
    opens(args.opens, args.listen_s)
    base = cpu_per_frame(lambda p: open_host_bus(p, fd=True), args.frames)
    ours = cpu_per_frame(lambda p: BusConfig("slcan", p, {"bitrate": 500_000, "fd": True}).open(), args.frames)
    print(f"reader CPU per 64-byte FD frame: python-can slcanBus {base * 1e3:.3f} ms (baseline), "
          f"SlcanBus {ours * 1e3:.3f} ms, ratio {ours / base:.3f} ({_load()})")


if __name__ == "__main__":
    main()
