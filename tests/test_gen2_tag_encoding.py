"""FM0 / Miller encoders: spec preambles, encoding rules, pilot, dummy bit, sampled waveforms."""

import numpy as np
import pytest

from dsp.gen2 import tag_encoding as te


def test_fm0_preamble_is_the_spec_sequence():
    assert te.preamble_levels("FM0").tolist() == [1, 1, -1, 1, -1, -1, 1, -1, -1, -1, 1, 1]


def test_miller2_preamble_matches_the_reference_half_cycles():
    want = [1, -1, 1, -1, 1, -1, -1, 1, -1, 1, -1, 1, -1, 1, 1, -1, 1, -1, -1, 1, -1, 1, 1, -1]
    assert te.levels_to_chips("M2", te.preamble_levels("M2")).tolist() == want


def test_fm0_rules_on_random_bits():
    rng = np.random.default_rng(1)
    bits = rng.integers(0, 2, 200)
    lv = te.fm0_levels(bits, last_level=1)
    first, second = lv[0::2], lv[1::2]
    prev_last = np.concatenate(([1], second[:-1]))
    assert np.all(first == -prev_last)                  # inversion at every bit boundary
    assert np.all((first != second) == (bits == 0))      # data-0 inverts mid-bit, data-1 does not


def test_miller_rules_on_random_bits():
    rng = np.random.default_rng(2)
    bits = rng.integers(0, 2, 200)
    lv = te.miller_levels(bits, last_level=1, last_bit=1)
    first, second = lv[0::2], lv[1::2]
    prev_level = np.concatenate(([1], second[:-1]))
    prev_bit = np.concatenate(([1], bits[:-1]))
    assert np.all((first != second) == (bits == 1))                       # mid-symbol for data-1
    assert np.all((first != prev_level) == ((bits == 0) & (prev_bit == 0)))  # between two data-0


@pytest.mark.parametrize("enc,trext,n_pilot_symbols", [("FM0", False, 0), ("FM0", True, 12),
                                                       ("M4", False, 4), ("M8", True, 16)])
def test_pilot_and_dummy(enc, trext, n_pilot_symbols):
    m = te.miller_m(enc)
    chips, npil = te.reply_chips(enc, [0, 1, 1, 0], trext=trext)
    assert npil == 2 * m * n_pilot_symbols
    assert len(chips) == npil + 2 * m * (6 + 4 + 1)
    # pilot flows into the preamble: the preamble chips sit right after it unchanged
    pre = te.levels_to_chips(enc, te.preamble_levels(enc))
    assert chips[npil:npil + len(pre)].tolist() == pre.tolist()
    if trext and m == 1:
        assert chips[:npil].tolist() == [1, -1] * 12
    if m > 1:
        assert chips[:npil].tolist() == te.half_symbol_pattern(enc).tolist() * (2 * n_pilot_symbols)
    # dummy 1: the last bit is a data-1
    lv, _ = te.reply_levels(enc, [0, 1, 1, 0], trext)
    a, b = lv[-2], lv[-1]
    assert (a == b) if m == 1 else (a != b)


def test_waveform_average_mode_preserves_area_at_fractional_rates():
    rng = np.random.default_rng(3)
    chips, _ = te.reply_chips("FM0", rng.integers(0, 2, 40))
    rate, blf, t0 = 1.37e6, 41.3e3, 37.3e-6
    n = int((t0 + len(chips) / (2 * blf)) * rate) + 5
    w = te.chips_to_waveform(chips, rate, blf, n, t0_s=t0)
    assert w.sum() / rate == pytest.approx(chips.sum() / (2 * blf), abs=1e-9)
    assert np.all(np.abs(w) <= 1 + 1e-12)
    # away from edges the average equals the point sample
    p = te.chips_to_waveform(chips, rate, blf, n, t0_s=t0, mode="point")
    same = np.abs(w) > 0.999
    assert same.sum() > 0.8 * n
    assert np.array_equal(np.sign(w[same]), p[same])
    assert w[: int(t0 * rate) - 1].tolist() == [0.0] * (int(t0 * rate) - 1)


def test_durations_and_rates():
    assert te.bit_rate("M4", 160e3) == 40e3
    assert te.reply_duration_s("FM0", 16, 40e3) == pytest.approx((6 + 16 + 1) / 40e3)
    assert te.reply_duration_s("M2", 16, 40e3, trext=True) == pytest.approx((16 + 6 + 17) * 2 / 40e3)
    with pytest.raises(ValueError):
        te.miller_m("M3")
