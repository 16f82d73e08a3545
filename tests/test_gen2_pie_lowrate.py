"""PIE decoding with fewer than 2.5 envelope samples per low pulse (the decoder's low-rate path).

At 0.4 MS/s a Tari of 6.25 us gives data-0 = 2.5 samples, PW = 1.25 samples: the trigger misses
pulses, so frames come from the cumulative deficit (``PieDecoder._lowrate``)."""

import numpy as np
import pytest

from dsp.gen2 import commands as C
from dsp.gen2.pie import LOW_PW, PieDecoder, PieTiming, decode_pie, pie_command_waveform

ALL = [C.Query(dr=8, m=2, trext=True, q=0), C.QueryRep(1), C.QueryAdjust(0, +1), C.Ack(0x0000),
       C.Nak(), C.ReqRN(0xBEEF), C.Read(membank=3, wordptr=200, wordcount=2, rn16=0x1234),
       C.Select(target=4, action=0, membank=1, pointer=32, mask="0" * 24), C.Ack(0xA5C3)]
TARI = 6.25e-6


def _timing(depth, tari=TARI):
    d1 = 1.5 if tari < 10e-6 else 2.0
    return PieTiming(tari_s=tari, data1_tari=d1, depth=depth, trcal_s=2.0 * tari * (1 + d1))


def _train(cmds, rate, timing, noise, seed, fir=False):
    """Commands 300 us apart, each at a different sub-sample phase; |env + complex noise|.
    ``fir``: synthesised at 8x the rate, low-passed (Hamming windowed sinc, 8 output samples,
    passband 0.8 Nyquist) and decimated: a band-limited envelope."""
    os_ = 8 if fir else 1
    rng = np.random.default_rng(seed)
    parts, truth, pos = [], [], 0.0
    for k, c in enumerate(cmds):
        lead = 300e-6 + rng.uniform() / rate
        w = pie_command_waveform(c, rate * os_, timing, lead_s=lead, tail_s=0.0)
        truth.append(((pos + w.start) / os_, (pos + w.end) / os_, C.bits_str(c.bits())))
        parts.append(w.samples)
        pos += w.samples.size
    parts.append(np.ones(int(300e-6 * rate * os_)))
    env = np.concatenate(parts)
    if fir:
        from scipy.signal import firwin
        env = np.convolve(env, firwin(8 * os_ + 1, 0.8 / os_, window="hamming"), mode="same")[::os_]
    if noise:
        env = np.abs(env + noise * (rng.normal(size=env.size) + 1j * rng.normal(size=env.size)))
    return env, truth


class _TriggerOnly(PieDecoder):
    """The decoder without its low-rate path (what it was before)."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.lowrate = False


@pytest.mark.parametrize("depth", [0.8, 1.0])
@pytest.mark.parametrize("fir", [False, True])
def test_commands_at_0p4_msps_tari_6p25_decode_exactly(depth, fir):
    rate = 0.4e6
    cmds = ALL * 2
    env, truth = _train(cmds, rate, _timing(depth), noise=0.02, seed=int(depth * 10) + fir)
    got = decode_pie(env, rate)
    assert [g.bits for g in got] == [t[2] for t in truth]
    assert [C.parse_command(g.bits).name for g in got] == [c.NAME for c in cmds]
    for g, (s, e, _) in zip(got, truth):
        assert abs(g.start - s) < 0.3 and abs(g.end - e) < 0.6
        assert g.pw < LOW_PW                       # these frames came through the low-rate path
        assert g.margin > 0.25
    # the trigger path alone decodes few of them (pulses of 1.25 samples are missed)
    old = _TriggerOnly(rate)
    n_old = sum(1 for c in old.push(env) + old.flush() if c.bits in {t[2] for t in truth})
    assert n_old < len(truth) // 2 or fir is False and depth == 1.0


def test_query_timing_is_measured():
    rate = 0.4e6
    timing = _timing(0.9)
    env, truth = _train([C.Query(q=4)] * 6, rate, timing, noise=0.02, seed=5)
    got = decode_pie(env, rate)
    assert len(got) == 6 and all(g.preamble for g in got)
    for g in got:
        assert g.tari == pytest.approx(TARI * rate, rel=0.04)           # 2.5 samples
        assert g.rtcal == pytest.approx(timing.rtcal * rate, rel=0.03)  # 6.25 samples
        assert g.trcal == pytest.approx(timing.trcal_s * rate, rel=0.03)
        assert g.pw == pytest.approx(timing.pw * rate, rel=0.10)        # 1.25 samples
        assert g.delimiter == pytest.approx(12.5e-6 * rate, rel=0.05)
        assert g.depth == pytest.approx(0.9, abs=0.03)


def test_0p5_msps_and_chunking_invariance():
    rate = 0.5e6
    env, truth = _train(ALL, rate, _timing(0.8), noise=0.03, seed=11)
    whole = decode_pie(env, rate, start_index=77)
    assert [g.bits for g in whole] == [t[2] for t in truth]
    rng = np.random.default_rng(2)
    for _ in range(2):
        dec = PieDecoder(rate, start_index=77)
        out, i = [], 0
        while i < env.size:
            n = int(rng.choice([1, 7, 64, 300, 2000]))
            out += dec.push(env[i:i + n])
            i += n
        assert out + dec.flush() == whole


def test_noise_and_carrier_give_no_commands():
    rng = np.random.default_rng(4)
    for rate in (0.4e6, 0.5e6):
        noise = np.abs(rng.normal(size=200000) + 1j * rng.normal(size=200000)) * 0.1
        assert decode_pie(noise, rate) == []
        carrier = np.abs(1.0 + 0.05 * (rng.normal(size=200000) + 1j * rng.normal(size=200000)))
        assert decode_pie(carrier, rate) == []
        # carrier drop-outs (delimiter-like lows with nothing after them) are no commands
        env = np.concatenate([np.ones(4000), 0.1 * np.ones(5), np.ones(4000), np.zeros(500), np.ones(4000)])
        assert decode_pie(env, rate) == []


def test_wider_pulses_keep_the_trigger_path():
    """Tari 12.5 and 25 us at 0.4 MS/s (PW 2.5 and 5 samples): the same commands as without the
    low-rate path."""
    rate = 0.4e6
    for tari in (12.5e-6, 25e-6):
        env, truth = _train(ALL, rate, _timing(0.8, tari), noise=0.03, seed=3)
        new = decode_pie(env, rate)
        old = _TriggerOnly(rate)
        assert new == old.push(env) + old.flush()
        assert [g.bits for g in new] == [t[2] for t in truth]


def test_nan_inside_a_frame_is_no_crash():
    rate = 0.4e6
    env, truth = _train(ALL[:3], rate, _timing(1.0), noise=0.0, seed=1)
    env = env.astype(np.float32)
    k = int(truth[1][0] + 20)                          # inside the second command
    env[k] = np.nan
    got = decode_pie(env, rate)
    assert [g.bits for g in got] == [truth[0][2], truth[2][2]]


class _OneFrame(PieDecoder):
    """The decoder with every low-rate candidate decoded alone (the one-frame reference)."""

    LR_BATCH = False


def _same(a, b):
    """Two decodes give the same commands: bits, preamble and flags equal, numbers within 1e-9."""
    assert [(x.bits, x.preamble, x.lowrate) for x in a] == [(y.bits, y.preamble, y.lowrate) for y in b]
    for x, y in zip(a, b):
        for k in ("start", "end", "delimiter", "tari", "rtcal", "pw", "high", "low", "depth", "margin"):
            assert getattr(x, k) == pytest.approx(getattr(y, k), abs=1e-9), k
        assert (x.trcal is None) == (y.trcal is None)
        assert x.symbols == pytest.approx(y.symbols, abs=1e-9)


@pytest.mark.parametrize("rate,fir,noise", [(0.4e6, False, 0.02), (0.4e6, True, 0.1), (0.5e6, True, 0.2),
                                            (0.5e6, False, 0.15)])
def test_batched_low_rate_frames_equal_the_one_frame_decoder(rate, fir, noise):
    """All candidates of a call are decoded together (one ML decision per step for every frame);
    each frame must come out as when decoded alone, noisy and rejected frames included (at
    0.2 noise most frames are rejected or lose bits: the same ones)."""
    for depth, seed in ((0.8, 1), (1.0, 2)):
        env, truth = _train(ALL * 2, rate, _timing(depth), noise=noise, seed=seed, fir=fir)
        one = _OneFrame(rate)
        want = one.push(env) + one.flush()
        got = decode_pie(env, rate)
        _same(got, want)
        if noise <= 0.02:
            assert [g.bits for g in got] == [t[2] for t in truth]


class _Singles(PieDecoder):
    """The batched low-rate decoder given one candidate per batch."""

    def _lowrate_many(self, P, cands, final):
        out = {}
        for i in cands:
            out.update(super()._lowrate_many(P, [i], final))
        return out


def test_a_frame_decodes_alike_alone_and_among_others():
    """A batch shares arrays between frames: no frame may read another's samples or state
    (frames with and without preamble, edge smoothing and lengths differ in one batch)."""
    rate = 0.4e6
    for fir in (False, True):
        env, truth = _train(ALL * 2, rate, _timing(0.9), noise=0.05, seed=8, fir=fir)
        whole = decode_pie(env, rate)
        assert [g.bits for g in whole] == [t[2] for t in truth]
        single = _Singles(rate)
        _same(whole, single.push(env) + single.flush())


def test_low_rate_flag_marks_the_path():
    rate = 0.4e6
    env, _ = _train(ALL, rate, _timing(0.9), noise=0.02, seed=4)
    assert all(g.lowrate for g in decode_pie(env, rate))
    env, _ = _train(ALL, rate, _timing(0.9, 25e-6), noise=0.02, seed=4)     # PW 5 samples: trigger path
    got = decode_pie(env, rate)
    assert len(got) == len(ALL) and not any(g.lowrate for g in got)


def test_command_cut_by_the_end_of_the_stream():
    """The stream ends inside the last command: the commands before it as from the one-frame
    decoder, no crash, nothing invented (the cut frame reads carrier after the end)."""
    rate = 0.5e6
    env, truth = _train(ALL[:4], rate, _timing(0.8), noise=0.02, seed=6)
    for cut in (truth[3][0] + 4, truth[3][0] + 20, truth[3][1] - 3):
        e = env[:int(cut)]
        one = _OneFrame(rate)
        want = one.push(e) + one.flush()
        got = decode_pie(e, rate)
        _same(got, want)
        assert [g.bits for g in got[:3]] == [t[2] for t in truth[:3]]
        assert len(got) == 3 or got[3].bits != truth[3][2] or cut >= truth[3][1] - 3


def test_pulses_of_trigger_frames_are_not_low_rate_candidates():
    """At Tari 25 us and 0.4 MS/s every data pulse (PW 5 samples) looks like a delimiter to the
    low-rate gate; inside a valid trigger frame none is decoded by the low-rate path (they would
    cost a batch each and be skipped anyway), and the commands are those of the trigger path."""
    rate = 0.4e6
    seen = []

    class _Count(PieDecoder):
        def _lowrate_many(self, P, cands, final):
            seen.extend(cands)
            return super()._lowrate_many(P, cands, final)

    env, truth = _train(ALL * 2, rate, _timing(0.8, 25e-6), noise=0.03, seed=3)
    dec = _Count(rate)
    got = dec.push(env) + dec.flush()
    assert [g.bits for g in got] == [t[2] for t in truth]
    assert len(seen) == 0
    old = _TriggerOnly(rate)
    assert got == old.push(env) + old.flush()
