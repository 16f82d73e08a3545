"""Bench: the seed's multistatic setup (antennas at 0.9/1.2/1.5 m) — DoA, 2D and 3D.

Scenes from :mod:`multistatic_scene` (seeded): Tx at x = -0.5, Rx1 0, Rx2 0.15, Rx3 0.6 m on
one horizontal line, Rx4 0.15 m above Rx1 for 3D; tags 0.6-1.7 m away at DoA -40..40 deg
(3D: height +-0.4 m); ``n_reads`` reads per position with Gaussian phase noise; ground
reflection (floor Gamma -0.5 seen through the antennas' pattern) unless the scene name
says ``noground``; per-receiver offsets removed by the simulated tone calibration (whose
tone also bounces off the floor). Rows: {scene, method, n, mae_m | mae_deg, rmse, median,
p90, runtime_s, notes}; runtime is the mean wall-clock time per position.
"""

import time
from typing import Dict, List

import numpy as np

from . import doa
from . import multistatic as mst
from . import multistatic_scene as ms
from . import tone_calibration as tc


def _row(scene, method, errs, times, unit, notes):
    e = np.asarray(errs, dtype=float)
    ok = np.isfinite(e)
    n_fail = int((~ok).sum())
    e = e[ok] if ok.any() else np.array([np.nan])
    note = notes + (f"; {n_fail} without solution" if n_fail else "")
    return {"scene": scene, "method": method, "n": int(ok.sum()), unit: float(np.mean(e)),
            "rmse": float(np.sqrt(np.mean(e ** 2))), "median": float(np.median(e)),
            "p90": float(np.percentile(e, 90)), "runtime_s": float(np.mean(times)), "notes": note}


def calibrated_phases(scene: ms.MultistaticScene) -> np.ndarray:
    """Scene phases (P, N, M) corrected with the offsets from its own tone record."""
    st = scene.setup
    cal = tc.calibrate_tone(scene.tone, st.ids, st.freq_hz, tone_xyz=scene.tone_xyz,
                            antenna_xyz=st.rx_xyz)
    return np.mod(scene.phases + cal.offsets_for(st.ids, st.freq_hz)[None, None, :], 2 * np.pi)


def doa_rows(height: float, noise_deg: float, n_pos: int, n_reads: int, seed: int) -> List[Dict]:
    st = ms.seed_setup(height, n_rx=3)
    sc = ms.simulate_scene(st, n_pos, n_reads, noise_deg, seed=seed)
    ph = calibrated_phases(sc)
    dx = float(np.linalg.norm(st.rx_xyz[1] - st.rx_xyz[0]))
    truth = np.array([doa.true_doa(t, st.rx_xyz[0], st.rx_xyz[1]) for t in sc.tags])
    rows = []
    for method in ("elldoa", "elldoa_ellipses", "music"):
        errs, times = [], []
        for p in range(len(sc.tags)):
            t0 = time.perf_counter()
            th = mst.doa_pair(ph[p][:, :2], dx, st.wavelength, method,
                              x_tx=float(st.tx_xyz[0] - st.rx_xyz[0][0]),
                              amplitudes=sc.amplitudes[p][:, :2])
            times.append(time.perf_counter() - t0)
            errs.append(abs(np.rad2deg(th - truth[p])))
        rows.append(_row(f"multistatic_doa_h{height:.1f}_noise{noise_deg:g}deg_{n_reads}reads", method, errs, times,
                         "mae_deg", sc.notes))
    return rows


def loc_rows(height: float, n_rx: int, noise_deg: float, n_pos: int, n_reads: int, seed: int,
             ground: bool = True) -> List[Dict]:
    st = ms.seed_setup(height, n_rx=n_rx)
    dz = (-0.4, 0.4) if n_rx == 4 else (0.0, 0.0)
    sc = ms.simulate_scene(st, n_pos, n_reads, noise_deg, seed=seed, dz_m=dz,
                           ground_gamma=-0.5 if ground else 0.0)
    ph = calibrated_phases(sc)
    g = mst.Geometry(st.tx_xyz, st.rx_xyz, st.wavelength)
    rows = []
    dim = "3d" if n_rx == 4 else "2d"
    for method in mst.METHODS_2D:
        errs, times = [], []
        for p in range(len(sc.tags)):
            t0 = time.perf_counter()
            e = mst.locate(ph[p], g, method, q_window=(0.3, 2.5),
                           z_window=(height - 0.8, height + 0.8))
            times.append(time.perf_counter() - t0)
            errs.append(float(np.linalg.norm(e.xyz - sc.tags[p])))
        scene = (f"multistatic_{dim}_h{height:.1f}_noise{noise_deg:g}deg_{n_reads}reads"
                 + ("" if ground else "_noground"))
        rows.append(_row(scene, method, errs, times, "mae_m", sc.notes))
    return rows


def run(seed: int = 0, quick: bool = False) -> List[Dict]:
    """All multistatic rows (DoA in degrees, 2D/3D in metres); ``n`` counts the positions
    with a solution (the notes say how many had none)."""
    n_pos = 30 if quick else 100
    heights = (1.2,) if quick else (0.9, 1.2, 1.5)
    rows: List[Dict] = []
    for h in heights:
        for noise, reads in (((10.0, 20),) if quick else ((1.0, 20), (10.0, 20), (25.0, 20), (10.0, 1))):
            rows += doa_rows(h, noise, n_pos, reads, seed)
    for h in heights:
        for noise, reads in (((1.0, 20), (10.0, 20)) if quick else
                             ((1.0, 20), (10.0, 20), (25.0, 20), (10.0, 100))):
            rows += loc_rows(h, 3, noise, n_pos, reads, seed)
    for h in heights:
        for noise in ((1.0,) if quick else (1.0, 25.0)):
            rows += loc_rows(h, 4, noise, n_pos, 20, seed)
            rows += loc_rows(h, 4, noise, n_pos, 20, seed, ground=False)
    return rows


if __name__ == "__main__":  # pragma: no cover - manual run
    for r in run(quick=True):
        print(r)
