"""The DBC contract and the codec: names and meanings fixed by shared/spec/can-alerts.md,
E2E profile 1 CRC and counter, encode/decode by signal name."""

from __future__ import annotations

import crccheck.crc
import cantools
import pytest

from vehicle_nlos.can.codec import (COUNTER_MODULO, DBC_PATH, Codec, crc8_e2e_p01, crc8_sae_j1850,
                                    next_counter)
from vehicle_nlos.errors import CanError, ConfigError
from vehicle_nlos.msgs import AlertLevel, Fault, StabState


@pytest.fixture(scope="module")
def codec() -> Codec:
    return Codec()


def test_dbc_follows_the_contract(codec):
    alert, status = codec.message("NLOS_ALERT"), codec.message("NLOS_STATUS")
    for msg in (alert, status):
        assert not msg.is_extended_frame and msg.frame_id < 0x800
        assert {"COUNTER", "CHECKSUM"} <= {s.name for s in msg.signals}
    assert alert.length == 8
    assert {s.name for s in alert.signals} == {"ALERT_LEVEL", "BEARING", "BEARING_RATE", "CONFIDENCE",
                                               "COUNTER", "CHECKSUM"}
    level = alert.get_signal_by_name("ALERT_LEVEL")
    assert {int(k): str(v) for k, v in level.choices.items()} == {lv.value: lv.name for lv in AlertLevel}
    bearing = alert.get_signal_by_name("BEARING")
    assert (bearing.unit, bearing.minimum, bearing.maximum) == ("deg", 0, 90)
    rate = alert.get_signal_by_name("BEARING_RATE")
    assert rate.unit == "deg/s" and rate.is_signed and rate.minimum < 0 < rate.maximum
    conf = alert.get_signal_by_name("CONFIDENCE")
    assert (conf.unit, conf.minimum, conf.maximum) == ("%", 0, 100)
    assert alert.cycle_time == 100  # 10 Hz
    assert 100 <= status.cycle_time <= 1000  # 1..10 Hz
    stab = status.get_signal_by_name("STAB_STATE")
    assert {int(k): str(v) for k, v in stab.choices.items()} == {s.value: s.name for s in StabState}
    assert {f"FAULT_{b.name}" for b in Fault} <= {s.name for s in status.signals}
    assert {"FRAME_RATE", "PIXEL_COUNT", "NOISE"} <= {s.name for s in status.signals}
    crc_comment = alert.get_signal_by_name("CHECKSUM").comment
    assert "SAE J1850" in crc_comment and "profile 1" in crc_comment
    assert "SAE J1850" in DBC_PATH.read_text()


def test_dbc_round_trip_load_dump_reload(codec, tmp_path):
    dumped = tmp_path / "dumped.dbc"
    cantools.database.dump_file(codec.db, str(dumped))
    again = cantools.database.load_file(str(dumped), strict=True)
    assert [m.name for m in again.messages] == [m.name for m in codec.db.messages]
    for orig in codec.db.messages:
        new = again.get_message_by_name(orig.name)
        assert (new.frame_id, new.length, new.cycle_time, new.comment) == \
               (orig.frame_id, orig.length, orig.cycle_time, orig.comment)
        assert new.dbc.attributes["E2EDataID"].value == orig.dbc.attributes["E2EDataID"].value
        for sig in orig.signals:
            other = new.get_signal_by_name(sig.name)
            assert (other.start, other.length, other.byte_order, other.is_signed, other.scale, other.offset,
                    other.minimum, other.maximum, other.unit, other.comment) == \
                   (sig.start, sig.length, sig.byte_order, sig.is_signed, sig.scale, sig.offset,
                    sig.minimum, sig.maximum, sig.unit, sig.comment)
            assert dict(other.choices or {}) == dict(sig.choices or {})
    # the dumped file is a working contract: frames made with it decode with the original
    reloaded = Codec(dumped)
    data = reloaded.encode("NLOS_ALERT", {"ALERT_LEVEL": "MOTION", "BEARING": 12.5, "BEARING_RATE": -1.0,
                                          "CONFIDENCE": 50.0}, 3)
    frame = codec.decode(codec.frame_id("NLOS_ALERT"), data)
    assert frame.crc_ok and frame.signals["ALERT_LEVEL"] == "MOTION" and frame.counter == 3


@pytest.mark.parametrize(("data", "crc"), [  # AUTOSAR SWS CRC Library, CRC-8 SAE J1850 check values
    (b"123456789", 0x4B), (bytes([0, 0, 0, 0]), 0x59), (bytes([0xF2, 0x01, 0x83]), 0x37),
    (bytes([0x0F, 0xAA, 0x00, 0x55]), 0x79), (bytes([0x00, 0xFF, 0x55, 0x11]), 0xB8),
    (bytes([0x33, 0x22, 0x55, 0xAA, 0xBB, 0xCC, 0xDD, 0xEE, 0xFF]), 0xCB), (bytes([0x92, 0x6B, 0x55]), 0x8C),
    (bytes([0xFF] * 4), 0x74)])
def test_crc8_sae_j1850_check_values(data, crc):
    assert crc8_sae_j1850(data) == crc
    # continuing a calculation gives the same result as one call over the whole data
    assert crc8_sae_j1850(data[1:], crc8_sae_j1850(data[:1]), first_call=False) == crc


def test_e2e_profile1_crc_matches_an_independent_implementation():
    """E2E_P01 variant 1A per the AUTOSAR chain, computed with crccheck's CRC-8 SAE J1850."""
    lib = crccheck.crc.Crc8SaeJ1850

    def calculate_crc8(data: bytes, start: int) -> int:  # Crc_CalculateCRC8(..., IsFirstCall=FALSE)
        return lib.calc(data, initvalue=start ^ 0xFF)

    for data_id in (0x0000, 0x12A0, 0xFFFF, 0x0102):
        for payload in (bytes(7), bytes(range(1, 8)), bytes([0xFF] * 7), bytes.fromhex("23a011a6fe9b00")):
            crc = calculate_crc8(bytes([data_id & 0xFF]), 0xFF)
            crc = calculate_crc8(bytes([data_id >> 8]), crc)
            crc = calculate_crc8(payload, crc) ^ 0xFF
            assert crc8_e2e_p01(data_id, payload) == crc
    # the Data ID is part of the CRC: the same payload under another message's ID fails
    assert crc8_e2e_p01(0x12A0, bytes(7)) != crc8_e2e_p01(0x12A1, bytes(7))


def _sample_values(codec: Codec, name: str) -> list[dict]:
    """Per signal: minimum, maximum and an interior value (value-table names where defined)."""
    rows: list[dict] = [{}, {}, {}]
    for sig in codec.message(name).signals:
        if sig.name in ("COUNTER", "CHECKSUM"):
            continue
        if sig.choices and len(sig.choices) > 1:
            names = [str(v) for v in sig.choices.values()]
            picks = [names[0], names[-1], names[len(names) // 2]]
        else:
            lo, hi, step = sig.minimum, sig.maximum, sig.scale
            if sig.choices:  # a reserved top value ("UNKNOWN") is tested by name
                picks = [lo, str(next(iter(sig.choices.values()))), lo + round((hi - lo) / 3 / step) * step]
            else:
                picks = [lo, hi, lo + round((hi - lo) / 3 / step) * step]
        for row, value in zip(rows, picks):
            row[sig.name] = value
    return rows


@pytest.mark.parametrize("name", ["NLOS_ALERT", "NLOS_STATUS"])
def test_every_signal_round_trips_encode_decode(codec, name):
    scales = {s.name: s.scale for s in codec.message(name).signals}
    for counter, values in enumerate(_sample_values(codec, name)):
        frame = codec.decode(codec.frame_id(name), codec.encode(name, values, counter))
        assert frame.crc_ok and frame.counter == counter and frame.name == name
        assert set(frame.signals) == set(values)
        for key, value in values.items():
            if isinstance(value, str):
                assert frame.signals[key] == value
            else:
                assert frame.signals[key] == pytest.approx(value, abs=scales[key] / 2 + 1e-9)


def test_physical_values_are_rounded_to_the_resolution(codec):
    data = codec.encode("NLOS_ALERT", {"ALERT_LEVEL": AlertLevel.APPROACHING, "BEARING": 45.123,
                                       "BEARING_RATE": -3.456, "CONFIDENCE": 77.3}, 0)
    sig = codec.decode(0x2A0, data).signals
    assert sig == {"ALERT_LEVEL": "APPROACHING", "BEARING": 45.12, "BEARING_RATE": -3.46, "CONFIDENCE": 77.5}


def test_counter_wraps_at_the_profile1_limit():
    seq = [0]
    for _ in range(2 * COUNTER_MODULO + 3):
        seq.append(next_counter(seq[-1]))
    assert max(seq) == 14 and 15 not in seq
    assert seq[14:17] == [14, 0, 1] and seq[29:32] == [14, 0, 1]


def test_encode_errors_are_clear(codec):
    full = {"ALERT_LEVEL": 0, "BEARING": 1.0, "BEARING_RATE": 0.0, "CONFIDENCE": 0.0}
    with pytest.raises(CanError, match="BEARING"):
        codec.encode("NLOS_ALERT", {"ALERT_LEVEL": 0}, 0)
    with pytest.raises(CanError, match="BEARING.*90"):  # out of the DBC's range, not missing
        codec.encode("NLOS_ALERT", {**full, "BEARING": 91.0}, 0)
    with pytest.raises(CanError, match="non-finite"):
        codec.encode("NLOS_ALERT", {**full, "BEARING": float("nan")}, 0)
    with pytest.raises(CanError, match="counter 15"):
        codec.encode("NLOS_ALERT", full, 15)
    with pytest.raises(CanError, match="no message 'NLOS_FOO'"):
        codec.encode("NLOS_FOO", full, 0)
    with pytest.raises(CanError, match="8 data bytes, expected|expected 8"):
        codec.decode(0x2A0, bytes(7))
    with pytest.raises(CanError, match="0x123"):
        codec.decode(0x123, bytes(8))


def test_bad_dbc_names_the_file(tmp_path):
    with pytest.raises(ConfigError, match="missing.dbc"):
        Codec(tmp_path / "missing.dbc")
    broken = tmp_path / "broken.dbc"
    broken.write_text(DBC_PATH.read_text().replace('BA_ "E2EDataID" BO_ 672 4768;\n', ""))
    with pytest.raises(ConfigError, match="broken.dbc.*NLOS_ALERT.*E2EDataID"):
        Codec(broken)
