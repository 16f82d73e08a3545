"""Localization inputs: JSON Lines (minimal and gen2), poses, LLRP/AdaRF importers, calibration, boxes."""

import json
import math

import numpy as np
import pytest

from sdr_reader.errors import InputError
from sdr_reader.localization import reads as R


def _write(path, rows):
    with open(path, "w") as fh:
        for r in rows:
            fh.write((r if isinstance(r, str) else json.dumps(r)) + "\n")
    return str(path)


def _minimal(epc="E1", ph=1.0, xyz=(0.0, 0.0, 0.0), **kw):
    d = {"epc": epc, "phase_rad": ph, "freq_hz": 866.9e6, "antenna": "1", "antenna_xyz": list(xyz)}
    d.update(kw)
    return d


def test_minimal_roundtrip(tmp_path):
    reads = R.Reads(np.array(["A", "B"], dtype=object), np.array([0.5, 6.0]), 866.9e6, np.array(["1", "2"], dtype=object),
                    np.array([[0, 0, 0], [1.5, 0.2, -0.3]]), np.array([0.0, 1.0]))
    p = str(tmp_path / "r.jsonl")
    R.write_reads_jsonl(p, reads)
    back = R.load_reads_jsonl(p)
    assert list(back.epc) == ["A", "B"]
    np.testing.assert_allclose(back.phase_rad, [0.5, 6.0])
    np.testing.assert_allclose(back.xyz, reads.xyz)
    np.testing.assert_allclose(back.wavelength_m, 299792458.0 / 866.9e6)


def test_gen2_records_are_converted_to_plus_convention(tmp_path):
    rows = [
        {"type": "gen2", "kind": "epc", "epc": "abcd", "crc_ok": True, "phase_rad": 1.0, "freq_hz": 866.9e6,
         "channel": 0, "antenna_xyz": [0, 0, 0]},
        {"type": "gen2", "kind": "rn16", "rn16": "1234", "phase_rad": 2.0, "freq_hz": 866.9e6},
        {"type": "gen2", "kind": "epc", "epc": "abcd", "crc_ok": False, "phase_rad": 2.0, "freq_hz": 866.9e6},
        {"type": "health", "event": "summary"},
    ]
    rep = R.LoadReport()
    r = R.load_reads_jsonl(_write(tmp_path / "g.jsonl", rows), report=rep)
    assert len(r) == 1 and r.epc[0] == "ABCD" and r.antenna[0] == "0"
    assert r.phase_rad[0] == pytest.approx(2 * math.pi - 1.0)
    assert rep.skipped == {"no_epc": 2}


def test_phase_sign_minus_negates_minimal_reads(tmp_path):
    p = _write(tmp_path / "m.jsonl", [_minimal(ph=1.0)])
    assert R.load_reads_jsonl(p, phase_sign="-").phase_rad[0] == pytest.approx(2 * math.pi - 1.0)
    assert R.load_reads_jsonl(p, phase_sign="+").phase_rad[0] == pytest.approx(1.0)
    with pytest.raises(InputError):
        R.load_reads_jsonl(p, phase_sign="x")


def test_nan_phase_is_skipped_and_counted(tmp_path):
    rows = [_minimal(ph=None), '{"epc": "E1", "phase_rad": NaN, "freq_hz": 866.9e6, "antenna": "1", "antenna_xyz": [0,0,0]}',
            _minimal(ph=0.3)]
    rep = R.LoadReport()
    r = R.load_reads_jsonl(_write(tmp_path / "n.jsonl", rows), report=rep)
    assert len(r) == 1 and rep.skipped["nan_phase"] == 2


@pytest.mark.parametrize("drop,msg", [("phase_rad", "missing 'phase_rad'"), ("epc", "missing 'epc'"),
                                      ("antenna_xyz", "antenna_xyz"), ("antenna", "missing 'antenna'")])
def test_missing_fields_name_file_line_and_key(tmp_path, drop, msg):
    bad = _minimal()
    del bad[drop]
    p = _write(tmp_path / "bad.jsonl", [_minimal(), bad])
    with pytest.raises(InputError) as e:
        R.load_reads_jsonl(p)
    assert "bad.jsonl:2" in str(e.value) and msg in str(e.value)


def test_all_nan_gives_clear_error(tmp_path):
    with pytest.raises(InputError, match="no usable reads"):
        R.load_reads_jsonl(_write(tmp_path / "a.jsonl", [_minimal(ph=None)]))


def test_poses_join_by_time_with_interpolation(tmp_path):
    pose = tmp_path / "p.csv"
    pose.write_text("time,x,y,z,antenna\n0,0,0,1,1\n1,1,2,1,1\n0,5,5,5,2\n2,5,7,5,2\n")
    rows = [{"epc": "E", "phase_rad": 0.1, "freq_hz": 866.9e6, "antenna": "1", "time_s": 0.25},
            {"epc": "E", "phase_rad": 0.1, "freq_hz": 866.9e6, "antenna": "2", "time_s": 1.0},
            {"epc": "E", "phase_rad": 0.1, "freq_hz": 866.9e6, "antenna": "1", "time_s": 3.0}]
    rep = R.LoadReport()
    r = R.load_reads_jsonl(_write(tmp_path / "r.jsonl", rows), poses=R.load_poses_csv(str(pose)), report=rep)
    np.testing.assert_allclose(r.xyz, [[0.25, 0.5, 1.0], [5, 6, 5]])
    assert rep.skipped == {"outside_pose_time_span": 1}


def test_pose_file_errors(tmp_path):
    p = tmp_path / "p.csv"
    p.write_text("t,x,y\n0,1,2\n")
    with pytest.raises(InputError, match="'z' column"):
        R.load_poses_csv(str(p))


def test_llrp_import_scales_12bit_phase_and_hop_table(tmp_path):
    p = tmp_path / "llrp.csv"
    p.write_text("EPC-96,AntennaID,ChannelIndex,ImpinjRFPhaseAngle,PeakRSSI,LastSeenTimestampUTC\n"
                 "e280,1,1,2048,-60,1000000\n"
                 "e280,2,3,1024,-61,2000000\n")
    hop = R.parse_hop_table("902.75:0.5:50")
    r = R.import_llrp_csv(str(p), hop, antenna_xyz={"1": (0, 0, 0), "2": (1, 0, 0)})
    np.testing.assert_allclose(r.phase_rad, [math.pi, math.pi / 2])
    np.testing.assert_allclose(r.freq_hz, [902.75e6, 903.75e6])
    np.testing.assert_allclose(r.time_s, [1.0, 2.0])
    assert list(r.antenna) == ["1", "2"] and r.xyz[1, 0] == 1
    p.write_text("EPC-96,AntennaID,ChannelIndex,ImpinjRFPhaseAngle\ne280,1,51,10\n")
    with pytest.raises(InputError, match="outside the hop table"):
        R.import_llrp_csv(str(p), hop, antenna_xyz={"1": (0, 0, 0)})
    p.write_text("EPC-96,AntennaID,ChannelIndex,ImpinjRFPhaseAngle\ne280,1,1,5000\n")
    with pytest.raises(InputError, match="0..4095"):
        R.import_llrp_csv(str(p), hop, antenna_xyz={"1": (0, 0, 0)})


def test_adarf_import(tmp_path):
    d = tmp_path / "run"
    d.mkdir()
    hdr = "epc,antennaIndex,frequency,time,RSSI,phase,dopplerShift,velocity,x,y,z,angle\n"
    (d / "0.csv").write_text("\ufeff" + hdr + "1000,1,920625000,0,-46.5,0.5,0,0,0.02,1.63,0,-5\n", encoding="utf-8")
    (d / "1.csv").write_text("\ufeff" + hdr + "1000,1,921125000,0,-47,6.0,0,0,0.04,1.63,0,-5\n", encoding="utf-8")
    r = R.import_adarf(str(d))
    np.testing.assert_allclose(r.xyz, [[0.02, 0, 0], [0.04, 0, 0]])  # documented-invalid y column ignored
    np.testing.assert_allclose(r.phase_rad, [0.5, 6.0])
    assert list(r.channel) == [0, 1] and r.rssi_dbm[1] == -47


def test_aggregate_uses_circular_mean():
    r = R.Reads(np.array(["A"] * 3, dtype=object), np.array([6.2, 0.1, 1.0]), 866.9e6, np.array(["1"] * 3, dtype=object),
                np.array([[0, 0, 0], [0, 0, 0], [1, 0, 0]]))
    ag, cnt = R.aggregate(r)
    assert list(cnt) == [2, 1]
    expect = np.angle(np.exp(1j * 6.2) + np.exp(1j * 0.1)) % (2 * math.pi)
    assert ag.phase_rad[0] == pytest.approx(expect) and min(expect, 2 * math.pi - expect) < 0.1


def _cal(tmp_path, d):
    p = tmp_path / "cal.json"
    p.write_text(json.dumps(d))
    return R.load_calibration(str(p))


def test_calibration_applies_offsets_eq_2_40(tmp_path):
    r = R.Reads(np.array(["A", "A", "B"], dtype=object), np.array([1.0, 0.2, 3.0]), np.array([866.9e6, 866.9e6, 865.7e6]),
                np.array(["1", "2", "2"], dtype=object), np.zeros((3, 3)))
    cal = _cal(tmp_path, {"antennas": {"1": 0.5, "2": 0.4}, "tags": {"B": 1.0}})
    out = cal.apply(r)
    np.testing.assert_allclose(out.phase_rad, [0.5, (0.2 - 0.4) % (2 * math.pi), 1.6])
    assert cal.relative_known


def test_calibration_errors(tmp_path):
    r = R.Reads(np.array(["A"], dtype=object), np.array([1.0]), 866.9e6, np.array(["1"], dtype=object), np.zeros((1, 3)))
    with pytest.raises(InputError, match="EPC ZZ"):
        _cal(tmp_path, {"tags": {"zz": 0.1}}).apply(r)
    with pytest.raises(InputError, match="antenna '1'"):
        _cal(tmp_path, {"antennas": {"7": 0.1}}).apply(r)
    with pytest.raises(InputError, match="unknown key"):
        _cal(tmp_path, {"antenas": {"1": 0.1}})
    with pytest.raises(InputError, match="finite number"):
        _cal(tmp_path, {"antennas": {"1": "x"}})


def test_box_checks():
    assert R.parse_box("0,1,0.3,1.5,0,0") == (0, 1, 0.3, 1.5, 0, 0)
    with pytest.raises(InputError, match="6 numbers"):
        R.parse_box("0,1,2")
    with pytest.raises(InputError, match="xmin"):
        R.parse_box("1,0,0,1,0,0")
    r = R.Reads(np.array(["A"] * 2, dtype=object), np.array([1.0, 2.0]), 866.9e6, np.array(["1"] * 2, dtype=object),
                np.array([[0, 0, 0], [1, 0, 0]]))
    with pytest.raises(InputError, match="nearest antenna"):
        R.make_problem(r, (1000, 1001, 0, 1, 0, 0))
    p = R.make_problem(r, (0, 1, 0.3, 1.5, 0, 0))
    assert list(p.free) == [True, True, False] and p.n_groups == 1


def test_offset_groups_per_channel():
    r = R.Reads(np.array(["A"] * 4, dtype=object), np.zeros(4), np.array([1e9, 2e9, 1e9, 1e9]),
                np.array(["1", "1", "2", "1"], dtype=object), np.zeros((4, 3)))
    g, names = R.offset_groups(r)
    assert list(g) == [0, 0, 1, 0] and names == ["1", "2"]
    g, names = R.offset_groups(r, per_channel=True)
    assert list(g) == [0, 1, 2, 0] and len(names) == 3
