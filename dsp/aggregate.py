"""Robust aggregation of many per-window estimates (frequency, capacitance, value) into one.

Two methods, compared in ``benchmarks/analog_aggregation.py``:

* :func:`densest_histogram_sg` -- the TU Crete group's receiver (phy-reference section 5):
  histogram the estimates, keep those in the densest bin (and its neighbours), smooth them in
  time order with a Savitzky-Golay filter and average.
* :func:`robust_mean` -- the project's default: start from the densest part of the data (the
  shortest interval holding 40 % of the values, :func:`shorth`), reject outliers by the Hampel
  rule (``|x - centre| <= k * sigma``), then take the (optionally inverse-variance weighted)
  mean of the inliers, re-centred twice. It keeps every inlier instead of one histogram bin,
  so its variance is close to the plain mean's on clean data, while outliers (wrong peaks, an
  interferer, a fade) are rejected like by the histogram, beyond 50 % of scattered outliers.

Inputs are 1-D sequences in time order; NaN entries are ignored. Each function returns an
:class:`Aggregate` (``value`` NaN when nothing is usable).
"""

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from .indexing import ix

MAD_TO_SIGMA = 1.4826


@dataclass(frozen=True)
class Aggregate:
    """``value``: the aggregate; ``std_err``: its standard error estimate (NaN if unknown);
    ``n_used`` of ``n_total`` finite inputs entered it."""

    value: float
    std_err: float
    n_used: int
    n_total: int


def _finite(values, weights=None):
    v = np.asarray(values, float).ravel()
    w = None if weights is None else np.asarray(weights, float).ravel()
    ok = np.isfinite(v)
    if w is not None:
        if w.shape != v.shape:
            raise ValueError("weights must have the shape of values")
        ok &= np.isfinite(w) & (w > 0)
        w = w[ok]
    return v[ok], w


def weighted_median(values, weights=None) -> float:
    """Weighted median (lower weighted median at exact ties); NaN for no finite values."""
    v, w = _finite(values, weights)
    if v.size == 0:
        return float("nan")
    if w is None:
        return float(np.median(v))
    o = np.argsort(v)
    v, w = v[o], w[o]
    c = np.cumsum(w)
    return float(v[int(np.searchsorted(c, 0.5 * c[-1]))])


def shorth(values, coverage: float = 0.4):
    """(centre, sigma) from the shortest interval holding ``coverage`` of the finite values.

    The centre is the median inside that interval; sigma comes from the median distance of
    the ``coverage`` fraction of values nearest the centre, which for Gaussian data is
    ``z_{(2 + coverage)/4} sigma``. The centre holds while the inliers outnumber the outliers
    inside the densest interval; the scale while more than half of the nearest values are
    inliers.
    """
    from scipy.stats import norm

    v = np.sort(_finite(values)[0])
    n = v.size
    if n == 0:
        return float("nan"), float("nan")
    h = max(2, int(np.ceil(coverage * n)))
    if h >= n:
        return float(np.median(v)), float(np.std(v)) if n > 1 else 0.0
    widths = v[h - 1:] - v[:n - h + 1]
    i = int(np.argmin(widths))
    centre = float(np.median(v[i:i + h]))
    d = np.sort(np.abs(v - centre))[:h]
    sigma = float(np.median(d)) / float(norm.ppf(0.5 + coverage / 4.0))
    return centre, sigma


def _hampel_keep(v: np.ndarray, center: float, limit: float, h: int) -> np.ndarray:
    """Values within ``limit`` of ``center``, widened to the ``h`` nearest ones when fewer
    pass: a few windows of trending data (or a pair of equal values) otherwise shrink the
    scale onto a 2-value cluster and report a tiny, wrong standard error."""
    d = np.abs(v - center)
    d_h = float(np.partition(d, h - 1)[h - 1])
    return d <= max(limit, d_h)


def robust_mean(values, weights=None, k: float = 3.5, min_scale: float = 0.0, coverage: float = 0.4) -> Aggregate:
    """Outlier rejection around the densest part of the data, then the (weighted) mean.

    Start: centre and scale from :func:`shorth` (the shortest interval holding ``coverage`` of
    the values), so up to ``1 - coverage`` scattered outliers cannot move it. Then twice: keep
    ``|x - centre| <= k * scale`` (Hampel rule) and set centre = (weighted) mean of the kept
    values, scale = 1.4826 MAD of the kept values. ``min_scale``: lower bound on the scale
    (same unit as ``values``), so quantized or constant data keep their equal values.
    ``weights``: e.g. inverse variances (larger = better), used in the mean.
    Each pass keeps at least the shorth's count ``max(2, ceil(coverage n))`` of values (the
    nearest ones), so the inliers never shrink below the densest interval that seeded them.
    """
    v, w = _finite(values, weights)
    n = v.size
    if n == 0:
        return Aggregate(float("nan"), float("nan"), 0, 0)
    ww = np.ones(n) if w is None else w
    center, scale = shorth(v, coverage)
    scale = max(scale, min_scale)
    h = min(n, max(2, int(np.ceil(coverage * n))))
    keep = np.ones(n, bool)
    for _ in range(2):
        keep = _hampel_keep(v, center, k * scale, h)
        center = float(np.sum(ww[keep] * v[keep]) / np.sum(ww[keep]))
        scale = max(MAD_TO_SIGMA * float(np.median(np.abs(v[keep] - center))), min_scale)
    vk, wk = v[keep], ww[keep]
    m = int(keep.sum())
    if m > 1:
        wn = wk / wk.sum()
        var = float(np.sum(wn * (vk - center) ** 2)) / max(1.0 - float(np.sum(wn * wn)), 1e-12)
        se = float(np.sqrt(var * np.sum(wn * wn)))
    else:
        se = float("nan")
    return Aggregate(center, se, m, n)


def densest_histogram_sg(values, bin_width: Optional[float] = None, neighbours: int = 1,
                         sg_window: int = 11, sg_order: int = 2) -> Aggregate:
    """The group's method: densest histogram bin (+- ``neighbours`` bins), SG-smooth, average.

    ``bin_width`` defaults to the Freedman-Diaconis width ``2 IQR n^(-1/3)``. The kept values
    (in time order) are smoothed by a Savitzky-Golay filter of ``sg_window`` points (shrunk to
    the largest odd length available) and order ``sg_order``, then averaged.
    """
    v, _ = _finite(values)
    n = v.size
    if n == 0:
        return Aggregate(float("nan"), float("nan"), 0, 0)
    if n < 3:
        return Aggregate(float(np.mean(v)), float("nan"), n, n)
    if bin_width is None:
        q75, q25 = np.percentile(v, [75, 25])
        bin_width = 2.0 * (q75 - q25) * n ** (-1.0 / 3.0)
    if not bin_width > 0:
        return Aggregate(float(np.median(v)), 0.0, n, n)
    lo = float(v.min())
    idx = np.floor((v - lo) / bin_width).astype(np.int64)
    counts = np.bincount(ix(idx))
    best = int(np.argmax(counts))
    keep = np.abs(idx - best) <= neighbours
    kept = v[keep]
    m = kept.size
    win = min(sg_window, m if m % 2 == 1 else m - 1)
    if win > sg_order:
        from scipy.signal import savgol_filter  # the baseline only; keeps scipy.signal off the import path

        kept = savgol_filter(kept, win, sg_order, mode="interp")
    value = float(np.mean(kept))
    se = float(np.std(v[keep], ddof=1) / np.sqrt(m)) if m > 1 else float("nan")
    return Aggregate(value, se, m, n)
