"""Chunk-invariance harness for stateful streaming kernels (import from any test).

    from tests.chunking import assert_chunk_invariant

    def test_my_kernel_is_chunk_invariant():
        x = np.random.default_rng(1).standard_normal(3001).astype(np.float32)
        assert_chunk_invariant(lambda: MyKernel(taps), x)

A *kernel* is any object with ``process(x) -> y`` and ``reset()``. The harness runs

1. a fresh kernel on the whole input (the reference),
2. fresh kernels on several chunkings: random uneven chunk lengths that include chunks of
   0 and 1 samples, fixed strides that do not divide the length (7, 13, 1000 ...), one
   sample at a time (inputs up to ``max_single`` samples) and a split into two halves,
3. the kernel used in (2) again on the whole input after ``reset()``, and one that was
   reset in the middle of a stream,

and asserts every run gives the reference: same length and dtype, and values equal
(``np.array_equal`` for integer/bool outputs or when ``rtol == atol == 0``; otherwise
``np.testing.assert_allclose(rtol, atol)``). It returns the reference output.

Kernels whose outputs are not arrays (lists of decisions, records) pass ``combine`` (joins
the per-chunk outputs, default: concatenate arrays or lists) and ``compare`` (asserts two
combined outputs equal). Kernels that hold data until the end pass ``finish(kernel)``,
whose result is appended as a last output. ``call(kernel, chunk)`` replaces
``kernel.process(chunk)``.

Runtime blocks (``sdr_reader.runtime.Block``: gates, decoders, anything emitting records)
get the same treatment through a real Flowgraph with :func:`assert_block_chunk_invariant`:
the items on every output port (stream ports: concatenated samples and start index,
checked contiguous; message ports: the list of emitted messages) must not depend on how
the source chunks the input.
"""

from typing import Any, Callable, List, Optional, Sequence

import numpy as np

__all__ = ["assert_chunk_invariant", "chunkings", "random_sizes", "run_chunked", "assert_same",
           "run_block", "assert_block_chunk_invariant"]


def random_sizes(n: int, rng: np.random.Generator, max_chunk: Optional[int] = None) -> List[int]:
    """Random chunk lengths summing to ``n``: uneven, with zeros and ones mixed in."""
    if max_chunk is None:
        max_chunk = max(2, n // 3)
    sizes: List[int] = [0, 1] if n >= 1 else [0]
    left = n - sum(sizes)
    while left > 0:
        kind = rng.integers(0, 6)
        if kind == 0:
            s = 0
        elif kind == 1:
            s = 1
        else:
            s = int(rng.integers(2, max(3, max_chunk + 1)))
        s = min(s, left)
        sizes.append(s)
        left -= s
    sizes.append(0)
    order = rng.permutation(len(sizes))
    return [sizes[i] for i in order]


def _stride(n: int, stride: int) -> List[int]:
    sizes = [stride] * (n // stride)
    if n % stride:
        sizes.append(n % stride)
    return sizes


def chunkings(n: int, rng: np.random.Generator, count: int = 4, max_single: int = 2000) -> List[List[int]]:
    """Chunk-length lists (each summing to ``n``) used by :func:`assert_chunk_invariant`."""
    out = [random_sizes(n, rng) for _ in range(count)]
    out.append(random_sizes(n, rng, max_chunk=8))
    for stride in (7, 13, 1000, 4099):
        if stride < n:
            out.append(_stride(n, stride))
    if n >= 2:
        out.append([n // 2, 0, n - n // 2])
    if n <= max_single:
        out.append([1] * n)
    return out


def _default_call(kernel, chunk):
    return kernel.process(chunk)


def _default_combine(outputs: Sequence[Any]) -> Any:
    outputs = [o for o in outputs if o is not None]
    if not outputs:
        return []
    if all(isinstance(o, np.ndarray) for o in outputs):
        return np.concatenate(outputs)
    joined: List[Any] = []
    for o in outputs:
        joined.extend(list(o))
    return joined


def assert_same(got: Any, ref: Any, rtol: float = 1e-6, atol: float = 0.0, what: str = "") -> None:
    """Assert two combined outputs are equal (arrays: length, dtype and values)."""
    if isinstance(ref, np.ndarray):
        assert isinstance(got, np.ndarray), f"{what}: output is {type(got).__name__}, reference is an array"
        assert got.shape == ref.shape, f"{what}: shape {got.shape} != reference {ref.shape}"
        assert got.dtype == ref.dtype, f"{what}: dtype {got.dtype} != reference {ref.dtype}"
        exact = (rtol == 0 and atol == 0) or not np.issubdtype(ref.dtype, np.inexact)
        if exact:
            if not np.array_equal(got, ref, equal_nan=np.issubdtype(ref.dtype, np.inexact)):
                bad = np.flatnonzero(got != ref)
                raise AssertionError(f"{what}: {bad.size} samples differ, first at {bad[:5].tolist()}")
        else:
            np.testing.assert_allclose(got, ref, rtol=rtol, atol=atol, err_msg=what)
    else:
        assert got == ref, f"{what}: output differs from the reference"


def run_chunked(kernel, x: np.ndarray, sizes: Sequence[int], call: Optional[Callable] = None,
                combine: Optional[Callable] = None, finish: Optional[Callable] = None) -> Any:
    """Feed ``x`` to ``kernel`` in chunks of ``sizes``; return the combined output."""
    call = call or _default_call
    combine = combine or _default_combine
    outs = []
    pos = 0
    for s in sizes:
        outs.append(call(kernel, x[pos : pos + s]))
        pos += s
    assert pos == len(x), f"chunk sizes sum to {pos}, input has {len(x)}"
    if finish is not None:
        outs.append(finish(kernel))
    return combine(outs)


def assert_chunk_invariant(make: Callable[[], Any], x, rng: Optional[np.random.Generator] = None,
                           rtol: float = 1e-6, atol: float = 0.0, count: int = 4,
                           call: Optional[Callable] = None, combine: Optional[Callable] = None,
                           finish: Optional[Callable] = None,
                           compare: Optional[Callable[[Any, Any, str], None]] = None,
                           max_single: int = 2000) -> Any:
    """Assert ``make()``-built kernels give the same output for every chunking of ``x``
    and after ``reset()``; return the whole-input reference output (see module docstring).

    ``rtol``/``atol``: tolerance for float outputs (both 0 demands bit-identical output).
    ``rng``: source of the random chunkings (default: seeded, reproducible).
    """
    x = np.asarray(x)
    rng = np.random.default_rng(12345) if rng is None else rng
    if compare is None:
        def compare(got, ref, what):
            assert_same(got, ref, rtol, atol, what)
    run = lambda k, sizes: run_chunked(k, x, sizes, call, combine, finish)  # noqa: E731
    ref = run(make(), [len(x)])
    k = None
    for sizes in chunkings(len(x), rng, count, max_single):
        k = make()
        got = run(k, sizes)
        desc = f"chunking of {len(sizes)} chunks {list(sizes[:8])}{'...' if len(sizes) > 8 else ''}"
        compare(got, ref, desc)
    # reset after a full chunked run
    k.reset()
    compare(run(k, [len(x)]), ref, "whole input after reset()")
    # reset in the middle of a stream, then a chunked run
    k = make()
    cut = int(rng.integers(0, len(x) + 1))
    run_chunked(k, x[:cut], [cut], call, combine, None)
    k.reset()
    compare(run(k, random_sizes(len(x), rng)), ref, f"chunked run after reset() at sample {cut}")
    return ref


# --------------------------------------------------------------------------- runtime blocks
def run_block(make_block: Callable[[], Any], x, sizes: Sequence[int], rate=2_000_000, start: int = 0,
              utc: Optional[float] = None) -> dict:
    """Run a fresh ``make_block()`` in a Flowgraph fed ``x`` in chunks of ``sizes`` (first
    sample at absolute index ``start``); return ``{port: result}`` for every output port:
    stream ports give ``(first_start, samples)`` (``first_start`` None when nothing came
    out), message ports the list of messages."""
    from fractions import Fraction

    from sdr_reader.runtime import Chunk, Collector, Flowgraph, Source, Stream
    from sdr_reader.timebase import TimeAnchor, as_rate

    r = as_rate(rate)
    anchor = TimeAnchor(start, r, t_s=float(Fraction(start) / r), utc=utc)
    x = np.asarray(x)
    chunks, pos = [], 0
    for s in sizes:
        chunks.append(Chunk(x[pos : pos + s], start + pos, anchor))
        pos += s

    class _List(Source):
        def chunks(self):
            yield from chunks

    src = _List()
    src.rate = r
    src.dtype = x.dtype
    block = make_block()
    fg = Flowgraph(src)
    fg.connect(Flowgraph.SOURCE, block)
    sinks = {}
    for port, kind in block.outputs.items():
        sinks[port] = Collector(kind)
        fg.connect(block, sinks[port], port, "in")
    fg.run()
    out = {}
    for port, kind in block.outputs.items():
        items = sinks[port].items
        if isinstance(kind, Stream):
            for a, b in zip(items, items[1:]):
                assert b.start == a.end, f"port {port}: chunk at {b.start} does not follow {a.end}"
            data = np.concatenate([c.data for c in items]) if items else np.zeros(0, kind.dtype)
            out[port] = (items[0].start if items else None, data)
        else:
            out[port] = list(items)
    return out


def assert_block_chunk_invariant(make_block: Callable[[], Any], x, rate=2_000_000, start: int = 0,
                                 rng: Optional[np.random.Generator] = None, rtol: float = 1e-6,
                                 atol: float = 0.0, count: int = 3,
                                 compare: Optional[Callable[[Any, Any, str], None]] = None,
                                 max_single: int = 300) -> dict:
    """Assert a runtime block emits the same items on every port for every chunking of
    ``x``; return the whole-input result of :func:`run_block`. ``compare(got, ref, what)``
    compares message lists (default ``==``, i.e. dataclass equality of records)."""
    x = np.asarray(x)
    rng = np.random.default_rng(12345) if rng is None else rng
    ref = run_block(make_block, x, [len(x)], rate, start)
    for sizes in chunkings(len(x), rng, count, max_single):
        got = run_block(make_block, x, sizes, rate, start)
        desc = f"chunking of {len(sizes)} chunks {list(sizes[:8])}{'...' if len(sizes) > 8 else ''}"
        for port, want in ref.items():
            have = got[port]
            if isinstance(want, tuple):
                assert have[0] == want[0], f"{desc}, port {port}: first index {have[0]} != {want[0]}"
                assert_same(have[1], want[1], rtol, atol, f"{desc}, port {port}")
            elif compare is not None:
                compare(have, want, f"{desc}, port {port}")
            else:
                assert have == want, f"{desc}, port {port}: messages differ"
    return ref
