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
    """
    table = _TABLES["fm0" if encoding == "FM0" else "miller"]
    ns = len(table)
    n = len(a)
    neg = -1e300
    metric = [neg] * ns
    metric[initial_state(encoding)] = 0.0
    back_state = []
    back_bit = []
    al = np.asarray(a, dtype=np.float64).tolist()
    bl = np.asarray(b, dtype=np.float64).tolist()
    for j in range(n):
        A = al[j]
        B = bl[j]
        new = [neg] * ns
        bs = [0] * ns
        bb = [0] * ns
        bits_allowed = (1,) if (last_bit_one and j == n - 1) else (0, 1)
        for s in range(ns):
            m = metric[s]
            if m == neg:
                continue
            for bit in bits_allowed:
                nxt, ca, cb = table[s][bit]
                v = m + ca * A + cb * B
                if v > new[nxt]:
                    new[nxt] = v
                    bs[nxt] = s
                    bb[nxt] = bit
        metric = new
        back_state.append(bs)
        back_bit.append(bb)
    state = int(np.argmax(metric))
    best = metric[state]
    bits = np.zeros(n, dtype=np.uint8)
    states = np.zeros(n + 1, dtype=np.int64)
    states[n] = state
    for j in range(n - 1, -1, -1):
        bits[j] = back_bit[j][state]
        state = back_state[j][state]
        states[j] = state
    levels = np.empty(2 * n, dtype=np.int8)
    for j in range(n):
        _, ca, cb = table[int(states[j])][int(bits[j])]
        levels[2 * j] = ca
        levels[2 * j + 1] = cb
    return bits, levels, float(best)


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
