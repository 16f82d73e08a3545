"""Bench: the seed's foil-wall scene (section 3.4), LoS-only vs K-path vs joint wall search.

Scene (2D, metres): a reflecting wall along the y axis at x = 0; a monostatic reader moving
along y = 0 over ``track_m`` (40 reads, seed: "about 40 phase/RSSI pairs"), centred at
x = 1.6; tag 1 at (0.84, 2.8) (0.84 m from the wall), tag 2 at (2.35, 2.8) (2.35 m), each
jittered by +-5 cm per trial; carrier 866.9 MHz. Channel: image method, one-way
h = e^{-jkd0}/d0 + Gamma e^{-jkd1}/d1 with Gamma uniform in [-0.7, -0.3], round trip h^2
(LoS, first and second order). Reads: "+" phase with an unknown constant offset and
N(0, 0.1 rad) noise, RSSI amplitude with 0.5 dB noise. Tag grid: 2 m x 2 m at 3 cm around
a point up to 30 cm from the tag (the grid never contains the truth exactly).
Wall search: 1 m of offsets at 20 cm (which miss the true wall), then random refinement.
"""

import time
from typing import Dict, List

import numpy as np

from . import reflection as rf

FREQ = 866.9e6
TAGS = {"tag1_0.84m": (0.84, 2.8), "tag2_2.35m": (2.35, 2.8)}


def foil_wall_trial(rng: np.random.Generator, tag_xy, n_reads: int = 40, track_m: float = 1.2,
                    phase_sigma: float = 0.1, rssi_sigma_db: float = 0.5):
    """One simulated trial: (y, reader, truth, wall, gamma)."""
    lam = rf.C_LIGHT / FREQ
    wall = rf.Wall((0.0, 0.0), np.pi / 2)
    reader = np.column_stack([np.linspace(1.6 - track_m / 2, 1.6 + track_m / 2, n_reads), np.zeros(n_reads)])
    t = np.asarray(tag_xy, dtype=float) + rng.uniform(-0.05, 0.05, 2)
    gamma = rng.uniform(-0.7, -0.3)
    h = rf.round_trip_channel(reader, t, lam, wall, gamma)
    ph = np.mod(-np.angle(h) + rng.uniform(0, 2 * np.pi) + phase_sigma * rng.standard_normal(n_reads), 2 * np.pi)
    amp = np.abs(h) * 10 ** (rssi_sigma_db * rng.standard_normal(n_reads) / 20)
    return rf.measurements(ph, amp), reader, t, wall, gamma


def _row(scene, method, errs, times, unit="mae_m", notes=""):
    e = np.asarray(errs, dtype=float)
    return {"scene": scene, "method": method, "n": int(e.size), unit: float(np.mean(e)),
            "rmse": float(np.sqrt(np.mean(e ** 2))), "median": float(np.median(e)),
            "p90": float(np.percentile(e, 90)), "runtime_s": float(np.mean(times)), "notes": notes}


def run(seed: int = 0, quick: bool = False) -> List[Dict]:
    """Rows {scene, method, n, mae_m, rmse, median, p90, runtime_s, notes}; the wall rows
    report the wall position error (metres along its normal, at the tag)."""
    rng = np.random.default_rng(seed)
    n_trials = 2 if quick else 8
    rows = []
    for name, tag in TAGS.items():
        res = {k: ([], []) for k in ("los", "known_k2_1st", "known_k2_2nd", "known_k3", "joint_1st", "wall_1st")}
        for _ in range(n_trials):
            y, reader, t, wall, _g = foil_wall_trial(rng, tag)
            c = t + rng.uniform(-0.3, 0.3, 2)
            grid = rf.grid_points(c[0] - 1, c[0] + 1, c[1] - 1, c[1] + 1, 0.03)
            for key, fn in (("los", lambda: rf.solve_los(y, reader, [FREQ], grid)),
                            ("known_k2_1st", lambda: rf.solve_known_wall(y, reader, [FREQ], grid, wall, (1,))),
                            ("known_k2_2nd", lambda: rf.solve_known_wall(y, reader, [FREQ], grid, wall, (2,))),
                            ("known_k3", lambda: rf.solve_known_wall(y, reader, [FREQ], grid, wall, (1, 2)))):
                t0 = time.perf_counter()
                fit = fn()
                res[key][0].append(np.linalg.norm(fit.xy - t))
                res[key][1].append(time.perf_counter() - t0)
            off0 = rng.uniform(-0.6, -0.4)  # the coarse wall grid does not contain the wall
            t0 = time.perf_counter()
            fit = rf.joint_wall_tag(y, reader, [FREQ], grid, wall.shifted(off0),
                                    np.arange(0.0, 1.0001, 0.2), (1,), n_random=5 if quick else 12)
            dt = time.perf_counter() - t0
            res["joint_1st"][0].append(np.linalg.norm(fit.xy - t))
            res["joint_1st"][1].append(dt)
            res["wall_1st"][0].append(fit.wall.distance_to(wall, t))
            res["wall_1st"][1].append(dt)
        scene = f"foil_wall_{name}"
        rows.append(_row(scene, "sparsa_los_k1", *res["los"], notes="LoS only"))
        rows.append(_row(scene, "sparsa_k2_1st_known_wall", *res["known_k2_1st"]))
        rows.append(_row(scene, "sparsa_k2_2nd_known_wall", *res["known_k2_2nd"]))
        rows.append(_row(scene, "sparsa_k3_known_wall", *res["known_k3"]))
        rows.append(_row(scene, "joint_wall_tag_1st", *res["joint_1st"], notes="tag error"))
        rows.append(_row(scene, "joint_wall_tag_1st:wall", *res["wall_1st"], notes="wall position error"))
    return rows


if __name__ == "__main__":  # pragma: no cover - manual run
    for r in run(quick=True):
        print(r)
