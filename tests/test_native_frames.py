"""The compiled frame pipeline (dsp.native.frames, hooked in dsp.gen2.batch._fast) against the
numpy ``_Frames`` path: the same kept windows, bits, status and flags, the same fit values.

Two references: the numpy frame pipeline with the other compiled kernels on
(``batch.NATIVE_FRAMES = False``: the same inputs to the frame stage, so the values agree to
the last bits) and every kernel off (``numpy_only``: the search and primitive differ in
rounding too, so the values agree to ~1e-6 and the decisions are the same).
"""

import argparse

import numpy as np
import pytest

from dsp.crc import crc16_gen2, int_to_bits
from dsp.gen2 import batch
from dsp.gen2.reply import LinkParams, noise_stats, t1_search_range_s
from dsp.native import frames as native_frames
from drivers.simulator.gen2_capture import Gen2SimConfig, TagModel, reply_window, simulate_inventory
from flowgraphs import gen2_reader
from tests.native_util import numpy_only, require
from tests.sources import ArraySource

RATE = 2e6
FLAGS = ("status", "kind", "collided", "crc_ok", "rn16", "epc", "pc")


def _windows(enc, kind, ebn0, n, seed, trext=False, collide_every=0, rate=RATE):
    """n reply windows of one kind: every 5th noise only, random payloads (RN16+CRC: a valid CRC), phases, BLF errors
    up to +-4 % and T1; with ``collide_every`` a second tag's reply (another payload, BLF,
    T1 and phase, 0.5-1 x the amplitude) added to every such window. ``rate``: input rate (Hz;
    4 MS/s: 50 samples a chip, a decimated primitive)."""
    rng = np.random.default_rng(seed)
    link = LinkParams(enc, trext, 40e3)
    t_lo, _ = t1_search_range_s(link)

    def payload():
        if kind == "epc":
            return TagModel(epc="%024X" % int(rng.integers(0, 2 ** 62))).epc_reply_bits()
        rn = rng.integers(0, 2, 16).astype(np.uint8)
        return rn if kind == "rn16" else np.concatenate((rn, int_to_bits(crc16_gen2(rn), 16)))

    xs, refs = [], []
    for i in range(n):
        x, _ = reply_window(rate, enc, payload(), 0.01 * np.exp(1j * rng.uniform(0, 2 * np.pi)), ebn0,
                            40e3 * (1 + rng.uniform(-0.04, 0.04)), rng.uniform(240e-6, 280e-6), rng,
                            trext=trext, dc=0.002 + 0.001j, noise_only=i % 5 == 4)
        if collide_every and i % collide_every == 0:
            y, _ = reply_window(rate, enc, payload(), 0.01 * rng.uniform(0.5, 1.0) * np.exp(1j * rng.uniform(0, 6.3)),
                                80.0, 40e3 * (1 + rng.uniform(-0.04, 0.04)), rng.uniform(240e-6, 280e-6), rng,
                                trext=trext, n_samples=len(x))
            x = (x + y).astype(np.complex64)
        xs.append(x)
        refs.append(noise_stats(x[:int(t_lo * rate) - 1], rate / (2 * 40e3)))
    return link, xs, refs


def _decode(link, xs, refs, kind, native_frames_on, native_finish=True, rate=RATE):
    """``decode_replies`` without its fallback, the frame pipeline (and, ``native_finish``,
    ``_finish``'s checks) compiled or numpy."""
    prev = batch.NATIVE_FRAMES, batch.NATIVE_FINISH
    batch.NATIVE_FRAMES, batch.NATIVE_FINISH = native_frames_on, native_finish
    try:
        return batch.decode_replies(xs, rate, link, kind, refs, search_s=t1_search_range_s(link), fallback=False)
    finally:
        batch.NATIVE_FRAMES, batch.NATIVE_FINISH = prev


def _same(got, ref, rel):
    """The same windows kept, identical decisions; fit values within ``rel``."""
    assert [r is None for r in got] == [r is None for r in ref]
    n_ok = 0
    for g, r in zip(got, ref):
        if g is None:
            continue
        assert tuple(getattr(g, f) for f in FLAGS) == tuple(getattr(r, f) for f in FLAGS)
        if g.status != "ok":
            continue
        n_ok += 1
        assert np.array_equal(g.bits, r.bits)
        ell = RATE / (2 * r.blf_hz)
        assert abs(g.start - r.start) <= rel * ell and abs(g.blf_hz / r.blf_hz - 1) <= rel
        assert abs(g.h - r.h) <= rel * abs(r.h) and abs(g.d - r.d) <= rel * abs(r.h)
        assert g.eye == pytest.approx(r.eye, rel=rel) and g.eye_threshold == r.eye_threshold
        assert g.residual_ratio == pytest.approx(r.residual_ratio, rel=100 * rel)
        assert g.n_samples == pytest.approx(r.n_samples, rel=rel)
    return n_ok


CASES = [("FM0", "epc", 5.0, 40, False, 0), ("FM0", "epc", 6.0, 24, False, 0), ("FM0", "epc", 9.0, 24, False, 3), ("FM0", "epc", 20.0, 10, True, 0),
         ("FM0", "rn16", 12.0, 24, False, 3), ("FM0", "rn16crc", 10.0, 16, True, 0),
         ("M2", "epc", 10.0, 10, False, 0), ("M2", "rn16", 8.0, 16, True, 4),
         ("M4", "epc", 7.0, 12, False, 0), ("M4", "epc", 12.0, 8, True, 0), ("M4", "rn16crc", 9.0, 12, False, 3),
         ("M8", "epc", 14.0, 6, False, 0), ("M8", "rn16", 10.0, 12, False, 3)]


@pytest.mark.parametrize("enc,kind,ebn0,n,trext,collide", CASES)
def test_native_frames_make_the_numpy_decisions(enc, kind, ebn0, n, trext, collide):
    require(native_frames.available)
    link, xs, refs = _windows(enc, kind, ebn0, n, seed=int(ebn0 * 7) + n + len(enc), trext=trext,
                              collide_every=collide)
    got = _decode(link, xs, refs, kind, True)
    # the numpy frame pipeline on the same search / primitive: last-bit differences only
    n_ok = _same(got, _decode(link, xs, refs, kind, False), 1e-9)
    # every kernel off: the search and primitive round differently too
    with numpy_only():
        _same(got, _decode(link, xs, refs, kind, False), 1e-5)
    assert n_ok >= 1            # the case decodes something (not only "left to decode_reply")


@pytest.mark.parametrize("enc,kind,ebn0,n", [("FM0", "epc", 7.0, 20), ("M2", "rn16crc", 8.0, 12), ("M4", "epc", 9.0, 8)])
def test_stressed_schedule_is_followed(monkeypatch, enc, kind, ebn0, n):
    """The schedule constants reach the kernel: with a convergence test that almost never
    passes (so every frame runs its final rounds until its bits stand, with the CRC keep-back),
    a shorter first segment and a tighter grow rule, the decisions are still the numpy path's."""
    require(native_frames.available)
    monkeypatch.setattr(batch, "CONVERGED_CHIPS", 1e-6)
    monkeypatch.setattr(batch, "GROW_SETTLED_CHIPS", 0.005)
    monkeypatch.setattr(batch, "FIRST_SEGMENT_BITS", 6)
    monkeypatch.setattr(batch, "FINAL_ROUNDS", 4)
    link, xs, refs = _windows(enc, kind, ebn0, n, seed=n + 1)
    assert _same(_decode(link, xs, refs, kind, True), _decode(link, xs, refs, kind, False), 1e-9) >= 1


def test_collided_frames_are_kept_the_same_way():
    """Two-tag windows: the collided flags (and the kept collided results) are the numpy path's."""
    require(native_frames.available)
    link, xs, refs = _windows("FM0", "rn16", 14.0, 20, seed=5, collide_every=1)
    got = _decode(link, xs, refs, "rn16", True)
    _same(got, _decode(link, xs, refs, "rn16", False), 1e-9)
    assert any(r is not None and r.collided for r in got)
    # the kernel's FIR residual decided them (the bound alone flags more frames than it)
    fir = np.concatenate([r.fir for _, r in _kernel_calls(link, xs, refs, "rn16")])
    assert fir.sum() >= sum(1 for r in got if r is not None and r.collided)


FINISH_CASES = [("FM0", "epc", 6.0, 20, 0, RATE), ("FM0", "rn16", 10.0, 20, 2, RATE), ("M2", "rn16crc", 9.0, 12, 2, RATE),
                 ("M4", "epc", 9.0, 8, 0, RATE), ("M8", "rn16", 10.0, 10, 2, RATE),
                 ("FM0", "epc", 8.0, 10, 0, 4e6), ("FM0", "rn16", 10.0, 15, 1, 4e6), ("M4", "rn16crc", 9.0, 8, 2, 4e6)]


@pytest.mark.parametrize("enc,kind,ebn0,n,collide,rate", FINISH_CASES)
def test_compiled_finish_checks_are_the_numpy_ones(enc, kind, ebn0, n, collide, rate):
    """The frame kernel's _finish checks against _finish's numpy checks on the same converged
    frames (the compiled frame pipeline in both): identical decisions, values to rounding;
    4 MS/s windows use a decimated primitive (the fine fit sums the windows themselves)."""
    require(native_frames.available)
    link, xs, refs = _windows(enc, kind, ebn0, n, seed=n + 3, collide_every=collide, rate=rate)
    got = _decode(link, xs, refs, kind, True, rate=rate)
    assert _same(got, _decode(link, xs, refs, kind, True, native_finish=False, rate=rate), 1e-12) >= 1


def _kernel_calls(link, xs, refs, kind, rate=RATE):
    """The frame kernel's calls (arguments, results) in one ``decode_replies``."""
    calls = []
    orig = native_frames.run

    def spy(*a):
        got = orig(*a)
        calls.append((a, got))
        return got

    native_frames.run = spy
    try:
        _decode(link, xs, refs, kind, True, rate=rate)
    finally:
        native_frames.run = orig
    return calls


def _numpy_fine_fits(prim, det, a, got, xs, link, rate):
    """``_FineFit`` (numpy) of the kernel's converged frames, per (kind, frame length) group:
    [(frame indices, _FineFit)]."""
    fr = batch._Frames(prim, det, link, rate, got.start, got.blf, a[5])
    fr.h, fr.d = got.h, got.d
    conv = got.outcome == native_frames.CONVERGED
    out = []
    for n_total in sorted(set(got.n_total[conv].tolist())):
        for kind in batch._KINDS:
            sel = np.nonzero(conv & (got.n_total == n_total) & (np.asarray(a[2]) == kind))[0]
            if sel.size == 0:
                continue
            g = fr.subset(sel)
            g.bits = got.bits[sel, :n_total + 1]
            g.levels = got.levels[sel, :2 * (n_total + 1)]
            out.append((sel, batch._FineFit(xs, rate, g)))
    return out


@pytest.mark.parametrize("enc,kind,ebn0,n,rate", [("FM0", "epc", 8.0, 15, RATE), ("M2", "rn16crc", 9.0, 10, RATE),
                                                  ("M8", "rn16", 10.0, 10, RATE), ("FM0", "rn16", 10.0, 10, 4e6)])
def test_kernel_fine_fit_and_fir_residual_are_the_numpy_ones(enc, kind, ebn0, n, rate):
    """Per converged frame: the kernel's fine fit (h, d, single-tap residual, >= 4 blocks) is
    ``_FineFit``'s, and its FIR residual (run on every frame by passing a noise variance so
    small that no bound clears a frame) is ``_FineFit.fir``'s."""
    require(native_frames.available)
    link, xs, refs = _windows(enc, kind, ebn0, n, seed=n + 7, rate=rate)
    calls = _kernel_calls(link, xs, refs, kind, rate)
    assert calls
    n_fir = 0
    for a, got in calls:
        prim, det = a[0], a[1]
        tiny = np.asarray(a[14]) * 1e-6
        strict = native_frames.run(*a[:14], tiny, *a[15:])
        for sel, ff in _numpy_fine_fits(prim, det, a, got, xs, link, rate):
            assert np.array_equal(got.fit_ok[sel], ff.ok)
            ok = sel[ff.ok]
            np.testing.assert_allclose(got.fine_h[ok], ff.h[ff.ok], rtol=1e-12)
            np.testing.assert_allclose(np.abs(got.fine_d[ok] - ff.d[ff.ok]), 0, atol=1e-12 * np.abs(ff.h[ff.ok]).max())
            np.testing.assert_allclose(got.rv1[ok], ff.rv1[ff.ok], rtol=1e-9)
            # bits / levels and the fit are the same whatever s2 is; the FIR ran where CRC and length pass
            assert np.array_equal(strict.fine_h[sel], got.fine_h[sel])
            fir = strict.fir[sel]
            assert np.array_equal(fir, ff.ok & strict.crc_ok[sel] & strict.len_ok[sel])
            rvf = ff.fir(fir)
            np.testing.assert_allclose(strict.ratio[sel][fir] * tiny[sel][fir], rvf[fir], rtol=1e-7)
            n_fir += int(fir.sum())
    assert n_fir >= 3


def test_mixed_kinds_in_one_call():
    require(native_frames.available)
    link, xs, refs = _windows("FM0", "epc", 10.0, 12, seed=11)
    _, xr, rr = _windows("FM0", "rn16", 12.0, 12, seed=12)
    kinds = ["epc"] * 12 + ["rn16"] * 12
    a = _decode(link, xs + xr, refs + rr, kinds, True)
    b = _decode(link, xs + xr, refs + rr, kinds, False)
    assert _same(a, b, 1e-9) >= 8


def _records(x, native_frames_on):
    prev = batch.NATIVE_FRAMES
    batch.NATIVE_FRAMES = native_frames_on
    try:
        p = argparse.ArgumentParser()
        gen2_reader.add_arguments(p)
        out = []
        gen2_reader.build(ArraySource(x, RATE, center_freq=None), p.parse_args([]), out.append).run()
        return [r.to_dict() for r in out]
    finally:
        batch.NATIVE_FRAMES = prev


def test_whole_reader_gives_the_same_records():
    require(native_frames.available)
    cfg = Gen2SimConfig(q=1, ebn0_db=10)
    tags = [TagModel(epc="E2801160600002040A1B2C3D", h=0.01 * np.exp(1j), blf_error=0.03),
            TagModel(epc="300833B2DDD9014000000000", h=0.008 * np.exp(2j), blf_error=-0.02)]
    x, truth = simulate_inventory(cfg, tags, 3, np.random.default_rng(21))
    a, b = _records(x, True), _records(x, False)
    assert len(a) == len(b) and len(a) > 10
    for ra, rb in zip(a, b):
        assert ra.keys() == rb.keys()
        for k in ra:
            va, vb = ra[k], rb[k]
            if isinstance(va, float) and isinstance(vb, float):
                assert va == pytest.approx(vb, rel=1e-9, abs=1e-12), k
            else:
                assert va == vb, k
    assert sum(1 for r in a if r.get("epc")) == sum(1 for w in truth["replies"] if w["kind"] == "epc")


def test_kernel_refuses_frames_outside_the_primitive():
    require(native_frames.available)
    link, xs, refs = _windows("FM0", "rn16", 12.0, 2, seed=3)
    prim = batch.BatchPrimitive(xs, 1)
    levels, chips, _ = batch.template(link)
    sched = (8, 3, 32, 0.1, 0.02)

    def run(sel, start=1.0, q=np.ones(1)):
        return native_frames.run(prim, np.array([sel]), ["rn16"], np.array([start]), np.array([40e3]),
                                 np.array([1e-4]), RATE, 1, q, levels, chips, sched, 31, xs, np.array([1e-4]),
                                 np.array([300.0]), (6.0, 0.2))

    with pytest.raises(ValueError):
        run(5)                       # no such window
    with pytest.raises(ValueError):
        run(0, q=np.ones(2))         # pattern of the wrong length
    # a start far outside the window: clipped positions, the frame is simply not decoded
    got = run(0, start=1e9)
    assert got.outcome[0] == native_frames.SHORT and np.isnan(got.eye[0])
    assert np.isnan(got.ratio[0]) and not (got.fit_ok[0] or got.crc_ok[0] or got.collided[0])
    with pytest.raises(ValueError):
        native_frames.run(prim, np.array([0]), ["rn16"], np.array([1.0]), np.array([40e3]), np.array([1e-4]), RATE,
                          1, np.ones(1), levels, chips, sched, 31, xs[:1], np.array([1e-4]), np.array([300.0]),
                          (6.0, 0.2))      # one window missing


def _ab_table(repeat: int = 5) -> None:
    """Stage A/B (not a test): ``decode_replies(..., fallback=False)`` (presence search,
    primitive, frames, finish) with the numpy frame pipeline and finish ("numpy"), the compiled
    frame pipeline with _finish's checks in numpy ("C frames") and both compiled ("C all"), every
    other kernel compiled, the same windows; best of ``repeat`` (ms per call; noisy on a shared
    machine). ``python -m tests.test_native_frames``"""
    import time

    def best(f):
        t = []
        for _ in range(repeat):
            t0 = time.perf_counter()
            f()
            t.append(time.perf_counter() - t0)
        return min(t)

    print(f"_fast A/B (numpy _Frames vs compiled frames), best of {repeat}; "
          f"compiled frames available: {native_frames.available()}")
    print(f"{'windows':<24}{'numpy ms':>10}{'C frames':>10}{'C all':>8}{'speedup':>9}")
    for enc, kind, ebn0, n in [("FM0", "epc", 10.0, 60), ("FM0", "rn16", 12.0, 60), ("FM0", "rn16crc", 12.0, 40),
                               ("M2", "epc", 12.0, 20), ("M4", "epc", 12.0, 20), ("M8", "rn16", 12.0, 20)]:
        link, xs, refs = _windows(enc, kind, ebn0, n, seed=n)
        tn = best(lambda: _decode(link, xs, refs, kind, False))
        on = native_frames.available()
        tf = best(lambda: _decode(link, xs, refs, kind, True, native_finish=False)) if on else float("nan")
        tc = best(lambda: _decode(link, xs, refs, kind, True)) if on else float("nan")
        print(f"{f'{n} {enc} {kind} {ebn0:g} dB':<24}{tn * 1e3:>10.2f}{tf * 1e3:>10.2f}{tc * 1e3:>8.2f}"
              f"{tn / tc:>8.1f}x")


if __name__ == "__main__":
    _ab_table()
