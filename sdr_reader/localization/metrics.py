"""Error metrics of the localization bench (metres unless stated).

``summarize(errors)`` gives MAE (mean Euclidean error), RMSE, median, 90th percentile and
max; per-axis MAE from signed error vectors; DoA errors in degrees use the same functions.
Failed estimates (NaN) are counted separately and excluded from the statistics, so a method
that fails often shows a low ``n_ok`` instead of silently good figures.
"""

from typing import Dict, Optional, Sequence

import numpy as np


def euclidean_errors(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """|est - truth| per row ((n, 3) arrays; NaN rows stay NaN)."""
    return np.linalg.norm(np.asarray(est, float) - np.asarray(truth, float), axis=1)


def summarize(errors: Sequence[float], runtimes_s: Optional[Sequence[float]] = None) -> Dict[str, float]:
    """MAE, RMSE, median, p90, max over finite errors; ``n`` total, ``n_ok`` finite;
    ``runtime_s`` mean per item when given."""
    e = np.asarray(errors, dtype=float)
    ok = e[np.isfinite(e)]
    out = {"n": int(len(e)), "n_ok": int(len(ok))}
    if len(ok):
        out.update(mae=float(np.mean(ok)), rmse=float(np.sqrt(np.mean(ok ** 2))), median=float(np.median(ok)),
                   p90=float(np.percentile(ok, 90)), max=float(np.max(ok)))
    else:
        out.update(mae=float("nan"), rmse=float("nan"), median=float("nan"), p90=float("nan"), max=float("nan"))
    if runtimes_s is not None and len(runtimes_s):
        out["runtime_s"] = float(np.mean(runtimes_s))
    return out


def per_axis_mae(est: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Mean |error| along x, y, z (finite rows only)."""
    d = np.abs(np.asarray(est, float) - np.asarray(truth, float))
    d = d[np.isfinite(d).all(axis=1)]
    return d.mean(axis=0) if len(d) else np.full(3, np.nan)


def angle_error_deg(est_deg: Sequence[float], truth_deg: Sequence[float]) -> np.ndarray:
    """Absolute angular difference wrapped to [0, 180] degrees."""
    d = np.mod(np.asarray(est_deg, float) - np.asarray(truth_deg, float) + 180.0, 360.0) - 180.0
    return np.abs(d)


def error_over_crlb(errors: Sequence[float], crlb_traces: Sequence[float]) -> float:
    """RMSE / sqrt(mean trace of the CRLB): 1 means efficient."""
    e = np.asarray(errors, float)
    c = np.asarray(crlb_traces, float)
    m = np.isfinite(e) & np.isfinite(c)
    if not m.any():
        return float("nan")
    return float(np.sqrt(np.mean(e[m] ** 2)) / np.sqrt(np.mean(c[m])))
