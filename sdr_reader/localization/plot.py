"""Plot of a localization run (optional extra ``plot``: matplotlib).

Top view (x-y; x-z as a second panel when any estimate has z spread): antenna positions of
the reads (grey), estimates with their 2-sigma error ellipses from the covariance (blue;
unreliable ones hollow red), true positions when given (black crosses, joined to the
estimate), and the search box (dashed). Metres, local frame.
"""

from typing import Dict, List, Optional, Sequence

import numpy as np

from ..errors import InputError


def _mpl():
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.patches import Ellipse, Rectangle
    except ImportError:
        raise InputError("--plot needs matplotlib: pip install 'sdr-reader[plot]' (or pip install matplotlib)")
    return plt, Ellipse, Rectangle


def ellipse_params(cov2: np.ndarray, nsig: float = 2.0):
    """(width, height, angle_deg) of the n-sigma ellipse of a 2x2 covariance."""
    w, v = np.linalg.eigh(cov2)
    w = np.sqrt(np.maximum(w, 0.0))
    ang = float(np.degrees(np.arctan2(v[1, 1], v[0, 1])))
    return 2 * nsig * w[1], 2 * nsig * w[0], ang


def plot_estimates(path: str, reads, rows: List[Dict], truth: Optional[Dict[str, np.ndarray]] = None,
                   box: Optional[Sequence[float]] = None) -> None:
    """Write the figure to ``path`` (format from the suffix, e.g. .png/.pdf/.svg)."""
    plt, Ellipse, Rectangle = _mpl()
    truth = truth or {}
    zs = [r["z"] for r in rows if r["z"] is not None]
    views = [(0, 1, "x (m)", "y (m)")]
    if len(zs) > 1 and (max(zs) - min(zs)) > 0.05:
        views.append((0, 2, "x (m)", "z (m)"))
    fig, axes = plt.subplots(1, len(views), figsize=(6 * len(views), 5), squeeze=False)
    for ax, (i, j, xl, yl) in zip(axes[0], views):
        a = np.unique(np.round(reads.xyz, 3), axis=0)
        ax.plot(a[:, i], a[:, j], ".", color="0.6", ms=2, label="antenna positions")
        if box is not None:
            ax.add_patch(Rectangle((box[2 * i], box[2 * j]), box[2 * i + 1] - box[2 * i],
                                   max(box[2 * j + 1] - box[2 * j], 1e-3), fill=False, ls="--", color="0.4"))
        first = True
        seen_truth = False
        for r in rows:
            if r["x"] is None:
                continue
            p = np.array([r["x"], r["y"], r["z"]])
            good = r["reliable"]
            ax.plot(p[i], p[j], "o", mfc="C0" if good else "none", mec="C0" if good else "C3", ms=5,
                    label="estimate" if first else None)
            first = False
            if r.get("cov") is not None:
                c = np.array(r["cov"])[np.ix_([i, j], [i, j])]
                if np.isfinite(c).all():
                    w, h, ang = ellipse_params(c)
                    ax.add_patch(Ellipse((p[i], p[j]), w, h, angle=ang, fill=False,
                                         color="C0" if good else "C3", lw=1))
            t = truth.get(r["epc"])
            if t is not None:
                ax.plot(t[i], t[j], "kx", ms=6, label="truth" if not seen_truth else None)
                seen_truth = True
                ax.plot([p[i], t[i]], [p[j], t[j]], "k-", lw=0.5)
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
    axes[0][0].legend(loc="best", fontsize=8)
    fig.tight_layout()
    try:
        fig.savefig(path, dpi=120)
    except (OSError, ValueError) as e:
        raise InputError("%s: cannot write plot (%s)" % (path, e))
    finally:
        plt.close(fig)
