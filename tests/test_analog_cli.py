"""simulate analog + process --protocol analog through the CLI, and the bundled demo capture."""
import json
from pathlib import Path

import pytest

from sdr_reader.cli import main
from sdr_reader.storage import read_records

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "captures" / "analog_demo"


def compare(truth_path, records, max_f=0.6, max_c=0.05):
    tr = json.loads(Path(truth_path).read_text())
    T = {t["tag_id"]: t for t in tr["tags"]}
    n = 0
    for r in records:
        if r["type"] != "sensor":
            continue
        w = T[r["tag_id"]]["windows"][r["seq"]]
        assert r["sample"] == w["sample"] and r["fields"]["detected"] is True
        assert abs(r["fields"]["frequency_hz"] - w["frequency_hz"]) < max_f
        assert abs(r["fields"]["capacitance_pf"] - w["capacitance_pf"]) < max_c
        assert abs(r["value"] - w["value"]) < 0.25 * max_c + 1e-9 and r["unit"] == "%VWC"
        n += 1
    return n, tr


def test_bundled_demo_decodes_to_truth(tmp_path, capsys):
    assert (DEMO.parent / "analog_demo.sigmf-data").stat().st_size < 2_000_000
    out = tmp_path / "reads.jsonl"
    rc = main(["process", str(DEMO) + ".sigmf-meta", "--protocol", "analog",
               "--deployment", str(DEMO) + ".truth.json", "--out", str(out)])
    assert rc == 0
    recs = read_records(out)
    n, tr = compare(str(DEMO) + ".truth.json", recs)
    assert n == 3 * 3
    for r in recs:
        if r["type"] == "sensor":
            t_mid = (r["sample"] + 0.25 * 250e3) / 250e3
            assert abs(r["cfo_hz"] - (tr["scene"]["cfo_hz"] + tr["scene"]["drift_hz_per_s"] * t_mid)) < 3.0
    text = capsys.readouterr().out
    assert "soil-1" in text and "soil-3" in text and "%VWC" in text


def test_ml_option_reaches_the_block(tmp_path):
    """--analog-ml switches the receiver to the ML line fit; the demo still decodes to truth."""
    from argparse import Namespace

    from flowgraphs import analog_sensor

    base = dict(profile=None, deployment=str(DEMO) + ".truth.json", analog_window=None, analog_cfo_search=None,
                analog_geometry="auto", analog_temperature=None, capture="demo")
    assert analog_sensor.make_block(250e3, Namespace(**base, analog_ml=True)).ml_refine is True
    assert analog_sensor.make_block(250e3, Namespace(**base, analog_ml=False)).ml_refine is False
    out = tmp_path / "ml.jsonl"
    assert main(["process", str(DEMO) + ".sigmf-meta", "--protocol", "analog", "--analog-ml",
                 "--deployment", str(DEMO) + ".truth.json", "--out", str(out), "--quiet"]) == 0
    n, _ = compare(str(DEMO) + ".truth.json", read_records(out))
    assert n == 3 * 3


@pytest.mark.parametrize("geometry", ["monostatic", "bistatic"])
def test_simulate_then_process_csv(tmp_path, geometry):
    base = tmp_path / "sim"
    assert main(["simulate", "analog", "--out", str(base), "--rate", "400e3", "--duration", "1.0",
                 "--tags", "4", "--geometry", geometry, "--cfo", "-35000", "--quiet"]) == 0
    for suf in (".sigmf-meta", ".sigmf-data", ".truth.json", ".deployment.toml"):
        assert Path(str(base) + suf).exists()
    out = tmp_path / "reads.csv"
    assert main(["process", str(base) + ".sigmf-meta", "--protocol", "analog", "--deployment",
                 str(base) + ".deployment.toml", "--analog-window", "0.25", "--out", str(out), "--quiet"]) == 0
    recs = read_records(out)
    for r in recs:  # CSV gives text: restore the types compare() needs
        if r["type"] == "sensor":
            r["fields"] = json.loads(r["fields"])
            r["sample"], r["seq"], r["value"] = int(r["sample"]), int(r["seq"]), float(r["value"])
    tr = json.loads(Path(str(base) + ".truth.json").read_text())
    # the truth windows are 0.5 s; compare only the records whose window starts on one
    half = [r for r in recs if r["type"] == "sensor" and r["sample"] % 200000 == 0]
    for r in half:
        r["seq"] = r["sample"] // 200000
    n, _ = compare(str(base) + ".truth.json", half, max_f=1.5, max_c=0.1)
    assert n == 4 * 2


def test_no_carrier_capture_warns(tmp_path):
    base = tmp_path / "nc"
    assert main(["simulate", "analog", "--out", str(base), "--rate", "250e3", "--duration", "0.6",
                 "--tags", "2", "--no-carrier", "--quiet"]) == 0
    out = tmp_path / "r.jsonl"
    assert main(["process", str(base) + ".sigmf-meta", "--protocol", "analog", "--deployment",
                 str(base) + ".deployment.toml", "--out", str(out), "--quiet"]) == 0
    recs = read_records(out)
    assert [r["type"] for r in recs] == ["warning", "health"] and recs[0]["code"] == "no_carrier"


def test_bad_options_are_one_line_errors(tmp_path, capsys):
    assert main(["simulate", "analog", "--out", str(tmp_path / "x"), "--tags", "0"]) == 2
    assert "--tags" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text('[[tag]]\nid = "a"\nprotocol = "analog"\ncenter_hz = 60000\ncolour = "red"\n')
    assert main(["process", str(DEMO) + ".sigmf-meta", "--protocol", "analog", "--deployment", str(bad),
                 "--out", str(tmp_path / "o.jsonl")]) == 2
    err = capsys.readouterr().err.strip()
    assert "colour" in err and len(err.splitlines()) == 1
    prof = tmp_path / "p.toml"
    prof.write_text('harmonics = [2]\n')
    assert main(["process", str(DEMO) + ".sigmf-meta", "--protocol", "analog", "--profile", str(prof),
                 "--out", str(tmp_path / "o.jsonl")]) == 2
    assert "harmonics" in capsys.readouterr().err
