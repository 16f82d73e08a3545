"""Analog (555) receiver end to end: simulator -> block/flowgraph -> records vs truth."""
import math
from argparse import Namespace
from fractions import Fraction

import numpy as np
import pytest

from drivers.simulator.analog_capture import AnalogScene, AnalogTagSim, generate, truth
from flowgraphs import analog_sensor
from sdr_reader.errors import InputError
from sdr_reader.runtime import Chunk, Collector, Flowgraph, Source
from sdr_reader.sensors.analog_block import AnalogSensorBlock, usable_harmonics
from sdr_reader.sensors.analog_profile import ANALOG_555, parse_analog_profile
from sdr_reader.sensors.deployment import parse_deployment
from sdr_reader.timebase import TimeAnchor

RATE = 500e3


class ArraySource(Source):
    def __init__(self, x, rate, sizes=(65536,), gap_at=None, gap=0):
        self.x, self.rate, self.sizes = x, Fraction(rate), sizes
        self.gap_at, self.gap = gap_at, gap

    def chunks(self):
        a = TimeAnchor(0, self.rate, 0.0, 1.7e9)
        i, j, lost_total = 0, 0, 0
        while i < len(self.x):
            n = self.sizes[j % len(self.sizes)]
            j += 1
            lost = 0
            if self.gap_at is not None and i >= self.gap_at and lost_total == 0:
                lost, lost_total = self.gap, self.gap
            yield Chunk(self.x[i:i + n], i + lost_total, a, lost)
            i += n


def scene(geometry="monostatic", **kw):
    tags = [AnalogTagSim("a", 120.0, 120.01, r2_ohm=100e3, line_dbfs=-58, jitter_hz=0.02),
            AnalogTagSim("b", 60.0, 60.01, r2_ohm=60e3, line_dbfs=-62, jitter_hz=0.02)]
    d = dict(tags=tags, rate=RATE, duration_s=1.5, geometry=geometry, cfo_hz=31234.5, drift_hz_per_s=25.0,
             noise_dbfs=-40.0, window_s=0.25, seed=3)
    d.update(kw)
    return AnalogScene(**d)


def deployment_for(sc):
    tr = truth(sc)
    tags = []
    for t in tr["tags"]:
        f0 = t["windows"][0]["frequency_hz"]
        tags.append({"id": t["tag_id"], "protocol": "analog", "center_hz": round(f0 + 300.0), "r2_ohm": t["r2_ohm"],
                     "calibration": {"coefficients": [-10.0, 0.25], "input": "capacitance", "unit": "%VWC"}})
    return parse_deployment({"tag": tags}, "test"), tr


def run_block(x, tags, geometry="auto", sizes=(65536,), window_s=0.25, **src):
    from dataclasses import replace
    prof = replace(ANALOG_555, window_s=window_s)
    fg = Flowgraph(ArraySource(x, RATE, sizes, **src))
    blk = AnalogSensorBlock(tags, prof, geometry)
    col = Collector()
    fg.connect(fg.SOURCE, blk)
    fg.connect(blk, col)
    fg.run()
    return col.items


def check_against_truth(recs, tr, max_f_err=0.6):
    T = {t["tag_id"]: t for t in tr["tags"]}
    sensors = [r for r in recs if r.TYPE == "sensor"]
    assert sensors
    for r in sensors:
        w = T[r.tag_id]["windows"][r.seq]
        assert r.sample == w["sample"] and r.field("detected")
        assert abs(r.field("frequency_hz") - w["frequency_hz"]) < max_f_err
        assert abs(r.field("capacitance_pf") - w["capacitance_pf"]) < 0.05
        assert r.value == pytest.approx(-10 + 0.25 * r.field("capacitance_pf")) and r.unit == "%VWC"
        assert r.protocol == "analog" and r.time_s == pytest.approx(r.sample / RATE)
        assert r.utc == pytest.approx(1.7e9 + r.sample / RATE)
    return sensors


@pytest.fixture(scope="module")
def mono():
    sc = scene("monostatic")
    return sc, np.concatenate(list(generate(sc)))


@pytest.fixture(scope="module")
def bi():
    sc = scene("bistatic")
    return sc, np.concatenate(list(generate(sc)))


def test_monostatic_two_tags_match_truth(mono):
    sc, x = mono
    dep, tr = deployment_for(sc)
    recs = run_block(x, dep.tags, "monostatic")
    s = check_against_truth(recs, tr)
    assert len(s) == 2 * 6 and all(r.cfo_hz == pytest.approx(0.0, abs=0.5) for r in s)
    # tag a (~63 kHz) has its 3rd harmonic (~190 kHz) clear of b (~134 kHz) and below 0.45 rate
    assert any(3 in r.field("harmonics") for r in s)


def test_bistatic_cfo_and_drift(bi):
    sc, x = bi
    dep, tr = deployment_for(sc)
    recs = run_block(x, dep.tags, "auto")
    s = check_against_truth(recs, tr)
    assert len(s) == 12
    for r in s:
        t_mid = (r.sample + 0.125 * RATE) / RATE
        assert r.cfo_hz == pytest.approx(31234.5 + 25.0 * t_mid, abs=3.0)


def test_chunking_does_not_change_records(bi):
    sc, x = bi
    dep, _ = deployment_for(sc)
    a = run_block(x, dep.tags, "auto", sizes=(65536,))
    b = run_block(x, dep.tags, "auto", sizes=(1, 7777, 0, 40000, 123457))
    # the receiver works on whole windows: the chunking cannot change a single bit
    assert len(a) == len(b) == 12
    assert [r.to_dict() for r in a] == [r.to_dict() for r in b]


def test_gap_restarts_the_window_grid(mono):
    sc, x = mono
    dep, _ = deployment_for(sc)
    recs = run_block(x, dep.tags, "monostatic", sizes=(50000,), gap_at=200000, gap=1000)
    starts = sorted({r.sample for r in recs if r.TYPE == "sensor"})
    # windows of 125000: 0 before the gap (the partial one is dropped), then from 201000 on
    assert starts[0] == 0 and 201000 in starts and all(s < 200000 - 124999 or s >= 201000 for s in starts)


def test_no_carrier_gives_a_warning_and_no_values():
    sc = scene("monostatic", carrier=False, duration_s=0.6)
    x = np.concatenate(list(generate(sc)))
    dep, _ = deployment_for(sc)
    for geo in ("monostatic", "auto"):
        recs = run_block(x, dep.tags, geo)
        assert [r.TYPE for r in recs] == ["warning"], geo
        assert recs[0].code == "no_carrier" and "no analog sensor values" in recs[0].message


def test_carrier_outside_search_range_warns():
    sc = scene("bistatic", cfo_hz=-235e3, duration_s=0.6)
    x = np.concatenate(list(generate(sc)))
    dep, _ = deployment_for(sc)
    from dataclasses import replace
    prof = replace(ANALOG_555, window_s=0.25, cfo_search_hz=100e3)
    fg = Flowgraph(ArraySource(x, RATE))
    blk = AnalogSensorBlock(dep.tags, prof, "auto")
    col = Collector()
    fg.connect(fg.SOURCE, blk)
    fg.connect(blk, col)
    fg.run()
    assert [r.TYPE for r in col.items] == ["warning"] and col.items[0].code == "carrier_out_of_range"


def test_absent_tag_is_flagged_not_invented(mono):
    sc, x = mono
    dep = parse_deployment({"tag": [{"id": "ghost", "protocol": "analog", "center_hz": 110000.0}]})
    recs = run_block(x, dep.tags, "monostatic")
    assert recs and all(r.TYPE == "sensor" and r.field("detected") is False and r.value is None for r in recs)


def test_usable_harmonics_avoid_other_tags_and_nyquist():
    dep = parse_deployment({"tag": [{"id": "lo", "protocol": "analog", "center_hz": 50000.0, "r2_ohm": 150e3},
                                    {"id": "hi", "protocol": "analog", "center_hz": 150000.0, "r2_ohm": 50e3},
                                    {"id": "mid", "protocol": "analog", "center_hz": 70000.0}]})
    h = usable_harmonics(dep.tags, (1, 3, 5), 1e6)
    assert h["lo"] == (1, 5)        # 3 x 50 kHz lands on "hi"
    assert h["hi"] == (1,)          # 450 kHz and 750 kHz are above 0.45 x rate
    assert h["mid"] == (1, 3, 5)    # 210 kHz and 350 kHz are clear of every other line
    assert usable_harmonics(dep.tags, (1,), 1e6)["mid"] == (1,)


def test_protocol_module_options_and_errors(tmp_path):
    import argparse
    from sdr_reader.commands import process

    p = argparse.ArgumentParser()
    process.add_arguments(p)  # --profile/--deployment come from the process command
    a = p.parse_args(["cap.sigmf-meta", "--protocol", "analog", "--out", "x.jsonl", "--analog-window", "0.25"])
    assert a.profile is None and a.deployment is None and a.analog_geometry == "auto"
    blk = analog_sensor.make_block(1e6, a)
    assert blk.tags[0].id == "analog-555" and blk.profile.window_s == 0.25
    with pytest.raises(InputError, match="analog-window"):
        analog_sensor.make_block(1e6, Namespace(profile=None, deployment=None, analog_window=-1.0,
                                                analog_cfo_search=None, analog_geometry="auto"))
    # a tag band above Nyquist for this capture
    d = tmp_path / "d.toml"
    d.write_text('[[tag]]\nid = "x"\nprotocol = "analog"\ncenter_hz = 130000\n')
    with pytest.raises(InputError, match="Nyquist"):
        analog_sensor.make_block(250e3, Namespace(profile=None, deployment=str(d), analog_window=None,
                                                  analog_cfo_search=None, analog_geometry="auto", capture="c"))
    d2 = tmp_path / "fsk.toml"
    d2.write_text('[[tag]]\nid = 3\nprotocol = "fsk"\n')
    with pytest.raises(InputError, match="no analog tags"):
        analog_sensor.make_block(1e6, Namespace(profile=None, deployment=str(d2), analog_window=None,
                                                analog_cfo_search=None, analog_geometry="auto"))


def test_profile_validation(tmp_path):
    p = parse_analog_profile({"name": "x", "r2_ohm": 80e3, "harmonics": [1, 3, 5], "window_s": 1.0})
    assert p.r2_ohm == 80e3 and p.harmonics == (1, 3, 5) and p.cs_pf == 150.0
    lo, hi = ANALOG_555.frequency_span_hz()
    assert lo == pytest.approx(45.1e3, rel=3e-3) and hi == pytest.approx(137.9e3, rel=3e-3)
    for bad, key in [({"r2": 1}, "r2"), ({"harmonics": [2]}, "harmonics"), ({"harmonics": [3]}, "harmonics"),
                     ({"cp_pf": -1}, "cp_pf"), ({"protocol": "fsk"}, "protocol"),
                     ({"sensor_range_pf": [10, 5]}, "sensor_range_pf"), ({"window_s": 0}, "window_s")]:
        with pytest.raises(InputError, match=key):
            parse_analog_profile(bad, "prof.toml")


def test_summary_aggregates_per_tag(mono):
    sc, x = mono
    dep, tr = deployment_for(sc)
    recs = run_block(x, dep.tags, "monostatic")
    s = analog_sensor.Summary()
    for r in recs:
        s.add(r)
    txt = s.text()
    # the scene's sensor drifts (the windows' true F spans ~1.4 Hz), so the robust aggregate may
    # settle on a cluster of windows: check it is the robust mean of this tag's records and lies
    # within the truth's span
    from dsp.aggregate import robust_mean
    fa = [w["frequency_hz"] for w in tr["tags"][0]["windows"]]
    line = [l for l in txt.splitlines() if l.startswith("a ")][0]
    got = float(line.split()[3])
    mine = robust_mean([r.field("frequency_hz") for r in recs if r.TYPE == "sensor" and r.tag_id == "a"]).value
    assert got == pytest.approx(mine, abs=0.006) and "%VWC" in line
    assert min(fa) - 0.3 < got < max(fa) + 0.3


def test_ml_refinement_matches_truth_and_is_off_switchable(bi):
    sc, x = bi
    dep, tr = deployment_for(sc)
    from dataclasses import replace
    out = {}
    for ml in (False, True):
        fg = Flowgraph(ArraySource(x, RATE))
        blk = AnalogSensorBlock(dep.tags, replace(ANALOG_555, window_s=0.25), "auto", ml_refine=ml)
        col = Collector()
        fg.connect(fg.SOURCE, blk)
        fg.connect(blk, col)
        fg.run()
        out[ml] = check_against_truth(col.items, tr, max_f_err=0.4)
    assert len(out[True]) == len(out[False]) == 12
    # the two refinements are different estimators of the same lines
    d = [abs(a.field("frequency_hz") - b.field("frequency_hz")) for a, b in zip(out[True], out[False])]
    assert max(d) < 0.2 and max(d) > 1e-6


def test_carrier_phase_noise_is_stripped():
    sc = scene("bistatic", carrier_linewidth_hz=50.0, duration_s=0.75)
    x = np.concatenate(list(generate(sc)))
    dep, tr = deployment_for(sc)
    recs = run_block(x, dep.tags, "auto")
    assert len(check_against_truth(recs, tr, max_f_err=0.6)) == 6
    # without the stripping, the 50 Hz carrier linewidth smears the lines: errors of Hz
    from dataclasses import replace
    fg = Flowgraph(ArraySource(x, RATE))
    blk = AnalogSensorBlock(dep.tags, replace(ANALOG_555, window_s=0.25), "auto", strip_phase=False)
    col = Collector()
    fg.connect(fg.SOURCE, blk)
    fg.connect(blk, col)
    fg.run()
    T = {t["tag_id"]: t for t in tr["tags"]}
    errs = [abs(r.field("frequency_hz") - T[r.tag_id]["windows"][r.seq]["frequency_hz"])
            for r in col.items if r.TYPE == "sensor" and r.field("detected")]
    assert max(errs) > 1.0


def test_lost_carrier_warns_once_then_recovers(bi):
    sc, x = bi
    dep, _ = deployment_for(sc)
    y = x.copy()
    w = int(0.25 * RATE)
    off = scene("bistatic", carrier=False, duration_s=0.5, seed=9)
    y[2 * w:4 * w] = np.concatenate(list(generate(off)))      # windows 2 and 3: no carrier
    recs = run_block(y, dep.tags, "auto")
    kinds = [(r.TYPE, r.sample) for r in recs]
    assert kinds.count(("warning", 2 * w)) == 1 and not any(k == ("warning", 3 * w) for k in kinds)
    sensed = sorted({r.sample for r in recs if r.TYPE == "sensor" and r.field("detected")})
    assert sensed == [0, w, 4 * w, 5 * w]
