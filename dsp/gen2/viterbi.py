"""Maximum-likelihood sequence detection of FM0 and Miller over their trellises.

Input statistics: for data bit ``j`` the two *half-symbol* statistics ``A[j]`` and ``B[j]``,
real numbers proportional to ``Re(H * conj(h))`` where ``H`` is the matched-filter output of
one half-symbol (the chips of the half-symbol weighted by the half-symbol pattern ``q`` of
``dsp.gen2.tag_encoding``) and ``h`` the complex channel. With additive white Gaussian noise
and a known ``h`` the log-likelihood of a level sequence ``L`` is ``sum L_i y_i`` (+ const),
so the Viterbi algorithm below finds the ML bit sequence.

Trellises (levels as in ``tag_encoding``):

* FM0: state = level of the last half-bit ``s``. data-1 -> halves ``(-s, -s)``, next ``-s``;
  data-0 -> halves ``(-s, +s)``, next ``s``.
* Miller: state = (level ``L`` at the end of the last symbol, last bit ``p``).
  data-0 -> level ``L' = -L`` if ``p == 0`` else ``L``, halves ``(L', L')``, next ``(L', 0)``;
  data-1 -> halves ``(L, -L)``, next ``(-L, 1)``.

The loops run over bits (tens to hundreds per reply), never over samples.
"""

from typing import List, Tuple

import numpy as np

from dsp.native import viterbi as native_viterbi

# state tables: for each state, for bit 0 and bit 1: (next_state, coefA, coefB)
_FM0_STATES = (1, -1)


def _fm0_table():
    tab = []
    for s in _FM0_STATES:
        t0 = (_FM0_STATES.index(s), -s, s)          # data-0: halves (-s, s)
        t1 = (_FM0_STATES.index(-s), -s, -s)        # data-1: halves (-s, -s)
        tab.append((t0, t1))
    return tab


_MILLER_STATES = ((1, 0), (1, 1), (-1, 0), (-1, 1))  # (L, p)


def _miller_table():
    tab = []
    for (L, p) in _MILLER_STATES:
        L0 = -L if p == 0 else L
        t0 = (_MILLER_STATES.index((L0, 0)), L0, L0)
        t1 = (_MILLER_STATES.index((-L, 1)), L, -L)
        tab.append((t0, t1))
    return tab


_TABLES = {"fm0": _fm0_table(), "miller": _miller_table()}


def initial_state(encoding: str) -> int:
    """Trellis state right after the preamble (both end at level +1; Miller's last bit is 1)."""
    return 0 if encoding == "FM0" else _MILLER_STATES.index((1, 1))


def viterbi_decode(a: np.ndarray, b: np.ndarray, encoding: str,
                   last_bit_one: bool = True) -> Tuple[np.ndarray, np.ndarray, float]:
    """ML bit sequence from half-symbol statistics ``a``, ``b`` (one pair per bit).

    ``encoding``: "FM0" or "M2"/"M4"/"M8" (all Miller share one trellis). When
    ``last_bit_one`` the final bit is forced to 1 (the dummy data-1 that ends every reply).
    Returns ``(bits uint8, half-symbol levels int8, path metric)``.

    Cost: FM0's survivor path has a closed form (:func:`fm0_ml_states`, a few numpy calls,
    no loop); for Miller the branch metrics ``+-a +- b`` are formed once with numpy, the
    add-compare-select recursion is a hand-unrolled loop over bits on Python floats (about
    0.8 us per bit) and the traceback and level expansion are vectorized lookups; the
    compiled kernel (:func:`dsp.native.viterbi.decode_miller`, identical results) runs instead
    for Miller when it is built.
    """
    if encoding != "FM0":
        got = native_viterbi.decode_miller(a, b, last_bit_one)     # compiled, identical results
        if got is not None:
            return got
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    n = a.size
    if n == 0:
        return np.zeros(0, dtype=np.uint8), np.zeros(0, dtype=np.int8), 0.0
    if encoding == "FM0":
        # closed-form survivor path (fm0_ml_states; the same decisions as _acs_fm0's recursion)
        states = fm0_ml_states(a[None, :], b[None, :], last_bit_one)[0]
        bits_path = (states[1:] != states[:-1]).astype(np.int64)
        tab = _TAB_ARR["fm0"]
        la = tab[states[:-1], bits_path, 1]
        lb = tab[states[:-1], bits_path, 2]
        best = float((la * a).sum() + (lb * b).sum())
    else:
        states, bits_path, best = _acs_miller(a, b, last_bit_one)
        tab = _TAB_ARR["miller"]
    levels = np.empty(2 * n, dtype=np.int8)
    levels[0::2] = tab[states[:-1], bits_path, 1]
    levels[1::2] = tab[states[:-1], bits_path, 2]
    return bits_path.astype(np.uint8), levels, float(best)


def _table_array(table) -> np.ndarray:
    """(state, bit) -> (next_state, coefA, coefB) as an int array."""
    return np.array([[list(t) for t in row] for row in table], dtype=np.int64)


_TAB_ARR = {k: _table_array(v) for k, v in _TABLES.items()}


def _acs_fm0(a: np.ndarray, b: np.ndarray, last_bit_one: bool):
    """FM0 add-compare-select. State 0 = last half-bit +1, state 1 = -1. With u = a + b and
    v = a - b: into state 0 from 0 by data-0 (halves -,+ : -v), from 1 by data-1 (+,+ : +u);
    into state 1 from 0 by data-1 (-,- : -u), from 1 by data-0 (+,- : +v)."""
    n = a.size
    u = (a + b).tolist()
    v = (a - b).tolist()
    neg = -1e300
    m0, m1 = 0.0, neg                     # initial state 0 (preamble ends at +1)
    p0 = bytearray(n)                     # predecessor of state 0 at bit j (0/1)
    p1 = bytearray(n)
    last = n - 1 if last_bit_one else n
    for j in range(last):
        uj = u[j]
        vj = v[j]
        x0 = m0 - vj
        y0 = m1 + uj
        x1 = m0 - uj
        y1 = m1 + vj
        if y0 > x0:
            p0[j] = 1
            x0 = y0
        if y1 > x1:
            p1[j] = 1
            x1 = y1
        m0, m1 = x0, x1
    if last_bit_one:
        # last bit forced to data-1: into 0 only from 1 (+u), into 1 only from 0 (-u)
        j = n - 1
        x0 = m1 + u[j]
        x1 = m0 - u[j]
        p0[j] = 1
        p1[j] = 0
        m0, m1 = x0, x1
    state = 0 if m0 >= m1 else 1
    best = m0 if state == 0 else m1
    pred = np.stack((np.frombuffer(bytes(p0), dtype=np.uint8), np.frombuffer(bytes(p1), dtype=np.uint8)))
    states = _traceback(pred, state)
    # data-1 changes the state (level inverts at the boundary, stays within the bit)
    bits_path = (states[1:] != states[:-1]).astype(np.int64)
    return states, bits_path, best


def _traceback(pred: np.ndarray, final_state: int) -> np.ndarray:
    """States 0..n along the survivor path from predecessor table ``pred[state, j]``."""
    n = pred.shape[1]
    states = np.empty(n + 1, dtype=np.int64)
    s = int(final_state)
    states[n] = s
    pl = [pred[k].tolist() for k in range(pred.shape[0])]
    for j in range(n - 1, -1, -1):
        s = pl[s][j]
        states[j] = s
    return states


# Miller transitions into each state: (from_state, bit, coefA, coefB), from _MILLER_STATES
def _miller_into():
    into = [[] for _ in _MILLER_STATES]
    for s, row in enumerate(_TABLES["miller"]):
        for bit, (nxt, ca, cb) in enumerate(row):
            into[nxt].append((s, bit, ca, cb))
    return into


_MILLER_INTO = _miller_into()


def _acs_miller(a: np.ndarray, b: np.ndarray, last_bit_one: bool):
    """Miller add-compare-select over the 4 states (L, p); the state's ``p`` is the bit that
    led into it, so the bits follow from the state path."""
    n = a.size
    u = (a + b).tolist()
    v = (a - b).tolist()
    nu = [-x for x in u]
    nv = [-x for x in v]
    br = {(1, 1): u, (-1, -1): nu, (1, -1): v, (-1, 1): nv}
    neg = -1e300
    m = [neg] * 4
    m[initial_state("M2")] = 0.0
    pred = np.zeros((4, n), dtype=np.int64)
    # two candidate predecessors per state; each with its branch-metric list
    plan = []
    for t in range(4):
        (s_a, bit_a, ca_a, cb_a), (s_b, bit_b, ca_b, cb_b) = _MILLER_INTO[t]
        plan.append((s_a, br[(ca_a, cb_a)], bit_a, s_b, br[(ca_b, cb_b)], bit_b))
    preds = [[0] * n for _ in range(4)]
    for j in range(n):
        forced = last_bit_one and j == n - 1
        new = [neg] * 4
        for t in range(4):
            s_a, ba, bit_a, s_b, bb, bit_b = plan[t]
            xa = m[s_a] + ba[j] if not (forced and bit_a == 0) else neg
            xb = m[s_b] + bb[j] if not (forced and bit_b == 0) else neg
            if xb > xa:
                new[t] = xb
                preds[t][j] = s_b
            else:
                new[t] = xa
                preds[t][j] = s_a
        m = new
    state = int(np.argmax(m))
    best = m[state]
    pred = np.array(preds, dtype=np.int64)
    states = _traceback(pred, state)
    bits_path = np.array([s[1] for s in _MILLER_STATES], dtype=np.int64)[states[1:]]
    return states, bits_path, best


def halves_inverted(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per bit, 1 when the two half-symbols most likely have opposite levels (``|a - b| > |a + b|``)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    return (np.abs(a - b) > np.abs(a + b)).astype(np.uint8)


def sbs_decode(a: np.ndarray, b: np.ndarray, encoding: str) -> np.ndarray:
    """Symbol-by-symbol coherent detector (the reference reader's rule, with the channel known).

    FM0: data-1 keeps the level within the bit (``|a + b|`` large), data-0 inverts it.
    Miller: data-1 inverts mid-symbol, data-0 keeps it. Each bit is decided alone.
    """
    inverted = halves_inverted(a, b)
    return (1 - inverted).astype(np.uint8) if encoding == "FM0" else inverted


def viterbi_decode_batch(a: np.ndarray, b: np.ndarray, encoding: str,
                         last_bit_one: bool = True) -> Tuple[np.ndarray, np.ndarray]:
    """:func:`viterbi_decode` for several frames at once.

    ``a``, ``b``: (W, n) half-symbol statistics of W frames of n bits each. Returns
    ``(bits (W, n) uint8, levels (W, 2n) int8)``, the same paths as ``viterbi_decode`` on
    each row (same tie rules). The loop runs over bits with the (windows x states) metrics
    as numpy arrays. The compiled kernel (:mod:`dsp.native.viterbi`, identical paths) runs
    instead when it is built.
    """
    got = native_viterbi.decode_batch(a, b, encoding, last_bit_one)
    if got is not None:
        return got
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    W, n = a.shape
    if n == 0:
        return np.zeros((W, 0), dtype=np.uint8), np.zeros((W, 0), dtype=np.int8)
    if encoding == "FM0":
        return _batch_fm0(a, b, last_bit_one)
    if W <= SCALAR_ROWS_MAX:       # a few frames: the scalar ACS is cheaper than array ops
        out = [viterbi_decode(a[w], b[w], encoding, last_bit_one)[:2] for w in range(W)]
        return np.stack([o[0] for o in out]), np.stack([o[1] for o in out])
    fm0 = encoding == "FM0"
    tab = _TAB_ARR["fm0" if fm0 else "miller"]
    ns = tab.shape[0]
    # transitions into each state t: two (from, bit, coefA, coefB) entries
    into = [[] for _ in range(ns)]
    for s in range(ns):
        for bit in (0, 1):
            nxt, ca, cb = tab[s, bit]
            into[nxt].append((s, bit, ca, cb))
    sa = np.array([into[t][0][0] for t in range(ns)])
    sb = np.array([into[t][1][0] for t in range(ns)])
    ba = np.array([into[t][0][1] for t in range(ns)])
    bb = np.array([into[t][1][1] for t in range(ns)])
    caa = np.array([into[t][0][2] for t in range(ns)], dtype=np.float64)
    cba = np.array([into[t][0][3] for t in range(ns)], dtype=np.float64)
    cab = np.array([into[t][1][2] for t in range(ns)], dtype=np.float64)
    cbb = np.array([into[t][1][3] for t in range(ns)], dtype=np.float64)
    # FM0's scalar ACS lists predecessor 0 first and takes 1 only when strictly better;
    # Miller's takes the second listed (into[t][1]) only when strictly better: same here
    neg = -1e300
    m = np.full((W, ns), neg)
    m[:, initial_state(encoding)] = 0.0
    ga = a[:, :, None] * caa + b[:, :, None] * cba          # (W, n, ns) branch metric via sa
    gb = a[:, :, None] * cab + b[:, :, None] * cbb          # via sb
    pred = np.empty((n, W, ns), dtype=np.int64)
    for j in range(n):
        xa = m[:, sa] + ga[:, j]
        xb = m[:, sb] + gb[:, j]
        if last_bit_one and j == n - 1:
            xa = np.where(ba == 0, neg, xa)
            xb = np.where(bb == 0, neg, xb)
        take_b = xb > xa
        m = np.where(take_b, xb, xa)
        pred[j] = np.where(take_b, sb, sa)
    state = np.argmax(m, axis=1)
    if fm0:
        state = np.where(m[:, 0] >= m[:, 1], 0, 1)
    states = np.empty((n + 1, W), dtype=np.int64)
    states[n] = state
    rw = np.arange(W)
    for j in range(n - 1, -1, -1):
        state = pred[j, rw, state]
        states[j] = state
    prev = states[:-1].T
    nxt = states[1:].T
    # the bit of each step: the one whose table entry leads prev -> nxt
    bits = (tab[prev, 1, 0] == nxt).astype(np.int64)
    levels = np.empty((W, 2 * n), dtype=np.int8)
    levels[:, 0::2] = tab[prev, bits, 1]
    levels[:, 1::2] = tab[prev, bits, 2]
    return bits.astype(np.uint8), levels


def _batch_fm0(a: np.ndarray, b: np.ndarray, last_bit_one: bool) -> Tuple[np.ndarray, np.ndarray]:
    """FM0 ML paths of W frames at once through :func:`fm0_ml_states` (no loop over bits)."""
    W, n = a.shape
    st = fm0_ml_states(a, b, last_bit_one)
    bits = (st[:, 1:] != st[:, :-1]).astype(np.int64)
    tab = _TAB_ARR["fm0"]
    prev = st[:, :-1]
    levels = np.empty((W, 2 * n), dtype=np.int8)
    levels[:, 0::2] = tab[prev, bits, 1]
    levels[:, 1::2] = tab[prev, bits, 2]
    return bits.astype(np.uint8), levels


#: up to this many frames :func:`viterbi_decode_batch` runs the scalar ACS per frame
SCALAR_ROWS_MAX = 3


def fm0_ml_states(a: np.ndarray, b: np.ndarray, last_bit_one: bool) -> np.ndarray:
    """Survivor state path of the FM0 Viterbi decoder in closed form, for (W, n) statistics.

    With ``D = m0 - m1`` (metric of state 0 minus state 1) the ACS of :func:`_acs_fm0` gives
    ``D = 2 b_j`` after every unforced bit j whichever branch wins, and both states pick
    predecessor 1 at bit j exactly when ``D < u_j + v_j = 2 a_j``. So the survivor through
    each bit boundary does not depend on the state after it: the level at the end of bit
    j-1 is +1 (state 0) unless ``b_{j-1} < a_j`` (the FM0 boundary inverts the level, so the
    pair (b_{j-1}, a_j) carries levels (s, -s)), and the traceback is that comparison for
    every boundary. The final state follows from the last metrics (forced dummy data-1:
    state 0 iff ``a + b >= b_prev`` of the last two bits). Returns states (W, n+1) int64.
    Same decisions as the ACS recursion (which accumulates the metrics and so can differ
    only on rounding-level ties).
    """
    W, n = a.shape
    st = np.zeros((W, n + 1), dtype=np.int64)
    if n == 0:
        return st
    st[:, 1:n] = b[:, :-1] < a[:, 1:]
    if last_bit_one:
        if n >= 2:
            final = np.where(a[:, n - 1] + b[:, n - 1] >= b[:, n - 2], 0, 1)
        else:
            final = np.ones(W, dtype=np.int64)
        st[:, n] = final
        st[:, n - 1] = 1 - final
    else:
        st[:, n] = np.where(b[:, n - 1] >= 0, 0, 1)
    return st
