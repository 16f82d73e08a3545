"""The compiled decode_reply candidate (dsp/native/src/candidate.c) against the Python
_decode_candidate it replaces: the same decisions (status, validity, payload, collision, CRC)
and the same fits to rounding, on reply windows of every encoding and kind, at low and high
SNR, with BLF errors, collisions, noise, and windows the kernel leaves to Python."""

import numpy as np
import pytest

from dsp.gen2 import reply
from dsp.gen2.reply import LinkParams, decode_reply, noise_stats, t1_search_range_s
from dsp.native import candidate as native_candidate
from drivers.simulator.gen2_capture import TagModel, command_dips, reply_window
from tests.native_util import require

RATE = 2e6


def _windows(enc, kind, n, seed, ebn0=(5.0, 16.0), blf=40e3, two_tags=False, trext=False):
    rng = np.random.default_rng(seed)
    link = LinkParams(enc, trext, blf)
    t_lo, _ = t1_search_range_s(link)
    out = []
    for i in range(n):
        if kind == "epc":
            bits = TagModel(epc="%024X" % int(rng.integers(0, 2 ** 62))).epc_reply_bits()
        else:
            bits = rng.integers(0, 2, 32 if kind == "rn16crc" else 16)
        e = rng.uniform(*ebn0)
        x, _ = reply_window(RATE, enc, bits, 0.01 * np.exp(1j * rng.uniform(0, 6.3)), e,
                            blf * (1 + rng.uniform(-0.04, 0.04)), rng.uniform(240e-6, 280e-6), rng,
                            trext=trext, dc=0.002 + 0.001j, noise_only=(i % 7 == 6))
        if two_tags:
            bits2 = rng.integers(0, 2, len(bits))
            x2, _ = reply_window(RATE, enc, bits2, 0.006 * np.exp(1j * rng.uniform(0, 6.3)), 300.0,
                                 blf * (1 + rng.uniform(-0.04, 0.04)), rng.uniform(240e-6, 280e-6), rng,
                                 trext=trext, n_samples=len(x))
            x = x + x2
        out.append((x, noise_stats(x[:int(t_lo * RATE) - 1], RATE / (2 * blf))))
    return link, out


def _both(link, windows, kind, monkeypatch, masks=None):
    """decode_reply on every window with the compiled candidate and without it (every other
    compiled kernel on in both runs, so only the candidate step differs); ``masks``: one 0/1
    mask per window."""
    masks = masks or [None] * len(windows)
    got = [decode_reply(x, RATE, link, kind=kind, noise_ref=ref, mask=mk) for (x, ref), mk in zip(windows, masks)]
    monkeypatch.setattr(reply, "_native_candidate", lambda *a, **k: None)
    want = [decode_reply(x, RATE, link, kind=kind, noise_ref=ref, mask=mk) for (x, ref), mk in zip(windows, masks)]
    monkeypatch.undo()
    return got, want


def _assert_same(got, want, tol_h=1e-7):
    for g, w in zip(got, want):
        assert (g.status, g.valid, g.epc, g.rn16, g.pc, g.crc_ok, g.collided) == \
            (w.status, w.valid, w.epc, w.rn16, w.pc, w.crc_ok, w.collided)
        if w.status in ("ok", "rejected"):
            assert np.array_equal(g.bits, w.bits)
            assert abs(g.h - w.h) <= tol_h * abs(w.h) + 1e-15
            assert g.eye == pytest.approx(w.eye, rel=1e-7, abs=1e-9)
            assert g.start == pytest.approx(w.start, abs=1e-7) and g.blf_hz == pytest.approx(w.blf_hz, rel=1e-10)
            if np.isfinite(w.residual_ratio):
                assert g.residual_ratio == pytest.approx(w.residual_ratio, rel=1e-6)


@pytest.mark.parametrize("enc,kind,blf", [("FM0", "epc", 40e3), ("FM0", "rn16", 40e3), ("FM0", "rn16crc", 40e3),
                                          ("M2", "epc", 80e3), ("M4", "rn16", 40e3), ("M4", "epc", 40e3),
                                          ("M8", "rn16", 40e3)])
def test_candidate_kernel_decides_as_python(enc, kind, blf, monkeypatch):
    require(native_candidate.available)
    link, windows = _windows(enc, kind, 14, seed=len(enc) * 7 + len(kind), blf=blf)
    got, want = _both(link, windows, kind, monkeypatch)
    _assert_same(got, want)
    statuses = {w.status for w in want}
    assert "ok" in statuses and ("no_reply" in statuses or "rejected" in statuses)   # both outcomes covered


def test_candidate_kernel_on_collisions_and_pilots(monkeypatch):
    require(native_candidate.available)
    link, windows = _windows("FM0", "rn16", 14, seed=3, ebn0=(10.0, 18.0), two_tags=True)
    got, want = _both(link, windows, "rn16", monkeypatch)
    _assert_same(got, want)
    assert any(w.collided for w in want)
    link, windows = _windows("M4", "epc", 6, seed=4, trext=True)
    got, want = _both(link, windows, "epc", monkeypatch)
    _assert_same(got, want)


@pytest.mark.parametrize("enc,kind,keep", [("FM0", "epc", 600), ("FM0", "epc", 2600), ("FM0", "rn16", 900),
                                           ("M4", "epc", 4000), ("M2", "rn16crc", 1500)])
def test_windows_cut_inside_the_frame_are_truncated_as_python(enc, kind, keep, monkeypatch):
    """A window that ends inside the reply (before its template ends, inside the PC, inside the
    data): status "truncated", the whole bits that fit, the same eye and fit."""
    require(native_candidate.available)
    link, windows = _windows(enc, kind, 3, seed=keep, ebn0=(18.0, 20.0))
    cut = [(x[:int(260e-6 * RATE) + keep], ref) for x, ref in windows[:2]]
    got, want = _both(link, cut, kind, monkeypatch)
    assert [w.status for w in want] == ["truncated"] * 2
    for g, w in zip(got, want):
        assert g.status == w.status
        assert (g.bits is None) == (w.bits is None)
        if w.bits is not None:
            assert np.array_equal(g.bits, w.bits)
        assert g.eye == pytest.approx(w.eye, rel=1e-7) and abs(g.h - w.h) <= 1e-7 * abs(w.h)
        assert g.start == pytest.approx(w.start, abs=1e-7) and g.end == pytest.approx(w.end, abs=1e-6)


def _masked(windows, frac, length, seed, hole=12, every=60):
    """Each window with a reader command's carrier dips over ``length`` samples from ``frac``
    of the window (``command_dips``: holes of ``hole`` samples every ``every``) and its mask."""
    rng = np.random.default_rng(seed)
    out, masks = [], []
    for x, ref in windows:
        y, mk = command_dips(x, int(frac * len(x)), length, hole, every, rng)
        out.append((y, ref))
        masks.append(mk)
    return out, masks


@pytest.mark.parametrize("enc,kind,trext,frac,length", [("FM0", "epc", False, 0.6, 1200), ("FM0", "rn16", False, 0.5, 600),
                                                        ("M4", "rn16", False, 0.55, 900), ("M2", "rn16", True, 0.7, 900),
                                                        ("M4", "epc", False, 0.5, 2000)])
def test_masked_windows_decide_as_python(enc, kind, trext, frac, length, monkeypatch):
    """A window with a command's dips masked (the reply block's re-decode through the next
    command): the compiled candidate weighs chips by their usable lengths, keeps only whole
    usable blocks in the sample-level fit and scales the eye by the mean usable length, as
    the Python code does: the same decisions, fits equal to rounding."""
    require(native_candidate.available)
    link, windows = _windows(enc, kind, 8, seed=len(enc) + 10 * length, ebn0=(9.0, 18.0), trext=trext)
    windows, masks = _masked(windows, frac, length, seed=length)
    compiled = []
    real = native_candidate.decode
    monkeypatch.setattr(native_candidate, "decode",
                        lambda *a, **k: compiled.append(a[-1] is not None) or real(*a, **k))
    got, want = _both(link, windows, kind, monkeypatch, masks)
    assert sum(compiled) >= 7                   # the masked windows took the compiled candidate
    _assert_same(got, want)
    assert sum(w.valid for w in want) >= 4
    assert all(np.count_nonzero(mk == 0) >= 100 for mk in masks)         # the holes are there
    # the dips are left out: the reads of the windows without them (the noise-only one aside)
    clean = [decode_reply(x, RATE, link, kind=kind, noise_ref=ref) for x, ref in _windows(
        enc, kind, 8, seed=len(enc) + 10 * length, ebn0=(9.0, 18.0), trext=trext)[1]]
    assert sum(g.valid and (g.epc or g.rn16) == (c.epc or c.rn16) for g, c in zip(got, clean) if c.valid) >= \
        sum(c.valid for c in clean) - 1


def test_masked_windows_cut_inside_the_frame_are_truncated_as_python(monkeypatch):
    require(native_candidate.available)
    link, windows = _windows("M2", "rn16", 3, seed=9, ebn0=(18.0, 20.0), trext=True)
    cut = [(x[:int(260e-6 * RATE) + 2200], ref) for x, ref in windows[:2]]
    cut, masks = _masked(cut, 0.8, 400, seed=2)
    got, want = _both(link, cut, "rn16", monkeypatch, masks)
    assert [w.status for w in want] == ["truncated"] * 2
    for g, w in zip(got, want):
        assert g.status == w.status and np.array_equal(g.bits, w.bits)
        assert g.eye == pytest.approx(w.eye, rel=1e-7) and abs(g.h - w.h) <= 1e-7 * abs(w.h)


def test_paths_left_to_python_give_none():
    """A Read, and a mask of fractional weights, are left to the Python code."""
    require(native_candidate.available)
    link, windows = _windows("FM0", "epc", 1, seed=5, ebn0=(20.0, 20.0))
    x, ref = windows[0]
    prim = reply.Primitive(x, 1)
    assert reply._native_candidate(x, RATE, prim, link, "read", 500.0, 40e3, 1e-6, 8, 31) is None
    assert reply._native_candidate(x, RATE, prim, link, "epc", 520.0, 40e3, 1e-6, 8, 31) is not None
    weights = np.ones(len(x), dtype=np.float32)
    weights[3000:3100] = 0.5
    wprim = reply.Primitive(x, 1, weights)
    assert reply._native_candidate(x, RATE, wprim, link, "epc", 520.0, 40e3, 1e-6, 8, 31, weights) is None
    bmask = weights == 1.0
    bprim = reply.Primitive(x, 1, bmask)
    assert reply._native_candidate(x, RATE, bprim, link, "epc", 520.0, 40e3, 1e-6, 8, 31, bmask) is not None
