"""`sdr-reader localize`: end to end on simulated reads, bad input, subfamily dispatch, outputs."""

import json
import math
import sys
import types

import numpy as np
import pytest

from sdr_reader import cli
from sdr_reader.localization import reads as R
from sdr_reader.localization import scene

BOX = "0.7,2.3,0.3,1.5,0,0"


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    d = tmp_path_factory.mktemp("loc")
    sc = scene.los_line_2d(11, n_tags=2)
    p = str(d / "reads.jsonl")
    R.write_reads_jsonl(p, sc.reads)
    truth = d / "truth.json"
    truth.write_text(json.dumps({k: list(v) for k, v in sc.truth.items()}))
    return d, p, str(truth), sc


def _rows(path):
    with open(path) as fh:
        return [json.loads(l) for l in fh if l.strip()]


def test_localize_default_method_end_to_end(sim, capsys):
    d, p, truth, sc = sim
    out = str(d / "est.jsonl")
    assert cli.main(["localize", p, "--search", BOX, "--out", out, "--truth", truth]) == 0
    rows = _rows(out)
    assert [r["epc"] for r in rows] == sc.reads.epcs()
    for r in rows:
        for k in ("x", "y", "z", "method", "n_reads", "sigma_x", "sigma_y", "sigma_z", "cov", "quality",
                  "reliable", "runtime_s"):
            assert k in r
        assert r["method"] == "ml" and r["n_reads"] == 300 and r["reliable"] and r["z"] == 0.0
        assert r["error_m"] < 0.01
        err = np.linalg.norm(np.array([r["x"], r["y"], r["z"]]) - sc.truth[r["epc"]])
        assert err < 5 * max(r["sigma_x"], r["sigma_y"]) + 0.003
    assert "MAE" in capsys.readouterr().err


@pytest.mark.parametrize("method", ["rdpf2", "hologram", "relock", "backpos"])
def test_methods_and_options_after_or_before_reads(sim, method):
    d, p, truth, sc = sim
    out = str(d / ("est_%s.csv" % method))
    argv = ["localize", "--method", method, p, "--search", BOX, "--out", out, "-q", "--particles", "2000"] \
        if method == "rdpf2" else ["localize", p, "--method", method, "--search", BOX, "--out", out, "-q"]
    assert cli.main(argv) == 0
    text = open(out).read().splitlines()
    assert text[0].startswith("epc,x,y,z,method") and len(text) == 3
    assert all((",%s," % method) in line for line in text[1:])


def _one_tag_file(tmp_path, xyzs, phases=None):
    rows = []
    for i, xyz in enumerate(xyzs):
        rows.append({"epc": "AA", "phase_rad": float(phases[i] if phases is not None else (i * 0.7) % 6),
                     "freq_hz": 866.9e6, "antenna": "1", "antenna_xyz": list(xyz)})
    p = tmp_path / "one.jsonl"
    p.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    return str(p)


def test_single_read_gives_flagged_row(tmp_path):
    p = _one_tag_file(tmp_path, [(0, 0, 0)])
    out = str(tmp_path / "e.jsonl")
    assert cli.main(["localize", p, "--search", BOX, "--out", out, "-q"]) == 0
    (r,) = _rows(out)
    assert r["x"] is None and r["reliable"] is False and "too few reads" in r["notes"][0]


def test_reads_from_one_point_are_unobservable(tmp_path):
    p = _one_tag_file(tmp_path, [(1.0, 0, 0)] * 20)
    out = str(tmp_path / "e.jsonl")
    assert cli.main(["localize", p, "--search", BOX, "--out", out, "-q"]) == 0
    (r,) = _rows(out)
    assert r["x"] is None and not r["reliable"] and "one antenna position" in r["notes"][0]


def test_random_phases_are_flagged_unreliable(tmp_path):
    rng = np.random.default_rng(0)
    xs = [(x, 0, 0) for x in np.linspace(0, 3, 200)]
    p = _one_tag_file(tmp_path, xs, rng.uniform(0, 2 * math.pi, 200))
    out = str(tmp_path / "e.jsonl")
    assert cli.main(["localize", p, "--search", BOX, "--out", out, "-q"]) == 0
    (r,) = _rows(out)
    assert r["x"] is not None and r["reliable"] is False and r["quality"] < 0.5


def test_bad_inputs_exit_2_with_one_line(sim, tmp_path, capsys):
    d, p, truth, sc = sim
    out = str(tmp_path / "e.jsonl")
    cases = [
        (["localize", p, "--search", "1000,1001,0,1,0,0", "--out", out], "nearest antenna"),
        (["localize", p, "--search", "2,1,0,1,0,0", "--out", out], "xmin"),
        (["localize", p, "--out", out], "--search"),
        (["localize", str(tmp_path / "nope.jsonl"), "--search", BOX, "--out", out], "no such file"),
    ]
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps({"antennas": {"1": 0.2}, "tags": {"DEADBEEF": 0.1}}))
    cases.append((["localize", p, "--search", BOX, "--out", out, "--calibration", str(cal)], "EPC DEADBEEF"))
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"epc": "A", "freq_hz": 866.9e6, "antenna": "1", "antenna_xyz": [0,0,0]}\n')
    cases.append((["localize", str(bad), "--search", BOX, "--out", out], "bad.jsonl:1: missing 'phase_rad'"))
    for argv, msg in cases:
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert msg in err and len(err.splitlines()) == 1, (argv, err)


def test_calibrated_reads_share_one_offset(sim, tmp_path):
    d, p, truth, sc = sim
    cal = tmp_path / "cal.json"
    cal.write_text(json.dumps({"antennas": {"1": sc.offsets["antennas"]["1"]}}))
    out = str(tmp_path / "e.jsonl")
    assert cli.main(["localize", p, "--search", BOX, "--out", out, "--calibration", str(cal), "-q",
                     "--truth", truth]) == 0
    rows = _rows(out)
    assert all(r["n_offset_groups"] == 1 and r["error_m"] < 0.01 for r in rows)


def test_nan_phase_lines_warn_and_continue(sim, tmp_path, capsys):
    d, p, truth, sc = sim
    q = tmp_path / "withnan.jsonl"
    q.write_text(open(p).read() + '{"epc": "X", "phase_rad": null, "freq_hz": 866.9e6, "antenna": "1", "antenna_xyz": [0,0,0]}\n')
    out = str(tmp_path / "e.jsonl")
    assert cli.main(["localize", str(q), "--search", BOX, "--out", out, "--method", "hologram"]) == 0
    assert "1 nan phase" in capsys.readouterr().err
    assert len(_rows(out)) == 2


def test_subfamily_dispatch(monkeypatch, capsys):
    from sdr_reader.commands import localize
    seen = {}
    mod = types.ModuleType("fake_localize_multistatic")
    mod.HELP = "fake"

    def add_arguments(p):
        p.add_argument("capture")
        p.add_argument("--rx", type=int, default=3)

    def run(args, ui):
        seen["args"] = (args.capture, args.rx, args.quiet)
        return 0

    mod.add_arguments, mod.run = add_arguments, run
    monkeypatch.setitem(sys.modules, "fake_localize_multistatic", mod)
    monkeypatch.setitem(localize.SUBFAMILIES, "multistatic", "fake_localize_multistatic")
    assert cli.main(["localize", "multistatic", "cap.sigmf-meta", "--rx", "4", "-q"]) == 0
    assert seen["args"] == ("cap.sigmf-meta", 4, True)
    monkeypatch.setitem(localize.SUBFAMILIES, "wall", "no_such_module_xyz")
    assert cli.main(["localize", "wall", "x"]) == 2
    assert "not available" in capsys.readouterr().err


def test_plot_option(sim, tmp_path):
    pytest.importorskip("matplotlib")
    d, p, truth, sc = sim
    png = tmp_path / "loc.png"
    assert cli.main(["localize", p, "--search", BOX, "--out", str(tmp_path / "e.jsonl"), "--method", "hologram",
                     "--truth", truth, "--plot", str(png), "-q"]) == 0
    assert png.stat().st_size > 5000 and png.read_bytes()[:4] == b"\x89PNG"


def test_poses_file_and_llrp_import_via_cli(sim, tmp_path):
    d, p, truth, sc = sim
    epc = sc.reads.epcs()[0]
    tr = sc.reads.for_epc(epc)
    # reads without positions + a pose file sampled every 10th read (linear motion: exact)
    rows = [{"epc": epc, "phase_rad": float(ph), "freq_hz": 866.9e6, "antenna": "1", "time_s": float(t)}
            for ph, t in zip(tr.phase_rad, tr.time_s)]
    q = tmp_path / "nopos.jsonl"
    q.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    pose = tmp_path / "pose.csv"
    o = np.argsort(tr.time_s)
    pose.write_text("time,x,y,z\n" + "\n".join("%.9f,%.9f,0,0" % (tr.time_s[i], tr.xyz[i, 0]) for i in o[::10])
                    + "\n%.9f,%.9f,0,0\n" % (tr.time_s[o[-1]], tr.xyz[o[-1], 0]))
    out = str(tmp_path / "e.jsonl")
    tfile = tmp_path / "t.csv"
    tfile.write_text("epc,x,y,z\n%s,%f,%f,%f\n" % ((epc,) + tuple(sc.truth[epc])))
    assert cli.main(["localize", str(q), "--poses", str(pose), "--search", BOX, "--out", out, "-q",
                     "--truth", str(tfile)]) == 0
    (r,) = _rows(out)
    assert r["error_m"] < 0.03  # positions interpolated between pose samples (read jitter 2 mm)
    # the same reads as an LLRP CSV (12-bit phase, channel index, fixed antenna would be a
    # single point, so use a pose file joined on the microsecond timestamp)
    llrp = tmp_path / "r.csv"
    llrp.write_text("EPC-96,AntennaID,ChannelIndex,ImpinjRFPhaseAngle,LastSeenTimestampUTC\n" + "\n".join(
        "%s,1,3,%d,%d" % (epc, int(round(ph * 4096 / (2 * math.pi))) % 4096, int(round(t * 1e6)))
        for ph, t in zip(tr.phase_rad, tr.time_s)) + "\n")
    assert cli.main(["localize", str(llrp), "--format", "llrp", "--hop-table", "865.7,866.3,866.9,867.5",
                     "--poses", str(pose), "--search", BOX, "--out", out, "-q", "--truth", str(tfile)]) == 0
    (r,) = _rows(out)
    assert r["error_m"] < 0.03
    assert cli.main(["localize", str(llrp), "--format", "llrp", "--search", BOX, "--out", out]) == 2


def test_ml_wall_without_wall_estimates_it(tmp_path, capsys):
    """--method ml-wall with no --wall: one shared wall estimated from every tag's reads; each
    row carries it, and the wall-aware estimates are far better than LoS-only ml (which is
    ~15-20 cm off on this scene)."""
    sc = scene.library_3d(seed=2, n_tags=5, n_reads=220)
    p = str(tmp_path / "lib.jsonl")
    R.write_reads_jsonl(p, sc.reads)
    truth = tmp_path / "truth.json"
    truth.write_text(json.dumps({k: list(map(float, v)) for k, v in sc.truth.items()}))
    out = str(tmp_path / "e.jsonl")
    assert cli.main(["localize", p, "--search", "0.2,3.8,0.3,1.3,0,2.5", "--out", out, "--method", "ml-wall",
                     "--truth", str(truth)]) == 0
    rows = _rows(out)
    w = rows[0]["wall"]
    assert w["estimated"] and w["supported"] and all(r["wall"] == w for r in rows)
    assert all(r["method"] == "ml-wall" for r in rows)
    # true wall: the plane y = 1.2 m
    assert abs(w["normal"][1]) > 0.995 and abs(w["point"][1] - 1.2) < 0.05, w
    errs = [r["error_m"] for r in rows]
    assert np.median(errs) < 0.04 and np.mean(errs) < 0.08, errs
    assert "wall estimate" in capsys.readouterr().err
