"""PIE waveform synthesis and decoding."""

import numpy as np
import pytest

from dsp.gen2 import commands as C
from dsp.gen2.pie import PieDecoder, PieTiming, decode_pie, pie_command_waveform, pie_edges, pie_waveform

ALL = [C.Query(dr=8, m=2, trext=True, q=0), C.QueryRep(1), C.QueryAdjust(0, +1), C.Ack(0x0000),
       C.Nak(), C.ReqRN(0xBEEF), C.Read(membank=3, wordptr=200, wordcount=2, rn16=0x1234),
       C.Select(target=4, action=0, membank=1, pointer=32, mask="0" * 24)]


def _timing(tari, depth=0.9, **kw):
    rtcal = tari * (1 + kw.get("data1_tari", 2.0))
    return PieTiming(tari_s=tari, depth=depth, trcal_s=2.0 * rtcal, **kw)


def _train(cmds, rate, timing, gap_s=300e-6, noise=0.0, seed=0):
    parts, truth, pos = [], [], 0.0
    for c in cmds:
        w = pie_command_waveform(c, rate, timing, lead_s=gap_s, tail_s=0.0)
        truth.append((pos + w.start, pos + w.end, C.bits_str(c.bits())))
        parts.append(w.samples)
        pos += w.samples.size
    parts.append(np.ones(int(gap_s * rate)))
    env = np.concatenate(parts)
    if noise:
        env = np.abs(env + noise * (np.random.default_rng(seed).normal(size=(env.size, 2)) @ [1, 1j]))
    return env, truth


def test_edges_are_cumulative_and_exact():
    t = PieTiming(tari_s=12.5e-6, data1_tari=1.75, pw_s=6e-6, trcal_s=80e-6)
    bits = "0" * 200 + "1" * 200
    falls, rises = pie_edges(bits, t, preamble=True)
    expect_end = 12.5e-6 + 12.5e-6 + t.rtcal + 80e-6 + 200 * 12.5e-6 + 200 * 1.75 * 12.5e-6
    assert rises[-1] == pytest.approx(expect_end, rel=1e-12)
    assert np.allclose(rises[1:] - falls[1:], 6e-6)
    # at a rate with 13.37... samples per Tari the sampled edges stay within one sample of truth
    rate = 1.07e6
    w = pie_waveform(bits, rate, t, preamble=True, edges="hard")
    low = w.samples < 0.5
    fall_idx = np.nonzero(np.diff(low.astype(int)) == 1)[0] + 1
    assert np.all(np.abs(fall_idx - w.falls) < 1.0)


def test_timing_problems_flag_out_of_spec():
    assert PieTiming(tari_s=12.5e-6, trcal_s=80e-6).problems() == []
    p = PieTiming(tari_s=30e-6, depth=0.5, trcal_s=10e-6).problems()
    assert any("Tari" in s for s in p) and any("depth" in s for s in p) and any("TRcal" in s for s in p)


@pytest.mark.parametrize("rate", [0.4e6, 1.0e6, 2.5e6, 10e6])
@pytest.mark.parametrize("tari", [6.25e-6, 12.5e-6, 25e-6])
def test_decode_every_command(rate, tari):
    # 0.4 MS/s with Tari 6.25 us (PW 1.25 samples): the decoder's low-rate path
    timing = _timing(tari, depth=0.8, data1_tari=1.5 if tari < 10e-6 else 2.0)
    env, truth = _train(ALL, rate, timing, noise=0.02)
    got = decode_pie(env, rate)
    assert [g.bits for g in got] == [t[2] for t in truth]
    names = [C.parse_command(g.bits).name for g in got]
    assert names == [c.NAME for c in ALL]
    for g, (s, e, _) in zip(got, truth):
        assert abs(g.start - s) < 0.6 and abs(g.end - e) < 0.6
        assert g.tari == pytest.approx(tari * rate, rel=0.08, abs=0.5)
        assert g.rtcal == pytest.approx(timing.rtcal * rate, rel=0.05, abs=0.5)
    assert got[0].preamble and got[0].trcal == pytest.approx(timing.trcal_s * rate, rel=0.02, abs=0.5)
    assert not any(g.preamble for g in got[1:])
    assert np.median([g.depth for g in got]) == pytest.approx(0.8, abs=0.05)


def test_long_data0_runs_at_80_percent_depth_and_noise():
    # ACK 0x0000, Select with a 48-bit all-zero mask: runs of data-0 that pull a running mean down
    cmds = [C.Ack(0), C.Select(mask="0" * 48, pointer=0), C.Query(q=0), C.Ack(0)] * 5
    timing = _timing(25e-6, depth=0.8)
    env, truth = _train(cmds, 2e6, timing, noise=0.05, seed=3)
    got = decode_pie(env, 2e6)
    assert [g.bits for g in got] == [t[2] for t in truth]


def test_rise_time_and_pw_measurement():
    timing = PieTiming(tari_s=12.5e-6, pw_s=5e-6, depth=1.0, rise_s=1.5e-6, trcal_s=80e-6)
    env, truth = _train([C.Query(q=5), C.QueryRep()], 4e6, timing)
    got = decode_pie(env, 4e6)
    assert [g.bits for g in got] == [t[2] for t in truth]
    assert got[0].pw == pytest.approx(5e-6 * 4e6, rel=0.1)
    assert got[0].delimiter == pytest.approx(12.5e-6 * 4e6, rel=0.1)


def test_chunking_invariance_and_absolute_indices():
    timing = _timing(12.5e-6)
    env, truth = _train(ALL * 2, 1.3e6, timing, noise=0.03)
    whole = decode_pie(env, 1.3e6, start_index=1000)
    assert len(whole) == len(truth)
    rng = np.random.default_rng(7)
    for trial in range(3):
        dec = PieDecoder(1.3e6, start_index=1000)
        out, i = [], 0
        while i < env.size:
            n = int(rng.choice([0, 1, 2, 17, 333, 4096, 20000]))
            out += dec.push(env[i:i + n])
            i += n
        out += dec.flush()
        assert out == whole
    assert abs(whole[0].start - (truth[0][0] + 1000)) < 0.5


def test_frame_rows_equal_the_commands():
    """push_frames/flush_frames give every command's numbers and bits as push/flush do."""
    timing = _timing(12.5e-6)
    env, truth = _train(ALL, 2e6, timing, noise=0.03)
    whole = decode_pie(env, 2e6, start_index=5)
    dec = PieDecoder(2e6, start_index=5)
    rows = []
    for i in range(0, env.size, 3001):
        rows += dec.push_frames(env[i:i + 3001])
    rows += dec.flush_frames()
    assert len(rows) == len(whole) == len(truth)
    keys = ("start", "end", "delimiter", "tari", "rtcal", "trcal", "pw", "high", "low", "depth", "margin", "lowrate",
            "evidence")
    for (row, bits), c in zip(rows, whole):
        assert bits == c.bits
        want = [getattr(c, k) for k in keys]
        if c.trcal is None:
            assert np.isnan(row[5])
            want[5] = row[5]
        # evidence: a number for the frames of <= 18 bits (no CRC), NaN for the others
        assert (len(bits) <= 18) == (row[12] == row[12])
        if len(bits) > 18:
            want[12] = row[12]
        assert row == want


def test_pushing_a_list_of_pieces_equals_pushing_their_concatenation():
    """push/push_frames with a list of consecutive pieces (empty ones and a NaN included) give
    the frames of pushing each piece alone and of the whole envelope at once."""
    timing = _timing(12.5e-6)
    env, truth = _train(ALL * 2, 2e6, timing, noise=0.03)
    env = env.astype(np.float32)
    env[7] = np.nan                                   # before the first command: no effect on it
    one = PieDecoder(2e6, start_index=3)
    want = one.push_frames(env) + one.flush_frames()
    assert len(want) == len(truth)
    rng = np.random.default_rng(3)
    cuts = np.sort(rng.integers(0, env.size, 40))
    pieces = np.split(env, cuts)                       # includes empty pieces
    dec = PieDecoder(2e6, start_index=3)
    got = []
    for k in range(0, len(pieces), 7):                 # lists of 7 pieces per call
        got += dec.push_frames(pieces[k:k + 7])
    got += dec.flush_frames()
    assert len(got) == len(want)
    for (r1, b1), (r2, b2) in zip(got, want):
        assert b1 == b2
        assert np.array_equal(np.asarray(r1), np.asarray(r2), equal_nan=True)
    dec2 = PieDecoder(2e6, start_index=3)
    cmds = dec2.push(pieces[:20]) + dec2.push(tuple(pieces[20:])) + dec2.flush()
    assert [c.bits for c in cmds] == [b for _, b in want]


def test_noise_and_carrier_off_give_no_commands():
    rng = np.random.default_rng(1)
    noise = np.abs(rng.normal(size=200000) + 1j * rng.normal(size=200000)) * 0.1
    assert decode_pie(noise, 2e6) == []
    # carrier steps (on/off drop-outs) are no commands either
    env = np.concatenate([np.ones(5000), np.zeros(3000), np.ones(5000), 0.05 * np.ones(40), np.ones(5000)])
    assert decode_pie(env, 2e6) == []


class _SlowDecoder(PieDecoder):
    FAST_PARSE = False


@pytest.mark.parametrize("rate,tari,depth,noise", [(1e6, 12.5e-6, 0.8, 0.12), (2e6, 6.25e-6, 0.9, 0.08),
                                                   (0.4e6, 25e-6, 1.0, 0.05), (1.3e6, 25e-6, 0.8, 0.15)])
def test_vectorized_parser_equals_the_pulse_by_pulse_parser(rate, tari, depth, noise):
    """The vectorized frame parser and the one-pulse-at-a-time parser give identical commands,
    including on noisy streams (glitch pulses, broken frames) and for any chunking."""
    rng = np.random.default_rng(int(rate) % 1000 + int(tari * 1e7))
    cmds = [ALL[int(k)] for k in rng.integers(0, len(ALL), 24)]
    timing = _timing(tari, depth=depth, data1_tari=1.5 if tari < 10e-6 else 2.0)
    env, truth = _train(cmds, rate, timing, gap_s=250e-6, noise=noise, seed=int(rng.integers(1000)))
    fast = decode_pie(env, rate)
    slow = _SlowDecoder(rate)
    ref = slow.push(env) + slow.flush()
    assert fast == ref
    assert len(fast) >= len(truth) // 2          # the comparison is not vacuous
    dec = PieDecoder(rate)
    out, i = [], 0
    while i < env.size:
        n = int(rng.integers(1, 30000))
        out += dec.push(env[i:i + n])
        i += n
    assert out + dec.flush() == ref


def test_frames_with_inconsistent_timing_are_rejected():
    """PIE ties RTcal to the symbols (RTcal = data-0 + data-1) and Gen2 fixes the delimiter at
    12.5 us: frames breaking either are not commands."""
    rate = 2e6
    good = PieTiming(tari_s=12.5e-6, data1_tari=2.0, depth=0.9)
    rtcal_off = PieTiming(tari_s=12.5e-6, data1_tari=1.5, rtcal_s=3.0 * 12.5e-6, depth=0.9)   # data-1 1.5, RTcal 3 Tari
    long_delim = PieTiming(tari_s=12.5e-6, data1_tari=2.0, depth=0.9, delimiter_s=25e-6)
    cmds = [C.Ack(0x5A5A), C.QueryRep(1), C.Nak()]
    for timing, n_expected in ((good, 3), (rtcal_off, 0), (long_delim, 0)):
        env, truth = _train(cmds, rate, timing, noise=0.01)
        got = decode_pie(env, rate)
        assert len(got) == n_expected, timing
        if n_expected:
            assert [g.bits for g in got] == [t[2] for t in truth]
            assert all(g.margin == pytest.approx(0.5, abs=0.05) for g in got)
