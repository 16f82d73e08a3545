"""Direction of arrival with two receive antennas: EllDoA (seed ch. 4) and two-element MUSIC.

Geometry and conventions
------------------------
* Bistatic: a carrier emitter (Tx), a tag, and receive antennas Rx1 = A, Rx2 = B on one line,
  spaced ``delta_x`` < lambda/2 apart (seed Lemma 4.1). Distances in metres.
* Phases follow the "+" convention (seed eq. 4.2-4.3): the measured phase at Rx i is
  ``phi_i = (2 pi (d_CT + d_TR,i) / lambda + offset) mod 2 pi``; it grows with distance.
  The complex channel at Rx i is therefore ``h_i = |h_i| exp(-j phi_i)``.
* Array frame: the antenna line is the x axis, oriented from Rx1 (A) to Rx2 (B); the front
  half-plane (where the antennas face) is y > 0.
* DoA ``theta`` (radians unless a name says ``_deg``) is *signed*, measured from broadside
  (the +y direction through the pair's midpoint), positive towards Rx2 (B), i.e. towards +x.
  This is seed eq. 4.26 (``90 deg - atan(p_y / (p_x - x_s))``), and the theorem's unsigned
  theta in (0, pi/2) with the side chosen by ``alpha > beta`` (tag closer to B: positive).
* The common phase (the Tx-to-tag path, the tag's own phase, a common hardware offset)
  cancels in every estimator here: only the A-B phase difference matters. Per-channel
  hardware offsets must be removed first (see :mod:`tone_calibration`).
"""

from typing import Optional, Sequence, Tuple

import numpy as np

TWO_PI = 2.0 * np.pi


def wrap_pi(x):
    """Wrap angles (rad) to [-pi, pi)."""
    return (np.asarray(x, dtype=float) + np.pi) % TWO_PI - np.pi


def phase_difference(phi_a, phi_b) -> float:
    """Circular mean of ``phi_a - phi_b`` over reads (rad, wrapped to [-pi, pi)).

    ``phi_a``, ``phi_b``: equal-length arrays of simultaneous phases at A and B.
    """
    pa = np.asarray(phi_a, dtype=float).ravel()
    pb = np.asarray(phi_b, dtype=float).ravel()
    if pa.size == 0 or pa.size != pb.size:
        raise ValueError("phase_difference: need equal, non-empty phase arrays")
    return float(np.angle(np.sum(np.exp(1j * (pa - pb)))))


def circular_mean(phi) -> float:
    """Circular mean of phases (rad) in [0, 2 pi)."""
    return float(np.angle(np.sum(np.exp(1j * np.asarray(phi, dtype=float)))) % TWO_PI)


# ------------------------------------------------------------------ Theorem 4.1
def elldoa_closed_form(phi_a, phi_b, delta_x: float, wavelength: float):
    """Seed Theorem 4.1: DoA from the two wrapped phases, closed form (far field).

    ``phi_a``, ``phi_b``: phases at Rx1 (A) and Rx2 (B), rad, any real values (they are
    reduced to [0, 2 pi) first, as the theorem assumes); scalars or arrays (element-wise).
    ``delta_x``: |A - B| in metres, must be < lambda/2. Returns the signed DoA in radians
    (positive towards B). With delta_x < lambda/2 the side (alpha > beta, i.e. the tag is
    closer to B) is decided by whether (phi_a - phi_b) mod 2 pi lies below pi; the four
    cases of the theorem are then evaluated literally. Values of |sin theta| > 1 caused by
    noise are clipped to +-pi/2.
    """
    if not (0.0 < delta_x < wavelength / 2.0):
        raise ValueError("elldoa_closed_form: need 0 < delta_x < lambda/2 (Lemma 4.1)")
    pa = np.mod(np.asarray(phi_a, dtype=float), TWO_PI)
    pb = np.mod(np.asarray(phi_b, dtype=float), TWO_PI)
    diff = pa - pb
    alpha_gt_beta = np.mod(diff, TWO_PI) < np.pi  # |alpha-beta| < lambda/2 makes this exact
    k = wavelength / (TWO_PI * delta_x)
    s = np.select(
        [alpha_gt_beta & (pa >= pb), alpha_gt_beta & (pa < pb),
         ~alpha_gt_beta & (pa > pb), ~alpha_gt_beta & (pa <= pb)],
        [k * diff, k * (diff + TWO_PI),                 # theta towards B (alpha > beta)
         k * (diff - TWO_PI), k * diff],                # theta towards A: sign flipped
    )
    # For alpha < beta the theorem gives theta in (0, pi/2) towards A:
    # sin theta = -k (diff - 2pi) or -k diff; the signed DoA (towards B) is its negative.
    theta = np.arcsin(np.clip(s, -1.0, 1.0))
    return theta if theta.ndim else float(theta)


def elldoa_from_reads(phi_a, phi_b, delta_x: float, wavelength: float) -> float:
    """Closed-form EllDoA on many simultaneous reads: circular-mean phase difference first.

    Averaging the unit phasors exp(j(phi_a - phi_b)) before the theorem is the estimator's
    natural many-read form (it reduces noise by sqrt(N) and never wraps wrongly).
    """
    d = phase_difference(phi_a, phi_b)
    return elldoa_closed_form(d % TWO_PI, 0.0, delta_x, wavelength)


# ------------------------------------------------------------------ ellipse form
def ellipse_pair_intersections(x_tx: float, x_1: float, x_2: float, L1, L2) -> np.ndarray:
    """Front (y > 0) intersections of confocal-with-Tx ellipses, all foci on the x axis.

    Ellipse i is ``|p - (x_tx,0)| + |p - (x_i,0)| = L_i`` (L_i = major axis 2 a_i, metres).
    For every pair (L1[j], L2[k]) the intersection is solved exactly: with r = |p - Tx|,
    subtracting the Tx circle from each ellipse gives two equations linear in (x, r)::

        2 x (x_tx - x_i) + 2 L_i r = L_i^2 - x_i^2 + x_tx^2,

    then y = sqrt(r^2 - (x - x_tx)^2). Returns an (n, 2) array of the valid points (pairs
    that do not intersect, or whose ellipse is degenerate, are dropped).
    """
    L1 = np.asarray(L1, dtype=float).ravel()[:, None]
    L2 = np.asarray(L2, dtype=float).ravel()[None, :]
    L1, L2 = np.broadcast_arrays(L1, L2)
    a11, a12 = 2.0 * (x_tx - x_1), 2.0 * L1
    a21, a22 = 2.0 * (x_tx - x_2), 2.0 * L2
    b1 = L1 ** 2 - x_1 ** 2 + x_tx ** 2
    b2 = L2 ** 2 - x_2 ** 2 + x_tx ** 2
    det = a11 * a22 - a12 * a21
    ok = np.abs(det) > 1e-12
    det = np.where(ok, det, 1.0)
    x = (b1 * a22 - a12 * b2) / det
    r = (a11 * b2 - b1 * a21) / det
    y2 = r ** 2 - (x - x_tx) ** 2
    valid = ok & (r > 0) & (y2 > 0) & (L1 > abs(x_1 - x_tx)) & (L2 > abs(x_2 - x_tx))
    valid &= (L1 - r > 0) & (L2 - r > 0)  # distances to the receivers must be positive
    return np.column_stack([x[valid], np.sqrt(y2[valid])])


def ellipse_axes(phi: float, wavelength: float, k_max: int) -> np.ndarray:
    """Major axes 2 a[k] = lambda (phi / 2 pi + k), k = 0..k_max (seed eq. 4.5), metres."""
    return wavelength * (np.mod(phi, TWO_PI) / TWO_PI + np.arange(k_max + 1))


def elldoa_ellipses(phi_a: float, phi_b: float, x_tx: float, x_a: float, x_b: float,
                    wavelength: float, k_max: int = 15,
                    range_window: Tuple[float, float] = (0.5, 2.5)) -> Tuple[float, np.ndarray]:
    """EllDoA by ellipse intersection with the averaging of seed eq. 4.27.

    Array frame (x axis through the antennas, A at ``x_a`` < B at ``x_b``, Tx at ``x_tx``).
    Builds K+1 ellipses per receiver from its phase (eq. 4.5), intersects every A-ellipse
    with every B-ellipse, ignores intersections behind the antennas (y <= 0) and those whose
    distance from the midpoint x_s lies outside ``range_window`` (metres; near-field points
    bend away from the asymptote), and averages ``90 deg - atan2(p_y, p_x - x_s)`` over the
    remaining points (eq. 4.26-4.27). Returns (theta_rad, points). NaN if no point is valid.
    """
    if not x_a < x_b:
        raise ValueError("elldoa_ellipses: need x_a < x_b (A is Rx1, B is Rx2)")
    pts = ellipse_pair_intersections(x_tx, x_a, x_b,
                                     ellipse_axes(phi_a, wavelength, k_max),
                                     ellipse_axes(phi_b, wavelength, k_max))
    xs = 0.5 * (x_a + x_b)
    if pts.size:
        rng = np.hypot(pts[:, 0] - xs, pts[:, 1])
        pts = pts[(rng >= range_window[0]) & (rng <= range_window[1])]
    if not pts.size:
        return float("nan"), pts
    ang = np.pi / 2.0 - np.arctan2(pts[:, 1], pts[:, 0] - xs)
    return float(np.mean(ang)), pts


# ------------------------------------------------------------------ MUSIC
def steering_vector(theta, delta_x: float, wavelength: float) -> np.ndarray:
    """Two-element steering vectors (2, n) for signed DoA ``theta`` (rad, towards B).

    The B channel leads A by 2 pi delta_x sin(theta) / lambda, because the tag is nearer B
    when theta > 0 and h = |h| exp(-j phi) with phi growing with distance.
    """
    th = np.atleast_1d(np.asarray(theta, dtype=float))
    return np.vstack([np.ones_like(th, dtype=complex),
                      np.exp(1j * TWO_PI * delta_x * np.sin(th) / wavelength)])


def music_spectrum(snapshots: np.ndarray, delta_x: float, wavelength: float,
                   grid) -> np.ndarray:
    """MUSIC pseudo-spectrum 1 / |a(theta)^H E_n|^2 on ``grid`` (rad), one source.

    ``snapshots``: complex (N, 2) channel values (columns A, B), e.g. amp * exp(-j phi).
    """
    X = np.asarray(snapshots, dtype=complex)
    if X.ndim != 2 or X.shape[1] != 2 or X.shape[0] < 1:
        raise ValueError("music_spectrum: snapshots must be (N >= 1, 2)")
    R = X.T @ X.conj() / X.shape[0]          # R = E[x x^H], x = column (2,)
    _, V = np.linalg.eigh(R)
    en = V[:, :1]                             # noise subspace: smallest eigenvalue
    A = steering_vector(grid, delta_x, wavelength)
    den = np.abs(en.conj().T @ A)[0] ** 2
    return 1.0 / np.maximum(den, 1e-300)


def music_doa(snapshots: np.ndarray, delta_x: float, wavelength: float,
              step_deg: float = 0.05) -> float:
    """Two-element MUSIC DoA (rad, signed towards B): spectrum peak on a grid over
    [-90, 90] deg with ``step_deg`` spacing, refined by a parabola through the peak."""
    grid = np.deg2rad(np.arange(-90.0, 90.0 + step_deg / 2, step_deg))
    P = np.log(music_spectrum(snapshots, delta_x, wavelength, grid))
    i = int(np.argmax(P))
    if 0 < i < grid.size - 1:
        den = P[i - 1] - 2 * P[i] + P[i + 1]
        if den < 0:
            off = 0.5 * (P[i - 1] - P[i + 1]) / den
            return float(grid[i] + np.clip(off, -1, 1) * np.deg2rad(step_deg))
    return float(grid[i])


def snapshots_from_phases(phi_a, phi_b, amp_a=None, amp_b=None) -> np.ndarray:
    """(N, 2) complex snapshots h = amp exp(-j phi) from "+"-convention phases (rad)."""
    pa = np.asarray(phi_a, dtype=float).ravel()
    pb = np.asarray(phi_b, dtype=float).ravel()
    aa = np.ones_like(pa) if amp_a is None else np.asarray(amp_a, dtype=float).ravel()
    ab = np.ones_like(pb) if amp_b is None else np.asarray(amp_b, dtype=float).ravel()
    return np.column_stack([aa * np.exp(-1j * pa), ab * np.exp(-1j * pb)])


# ------------------------------------------------------------------ geometry helpers
def as_xyz(v) -> np.ndarray:
    """A 2- or 3-element position (metres) as a 3-vector (z = 0 for 2D input)."""
    a = np.asarray(v, dtype=float).ravel()
    if a.size == 2:
        return np.r_[a, 0.0]
    if a.size != 3:
        raise ValueError("position must have 2 or 3 coordinates")
    return a


def array_frame(rx_a, rx_b, front=None) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Orthonormal frame of a receiver pair in 3D: (A, u = unit A->B, n = front normal).

    ``front``: a vector pointing into the half-space the antennas face; it is made
    orthogonal to u. Default: u rotated +90 deg about z (for antennas on the x axis, +y).
    """
    a, b = as_xyz(rx_a), as_xyz(rx_b)
    u = b - a
    nu = np.linalg.norm(u)
    if nu <= 0:
        raise ValueError("array_frame: the two antennas coincide")
    u = u / nu
    f = np.array([-u[1], u[0], 0.0]) if front is None else as_xyz(front)
    if front is None and np.linalg.norm(f) < 1e-9:
        f = np.array([0.0, 1.0, 0.0])
    f = f - np.dot(f, u) * u
    if np.linalg.norm(f) < 1e-9:
        raise ValueError("array_frame: the front direction is parallel to the antenna line")
    return a, u, f / np.linalg.norm(f)


def true_doa(tag, rx_a, rx_b, front=None) -> float:
    """Geometric DoA (rad) of ``tag`` seen from the midpoint of A and B, signed towards B,
    measured from the front normal in the plane of the antenna line and that normal."""
    a, u, n = array_frame(rx_a, rx_b, front)
    v = as_xyz(tag) - 0.5 * (a + as_xyz(rx_b))
    return float(np.arctan2(np.dot(v, u), np.dot(v, n)))
