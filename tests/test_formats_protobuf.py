"""Protobuf accel blocks (issue 17): a raw file that generic MCAP tools decode, old files readable.

The generic side is mcap-protobuf-support's decoder on the plain `mcap` reader: no
roughlog code decodes the samples there.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from edge.formats import rawlog
import tomllib

from edge.service.config import ConfigError, config_from_mapping

T0 = 1_700_000_000_000_000_000


def _write(path, encoding, blocks, scale=(0.015, 0.015, 0.02)):
    meta = rawlog.RunMetadata(sample_rate_hz=2000.0, scale_mps2_per_count=scale, accel_encoding=encoding,
                              vehicle_id="tram-7")
    with rawlog.RawWriter(path, meta, start_time_ns=T0) as w:
        k = 0
        for i, b in enumerate(blocks):
            w.write_accel(k, b, 5_000_000 + i, T0 + i * 50_000_000)
            k += b.shape[0]
        w.write_nmea("$GPRMC,120000.00,A,5212.318,N,00007.308,E,10.0,90.0,020326,,,A*6B", 7, T0 + 1)


@pytest.fixture()
def blocks():
    rng = np.random.default_rng(4)
    return [rng.integers(-32768, 32768, size=(n, 3)).astype(np.int16) for n in (100, 1, 257)]


def test_a_generic_mcap_protobuf_decoder_reads_the_samples(tmp_path, blocks):
    path = tmp_path / "p.mcap"
    _write(path, "protobuf", blocks)
    got = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(topics=[rawlog.TOPIC_ACCEL]):
            assert (schema.name, schema.encoding, channel.message_encoding) == \
                ("roughlog.AccelBlock", "protobuf", "protobuf")
            counts = np.array([list(ch.counts) for ch in decoded.channels]).T
            got.append((decoded.first_counter, counts, [ch.scale_mps2_per_count for ch in decoded.channels],
                        decoded.sample_rate_hz, message.log_time))
    assert [g[0] for g in got] == [0, 100, 101]
    for (_, counts, scale, rate, _), b in zip(got, blocks):
        np.testing.assert_array_equal(counts, b)  # the int16 extremes included
        np.testing.assert_allclose(scale, [0.015, 0.015, 0.02], rtol=1e-7)
        assert rate == 2000.0


def test_roughlog_reads_both_encodings_to_the_same_blocks(tmp_path, blocks):
    items = {}
    for enc in ("binary", "protobuf"):
        _write(tmp_path / f"{enc}.mcap", enc, blocks)
        r = rawlog.RawReader(tmp_path / f"{enc}.mcap", strict=True)
        items[enc] = list(r)
        assert r.metadata.accel_encoding == enc
    acc = {e: [i for i in v if isinstance(i, rawlog.AccelBlock)] for e, v in items.items()}
    assert len(acc["binary"]) == len(acc["protobuf"]) == 3
    for a, b in zip(acc["binary"], acc["protobuf"]):
        assert (a.first_counter, a.receive_monotonic_ns, a.log_time_ns, a.sample_rate_hz) == \
            (b.first_counter, b.receive_monotonic_ns, b.log_time_ns, b.sample_rate_hz)
        np.testing.assert_array_equal(a.counts, b.counts)
        np.testing.assert_array_equal(a.scale_mps2_per_count, b.scale_mps2_per_count)
    nmea = [i.text for i in items["protobuf"] if isinstance(i, rawlog.NmeaMessage)]
    assert nmea == [i.text for i in items["binary"] if isinstance(i, rawlog.NmeaMessage)]


def _metadata_json(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _, channel, message in reader.iter_messages(topics=[rawlog.TOPIC_METADATA]):
            return json.loads(message.data)
    raise AssertionError("no metadata")


def test_binary_files_stay_version_1_and_protobuf_files_say_version_2(tmp_path, blocks):
    _write(tmp_path / "b.mcap", "binary", blocks)
    _write(tmp_path / "p.mcap", "protobuf", blocks)
    mb, mp = _metadata_json(tmp_path / "b.mcap"), _metadata_json(tmp_path / "p.mcap")
    # a version-1 file has no new key: readers of the old code read it as before
    assert mb["format_version"] == 1 and "accel_encoding" not in mb
    # a reader that knows only version 1 refuses a protobuf file by its version, not by
    # miscounting every block as malformed
    assert mp["format_version"] == 2 and mp["accel_encoding"] == "protobuf"
    with open(tmp_path / "p.mcap", "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert meta["roughlog"]["format_version"] == "2"
    bad = dict(mp, format_version=3)
    with pytest.raises(rawlog.RawFormatError, match="format_version 3 is not supported"):
        rawlog.RunMetadata.from_json(bad)
    with pytest.raises(rawlog.RawFormatError, match="accel_encoding 'json' is not known"):
        rawlog.RunMetadata.from_json(dict(mp, accel_encoding="json"))


def test_a_malformed_protobuf_block_is_counted_and_the_rest_is_read(tmp_path, blocks):
    path = tmp_path / "p.mcap"
    meta = rawlog.RunMetadata(sample_rate_hz=2000.0, scale_mps2_per_count=(1.0,) * 3, accel_encoding="protobuf")
    with rawlog.RawWriter(path, meta, start_time_ns=T0) as w:
        w.write_accel(0, blocks[0], 1, T0)
        w._add(w._ch_accel, b"\xff\xff\xff", T0 + 1, T0 + 1)  # not a protobuf message
        w.write_accel(100, blocks[1], 2, T0 + 2)
    r = rawlog.RawReader(path)
    acc = [i for i in r if isinstance(i, rawlog.AccelBlock)]
    assert [a.first_counter for a in acc] == [0, 100] and r.malformed == 1
    with pytest.raises(rawlog.RawFormatError, match="does not parse"):
        list(rawlog.RawReader(path, strict=True))


def test_roughlog_convert_keeps_every_message_and_replays_the_same(tmp_path, blocks):
    src = tmp_path / "b.mcap"
    _write(src, "binary", blocks)
    out = subprocess.run([sys.executable, "-m", "edge.cli", "convert", str(src), str(tmp_path / "p.mcap"),
                          "--accel-encoding", "protobuf"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "accel protobuf" in out.stdout
    a = [i for i in rawlog.RawReader(src) if not isinstance(i, rawlog.RunMetadata)]
    b = [i for i in rawlog.RawReader(tmp_path / "p.mcap") if not isinstance(i, rawlog.RunMetadata)]
    assert len(a) == len(b) == 4
    for x, y in zip(a, b):
        assert type(x) is type(y) and x.log_time_ns == y.log_time_ns
    again = subprocess.run([sys.executable, "-m", "edge.cli", "convert", str(src), str(tmp_path / "p.mcap"),
                            "--accel-encoding", "protobuf"], capture_output=True, text=True, timeout=120)
    assert again.returncode == 2 and "exists" in again.stderr


def test_the_daemon_configuration_takes_the_encoding_and_names_a_wrong_one():
    base = '[vehicle]\nid = "t"\n[sources.adc]\nkind = "can"\nsample_rate_hz = 10000.0\n' \
           '[sources.adc.can]\ninterface = "virtual"\nchannel = "x"\n[sources.gps]\nenabled = false\n'
    def load(text):
        return config_from_mapping(tomllib.loads(text))

    cfg = load(base + '[storage]\naccel_encoding = "protobuf"\n')
    assert cfg.storage.accel_encoding == "protobuf"
    assert load(base).storage.accel_encoding == "binary"
    with pytest.raises(ConfigError, match="accel_encoding"):
        load(base + '[storage]\naccel_encoding = "json"\n')
