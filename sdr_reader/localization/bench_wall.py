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
                    phase_sigma: float = 0.1, rssi_sigma_db: float = 0.5, gamma=None):
    """One simulated trial: (y, reader, truth, wall, gamma); gamma drawn if None."""
    lam = rf.C_LIGHT / FREQ
    wall = rf.Wall((0.0, 0.0), np.pi / 2)
    reader = np.column_stack([np.linspace(1.6 - track_m / 2, 1.6 + track_m / 2, n_reads), np.zeros(n_reads)])
    t = np.asarray(tag_xy, dtype=float) + rng.uniform(-0.05, 0.05, 2)
    gamma = rng.uniform(-0.7, -0.3) if gamma is None else gamma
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
    """Rows {scene, method, n, mae_m, rmse, median, p90, runtime_s, notes}. Methods:
    ``sparsa_los_k1`` (LoS only), ``sparsa_k2_1st_known_wall``, ``sparsa_k3_known_wall``,
    ``joint_k2_1st`` and ``joint_k3`` (one tag, wall searched), ``joint_k3_two_tags`` (both
    tags share the wall search); ``...:wall`` rows give the wall position error (metres
    along its normal, at the tag). Two reader tracks: 1.2 m (where LoS-only fails as in
    the seed's Table 3.1) and 2.0 m."""
    rng = np.random.default_rng(seed)
    n_trials = 1 if quick else 5
    tracks = (2.0,) if quick else (1.2, 2.0)
    n_random = 4 if quick else 8
    offsets = np.arange(0.0, 1.0001, 0.2)
    rows = []
    for track in tracks:
        res: Dict[str, Dict[str, tuple]] = {n: {} for n in TAGS}

        def add(tag, key, err, dt):
            e, t = res[tag].setdefault(key, ([], []))
            e.append(err)
            t.append(dt)

        for _ in range(n_trials):
            gamma = rng.uniform(-0.7, -0.3)
            trials = {n: foil_wall_trial(rng, xy, track_m=track, gamma=gamma) for n, xy in TAGS.items()}
            grids = {}
            off0 = rng.uniform(-0.6, -0.4)  # the coarse wall grid does not contain the wall
            for name, (y, reader, t, wall, _g) in trials.items():
                c = t + rng.uniform(-0.3, 0.3, 2)
                grid = grids[name] = rf.grid_points(c[0] - 1, c[0] + 1, c[1] - 1, c[1] + 1, 0.03)
                for key, fn in (("sparsa_los_k1", lambda: rf.solve_los(y, reader, [FREQ], grid)),
                                ("sparsa_k2_1st_known_wall",
                                 lambda: rf.solve_known_wall(y, reader, [FREQ], grid, wall, (1,))),
                                ("sparsa_k3_known_wall",
                                 lambda: rf.solve_known_wall(y, reader, [FREQ], grid, wall, (1, 2)))):
                    t0 = time.perf_counter()
                    fit = fn()
                    add(name, key, np.linalg.norm(fit.xy - t), time.perf_counter() - t0)
                for key, orders in (("joint_k2_1st", (1,)), ("joint_k3", (1, 2))):
                    t0 = time.perf_counter()
                    fit = rf.joint_wall_tag(y, reader, [FREQ], grid, wall.shifted(off0), offsets, orders,
                                            n_random=n_random)
                    dt = time.perf_counter() - t0
                    add(name, key, np.linalg.norm(fit.xy - t), dt)
                    add(name, key + ":wall", fit.wall.distance_to(wall, t), dt)
            names = list(trials)
            t0 = time.perf_counter()
            fits = rf.joint_wall_tags([trials[n][0] for n in names], [trials[n][1] for n in names], [FREQ],
                                      [grids[n] for n in names], trials[names[0]][3].shifted(off0),
                                      offsets, (1, 2), n_random=n_random)
            dt = (time.perf_counter() - t0) / len(names)
            for n, fit in zip(names, fits):
                y, reader, t, wall, _g = trials[n]
                add(n, "joint_k3_two_tags", np.linalg.norm(fit.xy - t), dt)
                add(n, "joint_k3_two_tags:wall", fit.wall.distance_to(wall, t), dt)
        for name in TAGS:
            for key, (errs, times) in res[name].items():
                note = "wall position error" if key.endswith(":wall") else "tag error"
                rows.append(_row(f"foil_wall_track{track:.1f}m_{name}", key, errs, times, notes=note))
    return rows


if __name__ == "__main__":  # pragma: no cover - manual run
    for r in run(quick=True):
        print(r)
