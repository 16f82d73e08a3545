"""No false reader commands from noise: commands without a CRC (QueryRep, QueryAdjust, ACK, NAK)
need their pulses' evidence against the frame's own measured noise (dsp.gen2.pie_evidence.frame_evidence)
to clear a false-alarm bound, besides the margin rule; the weakest commands still decode."""

import math
from fractions import Fraction

import numpy as np
import pytest

from benchmarks.gen2_commands import cell_rng, command_mix, make_capture, score
from dsp.gen2.pie import PieTiming
from dsp.gen2.pie_evidence import _t_log_sf, frame_evidence, range_quantile, search_nats
from sdr_reader.gen2.command_block import _NO_CRC, FALSE_ALARM_S, Gen2CommandBlock
from sdr_reader.runtime import Chunk
from sdr_reader.timebase import TimeAnchor


class _Block(Gen2CommandBlock):
    """The command block; also keeps the no-CRC records its evidence test dropped (those the
    margin rule alone emitted) in ``dropped``."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.out, self.dropped = [], []
        self._emit = lambda port, item: self.out.append(item)

    def _record(self, row, bits):
        thr = self.min_evidence
        self.min_evidence = -math.inf
        try:
            r = super()._record(row, bits)
        finally:
            self.min_evidence = thr
        if r is not None and r.crc_ok is None and r.name in _NO_CRC and not row[12] >= thr:
            self.dropped.append(r)
            return None
        return r


def _run(x, rate, chunk=65536):
    blk = _Block()
    fr = Fraction(rate).limit_denominator(1000)
    blk.start({"in": fr})
    anchor = TimeAnchor(0, fr)
    for s in range(0, x.size, chunk):
        blk.process("in", Chunk(x[s:s + chunk], s, anchor))
    blk.finish()
    return blk


def _carrier(rate, seconds, snr_db, seed):
    rng = np.random.default_rng(seed)
    n = int(rate * seconds)
    sig = 10 ** (-snr_db / 20) / np.sqrt(2)
    x = np.exp(1j * 0.4) + sig * (rng.standard_normal(n) + 1j * rng.standard_normal(n))
    return x.astype(np.complex64)


@pytest.mark.parametrize("rate,snr,seed", [(0.4e6, 8.0, 11), (0.5e6, 6.0, 12), (0.4e6, 12.0, 13)])
def test_carrier_only_streams_at_low_snr_give_no_command(rate, snr, seed):
    """10 s of carrier at low per-sample SNR: the margin rule alone lets QueryReps through at
    these rates (the trigger finds noise dips with PIE timing); with the evidence test none."""
    blk = _run(_carrier(rate, 10.0, snr, seed), rate)
    assert blk.out == []


def test_the_margin_rule_alone_reports_noise_commands():
    """The comparison above is not vacuous: over these streams the margin rule alone emits
    false no-CRC commands (the finding of benchmarks/gen2_commands.py --lowrate-margin)."""
    dropped = 0
    for rate, snr, seed in [(0.4e6, 8.0, 11), (0.5e6, 6.0, 12), (0.4e6, 12.0, 13)]:
        dropped += len(_run(_carrier(rate, 10.0, snr, seed), rate).dropped)
    assert dropped >= 1


def test_noise_only_gives_no_command():
    rng = np.random.default_rng(4)
    for rate in (0.4e6, 2e6):
        n = int(rate * 3.0)
        x = (0.1 * (rng.standard_normal(n) + 1j * rng.standard_normal(n))).astype(np.complex64)
        blk = _run(x, rate)
        assert blk.out == [] and blk.dropped == []


# cells of the benchmark table (benchmarks/gen2_commands.py, seed 1) whose weakest no-CRC
# commands the evidence test keeps: (rate, Tari, depth, SNR, model, decoded commands)
WEAK_CELLS = [(2e6, 25e-6, 0.8, 8.0, "area", 15), (0.4e6, 6.25e-6, 1.0, 12.0, "area", 11),
              (1e6, 12.5e-6, 0.8, 8.0, "area", 3), (0.4e6, 25e-6, 1.0, 8.0, "area", 5),
              (0.5e6, 6.25e-6, 1.0, 12.0, "fir", 17)]


@pytest.mark.parametrize("rate,tari,depth,snr,model,want", WEAK_CELLS)
def test_weakest_table_commands_still_decode(rate, tari, depth, snr, model, want):
    d1 = 1.5 if tari < 10e-6 else 2.0
    timing = PieTiming(tari_s=tari, data1_tari=d1, depth=depth, trcal_s=2.0 * tari * (1 + d1))
    rng = cell_rng(1, rate, tari, depth, snr, model)
    x, truth = make_capture(command_mix(50, rng), rate, timing, snr, rng, model=model)
    blk = _run(x, rate)
    ok, _flagged, false = score(blk.out, truth, blk.D, rate)
    assert ok == want and false == 0
    # nothing the margin rule alone decoded correctly was dropped by the evidence test
    assert score(blk.out + blk.dropped, truth, blk.D, rate)[0] == ok
    assert any(r.crc_ok is None for r in blk.out)          # the cell holds no-CRC commands


def test_evidence_of_a_known_frame_against_its_noise():
    """A QueryRep envelope at 20 dB has overwhelming evidence, the same placement on carrier
    noise none, and the value is the t tail less the placement count (cross-check); positions
    in envelope samples (1 MS/s: 1 us each)."""
    rng = np.random.default_rng(0)
    n = 2000
    carrier = 1.0 + 0.05 * rng.standard_normal(n)
    env = carrier.copy()
    # delimiter at 500 (12.5 samples), data-0 12.5, RTcal 37.5, bits 0,0,0,1 (data-1 25), PW 6.25
    tari, rtcal, pw, delim = 12.5, 37.5, 6.25, 12.5
    lens = [tari, rtcal, tari, tari, tari, rtcal - tari]
    ends = 500 + delim + np.cumsum(lens)
    pulses = [(500.0, 500 + delim)] + [(e - pw, e) for e in ends]
    grid = np.arange(n)
    for f, r in pulses:                           # area model: overlap of each sample with the pulse
        ov = np.clip(np.minimum(r, grid + 0.5) - np.maximum(f, grid - 0.5), 0, 1)
        env -= 0.9 * ov
    row = [500.0, float(ends[-1]), delim, tari, rtcal, math.nan, pw]
    ev, d = frame_evidence(env.astype(np.float32), 0, [row], ["0001"], 12.5, 150.0, detail=True)
    assert ev[0] > 100
    assert d["c"][0] == pytest.approx(1.0, abs=0.02) and d["sigma"][0] == pytest.approx(0.05, rel=0.25)
    z, k = d["z"][0], d["n_carrier"][0]
    assert ev[0] == pytest.approx(-_t_log_sf(z, k - 1.0) - d["search"][0])
    noise_ev = frame_evidence(carrier.astype(np.float32), 0, [row], ["0001"], 12.5, 150.0)
    assert noise_ev[0] < 0
    # frames longer than 18 bits carry a CRC: not measured
    assert math.isnan(frame_evidence(env.astype(np.float32), 0, [row], ["0" * 22], 12.5, 150.0)[0])


def test_t_tail_and_range_quantile():
    from scipy import stats
    for t, nu in [(3.0, 10.0), (8.0, 40.0), (20.0, 100.0)]:
        assert _t_log_sf(np.array([t]), np.array([nu]))[0] == pytest.approx(stats.t.logsf(t, nu), rel=1e-6)
    # far tail (underflow of the direct form): the leading term, still finite and decreasing
    far = _t_log_sf(np.array([1e7, 1e9]), np.array([100.0, 100.0]))
    assert np.all(np.isfinite(far)) and far[1] < far[0] < -600
    # the range of n Gaussian samples falls below q sigma with probability <= 1e-9
    q = range_quantile(100)
    r = np.ptp(np.random.default_rng(1).standard_normal((20000, 100)), axis=1)
    assert 1.5 < q < r.min()
    # the union bound never counts fewer placements than one per pulse
    assert search_nats(20, 25.0, 12.5, 12.5, 18, 75.0, False, 25.0) <= search_nats(20, 25.0, 12.5, 12.5)


def test_false_alarm_threshold_follows_the_envelope_rate():
    for rate in (0.4e6, 2e6, 10e6):
        blk = Gen2CommandBlock()
        blk.start({"in": Fraction(rate)})
        assert blk.min_evidence == pytest.approx(math.log(rate / blk.D * FALSE_ALARM_S))
