"""Raw MCAP v1: round trip through our reader AND the standard mcap reader; torn files."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader

from drivers.types import SampleBlock
from edge.formats import rawlog
from edge.formats.rawlog import AccelBlock, FixMessage, JsonMessage, NmeaMessage, RawFormatError, RawReader, RawWriter, RunMetadata

T0_NS = 1_767_225_600_000_000_000  # 2026-01-01T00:00:00Z


def _meta(n_channels: int = 2) -> RunMetadata:
    return RunMetadata(
        sample_rate_hz=10000.0,
        scale_mps2_per_count=tuple(0.0153 * (i + 1) for i in range(n_channels)),
        vehicle_id="tram-07",
        sensor_id="ab-1",
        run_id="run-1",
        source="test",
        adc_range_mps2=500.0,
        channels=tuple(rawlog.ChannelInfo(i, f"axle1-{i}", "left" if i == 0 else "right") for i in range(n_channels)),
        start_utc="2026-01-01T00:00:00Z",
        extra={"note": "x"},
    )


def test_round_trip_our_reader_and_standard_mcap_reader(tmp_path):
    path = tmp_path / "raw.mcap"
    rng = np.random.default_rng(1)
    blocks = [rng.integers(-32768, 32768, size=(500, 2), dtype=np.int16) for _ in range(20)]
    with RawWriter(path, _meta()) as w:
        for i, b in enumerate(blocks):
            w.write_accel(i * 500, b, receive_monotonic_ns=10**9 + i * 5 * 10**7, log_time_ns=T0_NS + i * 5 * 10**7)
        w.write_nmea("$GPRMC,000000.00,A,5212.0000,N,00007.0000,E,19.4,90.0,010126,,,A*6B\r\n", 7, T0_NS + 7)
        w.write_fix(52.2, 0.1166, T0_NS, T0_NS + 8, altitude_m=12.0, horizontal_variance_m2=4.0)
        w.write_summary({"schema_version": 1, "section": 0, "levels_db": [1.0, float("nan")]}, T0_NS + 9)
        w.write_status({"state": "running"}, T0_NS + 10)

    # The standard reader, seeking (summary + footer present): topics, schemas, counts.
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {rawlog.TOPIC_METADATA, rawlog.TOPIC_ACCEL, rawlog.TOPIC_FIX, rawlog.TOPIC_NMEA,
                               rawlog.TOPIC_SUMMARY, rawlog.TOPIC_STATUS}
        fix_schema = summary.schemas[topics[rawlog.TOPIC_FIX].schema_id]
        assert fix_schema.name == "foxglove.LocationFix" and fix_schema.encoding == "jsonschema"
        assert topics[rawlog.TOPIC_FIX].message_encoding == "json"
        assert summary.statistics.message_count == 1 + 20 + 4
        md = list(reader.iter_metadata())
        assert md[0].name == "roughlog" and md[0].metadata["format_version"] == "1"
        fixes = [json.loads(m.data) for _, ch, m in reader.iter_messages(topics=[rawlog.TOPIC_FIX])]
        assert fixes[0]["timestamp"] == {"sec": T0_NS // 10**9, "nsec": 0}
        assert fixes[0]["latitude"] == 52.2 and len(fixes[0]["position_covariance"]) == 9
        # Accel payloads decoded independently of edge.rawlog: header layout as documented.
        msgs = [m for _, _, m in reader.iter_messages(topics=[rawlog.TOPIC_ACCEL])]
        d = msgs[3].data
        header_bytes, c, n = int.from_bytes(d[0:2], "little"), int.from_bytes(d[2:4], "little"), int.from_bytes(d[4:8], "little")
        assert (header_bytes, c, n) == (32 + 8, 2, 500)
        assert int.from_bytes(d[8:16], "little") == 1500
        np.testing.assert_array_equal(np.frombuffer(d[header_bytes:], "<i2").reshape(n, c), blocks[3])

    items = list(RawReader(path))
    meta = items[0]
    assert isinstance(meta, RunMetadata) and meta == _meta()
    accel = [x for x in items if isinstance(x, AccelBlock)]
    assert len(accel) == 20
    for i, b in enumerate(accel):
        np.testing.assert_array_equal(b.counts, blocks[i])
        assert b.first_counter == i * 500 and b.log_time_ns == T0_NS + i * 5 * 10**7
    np.testing.assert_allclose(accel[0].scale_mps2_per_count, [0.0153, 0.0306], rtol=1e-6)
    nmea = [x for x in items if isinstance(x, NmeaMessage)][0]
    assert nmea.text.endswith("*6B") and nmea.receive_monotonic_ns == 7
    fix = [x for x in items if isinstance(x, FixMessage)][0]
    assert fix.fix_time_ns == T0_NS and fix.horizontal_variance_m2 == 4.0
    summ = [x for x in items if isinstance(x, JsonMessage) and x.topic == rawlog.TOPIC_SUMMARY][0]
    assert summ.record["levels_db"] == [1.0, None]  # NaN is not valid JSON: written as null


def test_sample_block_with_lost_rows_round_trips_as_counter_gap(tmp_path):
    path = tmp_path / "raw.mcap"
    valid = np.ones(100, bool)
    valid[10:20] = False
    samples = np.arange(200, dtype=np.int16).reshape(100, 2)
    block = SampleBlock(5000, samples, valid, 12.5, 0.0153, 10000.0)
    meta = RunMetadata(sample_rate_hz=10000.0, scale_mps2_per_count=(0.0153, 0.0153))
    with RawWriter(path, meta) as w:
        assert w.write_sample_block(block, T0_NS) == 2
    got = [x.to_sample_block() for x in RawReader(path) if isinstance(x, AccelBlock)]
    assert [(g.first_counter, g.n_samples) for g in got] == [(5000, 10), (5020, 80)]
    np.testing.assert_array_equal(got[1].samples, samples[20:])
    assert got[1].receive_monotonic_s == pytest.approx(12.5)


def test_truncated_file_reads_up_to_the_torn_end(tmp_path):
    path = tmp_path / "raw.mcap"
    rng = np.random.default_rng(2)
    with RawWriter(path, _meta(), chunk_size_bytes=16 * 1024, flush_interval_s=None) as w:
        for i in range(200):
            w.write_accel(i * 100, rng.integers(-1000, 1000, size=(100, 2), dtype=np.int16), i, T0_NS + i)
    data = path.read_bytes()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(data[: len(data) * 2 // 3])
    with open(torn, "rb") as f, pytest.raises(McapError):
        make_reader(f).get_summary().statistics  # the standard seeking reader refuses it
    reader = RawReader(torn)
    blocks = [x for x in reader if isinstance(x, AccelBlock)]
    assert reader.torn and reader.error
    assert 50 < len(blocks) < 200
    # What was read is exactly the head of what was written, in order, with no gap.
    assert [b.first_counter for b in blocks] == [i * 100 for i in range(len(blocks))]
    # A file torn before its metadata chunk is not a recording: refused by name.
    head = tmp_path / "head.mcap"
    head.write_bytes(data[:40])
    with pytest.raises(RawFormatError, match="metadata"):
        list(RawReader(head))


WRITER_SCRIPT = r"""
import sys, time, numpy as np
from edge.formats.rawlog import RawWriter, RunMetadata
meta = RunMetadata(sample_rate_hz=10000.0, scale_mps2_per_count=(0.01,))
w = RawWriter(sys.argv[1], meta, flush_interval_s=0.05, fsync_interval_s=0.1)
i = 0
while True:
    w.write_accel(i * 1000, np.full((1000, 1), i % 30000, dtype=np.int16), i, i)
    i += 1
    if i == 20:
        print("ready", flush=True)
    time.sleep(0.005)
"""


def test_writer_killed_by_sigkill_leaves_a_readable_file(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", WRITER_SCRIPT, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(0.3)
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    reader = RawReader(path)
    blocks = [x for x in reader if isinstance(x, AccelBlock)]
    assert reader.metadata is not None and reader.metadata.sample_rate_hz == 10000.0
    assert len(blocks) >= 20
    assert [b.first_counter for b in blocks] == [i * 1000 for i in range(len(blocks))]
    assert all(int(b.counts[0, 0]) == i % 30000 for i, b in enumerate(blocks))


def test_bad_values_refused_by_name(tmp_path):
    with pytest.raises(RawFormatError, match="sample_rate_hz"):
        RunMetadata(sample_rate_hz=0.0, scale_mps2_per_count=(0.01,))
    with pytest.raises(RawFormatError, match="scale"):
        RunMetadata(sample_rate_hz=1.0, scale_mps2_per_count=(-1.0,))
    with RawWriter(tmp_path / "x.mcap", _meta()) as w:
        with pytest.raises(RawFormatError, match="channels"):
            w.write_accel(0, np.zeros((10, 3), np.int16), 0, 0)
        with pytest.raises(RawFormatError, match="int16"):
            w.write_accel(0, np.full((10, 2), 40000, np.int32), 0, 0)
    with pytest.raises(RawFormatError, match="bytes"):
        rawlog.decode_accel_block(b"\x28\x00\x02\x00\x05\x00\x00\x00" + b"\x00" * 32)  # says 5 rows, has none
    bad = dict(_meta().to_json(), format_version=3)  # 1 and 2 are read (2: accel_encoding)
    with pytest.raises(RawFormatError, match="format_version"):
        RunMetadata.from_json(bad)
