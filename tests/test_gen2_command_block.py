"""Gen2CommandBlock: records from IQ at any rate, chunk invariance, gaps."""

from fractions import Fraction

import numpy as np
import pytest

from dsp.gen2 import commands as C
from dsp.gen2.pie import PieTiming, pie_command_waveform
from sdr_reader.gen2.command_block import Gen2CommandBlock
from sdr_reader.runtime import Chunk
from sdr_reader.timebase import TimeAnchor

try:
    from tests.chunking import random_sizes
except ImportError:  # pragma: no cover
    random_sizes = None

CMDS = [C.Query(dr=8, m=4, trext=True, q=3, session=2, target="B"), C.QueryRep(2),
        C.Ack(0x3A5C), C.QueryAdjust(2, -1), C.Nak(), C.ReqRN(0x3A5C),
        C.Read(membank=2, wordptr=0, wordcount=6, rn16=0x3A5C), C.Select(target=2, action=4, mask="1" * 16)]


def make_iq(rate, tari=12.5e-6, blf=80e3, depth=0.85, noise=0.02, seed=0, cfo_phase=0.7):
    timing = PieTiming.with_blf(tari, 8, blf, depth=depth)
    parts, truth, pos = [], [], 0
    for c in CMDS:
        w = pie_command_waveform(c, rate, timing, lead_s=400e-6, tail_s=0.0)
        truth.append((pos + w.start, pos + w.end, c))
        parts.append(w.samples)
        pos += w.samples.size
    parts.append(np.ones(int(400e-6 * rate)))
    env = np.concatenate(parts)
    rng = np.random.default_rng(seed)
    x = 0.5 * env * np.exp(1j * cfo_phase) + noise * (rng.normal(size=env.size) + 1j * rng.normal(size=env.size))
    return x.astype(np.complex64), truth, timing


def run_block(x, rate, sizes, start=0, **kw):
    blk = Gen2CommandBlock(**kw)
    out = []
    blk._emit = lambda port, item: out.append(item)
    blk.start({"in": Fraction(rate)})
    anchor = TimeAnchor(0, Fraction(rate), t_s=0.0, utc=1.7e9)
    pos = 0
    for n in sizes:
        blk.process("in", Chunk(x[pos:pos + n], start + pos, anchor))
        pos += n
    blk.finish()
    return out


@pytest.mark.parametrize("rate", [400e3, 2e6, 4.4e6, 10e6])
def test_records_at_any_rate(rate):
    x, truth, timing = make_iq(rate)
    recs = run_block(x, rate, [x.size], start=0)
    assert [r.name for r in recs] == [c.NAME for _, _, c in truth]
    for r, (s, e, c) in zip(recs, truth):
        assert r.bits == C.bits_str(c.bits())
        tol = max(1.0, 0.5 * max(1, int(rate // 1e6)))
        assert abs(r.sample - s) <= tol + 0.5 and abs(r.end_sample - e) <= tol + 0.5
        assert r.time_s == pytest.approx(r.sample / rate) and r.utc == pytest.approx(1.7e9 + r.sample / rate)
        assert r.tari_s == pytest.approx(12.5e-6, rel=0.1) and r.rtcal_s == pytest.approx(37.5e-6, rel=0.05)
        if c.NAME in ("Query", "Select", "Read", "Req_RN"):
            assert r.crc_ok is True
    q = recs[0]
    assert q.field("DR") == 8.0 and q.field("M") == 4 and q.field("encoding") == "M4" and q.field("TRext") == 1
    assert q.field("Session") == 2 and q.field("Target") == "B" and q.field("Q") == 3
    assert q.trcal_s == pytest.approx(100e-6, rel=0.02) and q.field("BLF_hz") == pytest.approx(80e3, rel=0.02)
    assert q.field("T1_min_s") < q.field("T1_nom_s") < q.field("T1_max_s")
    assert recs[2].field("RN16") == 0x3A5C and recs[3].field("UpDn") == -1
    d = q.to_dict()
    assert d["type"] == "gen2_command" and d["fields"]["Q"] == 3
    # records are built without the dataclass __init__: they equal (and hash like) built ones
    from dataclasses import fields as dc_fields
    from sdr_reader.gen2.records import Gen2Command
    for r in recs:
        twin = Gen2Command(**{f.name: getattr(r, f.name) for f in dc_fields(Gen2Command)})
        assert r == twin and hash(r) == hash(twin) and r.to_dict() == twin.to_dict()
    from sdr_reader import records
    assert records._FAST_NAMES[Gen2Command] is not None     # the fast path is the one taken
    # the Query's link-timing fields are exactly dsp.gen2.timing's
    from dsp.gen2 import timing as T
    t = T.link_timing(8.0, q.rtcal_s, q.trcal_s)
    w0, w1 = T.reply_window(t, 20e-6)
    assert (q.field("BLF_hz"), q.field("FT"), q.field("T1_nom_s"), q.field("T1_min_s"), q.field("T1_max_s"),
            q.field("T2_max_s"), q.field("window_start_s"), q.field("window_end_s"), q.field("blf_in_spec")) == \
        (t.blf_hz, t.ft, t.t1_nom_s, t.t1_min_s, t.t1_max_s, t.t2_max_s, w0, w1, t.in_spec)


def test_chunk_invariance_including_empty_and_single_sample_chunks():
    rate = 3e6   # D = 3: envelope groups straddle chunk seams
    x, truth, _ = make_iq(rate, noise=0.03, seed=5)
    ref = run_block(x, rate, [x.size], start=7)
    assert len(ref) == len(CMDS)
    rng = np.random.default_rng(11)
    for trial in range(3):
        if random_sizes is not None:
            sizes = random_sizes(x.size, rng, max_chunk=9000)
        else:
            sizes = [int(v) for v in rng.integers(0, 9000, 100)]
            sizes.append(x.size - sum(sizes))
        assert run_block(x, rate, sizes, start=7) == ref
    assert run_block(x, rate, [1] * 500 + [x.size - 500], start=7) == ref


def test_gap_drops_the_cut_command_and_keeps_the_rest():
    rate = 2e6
    x, truth, _ = make_iq(rate)
    s1, e1, _ = truth[1]
    cut = int((s1 + e1) / 2)         # inside the QueryRep
    blk = Gen2CommandBlock()
    out = []
    blk._emit = lambda port, item: out.append(item)
    blk.start({"in": Fraction(rate)})
    anchor = TimeAnchor(0, Fraction(rate))
    blk.process("in", Chunk(x[:cut], 0, anchor))
    skip = 200
    blk.process("in", Chunk(x[cut + skip:], cut + skip, anchor, lost_before=skip))
    blk.finish()
    names = [r.name for r in out]
    assert names == ["Query"] + [c.NAME for c in CMDS[2:]]
    assert out[1].sample == pytest.approx(truth[2][0], abs=1.5)


def test_no_carrier_and_pure_noise_give_nothing():
    rng = np.random.default_rng(3)
    x = (0.01 * (rng.normal(size=300000) + 1j * rng.normal(size=300000))).astype(np.complex64)
    assert run_block(x, 2e6, [65536] * 4 + [300000 - 4 * 65536]) == []


def test_noisy_commands_at_80_percent_depth_with_long_data0_runs():
    """12 dB per-sample carrier SNR, 80 % depth: noise glitches inside highs must not break frames."""
    import benchmarks.gen2_commands as bench
    rng = np.random.default_rng(21)
    timing = PieTiming(tari_s=12.5e-6, depth=0.8, trcal_s=75e-6)
    cmds = bench.command_mix(50, rng)
    x, truth = bench.make_capture(cmds, 2e6, timing, 12.0, rng)
    recs, D = bench.run_block(x, 2e6)
    ok, flagged, false = bench.score(recs, truth, D)
    assert ok >= 45 and false == 0


def test_chunk_invariance_at_10_msps_with_batching():
    """D = 10 (one-pass group sums) and the envelope held in batches: records do not depend on
    the chunking nor on the batch length."""
    rate = 10e6
    x, truth, _ = make_iq(rate, noise=0.03, seed=8)
    ref = run_block(x, rate, [x.size], start=3)
    assert [r.name for r in ref] == [c.NAME for _, _, c in truth]
    rng = np.random.default_rng(4)
    sizes = [int(v) for v in rng.integers(1, 40000, 60)]
    sizes.append(max(0, x.size - sum(sizes)))
    assert run_block(x, rate, sizes, start=3) == ref
    assert run_block(x, rate, sizes, start=3, batch_s=0.0) == ref
    assert run_block(x, rate, [65536] * (x.size // 65536 + 1), start=3, batch_s=0.2) == ref


def test_records_leave_within_the_batch_latency():
    """A record is emitted at most batch_s (plus one chunk and the decoder's look-ahead) after
    its command's last sample arrived; the default batch stays 15 ms inside the reply block's
    history (which must still hold the command's reply window)."""
    from sdr_reader.gen2.reply_block import HISTORY_S
    rate = 2e6
    x, truth, _ = make_iq(rate)
    x = np.concatenate([x] * 6)
    blk = Gen2CommandBlock()
    emitted = []
    state = {"end": 0}
    blk._emit = lambda port, item: emitted.append((item, state["end"]))
    blk.start({"in": Fraction(rate)})
    anchor = TimeAnchor(0, Fraction(rate))
    n = 16384
    for s in range(0, x.size, n):
        state["end"] = min(x.size, s + n)
        blk.process("in", Chunk(x[s:s + n], s, anchor))
    state["end"] = x.size
    blk.finish()
    assert len(emitted) == 6 * len(CMDS)
    lag = max((arrived - r.end_sample) / rate for r, arrived in emitted[:-len(CMDS)])
    assert 0 < lag <= blk.batch_s + n / rate + 1e-3 < HISTORY_S
    assert blk.batch_s <= HISTORY_S - 0.015 + 1e-12


def _frame_iq(bits, rate=2e6, tari=12.5e-6):
    timing = PieTiming(tari_s=tari, depth=0.9)
    from dsp.gen2.pie import pie_waveform
    w = pie_waveform(bits, rate, timing, preamble=False, lead_s=300e-6, tail_s=300e-6)
    return (0.5 * w.samples).astype(np.complex64)


def test_frames_without_a_command_layout_are_dropped_unless_their_crc16_passes():
    from dsp.crc import crc16_gen2, int_to_bits
    garbage = "1011001"              # 7 bits: no Gen2 command has this length and prefix
    body = "11000011" + "0101" * 8 + "1111000011110000"     # an 8-bit-code command we do not parse
    b = C.as_bits(body)
    good = C.bits_str(np.concatenate([b, int_to_bits(crc16_gen2(b), 16)]))
    bad = good[:-1] + ("0" if good[-1] == "1" else "1")
    x = np.concatenate([_frame_iq(garbage), _frame_iq(good), _frame_iq(bad)])
    blk = Gen2CommandBlock()
    out = []
    blk._emit = lambda port, item: out.append(item)
    blk.start({"in": Fraction(2000000)})
    blk.process("in", Chunk(x, 0, TimeAnchor(0, Fraction(2000000))))
    blk.finish()
    assert [(r.name, r.bits, r.crc_ok) for r in out] == [("unknown", good, True)]
    assert out[0].field("code") == 0b11000011 and out[0].field("nbits") == len(good)
    assert blk.rejected["unknown"] == 2


def test_commands_without_crc_need_clear_symbols():
    """An ACK with a data-1 symbol near the data-0/data-1 pivot is not reported (it could be the
    wrong RN16); the same ACK with clean symbols is."""
    from dsp.gen2.pie import pie_edges
    rate, tari = 2e6, 12.5e-6
    timing = PieTiming(tari_s=tari, depth=0.9)
    bits = C.bits_str(C.Ack(0xA5A5).bits())

    def iq(squeeze):
        falls, rises = pie_edges(bits, timing, preamble=False)
        # shorten the first data-1 symbol by moving its pulse (and all later ones) earlier
        lengths = np.diff(rises[2:])
        first_one = int(np.argmax(lengths > 1.5 * tari))
        shift = np.zeros(rises.size)
        shift[3 + first_one:] = squeeze * tari
        falls, rises = falls - shift, rises - shift
        t = np.arange(int((rises[-1] + 600e-6) * rate)) / rate - 300e-6
        low = np.zeros(t.size, bool)
        for f, r in zip(falls, rises):
            low |= (t >= f) & (t < r)
        return (0.5 * np.where(low, 0.1, 1.0)).astype(np.complex64)

    res = {}
    for squeeze in (0.0, 0.42):
        blk = Gen2CommandBlock()
        out = []
        blk._emit = lambda port, item: out.append(item)
        blk.start({"in": Fraction(2000000)})
        blk.process("in", Chunk(iq(squeeze), 0, TimeAnchor(0, Fraction(2000000))))
        blk.finish()
        res[squeeze] = (out, blk.rejected["margin"])
    assert [r.bits for r in res[0.0][0]] == [bits] and res[0.0][1] == 0
    assert res[0.42][0] == [] and res[0.42][1] == 1
    # the decoder still returns the frame, with its margin: |1.58 - 1.5| / (3 - 2) Tari
    from dsp.gen2.pie import decode_pie
    cm = decode_pie(np.abs(iq(0.42)), rate)
    assert [c.bits for c in cm] == [bits] and cm[0].margin == pytest.approx(0.08, abs=0.03)
    assert decode_pie(np.abs(iq(0.0)), rate)[0].margin == pytest.approx(0.5, abs=0.03)


def test_non_finite_samples_do_not_poison_the_levels():
    """An inf sample (or NaN bursts) must not blank the carrier floor for the next 25 ms nor
    produce commands: it is ignored by the level statistics."""
    rate = 2e6
    x, truth, _ = make_iq(rate)
    names = [c.NAME for _, _, c in truth]
    n = x.size
    chunks = [65536] * (n // 65536 + 1)
    inf_before = np.where(np.arange(n) == 1000, np.inf, x).astype(np.complex64)
    inf_inside = np.where(np.arange(n) == int(truth[2][0]) + 40, np.inf, x).astype(np.complex64)
    for y in (inf_before, inf_inside):
        assert [r.name for r in run_block(y, rate, chunks)] == names
    bursts = np.where(np.arange(n) % 5000 < 50, np.nan, x).astype(np.complex64)
    recs = run_block(bursts, rate, chunks)
    sent = {C.bits_str(c.bits()) for _, _, c in truth}
    assert len(recs) >= len(truth) - 2 and all(r.bits in sent for r in recs)


def test_no_crc_margin_thresholds_of_the_two_decoder_paths():
    """Commands without CRC need margin >= min_margin (trigger path) or >= min_margin_lowrate
    (frames of the decoder's low-rate path, ``lowrate`` 1.0 in the row); CRC commands ignore both."""
    from sdr_reader.gen2.command_block import MIN_NO_CRC_MARGIN, MIN_NO_CRC_MARGIN_LOWRATE, _Clock

    def blk(**kw):
        b = Gen2CommandBlock(**kw)
        b.start({"in": Fraction(400000)})
        b._clock = _Clock(TimeAnchor(0, Fraction(400000)))
        return b

    def row(margin, lowrate):
        return [100.0, 130.0, 5.0, 2.5, 6.25, float("nan"), 1.25, 1.0, 0.1, 0.9, margin, lowrate, 1e3]

    rep = C.bits_str(C.QueryRep(1).bits())
    read = C.bits_str(C.Read(membank=3, wordptr=0, wordcount=1, rn16=0x1234).bits())
    assert MIN_NO_CRC_MARGIN == MIN_NO_CRC_MARGIN_LOWRATE == 0.2      # measured: lower lets noise in
    for lowrate in (0.0, 1.0):
        b = blk()
        assert b._record(row(0.19, lowrate), rep) is None and b.rejected["margin"] == 1
        assert b._record(row(0.21, lowrate), rep).name == "QueryRep"
        assert b._record(row(0.0, lowrate), read).crc_ok is True
    b = blk(min_margin_lowrate=0.1)
    assert b._record(row(0.15, 1.0), rep).name == "QueryRep"
    assert b._record(row(0.15, 0.0), rep) is None
    b = blk(min_margin=0.1)
    assert b._record(row(0.15, 0.0), rep).name == "QueryRep"
    assert b._record(row(0.15, 1.0), rep) is None
