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
3. The sustained rate of the whole link (emulated adapter, its default 64 kB FIFO, the
   pty, the reader): 64-byte FD frames sent at a paced rate (10 ms ticks, as the
   emulated ADC sends) for `--sustain-s`, doubled from 250/s until the adapter
   overruns or the reader is more than 1 s behind; the highest rate that held, for
   python-can's reader (baseline) and SlcanBus. `edge.commands.hil.FRAME_BUDGET`
   ("slcan") is set from this figure measured on a loaded machine (its comment).
The load average is printed with each part: the machine is shared.

    python bench/slcan.py [--opens 50] [--listen-s 1.0] [--sustain-s 3] [--only-sustained]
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


def _carries(opener, fps: float, sustain_s: float) -> bool:
    """True if the link carried `fps` 64-byte FD frames/s for `sustain_s` (paced in 10 ms ticks, as
    the emulated ADC sends) with no frame overrun at the adapter and every frame read within 1 s
    of the last sent."""
    msg = can.Message(arbitration_id=0x120, is_extended_id=False, is_fd=True, data=bytes(range(64)))
    with SlcanAdapter() as adapter:
        bus = opener(adapter.slave_path)
        try:
            t_end = time.monotonic() + 5.0
            while not adapter.is_open and time.monotonic() < t_end:
                time.sleep(0.01)
            got = [0]
            done = threading.Event()

            def reader() -> None:
                while not done.is_set():
                    if bus.recv(0.05) is not None:
                        got[0] += 1

            th = threading.Thread(target=reader)
            th.start()
            sent = 0
            t0 = time.monotonic()
            k = 0
            while (el := time.monotonic() - t0) < sustain_s and adapter.counters.frames_overrun == 0:
                k += 1
                while sent < fps * min(el + 0.01, sustain_s):
                    adapter.bus.send(msg)
                    sent += 1
                time.sleep(max(0.0, t0 + k * 0.01 - time.monotonic()))
            t_late = time.monotonic() + 1.0
            while got[0] < sent and time.monotonic() < t_late:
                time.sleep(0.01)
            done.set()
            th.join(5.0)
            return adapter.counters.frames_overrun == 0 and got[0] >= sent
        finally:
            bus.shutdown()


def sustained_rate(opener, sustain_s: float, top_fps: float = 32000.0) -> float:
    """The highest FD frames/s the link carries (`_carries`): doubled from 250/s until it fails,
    then 1.5x the last that held is tried; 0 if 250/s fails."""
    held = 0.0
    fps = 250.0
    while fps <= top_fps and _carries(opener, fps, sustain_s):
        held = fps
        fps *= 2.0
    if held and fps <= top_fps and _carries(opener, 1.5 * held, sustain_s):
        held *= 1.5
    return held


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--opens", type=int, default=50)
    ap.add_argument("--listen-s", type=float, default=1.0)
    ap.add_argument("--frames", type=int, default=3000)
    ap.add_argument("--sustain-s", type=float, default=3.0)
    ap.add_argument("--only-sustained", action="store_true", help="part 3 alone")
    args = ap.parse_args()
    if args.only_sustained:
        sustained(args.sustain_s)
        return
    opens(args.opens, args.listen_s)
    base = cpu_per_frame(lambda p: open_host_bus(p, fd=True), args.frames)
    ours = cpu_per_frame(lambda p: BusConfig("slcan", p, {"bitrate": 500_000, "fd": True}).open(), args.frames)
    print(f"reader CPU per 64-byte FD frame: python-can slcanBus {base * 1e3:.3f} ms (baseline), "
          f"SlcanBus {ours * 1e3:.3f} ms, ratio {ours / base:.3f} ({_load()})")
    sustained(args.sustain_s)


def sustained(sustain_s: float) -> None:
    base = sustained_rate(lambda p: open_host_bus(p, fd=True), sustain_s)
    ours = sustained_rate(lambda p: BusConfig("slcan", p, {"bitrate": 500_000, "fd": True}).open(), sustain_s)
    print(f"sustained 64-byte FD frames/s over the link ({sustain_s:g} s, no overrun, none late): python-can "
          f"slcanBus {base:.0f} (baseline), SlcanBus {ours:.0f}, ratio {f'{ours / base:.1f}' if base else '-'} "
          f"({_load()})")


if __name__ == "__main__":
    main()
