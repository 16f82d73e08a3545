"""The compiled PIE decoder kernels (dsp/native/src/pie.c) against their numpy code.

Every kernel must give the numpy values bit for bit: the envelope (|x| of complex64 and the
command block's group means) against ``np.abs`` and ``Gen2CommandBlock._group_means``; the
block max/min and the level sums against ``np.fmax/fmin/add.reduceat``; the Schmitt trigger
and edge search against ``PieDecoder._trigger_numpy``; and the decoder and command block as a
whole, native on and off, give the same commands / records. Skipped when the library is not
built.
"""

from fractions import Fraction

import numpy as np
import pytest

from dsp.gen2 import commands as C
from dsp.gen2.pie import PieDecoder, PieTiming, pie_command_waveform
from dsp.indexing import ix
from dsp.native import pie as native_pie
from sdr_reader.gen2.command_block import Gen2CommandBlock
from sdr_reader.runtime import Chunk
from sdr_reader.timebase import TimeAnchor
from tests.native_util import numpy_only, require


@pytest.fixture(autouse=True)
def _built():
    require(native_pie.available)


def _bits(a):
    return np.asarray(a, dtype=np.float32).view(np.uint32)


def _group_means_numpy(z, D):
    """The command block's numpy envelope of whole groups (np.abs, then _group_means)."""
    a = np.abs(z)
    if D == 1:
        return a
    blk = Gen2CommandBlock()
    blk.D, blk._pend_start = D, 0
    return blk._group_means(a)


# ---------------------------------------------------------------- envelope
def test_abs_is_numpys_bit_for_bit():
    if not native_pie.abs_matches_numpy():
        pytest.skip("this numpy's complex64 abs is not the kernel's formula: the command block keeps np.abs")
    z = native_pie._abs_probe()
    got = native_pie.envelope(z, 1)
    with np.errstate(over="ignore", invalid="ignore"):     # the probe's huge parts overflow
        ref = np.abs(z)
    nan = np.isnan(ref)
    np.testing.assert_array_equal(np.isnan(got), nan)
    np.testing.assert_array_equal(_bits(got)[~nan], _bits(ref)[~nan])
    # pieces of 7 samples run the scalar code only (the SIMD paths take 8 or 16 at a time)
    step = 7
    pieces = [native_pie.envelope(z[i:i + step], 1) for i in range(0, 7000 * step, step)]
    got7 = np.concatenate(pieces)
    ref7 = ref[:got7.size]
    nan7 = np.isnan(ref7)
    np.testing.assert_array_equal(np.isnan(got7), nan7)
    np.testing.assert_array_equal(_bits(got7)[~nan7], _bits(ref7)[~nan7])


def test_hypotf_formula_is_libms_hypotf():
    """The kernel's second |x| formula (numpy < 1.25, 32-bit ARM: npy_cabsf -> hypotf) is
    libm's hypotf, which np.hypot of float32 calls: the same bits on the probe values."""
    require(native_pie.available)
    z = native_pie._abs_probe()
    got = np.empty(z.size, dtype=np.float32)
    assert native_pie._lib().pie_envelope(native_pie.ptr(z), z.size, 1, 1.0, native_pie.ABS_FORMULAS["hypotf"],
                                          native_pie.ptr(got)) == 0
    with np.errstate(over="ignore", invalid="ignore"):
        ref = np.hypot(z.real, z.imag)
    nan = np.isnan(ref)
    np.testing.assert_array_equal(np.isnan(got), nan)
    np.testing.assert_array_equal(_bits(got)[~nan], _bits(ref)[~nan])
    assert native_pie._lib().pie_envelope(native_pie.ptr(z), z.size, 1, 1.0, 7, native_pie.ptr(got)) == -1


@pytest.mark.parametrize("D", [1, 2, 3, 4, 5, 7, 8, 9, 10, 16, 17, 25, 100, 129, 300])
def test_envelope_group_means(D):
    if not native_pie.abs_matches_numpy():
        pytest.skip("this numpy's complex64 abs is not the kernel's formula")
    rng = np.random.default_rng(D)
    for n in (0, 1, D - 1, D, 31 * D + 1, 33 * D, int(rng.integers(0, 9000))):
        scale = np.float32(10.0 ** rng.uniform(-30, 30))
        z = ((rng.normal(size=n) + 1j * rng.normal(size=n)) * scale).astype(np.complex64)
        if n > 10:
            z[rng.integers(0, n, 3)] = [np.nan, np.inf, 0]
        got = native_pie.envelope(z, D)
        ref = _group_means_numpy(z, D)
        assert got.dtype == np.float32 and got.shape == ref.shape
        np.testing.assert_array_equal(np.isnan(got), np.isnan(ref))
        ok = ~np.isnan(ref)
        np.testing.assert_array_equal(_bits(got)[ok], _bits(ref)[ok])


def test_envelope_refusals():
    z = np.ones(10, dtype=np.complex64)
    assert native_pie.envelope(z, native_pie.MAX_GROUP + 1) is None    # numpy keeps such groups
    assert native_pie.envelope(z, 0) is None


# ---------------------------------------------------------------- block statistics and level sums
def test_block_minmax():
    rng = np.random.default_rng(2)
    for trial in range(200):
        n = int(rng.integers(1, 3000))
        x = (rng.random(n) * 10.0 ** rng.uniform(-30, 30)).astype(np.float32)
        if trial % 3 == 0:
            x[rng.random(n) < 0.2] = np.nan
        B = int(rng.integers(1, 300))
        if trial % 7 == 0:
            x[:B] = np.nan                                     # an all-NaN block: NaN
        nb = -(-n // B)
        hi, lo = native_pie.block_minmax(x, B, nb)
        starts = np.arange(nb) * B
        np.testing.assert_array_equal(hi, np.fmax.reduceat(x, starts).astype(np.float64))
        np.testing.assert_array_equal(lo, np.fmin.reduceat(x, starts).astype(np.float64))
    with pytest.raises(ValueError):
        native_pie.block_minmax(np.zeros(10, np.float32), 5, 3)


def test_segment_sums_are_reduceat():
    rng = np.random.default_rng(3)
    for trial in range(200):
        n = int(rng.integers(1, 5000))
        x = (rng.random(n) * 10.0 ** rng.uniform(-20, 20)).astype(np.float32)
        k = int(rng.integers(1, 30))
        idx = np.sort(rng.integers(0, n, 2 * k))               # includes empty and long segments
        got = native_pie.segment_sums(x, idx[0::2], idx[1::2])
        ref = np.add.reduceat(x, ix(idx))[0::2].astype(np.float64)
        full = idx[1::2] > idx[0::2]
        np.testing.assert_array_equal(got[full], ref[full])
        assert np.isnan(got[~full]).all()
    with pytest.raises(ValueError):
        native_pie.segment_sums(np.zeros(5, np.float32), np.array([2]), np.array([6]))


# ---------------------------------------------------------------- trigger
def _trigger_case(rng, B, nt):
    """A pulse-train envelope over nt trigger blocks with random block levels and flags."""
    look = int(rng.integers(0, 5 * B + 1))
    n = look + nt * B
    x = np.ones(n)
    pos = look + int(rng.integers(0, B))
    while pos < n:                                             # low pulses of 1-40 samples
        w = int(rng.integers(1, 40))
        x[pos:pos + w] = 0.1 + 0.3 * rng.random()
        pos += w + int(rng.integers(1, 60))
    x = (x + 0.05 * rng.normal(size=n)).astype(np.float32)
    if rng.random() < 0.3:
        x[rng.random(n) < 0.05] = np.nan
    vt = rng.random(nt) < 0.7
    sel = vt.copy()
    sel[1:] |= vt[:-1]
    state = int(rng.choice([-1, 1]))
    if state == -1:
        sel[0] = True
    lo = 0.1 * rng.random(nt)
    d = 0.8 + 0.2 * rng.random(nt)
    fall = (lo + 0.30 * d).astype(np.float32)
    rise = (lo + 0.45 * d).astype(np.float32)
    ta = int(rng.integers(0, 6))
    edge = np.concatenate([rng.random(ta), lo + 0.42 * d])
    xoff = look
    if rng.random() < 0.3:                                      # a region starting mid-block (NaN before)
        qlo, qhi = int(rng.integers(0, B)), nt * B - int(rng.integers(0, B))
    else:
        qlo, qhi = 0, nt * B
    return x, xoff, qlo, qhi, sel, vt, fall, rise, edge, ta, state


def test_trigger_is_numpys():
    rng = np.random.default_rng(4)
    n_trans = 0
    for trial in range(150):
        B = int(rng.choice([4, 7, 20, 100, 200]))
        nt = int(rng.integers(1, 40))
        x, xoff, qlo, qhi, sel, vt, fall, rise, edge, ta, state = _trigger_case(rng, B, nt)
        W = min(PieDecoder.EDGE_SEARCH, B)
        a0 = int(rng.integers(0, 10 ** 9))
        got = native_pie.trigger(x, xoff, qlo, qhi, B, sel, vt, fall, rise, edge, ta, W, float(a0), state)
        dec = PieDecoder(1e6, block_samples=B)
        dec._state = state
        ref = dec._trigger_numpy(x, xoff, qlo, qhi, sel, vt, fall, rise, edge[ta:], W, a0, state)
        q, kinds, pos, st = got
        if ref is None:
            assert q.size == 0 and st == dec._state
            continue
        trans, rk, rpos = ref
        np.testing.assert_array_equal(q + xoff, trans)
        np.testing.assert_array_equal(kinds, rk)
        np.testing.assert_array_equal(pos, rpos)            # float64 positions, bit for bit
        assert st == dec._state
        n_trans += trans.size
    assert n_trans > 1000                                   # the cases do exercise the trigger


def test_trigger_refuses_a_region_past_the_envelope():
    x = np.ones(100, np.float32)
    one = np.ones(1, bool)
    with pytest.raises(ValueError):
        native_pie.trigger(x, 50, 0, 100, 100, one, one, np.zeros(1, np.float32), np.ones(1, np.float32),
                           np.zeros(1), 0, 10, 0.0, 1)


# ---------------------------------------------------------------- the decoder and the block as a whole
def _stream(rate, tari, seed, snr_db=25.0):
    rng = np.random.default_rng(seed)
    timing = PieTiming(tari_s=tari, depth=0.9, trcal_s=3 * tari * 3)
    cmds = [C.Query(dr=8, m=2, trext=True, q=0), C.QueryRep(1), C.Ack(0x1234), C.QueryAdjust(0, 1),
            C.ReqRN(0xBEEF), C.Select(target=4, action=0, membank=1, pointer=32, mask="0" * 32)] * 3
    parts = [pie_command_waveform(c, rate, timing, lead_s=float(rng.uniform(300e-6, 600e-6)), tail_s=0.0).samples
             for c in cmds]
    env = np.concatenate(parts + [np.ones(int(600e-6 * rate))])
    sigma = 10 ** (-snr_db / 20) / np.sqrt(2)
    x = 0.7 * env * np.exp(0.4j) + sigma * (rng.normal(size=env.size) + 1j * rng.normal(size=env.size))
    return x.astype(np.complex64), len(cmds)


def _block_records(x, rate, sizes):
    blk = Gen2CommandBlock(freq_hz=915e6)
    out = []
    blk._emit = lambda port, item: out.append(item)
    r = Fraction(rate)
    blk.start({"in": r})
    anchor = TimeAnchor(0, r, t_s=0.0, utc=1.7e9)
    pos = 0
    for n in sizes:
        blk.process("in", Chunk(x[pos:pos + n], pos, anchor))
        pos += n
    blk.finish()
    return [rec.to_dict() for rec in out]


@pytest.mark.parametrize("rate,tari", [(2e6, 12.5e-6), (3e6, 12.5e-6), (5e6, 25e-6), (1e6, 6.25e-6),
                                       (0.4e6, 6.25e-6)])
def test_command_block_same_records_native_on_and_off(rate, tari):
    x, n_cmds = _stream(rate, tari, seed=int(rate))
    rng = np.random.default_rng(7)
    sizes = list(rng.integers(1, 40000, size=x.size // 5000 + 2))        # odd chunks: straddling groups
    got = _block_records(x, rate, sizes)
    with numpy_only():
        ref = _block_records(x, rate, sizes)
    assert len(got) == len(ref) >= n_cmds - 2
    assert got == ref


def test_decoder_same_commands_native_on_and_off():
    x, n_cmds = _stream(1e6, 12.5e-6, seed=5, snr_db=18.0)
    env = np.abs(x)
    rng = np.random.default_rng(8)
    cuts = np.sort(rng.integers(0, env.size, 30))

    def run():
        dec = PieDecoder(1e6, start_index=3)
        out = []
        for piece in np.split(env, cuts):
            out += dec.push(piece)
        return out + dec.flush()

    got = run()
    with numpy_only():
        ref = run()
    assert len(got) >= n_cmds - 2
    assert got == ref
