"""calibrate two-point: fit, write, read back; degenerate points and records-file inputs."""
import json

import pytest

from sdr_reader.cli import main
from sdr_reader.commands.calibrate import fit_two_point
from sdr_reader.errors import InputError
from sdr_reader.sensors.decoder import SensorDecoder
from sdr_reader.sensors.deployment import load_deployment

DEP = """
[[tag]]
id = 7
protocol = "fsk"

[[tag]]
id = "soil-a"
protocol = "analog"
center_hz = 70000
[tag.calibration]
coefficients = [0.0, 1.0]
input = "capacitance"
unit = "%VWC"
temperature_coefficient = -0.1
"""


@pytest.fixture
def dep(tmp_path):
    p = tmp_path / "field.toml"
    p.write_text(DEP)
    return p


def test_fit_two_point_line_and_degenerate_points():
    c0, c1 = fit_two_point(100.0, 10.0, 200.0, 30.0)
    assert (c0, c1) == (pytest.approx(-10.0), pytest.approx(0.2))
    with pytest.raises(InputError, match="same raw input"):
        fit_two_point(0.5, 1.0, 0.5, 2.0)
    with pytest.raises(InputError, match="same value"):
        fit_two_point(0.4, 1.0, 0.5, 1.0)
    with pytest.raises(InputError, match="finite"):
        fit_two_point(float("nan"), 1.0, 0.5, 2.0)


def test_analog_two_point_writes_a_copy_keeping_temperature_term(dep, tmp_path, capsys):
    out = tmp_path / "cal.toml"
    rc = main(["calibrate", "two-point", "--tag", "soil-a", "--deployment", str(dep),
               "--point", "80=12.5", "--point", "160=32.5", "--out", str(out)])
    assert rc == 0
    new = load_deployment(out)
    cal = new.find("soil-a").calibration
    assert cal.coefficients == (pytest.approx(-7.5), pytest.approx(0.25)) and cal.unit == "%VWC"
    assert cal.temperature_coefficient == -0.1
    # the original is untouched and the FSK tag is carried over unchanged
    assert load_deployment(dep).find("soil-a").calibration.coefficients == (0.0, 1.0)
    assert new.find(7).subcarriers_hz == (100000.0, 150000.0)
    # the decoder uses it: 120 pF -> 22.5
    assert SensorDecoder(new).calibration("soil-a", "analog").apply(120.0) == pytest.approx(22.5)


def test_fsk_codes_need_a_unit_and_in_place(dep, capsys):
    rc = main(["calibrate", "two-point", "--tag", "7", "--deployment", str(dep),
               "--point", "400/1600=5", "--point", "1200/1600=45"])
    assert rc == 2 and "--unit" in capsys.readouterr().err
    rc = main(["calibrate", "two-point", "--tag", "7", "--deployment", str(dep), "--unit", "%VWC",
               "--point", "400/1600=5", "--point", "1200/1600=45", "--in-place"])
    assert rc == 0
    cal = load_deployment(dep).find(7).calibration
    assert cal.input == "ratio" and cal.coefficients == (pytest.approx(-15.0), pytest.approx(80.0))


@pytest.mark.parametrize("points, msg", [
    (["0.5=1", "0.5=2"], "same raw input"),
    (["0.5=1"], "exactly two"),
    (["abc=1", "0.5=2"], "not a number"),
    (["0.5", "0.6=2"], "RAW=VALUE"),
    (["1/0=1", "0.6=2"], "vref code is 0"),
])
def test_bad_points_are_one_line_errors(dep, capsys, points, msg):
    args = ["calibrate", "two-point", "--tag", "7", "--deployment", str(dep), "--unit", "x"]
    for p in points:
        args += ["--point", p]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert msg in err and len(err.splitlines()) == 1


def test_unknown_tag(dep, capsys):
    assert main(["calibrate", "two-point", "--tag", "nope", "--deployment", str(dep),
                 "--point", "1=1", "--point", "2=2"]) == 2
    assert "no tag with id 'nope'" in capsys.readouterr().err


def test_points_from_records_files(dep, tmp_path):
    def recs(path, ratio_pairs):
        with open(path, "w") as f:
            for s, v, ok in ratio_pairs:
                f.write(json.dumps({"type": "sensor", "protocol": "fsk", "tag_id": "7", "crc_ok": ok, "vref_ok": ok,
                                    "fields": {"sensor": s, "vref": v}}) + "\n")
                f.write(json.dumps({"type": "sensor", "protocol": "fsk", "tag_id": "8", "crc_ok": True,
                                    "vref_ok": True, "fields": {"sensor": 1, "vref": 1638}}) + "\n")
    dry, wet = tmp_path / "dry.jsonl", tmp_path / "wet.jsonl"
    recs(dry, [(400, 1600, True), (402, 1600, True), (3000, 1600, False)])   # bad read ignored
    recs(wet, [(1200, 1600, True)])
    out = tmp_path / "o.json"
    assert main(["calibrate", "two-point", "--tag", "7", "--deployment", str(dep), "--unit", "%",
                 "--point", f"{dry}=5", "--point", f"{wet}=45", "--out", str(out)]) == 0
    cal = load_deployment(out).find(7).calibration
    x_dry = (400 / 1600 + 402 / 1600) / 2
    c1 = 40 / (0.75 - x_dry)
    assert cal.coefficients[1] == pytest.approx(c1) and cal.coefficients[0] == pytest.approx(5 - c1 * x_dry)
    empty = tmp_path / "e.jsonl"
    empty.write_text("")
    with pytest.raises(InputError, match="no good fsk reads"):
        from sdr_reader.commands.calibrate import input_from_records
        input_from_records(str(empty), load_deployment(dep).find(7))
