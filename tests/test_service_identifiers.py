"""Identifiers from the configuration or the wire that reach a path or a log are checked
(issue 16: a vehicle id became a file name outside the data directory)."""

from __future__ import annotations

import functools
import operator

import pytest

from edge.service.config import ConfigError, config_from_mapping
from edge.service.daemon import Daemon
from edge.service.storage import RawStore, SummaryStore

HOSTILE = ["../../etc/x", "a/b", "tram 7", "tram\n7", "-rf", ".hidden", "", "x" * 65, "trä", "a;rm"]


@pytest.mark.parametrize("value", HOSTILE)
def test_vehicle_id_refused_naming_the_key(value):
    with pytest.raises(ConfigError) as e:
        config_from_mapping({"vehicle": {"id": value}}, source="t")
    assert "vehicle.id" in str(e.value)


@pytest.mark.parametrize("key", ["axle_box", "sensor_id"])
def test_channel_identifiers_refused_naming_the_key(key):
    with pytest.raises(ConfigError) as e:
        config_from_mapping({"channels": [{"id": 0, key: "../up"}]}, source="t")
    assert f"channels[0].{key}" in str(e.value) and "file names" in str(e.value)


def test_safe_identifiers_pass():
    cfg = config_from_mapping({"vehicle": {"id": "tram-7.A_2"}, "channels": [{"id": 0, "axle_box": "1L",
                                                                              "sensor_id": "S-001"}]}, source="t")
    assert cfg.vehicle_id == "tram-7.A_2"


def test_a_hostile_run_id_creates_nothing(tmp_path):
    cfg = config_from_mapping({"storage": {"data_dir": str(tmp_path / "data")}}, source="t")
    with pytest.raises(ValueError, match="run_id"):
        Daemon(cfg, run_id="../../escape")
    with pytest.raises(ValueError, match="run_id"):
        SummaryStore(tmp_path / "s", "../escape")
    with pytest.raises(ValueError, match="run_id"):
        RawStore(cfg.storage, "a/b", None)  # type: ignore[arg-type]
    assert list(tmp_path.iterdir()) == []


def test_wire_names_in_the_nmea_tally_are_safe_and_bounded():
    from drivers.nmea import MAX_TALLY_KEYS, NmeaDecoder

    def sentence(body: str) -> bytes:
        return f"${body}*{functools.reduce(operator.xor, body.encode(), 0):02X}\r\n".encode()

    dec = NmeaDecoder()
    letters = "QWXYJKU"
    for i in range(300):  # 300 distinct made-up sentence types, 60 talkers
        stype = "".join(letters[(i // 7 ** k) % 7] for k in range(3))
        dec.feed(sentence(f"GP{stype},1,2") + sentence(f"Z{i % 60:02d}"[:2] + "GGA,1"), float(i))
    keys = list(dec.stats.ignored)
    assert len(keys) <= MAX_TALLY_KEYS + 1 and "other" in keys
    assert all(k.replace("-", "").replace("?", "").isalnum() for k in keys), keys
    assert dec.stats.consistent()
