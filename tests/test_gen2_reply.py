"""Reply decoding: trellis Viterbi, presence detection, BLF/timing search, EPC/XPC/CRC, collisions,
phase/RSSI accuracy, truncated windows. Small windows; the statistics live in benchmarks/."""

import numpy as np
import pytest

from dsp.crc import crc16_gen2, int_to_bits
from dsp.gen2 import tag_encoding as te
from dsp.gen2.channel_fit import circular_mean, fit_channel, phase_rad
from dsp.gen2.reply import LinkParams, decode_reply
from dsp.gen2.viterbi import sbs_decode, viterbi_decode
from drivers.simulator.gen2_capture import TagModel, reply_window


def _epc_bits(epc_hex, xpc=None):
    return TagModel(epc=epc_hex, xpc=xpc).epc_reply_bits()


@pytest.mark.parametrize("enc", ["FM0", "M2", "M4", "M8"])
def test_viterbi_recovers_noiseless_levels_and_beats_symbol_by_symbol(enc):
    rng = np.random.default_rng(5)
    bits = np.concatenate((rng.integers(0, 2, 300), [1]))
    lv = te.data_levels(enc, bits).astype(float)
    b, l, _ = viterbi_decode(lv[0::2], lv[1::2], enc)
    assert np.array_equal(b, bits) and np.array_equal(l, lv)
    errs_v, errs_s = 0, 0
    for _ in range(5):
        y = lv + rng.normal(0, 0.9, lv.size)
        errs_v += int((viterbi_decode(y[0::2], y[1::2], enc)[0] != bits).sum())
        errs_s += int((sbs_decode(y[0::2], y[1::2], enc) != bits).sum())
    assert errs_v < 0.7 * errs_s


@pytest.mark.parametrize("enc,trext,blf_err,rate", [
    ("FM0", False, 0.04, 2e6), ("FM0", True, -0.04, 1.37e6), ("M2", True, 0.03, 0.4e6),
    ("M4", False, -0.02, 2e6), ("M8", False, 0.01, 3.1e6)])
def test_rn16_decodes_with_blf_error_and_fractional_rates(enc, trext, blf_err, rate):
    rng = np.random.default_rng(11)
    bits = rng.integers(0, 2, 16)
    h = 0.02 * np.exp(1j * 2.5)
    blf = 40e3 * (1 + blf_err)
    x, truth = reply_window(rate, enc, bits, h, 18.0, blf, 263e-6, rng, trext=trext, dc=0.3 * h)
    r = decode_reply(x, rate, LinkParams(enc, trext, 40e3), kind="rn16")
    assert r.valid and r.status == "ok"
    assert r.rn16 == format(int("".join(map(str, bits)), 2), "04X")
    assert abs(r.blf_hz / blf - 1) < 0.003
    assert abs(r.start - truth["start"]) < 0.05 * rate / (2 * blf)      # 5 % of a chip
    assert abs(np.angle(r.h * np.conj(h))) < 0.1
    assert 0.0 <= r.phase_rad < 2 * np.pi


def test_epc_with_long_t1_large_blf_error_and_xpc():
    rng = np.random.default_rng(12)
    epc = "3034257BF7194E4000001A85ABCD"       # 7 words
    bits = _epc_bits(epc, xpc=0x1234)
    blf = 40e3 * 1.15                            # outside FM0's +-4 %, within the +-22 % search
    x, _ = reply_window(2e6, "FM0", bits, 0.01, 16.0, blf, 320e-6, rng)
    r = decode_reply(x, 2e6, LinkParams("FM0", False, 40e3), kind="epc")
    assert r.valid and r.crc_ok
    assert r.epc == epc and r.pc == format(7 << 11 | 0x0200, "04X") and r.xpc == "1234"


def test_crc_failure_is_never_a_valid_epc():
    rng = np.random.default_rng(13)
    bits = _epc_bits("E2801160600002040A1B2C3D").copy()
    bits[40] ^= 1                                # the tag sends a corrupted frame
    x, _ = reply_window(2e6, "FM0", bits, 0.01, 20.0, 40e3, 250e-6, rng)
    r = decode_reply(x, 2e6, LinkParams("FM0", False, 40e3), kind="epc")
    assert r.status == "ok" and r.crc_ok is False and r.epc is None and not r.valid
    assert r.pc == "3000"


def test_noise_windows_are_never_replies():
    rng = np.random.default_rng(14)
    bits = rng.integers(0, 2, 16)
    n_detect = 0
    for i in range(40):
        x, _ = reply_window(2e6, "FM0" if i % 2 else "M4", bits, 0.01, 10.0, 40e3, 250e-6, rng,
                            noise_only=True)
        for kind in ("rn16", "epc"):
            r = decode_reply(x, 2e6, LinkParams("FM0" if i % 2 else "M4", False, 40e3), kind=kind)
            assert not r.valid
            n_detect += r.status == "ok"
    assert n_detect == 0


def test_collision_is_flagged_and_not_valid():
    rng = np.random.default_rng(15)
    a = _epc_bits("E2801160600002040A1B2C3D")
    b = _epc_bits("300833B2DDD9014000000000")
    xa, _ = reply_window(2e6, "FM0", a, 0.01, 20.0, 40e3 * 1.01, 250e-6, rng)
    xb, _ = reply_window(2e6, "FM0", b, 0.008j, 60.0, 40e3 * 0.975, 256e-6, rng, n_samples=len(xa))
    r = decode_reply(xa + xb, 2e6, LinkParams("FM0", False, 40e3), kind="epc")
    assert not r.valid and r.epc is None
    assert r.collided or r.status != "ok" or not r.crc_ok


def test_phase_and_rssi_accuracy_at_20db():
    rng = np.random.default_rng(16)
    h = 0.01 * np.exp(1j * 4.0)
    errs, rssi = [], []
    for _ in range(12):
        bits = _epc_bits("E2801160600002040A1B2C3D")
        x, _ = reply_window(2e6, "FM0", bits, h, 20.0, 40e3 * 0.98, 250e-6, rng, dc=0.5 * h)
        r = decode_reply(x, 2e6, LinkParams("FM0", False, 40e3), kind="epc")
        assert r.valid
        errs.append(np.angle(r.h * np.conj(h)))
        rssi.append(r.rssi_dbfs)
    # CRB: 1 / (2 N SNR), N = samples of the frame, per-sample SNR = 10^(Eb/N0/10) / spb
    n = te.reply_duration_s("FM0", 128, 40e3) * 2e6
    crb = 1 / (2 * n * (100 / 50.0))
    assert np.std(errs) < 1.5 * np.sqrt(crb) + 0.004
    assert abs(np.mean(rssi) - (-40.0)) < 0.2
    assert circular_mean([6.2, 0.1]) == pytest.approx((0.5 * (6.2 + 0.1 + 2 * np.pi)) % (2 * np.pi), abs=1e-9)


def test_truncated_window_is_reported_not_valid():
    rng = np.random.default_rng(17)
    bits = _epc_bits("E2801160600002040A1B2C3D")
    x, truth = reply_window(2e6, "FM0", bits, 0.01, 20.0, 40e3, 250e-6, rng)
    cut = int(truth["start"] + 0.6 * truth["n_samples_reply"])
    r = decode_reply(x[:cut], 2e6, LinkParams("FM0", False, 40e3), kind="epc")
    assert r.status == "truncated" and not r.valid and r.epc is None
    assert r.bits is not None and np.array_equal(r.bits, bits[:len(r.bits)]) and len(r.bits) > 40


def test_bad_arguments():
    x = np.zeros(1000, np.complex64)
    with pytest.raises(ValueError):
        decode_reply(x, 2e6, LinkParams("FM0", False, 40e3), kind="pc")
    with pytest.raises(ValueError):
        decode_reply(x[:10], 2e6, LinkParams("FM0", False, 40e3), noise=x[:4])


def test_channel_fit_is_exact_without_noise():
    c = np.array([1, -1, -1, 1, 1, 1, -1, 1], float)
    h, d = 0.3 - 0.2j, 0.05j
    f = fit_channel(4.0 * (d + h * c), c, 4.0)
    assert abs(f.h - h) < 1e-12 and abs(f.d - d) < 1e-12 and f.residual_var < 1e-20
    assert phase_rad(-1 - 1e-18j) == pytest.approx(np.pi)


def test_req_rn_reply_with_crc_and_xpc_w2():
    rng = np.random.default_rng(18)
    handle = rng.integers(0, 2, 16).astype(np.uint8)
    bits = np.concatenate((handle, int_to_bits(crc16_gen2(handle), 16)))
    x, _ = reply_window(2e6, "M2", bits, 0.01, 18.0, 41e3, 250e-6, rng)
    r = decode_reply(x, 2e6, LinkParams("M2", False, 40e3), kind="rn16crc")
    assert r.valid and r.crc_ok and r.rn16 == format(int("".join(map(str, handle)), 2), "04X")
    bad = bits.copy()
    bad[-1] ^= 1
    x, _ = reply_window(2e6, "M2", bad, 0.01, 18.0, 41e3, 250e-6, rng)
    r = decode_reply(x, 2e6, LinkParams("M2", False, 40e3), kind="rn16crc")
    assert r.status == "ok" and r.crc_ok is False and not r.valid and r.rn16 is None
    # PC with XI, XPC_W1 with XEB set, then XPC_W2, then a 2-word EPC
    pc = int_to_bits((2 << 11) | 0x0200, 16)
    w1 = int_to_bits(0x8001, 16)
    w2 = int_to_bits(0x00FF, 16)
    data = np.concatenate((pc, w1, w2, int_to_bits(0xBEEFCAFE, 32))).astype(np.uint8)
    frame = np.concatenate((data, int_to_bits(crc16_gen2(data), 16)))
    x, _ = reply_window(2e6, "FM0", frame, 0.01, 18.0, 40e3, 250e-6, rng)
    r = decode_reply(x, 2e6, LinkParams("FM0", False, 40e3), kind="epc")
    assert r.valid and r.xpc == "800100FF" and r.epc == "BEEFCAFE" and r.pc == "1200"


def test_miller_chip_slip_is_detected_from_the_decided_chips():
    """A Miller frame one chip off decodes the same bits with h off by pi; chip_slip finds
    the alignment whose decided chips correlate best (0 at the right start, -+1 when off)."""
    from dsp.gen2.reply import Primitive, _Frame
    rng = np.random.default_rng(21)
    bits = np.concatenate((rng.integers(0, 2, 16), [1]))
    blf = 40e3 * 1.01
    x, truth = reply_window(2e6, "M4", bits[:-1], 0.01, 14.0, blf, 250e-6, rng)
    fr = _Frame(Primitive(x, 1), LinkParams("M4", False, 40e3), 2e6, truth["reply_start"], blf, 1e-4)
    fr.levels = te.data_levels("M4", bits)
    ell = fr.ell()
    assert fr.chip_slip() == 0
    fr.start = truth["reply_start"] + ell
    assert fr.chip_slip() == -1
    fr.start = truth["reply_start"] - ell
    assert fr.chip_slip() == 1


def test_miller_epc_locked_one_chip_off_gets_the_right_phase():
    """Regression: the 128th trial of this sequence (M4, 10 dB) used to decode its EPC with
    the start one chip late and the phase off by pi."""
    rng = np.random.default_rng(3)
    for i in range(128):
        epc = "".join(format(int(v), "04X") for v in rng.integers(0, 1 << 16, 6))
        bits = TagModel(epc=epc).epc_reply_bits()
        blf = 40e3 * (1 + rng.uniform(-0.04, 0.04))
        h = 0.01 * np.exp(1j * rng.uniform(0, 2 * np.pi))
        t1 = 250e-6 * (1 + rng.uniform(-0.1, 0.1))
        x, truth = reply_window(2e6, "M4", bits, h, 10.0, blf, t1, rng, dc=0.5 * h)
    r = decode_reply(x, 2e6, LinkParams("M4", False, 40e3), kind="epc")
    assert r.valid and r.epc == epc
    assert abs(np.angle(r.h / h)) < 0.3
    assert abs(r.start - truth["start"]) < 0.2 * 2e6 / (2 * blf)
