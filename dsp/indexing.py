"""Index arguments that work on every platform numpy runs on.

``ndarray.take`` / ``np.take``, ``ufunc.reduceat``, ``np.repeat``'s counts, ``np.bincount``
(and ``put`` / ``choose``) cast their index argument to the platform's index type
``np.intp`` under the 'safe' rule, so an int64 array raises ``TypeError`` where ``intp`` is
int32: on 32-bit ARM, the drone's Odroid-XU4 (plain indexing ``a[i]`` accepts int64 there).
Every such argument goes through :func:`ix`; ``tests/test_index_args.py`` checks the call
sites, and ``.ci/armhf`` runs the test suite on a 32-bit ARM numpy.
"""

import numpy as np


def ix(a) -> np.ndarray:
    """``a`` as an array of ``np.intp`` (no copy when it already is one). For in-memory
    offsets, counts and bin numbers, which fit ``intp`` by definition (absolute sample
    indices of a long capture stay int64 and must not come here)."""
    return np.asarray(a, dtype=np.intp)
