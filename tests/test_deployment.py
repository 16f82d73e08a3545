"""Deployment files: schema, validation errors naming the key, lookup, round trip."""
import json

import pytest

from sdr_reader.errors import InputError
from sdr_reader.sensors.deployment import (Calibration, dump_deployment, load_deployment, parse_deployment)

GOOD = """
name = "north field"
[defaults]
vref_tolerance = 0.05

[[tag]]
id = 7
protocol = "fsk"
subcarriers_hz = [60000, 80000]
[tag.calibration]
coefficients = [-12.0, 85.0]
input = "ratio"
unit = "%VWC"

[[tag]]
id = "soil-a"
protocol = "analog"
center_hz = 101000
[tag.calibration]
coefficients = [-5.0, 0.25]
input = "capacitance"
unit = "%VWC"
temperature_coefficient = -0.02

[[tag]]
id = "soil-b"
protocol = "analog"
center_hz = 103500
r2_ohm = 95000
"""


def write(tmp_path, text, name="dep.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_good_file_parses_with_defaults(tmp_path):
    dep = load_deployment(write(tmp_path, GOOD))
    assert dep.name == "north field"
    assert [t.id for t in dep.tags] == ["7", "soil-a", "soil-b"]
    fsk = dep.find(7)
    assert fsk.protocol == "fsk" and fsk.subcarriers_hz == (60000.0, 80000.0)
    assert fsk.vref_tolerance == 0.05 and fsk.vref_expected == 1638
    assert fsk.calibration.coefficients == (-12.0, 85.0) and fsk.calibration.unit == "%VWC"
    a = dep.find("soil-a")
    assert a.band == (100250.0, 101750.0) and a.occupied == (99750.0, 102250.0)
    assert (a.r2_ohm, a.cp_pf, a.cs_pf) == (100e3, 47.0, 150.0)
    assert dep.find("soil-b").r2_ohm == 95000.0 and dep.find("soil-b").calibration is None
    # lookup by string forms of the packet id, and misses
    assert dep.find("7") is fsk and dep.find("0x0007") is fsk
    assert dep.find(8) is None and dep.find("nope") is None
    assert dep.find("soil-a", protocol="fsk") is None


def test_calibration_polynomial_is_ascending_with_temperature_term():
    cal = Calibration((1.0, 2.0, 3.0), "capacitance", "%", temperature_coefficient=0.5, reference_temperature_c=20.0)
    assert cal.apply(2.0) == 1 + 4 + 12
    assert cal.apply(2.0, temperature_c=30.0) == 17 + 5.0


def test_json_and_round_trip(tmp_path):
    dep = load_deployment(write(tmp_path, GOOD))
    out = tmp_path / "copy.toml"
    dump_deployment(dep, out)
    again = load_deployment(out)
    assert again.tags == tuple(t for t in dep.tags) or [t.to_dict() for t in again.tags] == [t.to_dict() for t in dep.tags]
    js = tmp_path / "copy.json"
    dump_deployment(dep, js)
    assert [t.to_dict() for t in load_deployment(js).tags] == [t.to_dict() for t in dep.tags]
    assert json.loads(js.read_text())["tag"][0]["id"] == 7


@pytest.mark.parametrize("text, key", [
    ('[[tag]]\nid = 1\nprotocol = "fsk"\nsubcarier_hz = [1, 2]\n', "subcarier_hz"),
    ('[[tags]]\nid = 1\nprotocol = "fsk"\n', "tags"),
    ('[[tag]]\nid = 1\nprotocol = "ook"\n', "protocol"),
    ('[[tag]]\nprotocol = "fsk"\n', "id"),
    ('[[tag]]\nid = "a"\nprotocol = "analog"\n', "center_hz"),
    ('[[tag]]\nid = "a"\nprotocol = "analog"\ncenter_hz = 100000\ncp_pf = -3\n', "cp_pf"),
    ('[[tag]]\nid = "a"\nprotocol = "analog"\ncenter_hz = 100000\nr2_ohm = 0\n', "r2_ohm"),
    ('[[tag]]\nid = "a"\nprotocol = "analog"\ncenter_hz = 300000\n', "center_hz"),
    ('[[tag]]\nid = "a"\nprotocol = "analog"\ncenter_hz = 20000\n', "center_hz"),
    ('[[tag]]\nid = 1\nprotocol = "fsk"\nsubcarriers_hz = [100000, 100000]\n', "subcarriers_hz"),
    ('[[tag]]\nid = 1\nprotocol = "fsk"\nvref_expected = 5000\n', "vref_expected"),
    ('[[tag]]\nid = 1\nprotocol = "fsk"\nvref_tolerance = 1.5\n', "vref_tolerance"),
    ('[[tag]]\nid = 1\nprotocol = "fsk"\n[tag.calibration]\ncoefficients = []\n', "coefficients"),
    ('[[tag]]\nid = 1\nprotocol = "fsk"\n[tag.calibration]\ncoefficients = [1]\ninput = "capacitance"\n', "input"),
    ('[[tag]]\nid = 1\nprotocol = "fsk"\n[tag.calibration]\ncoefficients = [1]\nslope = 2\n', "slope"),
    ('[[tag]]\nid = 1\nprotocol = "fsk"\n[[tag]]\nid = 1\nprotocol = "fsk"\n', "id"),
    ('[[tag]]\nid = 70000\nprotocol = "fsk"\n', "id"),
    ('[[tag]]\nid = "a"\nprotocol = "analog"\ncenter_hz = 100000\n'
     '[[tag]]\nid = "b"\nprotocol = "analog"\ncenter_hz = 102000\n', "center_hz"),
    ('[[tag]]\nid = "a"\nprotocol = "analog"\ncenter_hz = 100000\n'
     '[[tag]]\nid = 3\nprotocol = "fsk"\nsubcarriers_hz = [100500, 150000]\n', "subcarriers_hz"),
    ('name = "x"\n', "tag"),
    ('[[tag]\nid=1', "TOML"),
])
def test_bad_files_raise_one_line_errors_naming_the_key(tmp_path, text, key):
    p = write(tmp_path, text)
    with pytest.raises(InputError) as ei:
        load_deployment(p)
    msg = str(ei.value)
    assert "\n" not in msg and str(p) in msg and key in msg, msg


def test_adjacent_bands_touching_are_allowed():
    dep = parse_deployment({"tag": [
        {"id": "a", "protocol": "analog", "center_hz": 100000.0},
        {"id": "b", "protocol": "analog", "center_hz": 102500.0}]})
    assert len(dep.tags) == 2


def test_missing_file_and_with_calibration(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        load_deployment(tmp_path / "absent.toml")
    dep = load_deployment(write(tmp_path, GOOD))
    dep2 = dep.with_calibration("soil-b", Calibration((1.0, 0.5), "capacitance", "%"))
    assert dep2.find("soil-b").calibration.coefficients == (1.0, 0.5)
    assert dep.find("soil-b").calibration is None
    with pytest.raises(InputError):
        dep.with_calibration(7, Calibration((1.0, 0.5), "capacitance", "%"))
    with pytest.raises(InputError):
        dep.with_calibration("zz", Calibration((1.0, 0.5), "ratio", "%"))
