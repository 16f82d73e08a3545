"""Batched reply decoding (dsp/gen2/batch.py) against the per-window decoder it must agree with:
Viterbi paths and noise statistics bit-identical, the final channel fit to float32 rounding; decoded payloads,
status and phase the same as ``decode_reply`` on the same windows at several Eb/N0; the fast
path actually taking the confident windows; the reply block giving the same reads both ways."""

import argparse

import numpy as np
import pytest

from dsp.crc import crc16_gen2, crc16_gen2_ok, int_to_bits
from dsp.gen2 import batch
from dsp.gen2.channel_fit import _median
from dsp.gen2.reply import (LinkParams, NoiseStats, Primitive, _epc_frame_bits, _hex, _noise_estimates,
                            _sample_level_fit, decode_reply, noise_stats, t1_search_range_s)
from dsp.gen2.viterbi import _acs_fm0, viterbi_decode, viterbi_decode_batch
from drivers.simulator.gen2_capture import Gen2SimConfig, TagModel, reply_window, simulate_inventory
from flowgraphs import gen2_reader
from tests.sources import ArraySource

RATE = 2e6


@pytest.mark.parametrize("enc", ["FM0", "M2", "M4"])
@pytest.mark.parametrize("rows", [2, 37])
def test_batch_viterbi_is_the_scalar_viterbi_on_every_row(enc, rows):
    rng = np.random.default_rng(rows)
    for last in (True, False):
        a, b = rng.normal(size=(rows, 60)), rng.normal(size=(rows, 60))
        bits, levels = viterbi_decode_batch(a, b, enc, last_bit_one=last)
        for w in range(rows):
            b1, l1, _ = viterbi_decode(a[w], b[w], enc, last_bit_one=last)
            assert np.array_equal(bits[w], b1) and np.array_equal(levels[w], l1)


@pytest.mark.parametrize("n", [1, 2, 5, 129])
def test_fm0_closed_form_path_is_the_acs_recursion(n):
    rng = np.random.default_rng(n)
    for last in (True, False):
        for _ in range(100):
            a, b = rng.normal(size=n), rng.normal(size=n)
            bits, _, best = viterbi_decode(a, b, "FM0", last_bit_one=last)
            _, bits_acs, best_acs = _acs_fm0(a, b, last)
            assert np.array_equal(bits, bits_acs) and best == pytest.approx(best_acs, rel=1e-9, abs=1e-9)


def test_batch_noise_stats_are_identical():
    rng = np.random.default_rng(0)
    gaps = [(rng.normal(size=n) + 1j * rng.normal(size=n)).astype(np.complex64) for n in (331, 331, 330, 400, 10)]
    ells = [25.0, 25.3, 24.9, 26.1, 25.0]
    for g, e, st in zip(gaps, ells, batch.noise_stats_batch(gaps, ells)):
        ref = noise_stats(g, e)
        if np.isnan(ref.var):
            assert np.isnan(st.var)
        else:
            assert (st.var, st.block_var, st.block_len, st.n) == (ref.var, ref.block_var, ref.block_len, ref.n)


@pytest.mark.parametrize("n", [301, 302, 330, 331])
def test_batch_noise_stats_of_2d_arrays_are_identical(n):
    """A 2-D array of records (more rows than one pass holds, chip lengths with different
    floors) gives noise_stats' values row by row; so does the list form; even lengths too."""
    rng = np.random.default_rng(n)
    R = batch.NOISE_ROWS_MAX + 7
    g = ((rng.normal(size=(R, n)) + 1j * rng.normal(size=(R, n))) * 1e-3 + (0.2 - 0.1j)).astype(np.complex64)
    ells = rng.uniform(19.0, 27.0, R)
    got2d = batch.noise_stats_batch(g, ells)
    got = batch.noise_stats_batch(list(g), ells)
    for row, e, a, b in zip(g, ells, got2d, got):
        ref = noise_stats(row, e)
        assert (a.var, a.block_var, a.block_len, a.n) == (ref.var, ref.block_var, ref.block_len, ref.n)
        assert (b.var, b.block_var, b.block_len, b.n) == (ref.var, ref.block_var, ref.block_len, ref.n)
    # a record too short for block sums of its chip length: NaN block variance, as noise_stats
    short = batch.noise_stats_batch(g[:3, :60], [25.0] * 3)
    assert all(np.isnan(st.block_var) and st.var == noise_stats(r, 25.0).var for st, r in zip(short, g[:3, :60]))


def test_median_rows_single_partition_is_np_median():
    """Even lengths through one partition index (the max of the lower part is the lower
    middle): the values of np.median, with ties and with float32 rows."""
    rng = np.random.default_rng(4)
    for n in (8, 9, 10, 301, 302):
        for x in (rng.integers(0, 4, size=(20, n)).astype(np.float64), rng.normal(size=(20, n))):
            assert np.array_equal(batch._median_rows(x), np.median(x, axis=1))
            y = x.copy()
            assert np.array_equal(batch._median_rows(y, overwrite=True), np.median(x, axis=1))
        x = rng.normal(size=(5, n)).astype(np.float32)
        assert batch._median_rows(x).tolist() == [_median(r) for r in x]


def test_mixed_kinds_in_one_call_give_each_kinds_results():
    """RN16 and EPC windows interleaved in one decode_replies call (one search pass) give
    exactly what a call per kind gives, noise-only windows included; the old call form too."""
    link, xe, re_, want_e = _windows("FM0", "epc", 10.0, 10, seed=21)
    _, xr, rr, want_r = _windows("FM0", "rn16", 10.0, 10, seed=22)
    t_lo, t_hi = t1_search_range_s(link)
    xs = [x for pair in zip(xe, xr) for x in pair]
    refs = [r for pair in zip(re_, rr) for r in pair]
    kinds = ["epc", "rn16"] * 10
    for fb in (False, True):
        mixed = batch.decode_replies(xs, RATE, link, kinds, refs, search_s=(t_lo, t_hi), fallback=fb)
        alone = {"epc": batch.decode_replies(xe, RATE, link, "epc", re_, search_s=(t_lo, t_hi), fallback=fb),
                 "rn16": batch.decode_replies(xr, RATE, link, "rn16", rr, search_s=(t_lo, t_hi), fallback=fb)}
        for j, (m, k) in enumerate(zip(mixed, kinds)):
            a = alone[k][j // 2]
            assert (m is None) == (a is None)
            if m is None:
                continue
            assert m.kind == k
            for f in ("status", "epc", "rn16", "pc", "crc_ok", "collided", "start", "blf_hz", "h", "d",
                      "detect_stat", "eye"):
                va, vm = getattr(a, f), getattr(m, f)
                assert va == vm or (isinstance(va, (float, complex)) and np.isnan(va) and np.isnan(vm)), (j, f)
    # every true reply decoded, no noise window decoded
    mixed = batch.decode_replies(xs, RATE, [link] * 20, kinds, refs, search_s=[(t_lo, t_hi)] * 20)
    truth = [w for pair in zip(want_e, want_r) for w in pair]
    assert [r.epc if k == "epc" else r.rn16 for r, k in zip(mixed, kinds)] == truth
    with pytest.raises(ValueError):
        batch.decode_replies(xs, RATE, link, ["epc"] * 3, refs)
    with pytest.raises(ValueError):
        batch.decode_replies(xs[:1], RATE, link, ["nope"], refs[:1])


def test_crc16_rows_is_the_bit_serial_check():
    rng = np.random.default_rng(3)
    for n in (16, 17, 32, 128, 144):
        rows = rng.integers(0, 2, size=(40, n)).astype(np.uint8)
        # half the rows carry a valid CRC over their first n - 16 bits
        for r in rows[:20]:
            if n > 16:
                r[-16:] = int_to_bits(crc16_gen2(r[:-16]), 16)
        got = batch.crc16_ok_rows(rows)
        assert got.tolist() == [crc16_gen2_ok(r) for r in rows]
        assert got[:20].all() or n == 16
    assert not batch.crc16_ok_rows(np.zeros((3, 8), dtype=np.uint8)).any()


def test_epc_frame_bits_rows_and_hex_are_the_scalar_ones():
    rng = np.random.default_rng(4)
    bits = rng.integers(0, 2, size=(200, 40)).astype(np.uint8)
    n, nx = batch.epc_frame_bits_rows(bits, 31)
    for b, ni, xi in zip(bits, n, nx):
        assert (int(ni), int(xi)) == _epc_frame_bits(b, 31)
    for k in (8, 16, 96):
        for b in rng.integers(0, 2, size=(20, k)).astype(np.uint8):
            assert batch._hex_fast(b) == _hex(b)


def test_noise_estimates_rows_are_the_scalar_ones():
    rng = np.random.default_rng(6)
    refs = [NoiseStats(float(rng.uniform(0.5, 2)), float(rng.uniform(10, 60)), 25.0, int(rng.choice([5, 300, 3000])))
            for _ in range(100)]
    refs += [NoiseStats(float("nan"), float("nan"), 25.0, 0), NoiseStats(1.0, float("nan"), 25.0, 4000),
             NoiseStats(0.0, 3.0, 25.0, 4000)]
    s2, s2c = batch.noise_estimates_rows(refs, np.full(len(refs), 25.0))
    for r, a, b in zip(refs, s2, s2c):
        want = _noise_estimates(r, 25.0)
        assert np.array_equal([a, b], want, equal_nan=True)


def test_batch_primitive_span_matches_the_per_window_primitive():
    """Chip integrals inside each row's covered span are those of reply.Primitive (float32
    rounding); decimated rows too."""
    rng = np.random.default_rng(5)
    xs = [(rng.normal(size=n) + 1j * rng.normal(size=n)).astype(np.complex64) for n in (900, 1500, 1203)]
    for d in (1, 3):
        lo = np.array([0, 300, 451])
        hi = np.array([900, 1400, 1203])
        p = batch.BatchPrimitive(xs, d, lo, hi)
        assert p.limit.tolist() == [(len(x) // d) * d for x in xs]
        start = np.array([10.3, 333.7, 500.2])
        ell = np.array([24.7, 25.1, 26.6])
        z = p.chip_integrals(start, ell, 0, 20)
        for w, x in enumerate(xs):
            ref = Primitive(x, d).chip_integrals(start[w], ell[w], 0, 20)
            assert np.allclose(z[w], ref, rtol=0, atol=1e-4 * np.abs(ref).max())



def _reference_value(p, u, w):
    """The primitive of row ``w`` at positions ``u`` by the original formula: (u - lo) / decim,
    clipped to [0, n], interpolated between the row's entries (at float32 rounding)."""
    v = np.clip((np.asarray(u, dtype=np.float64) - p.lo[w]) / p.decim, 0.0, float(p.ns[w]))
    i = np.minimum(np.floor(v).astype(np.int64), max(int(p.ns[w]) - 1, 0))
    row = p.c[p.rows[w]:p.rows[w] + p.ns[w] + 1]
    return row[i] + (row[np.minimum(i + 1, p.ns[w])] - row[i]) * (v - i)


def test_primitive_values_in_passes_and_clipping():
    """value() on more than VALUE_POINTS_MAX points (evaluated in passes) is the one-pass value
    bit for bit, row subsets included, and positions outside a row's span clip to its ends."""
    rng = np.random.default_rng(11)
    xs = [(rng.normal(size=n) + 1j * rng.normal(size=n)).astype(np.complex64) for n in rng.integers(700, 900, 40)]
    for d in (1, 2):
        p = batch.BatchPrimitive(xs, d, np.full(40, 100), np.full(40, 650))
        u = rng.uniform(50.0, 700.0, size=(40, 3, 400))          # some before lo, some after hi
        assert u.size > batch.VALUE_POINTS_MAX
        whole = p.value(u)
        rows = np.arange(3, 40, 2)
        assert np.array_equal(p.value(u[rows], rows), whole[rows])
        for w in (0, 17, 39):
            one = p.value(u[w:w + 1], np.array([w]))[0]
            assert np.array_equal(one, whole[w])
            ref = _reference_value(p, u[w], w)
            assert np.allclose(whole[w], ref, rtol=0, atol=2e-5 * np.abs(ref).max())
        # clipped: before the span the value is the row's first entry, past it its last
        early = p.value(np.full((40, 1), 0.0))[:, 0]
        late = p.value(np.full((40, 1), 1e4))[:, 0]
        assert np.array_equal(early, p.c[p.rows])
        assert np.array_equal(late, p.c[p.rows + p.ns])


def test_chip_integrals_extended_and_kept_across_puts_are_fresh_ones():
    """_Frames.chip_z extends its cache by the missing chips only and a subset's timing put back
    keeps both caches: every value is the one a fresh evaluation at that timing gives."""
    rng = np.random.default_rng(12)
    xs = [(rng.normal(size=2000) + 1j * rng.normal(size=2000)).astype(np.complex64) for _ in range(6)]
    link = LinkParams(encoding="FM0", trext=False, blf_hz=40e3, rtcal_s=75e-6, dr=8.0)
    prim = batch.BatchPrimitive(xs, 1)
    rows = np.arange(6)
    start = rng.uniform(300.0, 400.0, 6)
    blf = 40e3 * (1 + rng.uniform(-0.03, 0.03, 6))
    fr = batch._Frames(prim, rows, link, RATE, start, blf, np.ones(6))

    def fresh(f, n):
        return f.prim.chip_integrals(f.start, f.ell(), 0, n, f.rows)

    a = fr.chip_z(20).copy()
    b = fr.chip_z(45)
    assert np.array_equal(b[:, :20], a) and np.array_equal(b, fresh(fr, 45))
    sub = fr.subset(np.array([1, 4]))
    sub.start = sub.start + 0.37
    sub.chip_z(60)
    fr.put_timing(np.array([1, 4]), sub)
    assert np.array_equal(fr.chip_z(45), fresh(fr, 45))
    assert np.array_equal(fr.chip_z(70), fresh(fr, 70))


def test_collision_test_of_all_frames_is_the_scalar_one():
    from dsp.gen2.reply import _collided
    rng = np.random.default_rng(13)
    n = 500
    ratio = rng.uniform(0.8, 2.5, n)
    ratio[::37] = np.nan
    h = rng.normal(scale=0.1, size=n) + 1j * rng.normal(scale=0.1, size=n)
    s2 = rng.uniform(1e-4, 2e-2, n)
    nf = rng.uniform(50.0, 8000.0, n)
    nn = rng.integers(1, 2000, n)
    got = batch._collided_rows(ratio, h, s2, nf, nn)
    ref = [_collided(float(r), complex(x), float(s), float(f), int(k)) for r, x, s, f, k in zip(ratio, h, s2, nf, nn)]
    assert got.tolist() == ref and 0 < sum(ref) < n

def test_search_threshold_is_decode_replys_also_for_short_windows():
    """Same candidate count (hence threshold) and same 'truncated' outcome when no template fits."""
    link, xs, refs, _ = _windows("FM0", "rn16", 12.0, 6, seed=11)
    t_lo, t_hi = t1_search_range_s(link)
    cut = [xs[0], xs[1][:int(t_hi * RATE) + 150], xs[2][:int(t_lo * RATE) + 100], xs[3][:int(t_lo * RATE) + 5]]
    ref = [decode_reply(x, RATE, link, kind="rn16", search_s=(t_lo, t_hi), noise_ref=nr) for x, nr in zip(cut, refs)]
    fast = batch.decode_replies(cut, RATE, link, "rn16", refs[:4], search_s=(t_lo, t_hi))
    for f, r in zip(fast, ref):
        assert f.status == r.status
        if np.isfinite(r.detect_threshold):
            assert f.detect_threshold == pytest.approx(r.detect_threshold, rel=1e-12)
    assert ref[3].status == "truncated"


def _windows(enc, kind, ebn0, n, seed, trext=False, noise_every=5):
    """n reply windows (every ``noise_every``-th noise only), random EPC/RN16, phase, BLF error
    up to +-4 % and T1; returns (windows, noise refs, truth payload hex or None)."""
    rng = np.random.default_rng(seed)
    link = LinkParams(enc, trext, 40e3)
    t_lo, _ = t1_search_range_s(link)
    xs, refs, want = [], [], []
    for i in range(n):
        if kind == "epc":
            epc = "%024X" % int(rng.integers(0, 2 ** 62))
            bits = TagModel(epc=epc).epc_reply_bits()
        else:
            bits = rng.integers(0, 2, 16)
            epc = format(int("".join(map(str, bits)), 2), "04X")
        noise_only = i % noise_every == noise_every - 1
        x, _ = reply_window(RATE, enc, bits, 0.01 * np.exp(1j * rng.uniform(0, 2 * np.pi)), ebn0,
                            40e3 * (1 + rng.uniform(-0.04, 0.04)), rng.uniform(240e-6, 280e-6), rng,
                            trext=trext, dc=0.002 + 0.001j, noise_only=noise_only)
        xs.append(x)
        refs.append(noise_stats(x[:int(t_lo * RATE) - 1], RATE / (2 * 40e3)))
        want.append(None if noise_only else epc)
    return link, xs, refs, want


@pytest.mark.parametrize("enc,kind,ebn0,n", [("FM0", "epc", 7.0, 30), ("FM0", "epc", 10.0, 30),
                                             ("FM0", "epc", 14.0, 20), ("FM0", "rn16", 12.0, 30),
                                             ("M4", "epc", 12.0, 6), ("M8", "epc", 10.0, 6),
                                             ("M8", "rn16", 10.0, 12)])
def test_batched_decode_matches_decode_reply(enc, kind, ebn0, n):
    link, xs, refs, want = _windows(enc, kind, ebn0, n, seed=int(ebn0 * 10) + n)
    t_lo, t_hi = t1_search_range_s(link)
    ref = [decode_reply(x, RATE, link, kind=kind, search_s=(t_lo, t_hi), noise_ref=nr) for x, nr in zip(xs, refs)]
    fast = batch.decode_replies(xs, RATE, link, kind, refs, search_s=(t_lo, t_hi), fallback=False)
    full = batch.decode_replies(xs, RATE, [link] * n, kind, refs, search_s=[(t_lo, t_hi)] * n)
    n_fast = 0
    ratios = []
    ell = RATE / (2 * 40e3)
    for r, f, g, w in zip(ref, fast, full, want):
        assert (g.status, g.valid, g.epc, g.rn16, g.crc_ok, g.collided) == \
            (r.status, r.valid, r.epc, r.rn16, r.crc_ok, r.collided)
        if f is None:
            continue
        # decode_reply's threshold (same candidate count)
        assert f.detect_threshold == pytest.approx(r.detect_threshold, rel=1e-12)
        if f.status == "no_reply":
            assert r.status == "no_reply" and f.detect_stat < f.detect_threshold
            continue
        n_fast += 1
        # the coarse-to-fine search reaches decode_reply's peak of the same exact statistic
        # (a noisy surface: either search may land on a point a few % higher; it refines
        # several coarse peaks, so it may find a higher one; a Miller peak one chip off, a
        # chip slip the decoder then corrects, scores up to ~10 % lower)
        assert f.detect_stat >= (0.93 if enc == "FM0" else 0.9) * r.detect_stat
        ratios.append(f.detect_stat / r.detect_stat)
        assert f.valid and (f.epc or f.rn16) == w       # only confident, correct frames are kept
        assert abs(np.angle(f.h * np.conj(r.h))) < 0.05
        assert abs(20 * np.log10(abs(f.h) / abs(r.h))) < 0.15    # timing refits stop at slightly different points
        assert abs(f.blf_hz / r.blf_hz - 1) < 2e-3 and abs(f.start - r.start) < 0.1 * ell
        assert f.eye == pytest.approx(r.eye, rel=0.05)
    assert np.median(ratios) >= 0.995
    n_reply = sum(w is not None for w in want)
    n_valid = sum(r.valid for r in ref)
    if ebn0 >= 14:       # at high SNR the fast path takes (nearly) every reply
        assert n_fast >= n_valid - 1 and n_valid >= n_reply - 1
    else:
        assert n_fast >= (0.75 if ebn0 >= 10 else 0.5) * n_valid


def test_weak_aligned_rn16_frames_stay_on_the_fast_path():
    """At 8 dB an RN16's eye is mostly below twice its threshold; the frames above 1.5 times it
    that are as open as their detection statistic predicts (batch.RN16_EYE_FACTOR / _REL) are
    kept by the batched decoder, with decode_reply's RN16 (none were kept by the old rule on
    these windows, which all went to decode_reply)."""
    link, xs, refs, want = _windows("FM0", "rn16", 8.0, 40, seed=80)
    t = t1_search_range_s(link)
    fast = batch.decode_replies(xs, RATE, link, "rn16", refs, search_s=t, fallback=False)
    ref = [decode_reply(x, RATE, link, kind="rn16", search_s=t, noise_ref=nr) for x, nr in zip(xs, refs)]
    kept = [(f, r, w) for f, r, w in zip(fast, ref, want) if f is not None and f.rn16 is not None]
    assert len(kept) >= 0.4 * sum(w is not None for w in want)
    assert all(f.rn16 == r.rn16 == w for f, r, w in kept)
    assert all(batch.RN16_EYE_FACTOR * f.eye_threshold < f.eye for f, _, _ in kept)


@pytest.mark.parametrize("enc", ["FM0", "M4"])
def test_noise_windows_are_never_decoded(enc):
    """Noise-only windows through the batched path (search, weak-detection rejection, fallbacks):
    no valid read, no RN16 or EPC; detections stay within the per-window bound pfa."""
    link = LinkParams(enc, False, 40e3)
    rng = np.random.default_rng(21)
    t_lo, _ = t1_search_range_s(link)
    n = 120
    xs, refs = [], []
    for _ in range(n):
        x, _ = reply_window(RATE, enc, rng.integers(0, 2, 16), 0.01, 10.0, 40e3, 250e-6, rng, noise_only=True)
        xs.append(x)
        refs.append(noise_stats(x[:int(t_lo * RATE) - 1], RATE / (2 * 40e3)))
    for kind in ("rn16", "epc"):
        res = []
        for k in range(0, n, 60):
            res += batch.decode_replies(xs[k:k + 60], RATE, link, kind, refs[k:k + 60], pfa=1e-2)
        assert not any(r.valid or r.rn16 or r.epc for r in res)
        assert sum(r.status != "no_reply" for r in res) <= 6         # pfa 1e-2: about 1 expected


def test_batch_fine_fit_is_the_per_window_fit():
    link, xs, refs, _ = _windows("FM0", "epc", 12.0, 12, seed=9, noise_every=100)
    cap = {}
    orig = batch._finish

    def spy(res, g, xs_, *a):
        cap["g"] = g
        return orig(res, g, xs_, *a)

    batch._finish = spy
    try:
        batch.decode_replies(xs, RATE, link, "epc", refs, fallback=False)
    finally:
        batch._finish = orig
    g = cap["g"]
    h, d, rv, ok = batch.batch_fine_fit(xs, RATE, g)
    chips = g.chips_all()

    class View:
        def __init__(self, j):
            self.start, self.blf, self.c = g.start[j], g.blf[j], chips[j]

        def ell(self):
            return RATE / (2 * self.blf)

        def chips_all(self):
            return self.c

        def end_pos(self, n):
            return self.start + self.ell() * n

    assert len(g.rows) >= 10
    for j, w in enumerate(g.rows):
        f = _sample_level_fit(xs[w], RATE, View(j))
        assert ok[j]
        # block sums from the complex64 cumulative sum: float32 rounding (~1e-7 of the sums)
        assert abs(f.h - h[j]) <= 1e-5 * abs(f.h) and abs(f.d - d[j]) <= 1e-5 * abs(f.h)
        assert rv[j] == pytest.approx(f.residual_var, rel=1e-4)


def _reads(x, no_batch):
    p = argparse.ArgumentParser()
    gen2_reader.add_arguments(p)
    args = p.parse_args(["--gen2-no-batch"] if no_batch else [])
    out = []
    gen2_reader.build(ArraySource(x, RATE, center_freq=None), args, out.append).run()
    return [r for r in out if r.TYPE == "gen2"]


def test_reply_block_batched_and_per_window_give_the_same_reads():
    """Same valid reads (sample, payload, phase, RSSI, T1) both ways. The batched block decodes
    on chunk arrival, when the next command has closed the window; the per-window block can
    decode a window before the command decoder reports that next command (so the window runs
    into it) and then reports "collided" reads where no tag replied: every batched read
    has a true reply at its sample."""
    cfg = Gen2SimConfig(q=1, ebn0_db=12)
    tags = [TagModel(epc="E2801160600002040A1B2C3D", h=0.01 * np.exp(1j), blf_error=0.03),
            TagModel(epc="300833B2DDD9014000000000", h=0.008 * np.exp(2j), blf_error=-0.02)]
    x, truth = simulate_inventory(cfg, tags, 3, np.random.default_rng(8))
    a, b = _reads(x, False), _reads(x, True)
    va = [r for r in a if r.status == "ok"]
    vb = [r for r in b if r.status == "ok"]
    assert [(r.sample, r.kind, r.epc, r.rn16) for r in va] == [(r.sample, r.kind, r.epc, r.rn16) for r in vb]
    for ra, rb in zip(va, vb):
        assert abs(np.angle(np.exp(1j * (ra.phase_rad - rb.phase_rad)))) < 0.05
        assert abs(ra.rssi_dbfs - rb.rssi_dbfs) < 0.2 and abs(ra.t1_s - rb.t1_s) < 0.5e-6
    assert sum(1 for r in va if r.epc) == sum(1 for w in truth["replies"] if w["kind"] == "epc") == 2
    true_samples = [w["sample"] for w in truth["replies"]]
    assert all(min(abs(r.sample - s) for s in true_samples) <= 3 for r in a)
    # every batched read is a per-window read (collided frames may start a sample apart: the
    # fast path keeps its own hypothesis, decode_reply the best of its candidates)
    assert all(any(q.status == r.status and abs(q.sample - r.sample) <= 2 for q in b) for r in a)
    assert any(r.status == "collided" for r in a)


@pytest.mark.parametrize("native_frames", [True, False])
@pytest.mark.parametrize("enc,kind", [("FM0", "rn16"), ("M4", "rn16"), ("FM0", "rn16crc")])
def test_frames_cut_by_the_window_end_come_back_truncated_with_their_timing(enc, kind, native_frames, monkeypatch):
    """``truncated=True``: RN16 (and RN16+CRC) windows cut in the middle of the frame (as a
    reader's early ACK cuts them) get a "truncated" result holding the located reply start
    and BLF (near the truth, from either frame pipeline), never bits or a payload; without it
    they are left to decode_reply (None); whole frames decode as before."""
    monkeypatch.setattr(batch, "NATIVE_FRAMES", native_frames)
    rng = np.random.default_rng(7 if enc == "FM0" else 8)
    link = LinkParams(enc, False, 40e3)
    t_lo, t_hi = t1_search_range_s(link)
    xs, refs, truth = [], [], []
    for i in range(8):
        blf = 40e3 * (1 + rng.uniform(-0.03, 0.03))
        t1 = rng.uniform(240e-6, 280e-6)
        bits = rng.integers(0, 2, 16)
        if kind == "rn16crc":
            bits = np.concatenate((bits, int_to_bits(crc16_gen2(bits), 16)))
        x, tr = reply_window(RATE, enc, bits,
                             0.01 * np.exp(1j * rng.uniform(0, 2 * np.pi)), 14.0, blf, t1, rng,
                             dc=0.002 + 0.001j)
        if i % 2 == 0:      # cut about half way through the frame
            x = x[:int(tr["reply_start"] + 0.5 * tr["n_samples_reply"])]
        xs.append(x)
        refs.append(noise_stats(x[:int(t_lo * RATE) - 1], RATE / (2 * 40e3)))
        truth.append((i % 2 == 0, tr["reply_start"], blf))
    cut = batch.decode_replies(xs, RATE, link, kind, refs, search_s=(t_lo, t_hi), fallback=False, truncated=True)
    plain = batch.decode_replies(xs, RATE, link, kind, refs, search_s=(t_lo, t_hi), fallback=False)
    ell = RATE / (2 * 40e3)
    n_whole = [0]
    for r, p, (is_cut, rs, blf) in zip(cut, plain, truth):
        if is_cut:
            assert p is None
            assert r.status == "truncated" and not r.valid and r.bits is None and r.rn16 is None
            # a Miller frame may be located one chip off (the chip ambiguity a decode resolves)
            off = abs(r.reply_start - rs)
            assert min(off, abs(off - ell) if enc != "FM0" else off) < 0.25 * ell
            assert abs(r.blf_hz / blf - 1) < 0.01
            assert r.detect_stat > r.detect_threshold
        elif p is None:             # left to decode_reply either way
            assert r is None
        else:
            assert r.status == p.status == "ok" and r.rn16 == p.rn16 and r.reply_start == p.reply_start
            n_whole[0] += 1
    assert n_whole[0] >= 2


def test_a_narrowed_blf_search_finds_the_full_searchs_reply_with_a_lower_threshold():
    """``decode_reply(search_blf=...)``: the BLF grid is the full search's steps inside the
    given range, so around the located BLF it decodes the same reply with a lower threshold
    (fewer candidates; its peak may be another point of the flat BLF ridge, no weaker); a
    range that misses the reply's BLF by 10 % does not decode it."""
    link, xs, refs, want = _windows("FM0", "epc", 14.0, 4, seed=3, noise_every=99)
    t = t1_search_range_s(link)
    for x, nr, w in zip(xs, refs, want):
        full = decode_reply(x, RATE, link, kind="epc", search_s=t, noise_ref=nr)
        b = full.blf_hz
        near = decode_reply(x, RATE, link, kind="epc", search_s=t, noise_ref=nr, search_blf=(0.99 * b, 1.01 * b))
        off = decode_reply(x, RATE, link, kind="epc", search_s=t, noise_ref=nr, search_blf=(1.09 * b, 1.11 * b))
        assert full.epc == near.epc == w and near.valid
        assert near.detect_threshold < full.detect_threshold
        assert near.detect_stat >= 0.97 * full.detect_stat
        assert abs(near.start - full.start) < 0.1 * RATE / (2 * b) and abs(near.blf_hz / b - 1) < 2e-3
        assert off.epc is None


@pytest.mark.parametrize("native_search", [True, False])
def test_search_resolves_the_blf_with_few_samples_per_chip(native_search, monkeypatch):
    """FM0 at 400 kS/s (5 samples per chip): the local stages' whole-sample taps leave the BLF
    unresolved by ~2 %, so the exact stage spans +-2 BLF steps there (EXACT_DRS_LOW): every
    located BLF is within 3 % of the tag's (5.6 % with the 3 x 3 grid) and the batch keeps
    every EPC (36 of 40 before, the rest went to decode_reply)."""
    if not native_search:
        monkeypatch.setattr(batch.native_search, "locate", lambda *a, **k: None)
    rate = 4e5
    rng = np.random.default_rng(1)
    link = LinkParams("FM0", False, 40e3)
    t_lo, t_hi = t1_search_range_s(link)
    xs, refs, truth = [], [], []
    for _ in range(40):
        epc = "%024X" % int(rng.integers(0, 2 ** 62))
        blf = 40e3 * (1 + rng.uniform(-0.04, 0.04))
        x, tr = reply_window(rate, "FM0", TagModel(epc=epc).epc_reply_bits(), 0.01 * np.exp(1j * rng.uniform(0, 6.3)),
                             15.0, blf, rng.uniform(240e-6, 280e-6), rng, dc=0.002 + 0.001j)
        xs.append(x)
        refs.append(noise_stats(x[:int(t_lo * rate) - 1], rate / (2 * 40e3)))
        truth.append((epc, blf))
    W = len(xs)
    _, s2c = batch.noise_estimates_rows(refs, np.full(W, rate / (2 * 40e3)))
    *_, blf, status = batch.batch_search(batch.window_limits(xs, 1), xs, rate, link, np.full(W, 40e3),
                                         np.full(W, t_lo * rate), np.full(W, t_hi * rate), s2c, 1e-3, 0.22)
    assert np.all(status == 1)
    assert np.all(np.abs(blf / np.array([b for _, b in truth]) - 1) < 0.03)
    res = batch.decode_replies(xs, rate, link, "epc", refs, search_s=(t_lo, t_hi), fallback=False)
    assert [r.epc if r is not None else None for r in res] == [e for e, _ in truth]
