"""Coverage-guided fuzzing (atheris, libFuzzer) of what comes from the wire (issue 16).

Targets, each a property checked on every input, not only "does not raise":

- ``nmea``: bytes -> `drivers.nmea.NmeaDecoder` in fuzzed chunks. Never raises; every
  sentence counted once (`NmeaStats.consistent`); a fix's UTC is nan or in 1980..2200;
  afterwards two clean RMC+GGA epochs come out valid with their own time (not poisoned).
- ``can``: bytes -> CAN frames (sample classic/FD, configuration, any id and length) ->
  `drivers.can_adc.AdcDecoder.decode_frames` in batches. Never raises; every frame
  accounted once (`DriverCounters.consistent`); afterwards a configuration and a clean
  run of CAN FD frames past everything seen come out complete and exact.
- ``serial``: bytes (the fuzzer's, with sample and configuration frames spliced in at
  fuzzed counters) -> `drivers.serial_adc.SerialAdcDecoder`. Same properties.
- ``sequencer``: bytes -> frames (counter, length, receive-time step) ->
  `drivers.sequencer.Sequencer.push`/`poll`. Never raises; frames accounted once; no
  block moves backwards except at a counted restart; a clean run afterwards is exact.

The suite runs each for a few seconds (tests/test_drivers_fuzz.py); a longer run:

    python bench/fuzz.py --target all --seconds 300

prints, per target, the inputs executed, the coverage reached (libFuzzer's ``cov:``) and
the executions per second; a failing input is written as ``crash-*`` under ``--artifacts``
(replay it with ``python bench/fuzz.py --target X --artifacts DIR crash-FILE``).
"""

from __future__ import annotations

import argparse
import os
import shutil
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if __name__ == "__main__" and not __package__:
    # run as a file (`python bench/fuzz.py`): bench/ would come first on sys.path, where
    # sim.py, hil.py and drivers.py stand for the packages; run as the module instead
    os.execv(sys.executable, [sys.executable, "-m", "bench.fuzz", *sys.argv[1:]])

TARGETS = ("nmea", "can", "serial", "sequencer")  # "mixed": all four in one process (the suite's run)


# ---------------------------------------------------------------------------
# properties (imported inside atheris.instrument_imports() in the fuzzing process)


def _setup_targets():
    import numpy as np

    from drivers.can_adc import (
        CONFIG_ID,
        SAMPLE_ID_CLASSIC,
        SAMPLE_ID_FD,
        AdcDecoder,
        AdcEncoder,
        encode_config_payload,
    )
    from drivers.nmea import NmeaDecoder
    from drivers.sequencer import Sequencer
    from drivers.serial_adc import (
        SerialAdcDecoder,
        SerialAdcEncoder,
        encode_config_frame,
        encode_sample_frame,
    )
    from drivers.types import AdcConfig, DriverCounters

    meta = {"scale_mps2_per_count": 0.01, "sample_rate_hz": 10000.0, "adc_id": 0}

    def exact(blocks, first: int, counts) -> None:
        got = {}
        for b in blocks:
            for c, row, v in zip(b.counters.tolist(), b.samples, b.valid):
                if v and first <= c < first + counts.shape[0]:
                    got[c] = row
        if len(got) != counts.shape[0]:
            raise AssertionError(f"poisoned: {counts.shape[0] - len(got)} clean slots missing after the input")
        if not np.array_equal(np.array([got[c] for c in sorted(got)]), counts):
            raise AssertionError("poisoned: clean values changed")

    def sentence(body: str) -> bytes:
        cs = 0
        for ch in body.encode():
            cs ^= ch
        return f"${body}*{cs:02X}\r\n".encode()

    clean_nmea = [sentence(f"GPRMC,2359{s}.00,A,4807.038,N,01131.000,E,10.0,84.4,160126,,,A")
                  + sentence(f"GPGGA,2359{s}.00,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,")
                  for s in ("57", "58", "59")]

    def fuzz_nmea(data: bytes) -> None:
        dec = NmeaDecoder()
        t = 0.0
        i = 0
        while i < len(data):
            n = 1 + data[i] % 64
            t += 0.05
            for f in dec.feed(data[i + 1:i + 1 + n], t):
                if not (f.utc_s != f.utc_s or 3.1e8 < f.utc_s < 7.3e9):
                    raise AssertionError(f"fix UTC {f.utc_s} out of range")
            i += 1 + n
        dec.feed(b"\r\n", t)
        dec.flush(t)
        if not dec.stats.consistent():
            raise AssertionError(f"sentences not accounted once: {dec.stats.as_dict()}")
        # an epoch at the time of day just emitted is a late repeat by design (NmeaParser)
        late = dec.parser._emitted_tod
        fixes = []
        for k, s in enumerate(clean_nmea):
            fixes += dec.feed(s, t + 10 + k)
        fixes += dec.flush(t + 20)
        tods = [round(f.time_of_day_s) for f in fixes if f.valid and f.time_of_day_s >= 86397]
        if tods != [x for x in (86397, 86398, 86399) if late is None or round(late) != x]:
            raise AssertionError(f"poisoned: clean epochs gave {tods}")

    can_cfg = AdcConfig(adc_id=0, sample_rate_hz=10000.0, n_channels=4, scale_mps2_per_count=0.01)
    can_enc = AdcEncoder(can_cfg, fd=True)
    rng = np.random.default_rng(0)
    can_counts = rng.integers(-30000, 30000, size=(can_enc.k * 12, 4)).astype(np.int16)

    def fuzz_can(data: bytes) -> None:
        dec = AdcDecoder(0, can_cfg if data[:1] != b"\0" else None, max_gap_slots=2000)
        ids, datas = [], []
        i, t = 1, 0.0
        while i + 2 <= len(data):
            kind, n = data[i], data[i + 1]
            i += 2
            ident = (SAMPLE_ID_CLASSIC, SAMPLE_ID_FD, CONFIG_ID, -1)[kind % 4] if kind < 200 else kind * 8 + n % 8
            ln = {SAMPLE_ID_CLASSIC: 8, SAMPLE_ID_FD: 64, CONFIG_ID: 8}.get(ident, n % 65) if n < 240 else n % 65
            ids.append(ident)
            datas.append(data[i:i + ln].ljust(ln, b"\0"))
            i += ln
            if kind & 0x80 or len(ids) >= 16:
                t += 0.001 * (1 + n % 50)
                dec.decode_frames(np.array(ids, np.int64), datas, np.full(len(ids), t))
                ids, datas = [], []
                if n % 7 == 0:
                    dec.poll(t)
        if ids:
            dec.decode_frames(np.array(ids, np.int64), datas, np.full(len(ids), t))
        dec.flush()
        if not dec.counters.consistent():
            raise AssertionError(f"frames not accounted once: {dec.counters.as_dict()}")
        dec.decode_frames(np.array([CONFIG_ID]), [encode_config_payload(can_cfg)], np.array([t]))
        seq = dec._seq[True]
        first = max(seq._max_seen, seq.next_counter or 0) + 2000 + 1000
        msgs = can_enc.sample_frames(first, can_counts)
        exact(dec.decode_messages(msgs, np.arange(len(msgs)) * 1e-4 + t + 1) + dec.flush(), first, can_counts)

    ser_cfg = AdcConfig(adc_id=0, sample_rate_hz=10000.0, n_channels=2, scale_mps2_per_count=0.01)
    ser_counts = rng.integers(-30000, 30000, size=(200, 2)).astype(np.int16)

    def fuzz_serial(data: bytes) -> None:
        dec = SerialAdcDecoder(0, ser_cfg, max_gap_slots=2000)
        i, t = 0, 0.0
        while i < len(data):
            op = data[i]
            i += 1
            if op < 64 and i + 5 <= len(data):  # a valid frame at a fuzzed counter, maybe torn
                counter, k = struct.unpack_from("<IB", data, i)
                i += 5
                f = encode_sample_frame(0, counter, np.ones((1 + k % 40, 1 + op % 3), np.int16))
                chunk = f if op & 1 else f[: 1 + k % len(f)]
            elif op < 72:
                chunk = encode_config_frame(ser_cfg)
            else:
                chunk = data[i:i + 1 + op % 48]
                i += len(chunk)
            t += 0.001
            dec.feed(chunk, t)
            if op % 11 == 0:
                dec.poll(t + 1)
        dec.feed(b"\0" * 16, t)
        dec.flush()
        if not dec.counters.consistent():
            raise AssertionError(f"frames not accounted once: {dec.counters.as_dict()}")
        seq = dec._seq
        first = max(seq._max_seen, seq.next_counter or 0) + 2000 + 1000
        enc = SerialAdcEncoder(ser_cfg, slots_per_frame=20, first_counter=first)
        exact(dec.feed(enc.config_frame() + enc.feed(ser_counts), t + 1) + dec.flush(), first, ser_counts)

    seq_counts = rng.integers(-30000, 30000, size=(200, 1)).astype(np.int16)

    def fuzz_sequencer(data: bytes) -> None:
        if not data:
            return
        c = DriverCounters()
        s = Sequencer(16 if data[0] & 1 else 32, c, reorder_window_frames=data[0] % 9, max_gap_slots=300,
                      history=64)
        pushed, t, last_end = 0, 0.0, None
        i = 1
        while i + 6 <= len(data):
            wire, k, step = struct.unpack_from("<IBB", data, i)
            i += 6
            n = 1 + step % 4
            frames = [((wire + j * (k % 16)) % s.modulus, 1 + (k + j) % 16) for j in range(n)]
            t += step * 1e-3
            restarts = c.restarts
            blocks = s.push(np.array([w for w, _ in frames]), np.array([ln for _, ln in frames]),
                            [np.full((ln, 1), 3, np.int16) for _, ln in frames], np.full(n, t), 1, meta)
            if step & 0x80:
                blocks += s.poll(t + 1, 1, meta)
            pushed += n
            if c.restarts != restarts:
                last_end = None
            for b in blocks:
                if last_end is not None and c.restarts == restarts and b.first_counter < last_end:
                    raise AssertionError(f"stream moved backwards: {b.first_counter} < {last_end}")
                if b.samples.shape != (b.n_samples, 1) or b.first_counter < 0:
                    raise AssertionError("malformed block")
                last_end = b.end_counter
        s.flush(1, meta)
        if c.frames_ok + c.frames_duplicated + c.frames_late != pushed:
            raise AssertionError(f"frames not accounted once: {c.as_dict()} for {pushed}")
        first = max(s._max_seen, s.next_counter or 0) + 300 + 1000
        out = []
        for j in range(0, 200, 10):
            out += s.push(np.array([(first + j) % s.modulus]), np.array([10]), [seq_counts[j:j + 10]],
                          np.array([t + 2 + j * 1e-4]), 1, meta)
        exact(out + s.flush(1, meta), first, seq_counts)

    seeds = {
        "nmea": [b"\x3f" + b"".join(clean_nmea)[:64] + b"\x3f" + b"".join(clean_nmea)[64:128]],
        "can": [b"\x01" + bytes([2, 0]) + encode_config_payload(can_cfg)
                + b"".join(bytes([1, 0]) + m.data for m in can_enc.sample_frames(0, can_counts[:can_enc.k * 4]))],
        "serial": [encode_config_frame(ser_cfg).join([b"\x40", b""])
                   + b"".join(b"\x01" + struct.pack("<IB", 20 * j, 19) for j in range(6))],
        "sequencer": [b"\x08" + b"".join(struct.pack("<IBB", 10 * j, 10, 1) for j in range(8))],
    }
    def fuzz_mixed(data: bytes) -> None:
        # one process for all four (the suite's short run pays one start-up): the first byte picks
        if data:
            (fuzz_nmea, fuzz_can, fuzz_serial, fuzz_sequencer)[data[0] % 4](data[1:])

    seeds["mixed"] = [bytes([k]) + seed for k, t in enumerate(TARGETS) for seed in seeds[t]]
    return {"nmea": fuzz_nmea, "can": fuzz_can, "serial": fuzz_serial, "sequencer": fuzz_sequencer,
            "mixed": fuzz_mixed}, seeds


def _fuzz_main(target: str, libfuzzer_args: list[str]) -> None:
    """Runs in the fuzzing process: instrument the drivers, then hand over to libFuzzer."""
    import atheris

    with atheris.instrument_imports(include=["drivers"]):
        import drivers.can_adc
        import drivers.nmea
        import drivers.sequencer
        import drivers.serial_adc  # noqa: F401
    targets, seeds = _setup_targets()
    fn = targets[target]
    corpus = [a for a in libfuzzer_args if not a.startswith("-")]
    if corpus and os.path.isdir(corpus[0]) and not os.listdir(corpus[0]):
        for k, seed in enumerate(seeds[target]):
            Path(corpus[0], f"seed-{k}").write_bytes(seed)
    atheris.Setup([sys.argv[0], *libfuzzer_args], fn)
    atheris.Fuzz()


def run_target(target: str, seconds: float, artifacts: Path, extra: list[str] | None = None) -> dict:
    """Fuzz one target in its own process for `seconds`; what libFuzzer reported."""
    artifacts.mkdir(parents=True, exist_ok=True)
    for old in artifacts.glob(f"{target}-crash-*"):
        old.unlink()  # a previous run's find, already reported then
    corpus = Path(tempfile.mkdtemp(prefix=f"fuzz-{target}-", dir=artifacts))
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, "-m", "bench.fuzz", "--child", target, "--",
           f"-max_total_time={max(1, int(seconds))}", f"-artifact_prefix={artifacts}/{target}-",
           "-print_final_stats=1", "-max_len=2048", *(extra or []), str(corpus)]
    t0 = time.monotonic()
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=seconds + 120, check=False)
    wall_s = time.monotonic() - t0
    log = r.stdout + r.stderr
    stats = {"target": target, "returncode": r.returncode, "wall_s": wall_s, "log": log}
    for line in log.splitlines():
        if line.startswith("stat::number_of_executed_units:"):
            stats["runs"] = int(line.split(":")[-1])
        elif line.startswith("stat::average_exec_per_sec:"):
            stats["exec_per_s"] = int(line.split(":")[-1])
        elif " cov: " in line:
            try:
                stats["cov"] = int(line.split(" cov: ")[1].split()[0])
            except (IndexError, ValueError):
                pass
    stats["crashes"] = sorted(str(p) for p in artifacts.glob(f"{target}-crash-*"))
    shutil.rmtree(corpus, ignore_errors=True)
    return stats


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--child"]:
        _fuzz_main(argv[1], argv[3:] if argv[2:3] == ["--"] else argv[2:])
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--target", default="all", choices=(*TARGETS, "mixed", "all"))
    ap.add_argument("--seconds", type=float, default=60.0, help="per target (default 60)")
    ap.add_argument("--artifacts", type=Path, default=Path(tempfile.gettempdir()) / "roughlog-fuzz")
    ap.add_argument("replay", nargs="*", help="crash files to replay instead of fuzzing")
    args = ap.parse_args(argv)
    targets = TARGETS if args.target == "all" else (args.target,)
    if args.replay:
        targets_fns, _ = _setup_targets()
        for f in args.replay:
            targets_fns[args.target](Path(f).read_bytes())
            print(f"{f}: no failure")
        return 0
    print(f"load average at start: {os.getloadavg()[0]:.2f} (cores: {os.cpu_count()})")
    failed = 0
    for t in targets:
        s = run_target(t, args.seconds, args.artifacts)
        print(f"fuzz {t:9s}: {s.get('runs', 0):8d} inputs in {s['wall_s']:6.1f} s "
              f"({s.get('exec_per_s', 0)} exec/s), coverage {s.get('cov', 0)} edges, "
              f"exit {s['returncode']}, crashes {len(s['crashes'])}")
        for c in s["crashes"]:
            print(f"  failing input: {c}")
        if s["returncode"] != 0:
            failed += 1
            print("\n".join(s["log"].splitlines()[-30:]))
    print(f"load average at end: {os.getloadavg()[0]:.2f}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
