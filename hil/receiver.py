"""The daemon's CAN receive path alone, in a process of its own (for bench/hil.py).

``python -m hil.receiver INTERFACE:CHANNEL[,key=value...]`` opens the bus with the
drivers' `CanSource` (own reader thread, bounded buffer) and decodes with
`AdcDecoder`, exactly as the daemon's ADC source does, prints ``ready`` once the bus
is open, and on SIGTERM (or after `--idle-exit-s` without frames, once some came)
prints one JSON line: samples received and lost, the decoder's and the source's
counters, CPU seconds. It is what the transport benchmark measures loss with when
the whole daemon would be too heavy to sweep rates and channel counts.
"""

from __future__ import annotations

import argparse
import json
import sys
import time


def main(argv: list[str] | None = None) -> int:
    from drivers.can_adc import AdcDecoder
    from drivers.can_source import BusConfig, CanSource
    from edge.service.daemon import SignalFlag

    p = argparse.ArgumentParser(prog="python -m hil.receiver", description=__doc__.splitlines()[0])
    p.add_argument("bus", help="INTERFACE:CHANNEL[,key=value...] (drivers.can_source.BusConfig.parse)")
    p.add_argument("--adc-id", type=int, default=0)
    p.add_argument("--idle-exit-s", type=float, default=0.0,
                   help="exit this long after the last frame (0: only on SIGTERM)")
    args = p.parse_args(argv)

    # the handler only records the signal; the loop below polls it at get_batch's 50 ms
    # timeout (an Event.set() in the handler can wait for ever on a lock the main thread
    # holds: a second SIGTERM arriving inside the first handler's set(); SignalFlag)
    stop = SignalFlag().install()
    dec = AdcDecoder(args.adc_id)
    src = CanSource(BusConfig.parse(args.bus)).start()
    t_open = time.monotonic() + 10
    while not src.is_open and time.monotonic() < t_open:
        time.sleep(0.01)
    print("ready" if src.is_open else f"not-open {src.last_error}", flush=True)
    samples_ok = samples_lost = 0
    first_counter = last_end = None
    last_frame_s = None
    cpu0 = time.process_time()
    t0 = time.monotonic()

    def take(blocks) -> None:
        nonlocal samples_ok, samples_lost, first_counter, last_end
        for b in blocks:
            if first_counter is None:
                first_counter = b.first_counter
            last_end = b.end_counter
            samples_ok += b.n_samples - b.n_lost
            samples_lost += b.n_lost

    while not stop:
        msgs, rx = src.get_batch(4096, 0.05)
        now = time.monotonic()
        if msgs:
            last_frame_s = now
            take(dec.decode_messages(msgs, rx))
        take(dec.poll(now))
        if args.idle_exit_s > 0 and last_frame_s is not None and now - last_frame_s > args.idle_exit_s:
            break
    take(dec.flush())
    src.stop()
    out = {
        "samples_ok": samples_ok, "samples_lost": samples_lost,
        "first_counter": first_counter, "end_counter": last_end,
        "decoder": dec.counters.as_dict(), "source": src.counters.as_dict(),
        "frames_received": src.frames_received, "cpu_s": time.process_time() - cpu0,
        "wall_s": time.monotonic() - t0,
        "config": None if dec.last_config_frame is None else {
            "sample_rate_hz": dec.last_config_frame.sample_rate_hz,
            "n_channels": dec.last_config_frame.n_channels},
    }
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
