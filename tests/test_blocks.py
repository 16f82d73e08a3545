"""Blocks through a real Flowgraph: absolute indices, time anchors, resets after losses."""

from fractions import Fraction

import numpy as np
import pytest
from scipy import signal

from dsp.dc import DCTracker
from dsp.filters import lowpass_taps
from sdr_reader.blocks import (BoxcarDecimator, DCRemover, Decimator, FirFilter, FrequencyShift,
                               Magnitude, Resampler)
from sdr_reader.runtime import Chunk, Collector, Flowgraph, Source, Stream
from sdr_reader.timebase import TimeAnchor

RATE = Fraction(2_000_000)


class ListSource(Source):
    """Yields prepared chunks (tests)."""

    def __init__(self, chunks, rate=RATE):
        self.rate = rate
        self._chunks = list(chunks)

    def chunks(self):
        yield from self._chunks


def _cx(n, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.standard_normal(n) + 1j * rng.standard_normal(n)).astype(np.complex64)


def _split(x, start, anchor, sizes, lost_before=0):
    """Chunks of ``x`` (first sample at absolute ``start``) of the given sizes."""
    out, pos = [], 0
    for i, s in enumerate(sizes):
        out.append(Chunk(x[pos:pos + s], start + pos, anchor, lost_before if i == 0 else 0))
        pos += s
    assert pos == len(x)
    return out


def _run(chunks, *blocks, port=Stream(np.complex64)):
    fg = Flowgraph(ListSource(chunks))
    last = fg.chain(*blocks)
    sink = Collector(port)
    fg.connect(last, sink)
    fg.run()
    return sink.items


def _check_contiguous(items):
    for a, b in zip(items, items[1:]):
        if b.lost_before == 0:
            assert b.start == a.end


def test_decimate_by_5_indices_times_and_values():
    x = _cx(10_007)
    anchor = TimeAnchor(0, RATE, t_s=0.0, utc=1.7e9)
    chunks = _split(x, 0, anchor, [1, 0, 999, 3, 4000, 5004])
    h = lowpass_taps(5)
    items = _run(chunks, Decimator(5))
    _check_contiguous(items)
    y = np.concatenate([c.data for c in items])
    assert y.dtype == np.complex64
    assert len(y) == -(-len(x) // 5)
    ref = signal.upfirdn(h, x, 1, 5)[: len(y)]  # output k: newest input 5k
    np.testing.assert_allclose(y, ref, rtol=0, atol=3e-6)
    for c in items:
        assert c.rate == RATE / 5
        for j in (0, len(c.data) - 1):
            k = c.start + j
            assert c.time_s(j) == pytest.approx(anchor.seconds(5 * k), abs=1e-12)
            assert c.anchor.utc_at(k) == pytest.approx(anchor.utc_at(5 * k), abs=1e-9)


def test_stream_starting_off_grid_and_a_loss_reset_the_kernel_on_the_absolute_grid():
    rate = RATE
    x1 = _cx(2003, seed=1)  # absolute 7 .. 2009
    x2 = _cx(1500, seed=2)  # after 494 lost samples: absolute 2504 .. 4003
    a1 = TimeAnchor(7, rate, t_s=7 / 2e6)
    a2 = TimeAnchor(2504, rate, t_s=2504 / 2e6 + 0.25)  # new anchor: clock jumped
    chunks = _split(x1, 7, a1, [500, 1, 1502]) + _split(x2, 2504, a2, [3, 1497], lost_before=494)
    h = lowpass_taps(5)
    items = _run(chunks, Decimator(5))
    # first run: outputs ceil(7/5)=2 .. ; output k = sum_j h[j] x_abs[5k - j], zeros before 7
    xa = np.concatenate([np.zeros(7, np.complex64), x1])
    first = [c for c in items if c.anchor.t_s < 0.2]
    second = [c for c in items if c.anchor.t_s > 0.2]
    y1 = np.concatenate([c.data for c in first])
    assert first[0].start == 2 and first[0].lost_before == 0
    k1 = np.arange(2, 2 + len(y1))
    assert 5 * k1[-1] <= 2009 < 5 * (k1[-1] + 1)
    full1 = signal.lfilter(h, 1, xa)
    np.testing.assert_allclose(y1, full1[5 * k1], atol=3e-6)
    # after the loss: new kernel history (zeros before 2504), indices keep counting
    y2 = np.concatenate([c.data for c in second])
    s0 = second[0]
    assert s0.start == -(-2504 // 5) == 501
    assert s0.lost_before == 501 - (2 + len(y1))
    k2 = np.arange(501, 501 + len(y2))
    full2 = signal.lfilter(h, 1, np.concatenate([np.zeros(2504, np.complex64), x2]))
    np.testing.assert_allclose(y2, full2[5 * k2], atol=3e-6)
    assert s0.time_s(0) == pytest.approx(a2.seconds(5 * 501), abs=1e-12)
    assert s0.time_s(0) == pytest.approx(2505 / 2e6 + 0.25, abs=1e-12)


def test_boxcar_output_k_sums_inputs_ending_at_5k():
    x = _cx(3001, seed=3)
    anchor = TimeAnchor(3, RATE, t_s=0.0)
    items = _run(_split(x, 3, anchor, [2, 13, 2986]), BoxcarDecimator(5))
    y = np.concatenate([c.data for c in items])
    assert items[0].start == 1
    xa = np.concatenate([np.zeros(3, np.complex64), x])  # absolute 0 .. 3003
    ref = [xa[max(0, 5 * k - 4): 5 * k + 1].sum() for k in range(1, 1 + len(y))]
    np.testing.assert_allclose(y, ref, atol=3e-6)
    assert 5 * (len(y)) <= 3003 < 5 * (len(y) + 1)


def test_resampler_3_over_2_time_grid():
    x = _cx(1000, seed=4)
    anchor = TimeAnchor(0, RATE, t_s=1.5)
    items = _run(_split(x, 0, anchor, [333, 667]), Resampler(3, 2))
    y = np.concatenate([c.data for c in items])
    assert items[0].rate == RATE * 3 / 2
    assert len(y) == 1500
    c = items[-1]
    j = len(c.data) - 1
    assert c.time_s(j) == pytest.approx(1.5 + (c.start + j) * 2 / 3 / 2e6, abs=1e-12)
    ref = signal.upfirdn(lowpass_taps(2, up=3), x, 3, 2)[:1500]
    np.testing.assert_allclose(y, ref, atol=1e-5)


def test_dc_remover_learns_rate_and_resets_after_loss():
    rng = np.random.default_rng(5)
    x = (20 + 5j + 0.1 * rng.standard_normal(6000)).astype(np.complex64)
    a = TimeAnchor(0, RATE)
    chunks = _split(x[:3000], 0, a, [1000, 2000]) + _split(x[3000:], 4000, TimeAnchor(4000, RATE), [3000],
                                                            lost_before=1000)
    blk = DCRemover(time_constant_s=1e-3, block=256)
    items = _run(chunks, blk)
    assert blk.kernel.time_constant == pytest.approx(2000)
    y = np.concatenate([c.data for c in items])
    ref = np.concatenate([DCTracker(2000, block=256).process(x[:3000]),
                          DCTracker(2000, block=256).process(x[3000:])])
    np.testing.assert_array_equal(y, ref)
    assert items[-1].start == 4000 and items[-1].lost_before == 1000


def test_frequency_shift_phase_follows_absolute_index_across_a_loss():
    x = np.ones(4000, np.complex64)
    f = 31250.5
    chunks = _split(x[:1500], 0, TimeAnchor(0, RATE), [700, 800]) + \
        _split(x[1500:], 2100, TimeAnchor(2100, RATE), [2500], lost_before=600)
    blk = FrequencyShift(f, phase0=0.5)
    items = _run(chunks, blk)
    idx = np.concatenate([np.arange(1500), np.arange(2100, 4600)])
    y = np.concatenate([c.data for c in items])
    np.testing.assert_allclose(y, np.exp(1j * (0.5 + 2 * np.pi * f * idx / 2e6)), atol=2e-6)


def test_frequency_shift_retune_between_chunks():
    x = np.ones(2000, np.complex64)
    blk = FrequencyShift(1000.0)
    fg = Flowgraph(ListSource([]))
    sink = Collector(Stream(np.complex64))
    fg.chain(blk)
    fg.connect(blk, sink)
    fg.start()
    a = TimeAnchor(0, RATE)
    fg.push(Chunk(x[:800], 0, a))
    blk.set_frequency(-4000.0)
    fg.push(Chunk(x[800:], 800, a))
    y = np.concatenate([c.data for c in sink.items])
    ph = np.where(np.arange(2000) < 800, 2 * np.pi * 1000 * np.arange(2000) / 2e6,
                  2 * np.pi * (1000 * 800 - 4000 * (np.arange(2000) - 800)) / 2e6)
    np.testing.assert_allclose(y, np.exp(1j * ph), atol=2e-6)


def test_magnitude_port_types_and_chain():
    x = _cx(2000, seed=6)
    items = _run(_split(x, 0, TimeAnchor(0, RATE), [1000, 1000]), Magnitude(smooth=4),
                 Decimator(2, dtype=np.float32), port=Stream(np.float32))
    y = np.concatenate([c.data for c in items])
    assert y.dtype == np.float32 and len(y) == 1000
    env = signal.lfilter(np.ones(4) / 4, 1, np.abs(x))
    np.testing.assert_allclose(y, signal.lfilter(lowpass_taps(2), 1, env)[::2], atol=2e-6)
    fg = Flowgraph(ListSource([]))
    with pytest.raises(TypeError):
        fg.connect(Magnitude(), Decimator(5))  # float32 cannot feed a complex64 input


def test_fir_then_decimate_chain_keeps_indices():
    x = _cx(5000, seed=7)
    h = signal.firwin(31, 0.2)
    items = _run(_split(x, 0, TimeAnchor(0, RATE), [1234, 3766]), DCRemover(1e-3), FirFilter(h),
                 BoxcarDecimator(10, mean=True))
    _check_contiguous(items)
    y = np.concatenate([c.data for c in items])
    assert len(y) == 500 and items[0].rate == RATE / 10
    ref = DCTracker(2000).process(x)
    ref = signal.lfilter(h, 1, ref)
    ref = signal.lfilter(np.ones(10) / 10, 1, ref)[::10]
    np.testing.assert_allclose(y, ref, atol=3e-5)


def test_every_block_is_chunk_invariant_through_a_flowgraph():
    from tests.chunking import assert_block_chunk_invariant

    x = _cx(3001, seed=8) + np.complex64(3 - 1j)
    for make, tol in [(lambda: Decimator(5), 3e-6), (lambda: BoxcarDecimator(4), 3e-6),
                      (lambda: Resampler(2, 3), 3e-6), (lambda: FirFilter(np.ones(7) / 7), 3e-6),
                      (lambda: DCRemover(1e-3, block=128), 0), (lambda: FrequencyShift(1234.5), 1e-6),
                      (lambda: Magnitude(smooth=3), 3e-6)]:
        ref = assert_block_chunk_invariant(make, x, start=13, rtol=tol, atol=tol)
        first, data = ref["out"]
        blk = make()
        assert first == -(-13 * blk.ratio.numerator // blk.ratio.denominator)
        assert len(data) > 0
