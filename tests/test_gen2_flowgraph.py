"""End to end: the gen2 protocol module on the bundled capture and on small simulated captures."""

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from drivers.capture import open_capture
from drivers.simulator.gen2_capture import Gen2SimConfig, TagModel, simulate_inventory
from drivers.sigmf import write_sigmf
from flowgraphs import gen2_reader
from sdr_reader.runtime import Chunk
from sdr_reader.timebase import TimeAnchor
from tests.sources import ArraySource

DEMO = Path(__file__).resolve().parents[1] / "captures" / "gen2_demo"


def _args(**kw):
    p = argparse.ArgumentParser()
    gen2_reader.add_arguments(p)
    a = p.parse_args([])
    for k, v in kw.items():
        setattr(a, k, v)
    return a


def _run(source, **kw):
    out = []
    fg = gen2_reader.build(source, _args(**kw), out.append)
    fg.run()
    return out


def test_demo_capture_decodes_every_epc_with_phase_and_sample():
    truth = json.loads(Path(str(DEMO) + ".truth.json").read_text())
    recs = _run(open_capture(str(DEMO) + ".sigmf-meta"), commands=True)
    reads = [r for r in recs if r.TYPE == "gen2"]
    epcs = [r for r in reads if r.kind == "epc" and r.epc]
    want = [r for r in truth["replies"] if r["kind"] == "epc"]
    assert len(epcs) == len(want) == 14
    by_sample = {w["sample"]: w for w in want}
    for r in epcs:
        w = min(by_sample.values(), key=lambda w: abs(w["sample"] - r.sample))
        assert abs(w["sample"] - r.sample) <= 1
        assert r.epc == w["epc"] and r.crc_ok and not r.collided and r.status == "ok"
        assert abs(np.angle(np.exp(1j * (r.phase_rad - w["phase_rad"])))) < 0.1
        assert abs(r.rssi_dbfs - w["rssi_dbfs"]) < 0.5
        assert abs(r.t1_s - w["t1_s"]) < 2e-6 and abs(r.blf_hz / w["blf_hz"] - 1) < 0.005
        assert r.encoding == "FM0" and r.time_s == pytest.approx(r.sample / 2e6)
    rn16_true = {w["sample"]: w["rn16"] for w in truth["replies"] if w["kind"] == "rn16" and not w["collided"]}
    rn16 = [r for r in reads if r.kind == "rn16" and r.rn16]
    assert len(rn16) >= len(rn16_true) - 1
    for r in rn16:
        s = min(rn16_true, key=lambda s: abs(s - r.sample))
        assert rn16_true[s] == r.rn16
    # collided RN16 slots are never reported as an RN16; status says why a read is not valid
    assert all(r.status == "collided" for r in reads if r.collided)
    assert all(r.status == "ok" for r in rn16)
    assert any(r.status == "collided" for r in reads)
    coll = [w for w in truth["replies"] if w["collided"]]
    for w in coll:
        assert not any(abs(r.sample - w["sample"]) < 5 and r.rn16 == w["rn16"] and not r.collided for r in rn16)
    assert sum(1 for r in recs if r.TYPE == "gen2_command") == len(truth["commands"])
    s = gen2_reader.Summary()
    for r in recs:
        s.add(r)
    text = s.text()
    for t in truth["tags"]:
        assert t["epc"] in text


def test_chunking_does_not_change_the_reads():
    cfg = Gen2SimConfig(q=1, ebn0_db=16)
    tags = [TagModel(epc="E2801160600002040A1B2C3D", h=0.01 * np.exp(1j), blf_error=0.02),
            TagModel(epc="300833B2DDD9014000000000", h=0.008 * np.exp(2j), blf_error=-0.03)]
    x, truth = simulate_inventory(cfg, tags, 2, np.random.default_rng(3))
    base = [(r.sample, r.epc, r.rn16, round(r.phase_rad, 9)) for r in _run(ArraySource(x, 2e6)) if r.TYPE == "gen2"]
    rng = np.random.default_rng(4)
    sizes = rng.integers(1, 30000, 1000)
    odd = [(r.sample, r.epc, r.rn16, round(r.phase_rad, 9))
           for r in _run(ArraySource(x, 2e6, chunk=lambda k: int(sizes[k % 1000]))) if r.TYPE == "gen2"]
    assert base == odd
    assert sum(1 for b in base if b[1]) == sum(1 for w in truth["replies"] if w["kind"] == "epc")


def test_miller_trext_capture_with_gain_calibration(tmp_path):
    cfg = Gen2SimConfig(m=4, trext=True, q=0, ebn0_db=15, blf_hz=80e3, tari_s=12.5e-6)
    tags = [TagModel(epc="AAAA5555", h=0.02 * np.exp(0.5j), blf_error=0.05)]
    x, truth = simulate_inventory(cfg, tags, 2, np.random.default_rng(8))
    write_sigmf(tmp_path / "m4", x, 2e6, center_freq=915e6, datatype="ci16_le")
    recs = _run(open_capture(str(tmp_path / "m4.sigmf-meta")), gen2_gain_db=-20.0)
    epcs = [r for r in recs if r.TYPE == "gen2" and r.epc]
    assert len(epcs) == 2 and all(r.epc == "AAAA5555" and r.encoding == "M4" and r.trext for r in epcs)
    assert all(r.rssi_dbm == pytest.approx(r.rssi_dbfs - 20.0) and r.freq_hz == 915e6 for r in epcs)


def test_cut_by_end_of_file_no_carrier_and_clipping():
    cfg = Gen2SimConfig(q=0, ebn0_db=20)
    tags = [TagModel(epc="E2801160600002040A1B2C3D", h=0.01)]
    x, truth = simulate_inventory(cfg, tags, 1, np.random.default_rng(9))
    epc = [w for w in truth["replies"] if w["kind"] == "epc"][0]
    cut = x[: epc["sample"] + 2000]
    recs = _run(ArraySource(cut, 2e6))
    assert not any(r.TYPE == "gen2" and (r.epc or r.status == "ok") and r.kind == "epc" for r in recs)
    assert any(r.TYPE == "warning" and r.code == "reply_truncated" for r in recs)
    rng = np.random.default_rng(1)
    noise = (1e-5 * (rng.standard_normal(50000) + 1j * rng.standard_normal(50000))).astype(np.complex64)
    recs = _run(ArraySource(noise, 2e6))
    assert [r.code for r in recs if r.TYPE == "warning"] == ["no_carrier"]
    clipped = np.clip(x.real * 3, -1, 1) + 1j * x.imag
    recs = _run(ArraySource(clipped.astype(np.complex64), 2e6))
    assert any(r.TYPE == "health" and r.event == "clipping" for r in recs)


def test_bad_options_are_input_errors():
    from sdr_reader.errors import InputError
    src = ArraySource(np.zeros(10, np.complex64), 2e6)
    for kw in ({"gen2_pfa": 2.0}, {"gen2_blf_range": 0.9}, {"gen2_link": "X:1"}, {"gen2_latency": 0.01},
               {"gen2_latency": float("nan")}):
        with pytest.raises(InputError):
            gen2_reader.build(src, _args(**kw), lambda r: None)


# --------------------------------------------------------------------------- reply block internals
def _reads(recs):
    return [(r.sample, r.kind, r.epc, r.rn16, r.status, r.phase_rad, r.rssi_dbfs, r.snr_db, r.blf_hz, r.t1_s)
            for r in recs if r.TYPE == "gen2"]


def test_reads_do_not_depend_on_drain_interval_chunking_or_command_latency(monkeypatch):
    """Windows are decoded once closed by the next command (or HISTORY_S past their end), so
    the per-window decoder gives bit-identical reads whatever the drain interval, chunk sizes
    and the command decoder's batching; and an empty QueryRep slot never yields a read (a
    window decoded before its closing Query was reported used to run into that Query and
    report a 'collided' RN16 at the reader's level)."""
    from sdr_reader.gen2 import command_block, reply_block

    cfg = Gen2SimConfig(q=0, ebn0_db=15, closing_rep=True)
    tags = [TagModel(epc="3034257BF7194E4000001A85", h=0.01 * np.exp(0.7j), h0=0.004, blf_error=0.02)]
    x, truth = simulate_inventory(cfg, tags, 24, np.random.default_rng(21))
    runs = []
    for drain_s, chunk, batch_s in ((0.0, 65536, None), (0.08, 65536, None), (0.05, 7777, 0.02), (0.1, 100000, 0.1)):
        monkeypatch.setattr(reply_block, "DRAIN_S", drain_s)
        if batch_s is not None:
            monkeypatch.setattr(command_block, "BATCH_S", batch_s)
        recs = _run(ArraySource(x, 2e6, chunk=chunk), gen2_no_batch=True, commands=True)
        runs.append(recs)
        monkeypatch.undo()
    base = _reads(runs[0])
    assert len([r for r in base if r[2]]) == sum(1 for w in truth["replies"] if w["kind"] == "epc")
    for recs in runs[1:]:
        assert _reads(recs) == base
    cmds = [r for r in runs[1] if r.TYPE == "gen2_command"]
    reads = [r for r in runs[1] if r.TYPE == "gen2"]
    for c, nxt in zip(cmds, cmds[1:]):
        if c.name == "QueryRep":
            assert not any(c.end_sample <= r.sample < nxt.sample for r in reads)


def test_batched_reads_keep_their_content_across_drain_intervals(monkeypatch):
    """Batched decoding: the same reads (sample, kind, EPC/RN16, status) at any drain
    interval; figures agree to the kernel's convergence tolerance."""
    from sdr_reader.gen2 import reply_block

    cfg = Gen2SimConfig(q=1, ebn0_db=14)
    tags = [TagModel(epc="E2801160600002040A1B2C3D", h=0.01 * np.exp(1j), blf_error=0.02),
            TagModel(epc="300833B2DDD9014000000000", h=0.008 * np.exp(2j), blf_error=-0.03)]
    x, _ = simulate_inventory(cfg, tags, 6, np.random.default_rng(5))
    out = []
    for drain_s in (0.0, 0.08):
        monkeypatch.setattr(reply_block, "DRAIN_S", drain_s)
        out.append(_reads(_run(ArraySource(x, 2e6))))
    a, b = out
    assert [r[:5] for r in a] == [r[:5] for r in b] and len(a) > 10
    for ra, rb in zip(a, b):
        assert abs(np.angle(np.exp(1j * (ra[5] - rb[5])))) < 1e-3 and abs(ra[8] / rb[8] - 1) < 1e-4


def test_pooled_noise_reference_equals_pool_noise_stats_exactly():
    from dsp.gen2.reply import NoiseStats, pool_noise_stats
    from sdr_reader.gen2.reply_block import NOISE_GAPS, _pool_rows

    rng = np.random.default_rng(2)
    st = []
    for k in range(40):
        n = int(rng.choice([8, 200, 371, 372, 1000]))
        var = float(rng.uniform(1e-6, 1e-4)) if k % 9 else float("nan")
        bv = float(rng.uniform(1e-5, 1e-3)) if k % 4 else float("nan")
        st.append(NoiseStats(var, bv, float(rng.uniform(24, 26)), n))
    for first in (0, 3, 8, 39):
        got = _pool_rows(np.array([s.var for s in st]), np.array([s.block_var for s in st]),
                         np.array([s.block_len for s in st]), np.array([s.n for s in st]), first)
        for k, g in zip(range(first, len(st)), got):
            want = pool_noise_stats(st[max(0, k - NOISE_GAPS + 1):k + 1])
            for a, b in zip((g.var, g.block_var, g.block_len, g.n), (want.var, want.block_var, want.block_len, want.n)):
                assert (a == b) or (np.isnan(a) and np.isnan(b))


def test_sample_store_views_across_chunks():
    from sdr_reader.gen2.reply_block import _SampleStore

    rng = np.random.default_rng(0)
    x = (rng.standard_normal(5000) + 1j * rng.standard_normal(5000)).astype(np.complex64)
    st = _SampleStore()
    st.restart(100)
    i = 0
    for n in (700, 1, 1300, 999, 2000, 1000):
        st.append(x[i:i + n])
        i += n
    assert (st.start, st.end) == (100, 5100)
    for a, b in ((100, 101), (150, 5100), (799, 801), (801, 2002), (2000, 4999)):
        assert np.array_equal(st.view(a, b), x[a - 100:b - 100])
    assert st.view(150, 700).base is not None           # inside one chunk: a view, no copy
    st.trim(2102)                  # drops the whole chunks that end at or before it
    assert st.start == 2101 and np.array_equal(st.view(2101, 5100), x[2001:])
    st.trim(2100)                  # never un-drops
    assert st.start == 2101


def test_record_figures_equal_the_decode_properties():
    from dsp.gen2.reply import ReplyDecode
    from sdr_reader.gen2.reply_block import _h_figures

    rng = np.random.default_rng(3)
    for t in range(3000):
        h = complex(*(rng.standard_normal(2) * 10 ** rng.uniform(-4, 0, 2)))
        h = {0: 0j, 1: complex("nan"), 2: complex(-1e-3, -0.0)}.get(t % 400, h)
        nv = float(10 ** rng.uniform(-9, -3)) if t % 50 else float("nan")
        r = ReplyDecode(status="ok", kind="rn16", encoding="FM0", trext=False, h=h, noise_var=nv)
        for a, b in zip((r.phase_rad, r.rssi_dbfs, r.snr_db), _h_figures(h, nv)):
            assert a == b or (np.isnan(a) and np.isnan(b))


def test_flowgraph_refuses_command_batching_beyond_the_reply_history(monkeypatch):
    from sdr_reader.gen2 import reply_block

    class LateCommands(gen2_reader.Gen2CommandBlock):
        def __init__(self, **kw):
            super().__init__(**kw)
            self.batch_s = reply_block.HISTORY_S

    # the default batching fits
    gen2_reader.build(ArraySource(np.zeros(10, np.complex64), 2e6), _args(), lambda r: None).run()
    monkeypatch.setattr(gen2_reader, "Gen2CommandBlock", LateCommands)
    fg = gen2_reader.build(ArraySource(np.zeros(10, np.complex64), 2e6), _args(), lambda r: None)
    h = reply_block.HISTORY_S
    with pytest.raises(ValueError, match=f"trail its samples by {h + 1e-3:g} s .* holds only {h:g} s of history"):
        fg.run()


# --------------------------------------------------------------------------- carrier monitor
class _FullRateMonitor(gen2_reader.CarrierMonitor):
    """Reference: |x| of every sample, np.median, and the drop-out runs of the whole chunk."""

    def process(self, port, chunk):
        x = chunk.data
        if len(x) == 0:
            return
        if chunk.lost_before:
            self.reset()
        rate = float(chunk.rate)
        n_clip = int(np.count_nonzero(np.abs(x.view(np.float32)) >= self.clip_level))
        if n_clip:
            self.emit("out", ("clipping", chunk.start, n_clip))
        a = np.abs(x)
        med = float(np.median(a[::gen2_reader.MEDIAN_STRIDE] if len(a) >= 4096 * gen2_reader.MEDIAN_STRIDE else a))
        on = med >= self.carrier_min
        if on != self._carrier:
            if not on:
                self.emit("out", ("no_carrier", chunk.start, med))
            elif self._carrier is False:
                self.emit("out", ("carrier_back", chunk.start, med))
            self._carrier = on
        if not on:
            return
        self._level = med if self._level is None else 0.9 * self._level + 0.1 * med
        self._track_runs(chunk, gen2_reader._runs(a < self.dropout_frac * self._level), len(x),
                         int(self.dropout_s * rate), rate)


def _monitor_events(cls, x, sizes, rate=2e6):
    mon = cls()
    out = []

    def emit(port, r):
        if isinstance(r, tuple):
            out.append(r)
        elif r.TYPE == "health":
            out.append(("clipping", r.sample, int(r.detail.split()[0])))
        elif r.code in ("no_carrier", "carrier_back"):
            out.append((r.code, r.sample, float(r.message.split("= ")[1].split()[0])))
        else:
            out.append((r.code, r.sample, r.message))

    mon._emit = emit
    anchor = TimeAnchor(0, rate)
    i = k = 0
    while i < len(x):
        n = int(sizes[k % len(sizes)])
        mon.process("in", Chunk(x[i:i + n], i, anchor))
        i, k = i + n, k + 1
    return out


@pytest.mark.parametrize("rate", [2e6, 4e5])
def test_carrier_monitor_matches_a_full_rate_scan(rate):
    """Strided screening (2 MS/s) and the filtered full-rate scan (400 kS/s) find exactly the
    drop-outs (and clipping, carrier on/off) a scan of every sample finds: at 2 MS/s runs of
    5 us .. 35 ms, some just at the 50 us limit (at 400 kS/s 25 us .. 175 ms, the limit at
    20 samples), some across chunk boundaries, chunks of 1000 .. 100000 samples."""
    rng = np.random.default_rng(11)
    at = int(round(50e-6 * rate))                  # samples in dropout_s
    n_drop = 0
    for trial in range(16):
        N = 300000
        x = (0.5 + 0.02 * (rng.standard_normal(N) + 1j * rng.standard_normal(N))).astype(np.complex64)
        for _ in range(int(rng.integers(3, 12))):
            s = int(rng.integers(0, N))
            L = int(rng.choice([10, 19, at - 1, at, at + 1, at + 2, at + 3, 110, 300, 5000, 70000]))
            x[s:s + L] *= rng.choice([0.0, 0.05, 0.19])
        if trial % 4 == 0:
            x[1000:1100] = 1.0
        if trial == 5:
            x[100000:200000] = 0
        sizes = [65536] if trial % 2 else rng.choice([65536, 32768, 40000, 100000, 1000, 33333], size=40)
        want = _monitor_events(_FullRateMonitor, x, sizes, rate)
        got = _monitor_events(gen2_reader.CarrierMonitor, x, sizes, rate)
        assert [(c, s) for c, s, _ in got] == [(c, s) for c, s, _ in want]
        for (c, _, a), (_, _, b) in zip(got, want):
            if c in ("no_carrier", "carrier_back"):
                assert abs(a - b) <= 1e-3 * abs(b)        # printed with 3 digits
            elif c == "clipping":
                assert a == b
        n_drop += sum(1 for c, _, _ in want if c == "carrier_dropout")
    assert n_drop > 30


def test_carrier_median_equals_numpy_median():
    rng = np.random.default_rng(4)
    for t in range(500):
        m = int(rng.integers(2, 400))
        a = np.abs((rng.standard_normal(m) + 1j * rng.standard_normal(m)).astype(np.complex64))
        if t % 3 == 0:
            a = np.round(a, 1)
        if t % 40 == 0:
            a[int(rng.integers(0, m))] = np.nan
        want, got = np.median(a), gen2_reader._median_f32(a)
        assert (np.isnan(want) and np.isnan(got)) or (want == got and got.dtype == want.dtype)


def test_sample_gap_flushes_complete_windows_and_flags_the_cut_one():
    """At a chunk with lost_before, every window complete before the gap is decoded (as in the
    gap-free run), the window the gap cuts yields one reply_truncated warning, and decoding
    resumes after the gap."""
    cfg = Gen2SimConfig(q=0, ebn0_db=15, closing_rep=True)
    tags = [TagModel(epc="3034257BF7194E4000001A85", h=0.01 * np.exp(0.7j), h0=0.004, blf_error=0.02)]
    x, _ = simulate_inventory(cfg, tags, 12, np.random.default_rng(21))
    cut, lost = 70000, 3000

    class GapSource(ArraySource):
        def chunks(self):
            anchor = TimeAnchor(0, self.rate)
            for i in range(0, cut, 65536):
                yield Chunk(self.x[i:min(i + 65536, cut)], i, anchor)
            for k, i in enumerate(range(cut + lost, len(self.x), 65536)):
                yield Chunk(self.x[i:i + 65536], i, anchor, lost if k == 0 else 0)

    full = [(r.sample, r.epc, r.rn16) for r in _run(ArraySource(x, 2e6)) if r.TYPE == "gen2"]
    recs = _run(GapSource(x, 2e6))
    reads = [(r.sample, r.epc, r.rn16) for r in recs if r.TYPE == "gen2"]
    assert [r for r in reads if r[0] < cut - 12000] == [r for r in full if r[0] < cut - 12000]
    warns = [r for r in recs if r.TYPE == "warning" and r.code == "reply_truncated"]
    assert len(warns) == 1 and cut - 12000 < warns[0].sample < cut
    assert sum(1 for r in reads if r[0] > cut + lost and r[1]) >= 5


def _one_tag_rounds(n_rounds=40):
    """40 rounds Query -> RN16 -> ACK -> EPC -> QueryRep of one tag at 2 MS/s (80 reads)."""
    cfg = Gen2SimConfig(q=0, ebn0_db=15, closing_rep=True)
    tags = [TagModel(epc="3034257BF7194E4000001A85", h=0.01 * np.exp(0.7j), h0=0.004, blf_error=0.02)]
    return simulate_inventory(cfg, tags, n_rounds, np.random.default_rng(22))[0]


def _reads_with_lags(x, source_cls=ArraySource, **kw):
    """(flowgraph, [(lag s, read)]): each read with how far the stream had got (end of the
    chunk being processed) past the read's first sample when the read left."""
    pos = [0]

    class Tracking(source_cls):
        def chunks(self):
            for c in super().chunks():
                pos[0] = c.end
                yield c

    got = []
    fg = gen2_reader.build(Tracking(x, 2e6), _args(**kw),
                           lambda r: got.append(((pos[0] - r.sample) / 2e6, r)) if r.TYPE == "gen2" else None)
    return fg, got


def _reply_block_of(fg):
    return [b for b in fg.blocks if isinstance(b, gen2_reader.Gen2ReplyBlock)][0]


def test_read_latency_is_bounded_by_drain_interval_and_history():
    from sdr_reader.gen2 import reply_block

    fg, got = _reads_with_lags(_one_tag_rounds())
    fg.run()
    lags = [lag for lag, _ in got]
    bound = reply_block.DRAIN_S + reply_block.HISTORY_S + 65536 / 2e6
    assert len(lags) == 80 and max(lags[:-8]) < bound        # the last ones leave at the end of the data


def test_latency_option_bounds_read_delay_and_keeps_the_reads():
    """--gen2-latency: every read leaves within the bound (plus a chunk and the window's tail
    after the reply's first sample), with the same reads as the default (throughput) setting;
    a live source gets LIVE_LATENCY_S unless the option says otherwise."""
    x = _one_tag_rounds()
    fg, default = _reads_with_lags(x)
    fg.run()
    fg, fast = _reads_with_lags(x, gen2_latency=0.08)
    rep = _reply_block_of(fg)
    assert rep.history + rep.drain_s == pytest.approx(0.08)
    fg.run()
    assert [_reads([r]) for _, r in fast] == [_reads([r]) for _, r in default]
    assert len(fast) == 80
    reply_tail = 0.006                      # window end - reply start: EPC-96 at 40 kHz + T1
    assert max(lag for lag, _ in fast[:-8]) < 0.08 + 65536 / 2e6 + reply_tail
    assert max(lag for lag, _ in default[:-8]) > 0.2       # the default batches far longer

    class Live(ArraySource):
        live = True

    fg, _ = _reads_with_lags(x[:1000], Live)
    assert sum(_reply_block_of(fg).history_s.values()) + _reply_block_of(fg).drain_s == \
        pytest.approx(gen2_reader.LIVE_LATENCY_S)
    fg, _ = _reads_with_lags(x[:1000], Live, gen2_latency=0.5)
    assert _reply_block_of(fg).history + _reply_block_of(fg).drain_s == pytest.approx(0.5)


def _warnings(recs, *codes):
    return [r for r in recs if r.TYPE == "warning" and r.code in codes]


def test_a_wrong_sample_rate_gets_one_out_of_spec_warning_not_silence():
    """The 2 MS/s capture labelled 7.77 MS/s: its commands look 3.9x too short for Gen2, so
    none decodes; one commands_out_of_spec warning names the rate at which a 25 us Tari (the
    capture's) fits, within 5 %. At the right rate: no such warning."""
    x = _one_tag_rounds(40)
    assert not _warnings(_run(ArraySource(x, 2e6)), "no_commands", "commands_out_of_spec")
    recs = _run(ArraySource(x, 7.77e6))
    assert not [r for r in recs if r.TYPE == "gen2"]
    (w,) = _warnings(recs, "no_commands", "commands_out_of_spec")
    assert w.code == "commands_out_of_spec"
    est = float(w.message.split("a 25 us Tari ")[1].split()[0])
    assert est == pytest.approx(2e6, rel=0.05)


def test_carrier_without_commands_gets_one_no_commands_warning_after_a_second():
    rng = np.random.default_rng(5)
    n = int(1.3 * 2e6)
    x = (0.5 + 0.005 * (rng.standard_normal(n) + 1j * rng.standard_normal(n))).astype(np.complex64)
    (w,) = _warnings(_run(ArraySource(x, 2e6)), "no_commands", "commands_out_of_spec")
    assert w.code == "no_commands" and 1.0 <= w.time_s <= 1.0 + gen2_reader.FILE_LATENCY_S
    assert not _warnings(_run(ArraySource(x[:40000], 2e6)), "no_commands")      # 20 ms: too short to say


def test_link_from_query_takes_the_first_value_of_each_key():
    """DR, M and TRext: the first occurrence of each field wins (as ``Record.field``); a Query
    without M gives no link; BLF = DR / TRcal."""
    from sdr_reader.gen2.records import Gen2Command
    from sdr_reader.gen2.reply_block import link_from_query

    def q(fields, trcal=200e-6):
        return Gen2Command(sample=0, time_s=0.0, name="Query", fields=tuple(fields), crc_ok=True,
                           rtcal_s=75e-6, trcal_s=trcal)

    link = link_from_query(q([("start_pos", 1.0), ("DR", 64 / 3), ("M", 4), ("TRext", 1), ("M", 1),
                              ("DR", 8.0), ("TRext", 0)]))
    assert link.encoding == "M4" and link.trext is True and link.dr == 64 / 3
    assert abs(link.blf_hz - (64 / 3) / 200e-6) < 1e-9
    link = link_from_query(q([("TRext", 0), ("M", 2), ("DR", 0)], trcal=100e-6))   # raw DR bit 0 -> 8
    assert link.encoding == "M2" and link.trext is False and link.blf_hz == 8.0 / 100e-6
    assert link_from_query(q([("DR", 8.0), ("TRext", 0)])) is None
    assert link_from_query(q([("DR", 8.0), ("M", 1), ("TRext", 0)], trcal=None)) is None


@pytest.mark.parametrize("rate", [1e6, 4e5])
def test_windows_closed_by_a_command_end_before_its_carrier_falls(rate, monkeypatch):
    """Each empty QueryRep window (the round's closing QueryRep; the next Query follows
    400 us later) ends before the Query's delimiter starts to fall: its samples hold carrier
    only, so the batch finds no reply in it (before the close guard, at 1 MS/s a third of them
    were taken for a reply cut by the Query and decoded twice, one by one). With the search's
    wide exact stage at 400 kS/s (batch.EXACT_DRS_LOW) no window at all goes to the
    per-window decoder. Every EPC is still read, with no warning."""
    from sdr_reader.gen2 import reply_block
    cfg = Gen2SimConfig(q=0, ebn0_db=15, closing_rep=True, rate=rate)
    tags = [TagModel(epc="3034257BF7194E4000001A85", h=0.01 * np.exp(0.7j), h0=0.004, blf_error=0.02)]
    x, _ = simulate_inventory(cfg, tags, 20, np.random.default_rng(5))
    one_by_one = []
    real = reply_block.Gen2ReplyBlock._decode_one

    def spy(self, v, *a, **k):
        one_by_one.append(v.cmd.name)
        return real(self, v, *a, **k)
    monkeypatch.setattr(reply_block.Gen2ReplyBlock, "_decode_one", spy)
    recs = _run(ArraySource(x, rate))
    reads = [r for r in recs if r.TYPE == "gen2"]
    assert sorted(r.epc for r in reads if r.epc) == ["3034257BF7194E4000001A85"] * 20
    assert all(r.crc_ok for r in reads if r.epc)
    assert not [r for r in recs if r.TYPE == "warning" and r.code.startswith("reply")]
    assert one_by_one == []
