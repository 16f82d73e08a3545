"""`localize multistatic --method ground_shared` end to end on a floor-bounce scene."""

import argparse
import json
import math

import numpy as np
import pytest

from sdr_reader.commands import localize_multistatic as cmd
from sdr_reader.errors import InputError
from sdr_reader.localization import multistatic_scene as ms
from sdr_reader.localization import tone_calibration as tc


class _UI:
    def info(self, m):
        pass

    def warn(self, m):
        pass


def _write_scene(tmp_path, with_rssi=True):
    st = ms.seed_setup(1.2, n_rx=3)
    sc = ms.simulate_scene(st, n_positions=12, n_reads=20, noise_deg=1.0, seed=3, ground_gamma=-0.5)
    cal = tc.calibrate_tone(sc.tone, st.ids, st.freq_hz, tone_xyz=sc.tone_xyz, antenna_xyz=st.rx_xyz)
    cal.save(str(tmp_path / "cal.json"))
    reads = tmp_path / "reads.jsonl"
    with open(reads, "w") as fh:
        for p in range(sc.tags.shape[0]):
            for n in range(sc.phases.shape[1]):
                for i, a in enumerate(st.ids):
                    r = {"epc": f"E{p}", "phase_rad": float(sc.phases[p, n, i]), "antenna": a,
                         "freq_hz": st.freq_hz, "round": n}
                    if with_rssi:
                        r["rssi_dbm"] = 20 * math.log10(float(sc.amplitudes[p, n, i]))
                    fh.write(json.dumps(r) + "\n")
    return st, sc, reads


def _run(tmp_path, st, sc, reads, method):
    p = argparse.ArgumentParser()
    cmd.add_arguments(p)
    rx = [f"--rx-xyz={a}={x},{y},{z}" for a, (x, y, z) in zip(st.ids, st.rx_xyz)]
    tone = ",".join(str(v) for v in sc.tone_xyz)
    out = tmp_path / f"{method}.jsonl"
    args = p.parse_args([str(reads), *rx, "--tx-xyz=-0.5,0,1.2", f"--calibration={tmp_path / 'cal.json'}",
                         f"--method={method}", f"--tone-xyz={tone}", "--range-window=0.3,2.5",
                         "--z-window=0.4,2.0", f"--out={out}"])
    assert cmd.run(args, _UI()) == 0
    recs = [json.loads(l) for l in open(out)]
    err = [math.dist([r["x"], r["y"], r["z"]], sc.tags[int(r["epc"][1:])]) for r in recs]
    return recs, float(np.median(err))


def test_ground_shared_beats_equating_with_a_floor_bounce(tmp_path):
    st, sc, reads = _write_scene(tmp_path)
    recs, med_ground = _run(tmp_path, st, sc, reads, "ground_shared")
    _, med_eq = _run(tmp_path, st, sc, reads, "equating")
    assert len(recs) == 12 and all(r["method"] == "ground_shared" for r in recs)
    assert abs(complex(*recs[0]["gamma"])) <= 1.0
    # medians (here 2.0 vs 3.1 cm): the floor model removes the bounce's bias (the mean has a tail of wrong minima,
    # here 3 of 12 positions off by 10-30 cm, which the benchmark reports)
    assert med_ground < 0.025 and med_ground < 0.75 * med_eq


def test_ground_shared_needs_amplitudes(tmp_path):
    st, sc, reads = _write_scene(tmp_path, with_rssi=False)
    with pytest.raises(InputError, match="needs rssi_dbm"):
        _run(tmp_path, st, sc, reads, "ground_shared")
