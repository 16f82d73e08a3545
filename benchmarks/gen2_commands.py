"""Reader-command decoding success vs modulation depth, Tari, sample rate and noise.

Each configuration sends ``--commands`` (default 50) reader commands through the product
path (complex IQ with a random carrier phase and complex white noise ->
``sdr_reader.gen2.command_block.Gen2CommandBlock``, fed in 65536-sample chunks) and counts
the commands decoded with exactly the transmitted bits, at the right place (start within
2 input samples + 1 envelope sample + 3 us), the other records flagged by a failing CRC, and
the *false* ones: other records reported as valid (wrong bits, invented commands). Half
the commands hold long runs of data-0 (ACK with RN16 0x0000, Select with a 32-bit all-zero
mask, Query with Q=0), which is what defeats a gate whose threshold is a fixed fraction of a
running level (the reference reader decodes 40 of 50 such commands at 80 % depth, issue 3).

``snr_db`` is the per-sample carrier SNR at the input rate: |carrier|^2 / E|noise|^2.

``model``: "area" rows hold ideal edges integrated by each sample's hold (the mean envelope of
its interval); rows where PW spans fewer than 2.5 envelope samples (``PW smp``: Tari 6.25 us
at 0.4 and 0.5 MS/s, PW 1.25 and 1.56 samples) are repeated with "fir", the envelope
synthesised at 8x the rate and band-limited by a decimating SDR's anti-alias FIR (Hamming
windowed sinc, 8 output samples long, passband 0.8 Nyquist), so the decoder is not tuned to
one sampling model. At such PW the Schmitt trigger misses pulses (no sample of a 1.25-sample
pulse need reach its fall level), so these frames come from the decoder's low-rate path
(``PieDecoder._lowrate``: pulse masses and centres from the cumulative deficit, each symbol
an ML choice between data-0 and data-1 on the sample model, edge smoothing fitted on the
preamble). At 20 dB they decode like the wider pulses; at 12 dB a 1.25-sample pulse carries
too little energy for most 20-80-bit commands to arrive without a bit error (and commands
without CRC need a clear margin), so those cells stay low. Every cell has 0 false records.

The first speed table runs the block alone on the 1 tag and 4 tags captures of
benchmarks/gen2_speed.py (the budget of issue 3: <= 1 ms CPU per 0.22 s, i.e. >= 200x real
time). The second gives x real time (signal seconds per CPU second of the block, one core) at
0.4, 2 and 10 MS/s for a carrier-only stream, an inventory-like stream (simulated inventory
with FM0 tag replies, ~400 commands/s) and a dense command stream (~1500 commands/s, Tari
12.5 us); at 0.4 MS/s also the dense stream at Tari 6.25 us, whose commands all take the
low-rate path (decoded together per decoder call: ~0.08 ms of CPU per command, most of it
~80 steps of array operations over all frames of a call; was ~1 ms one frame at a time).

``--lowrate-margin`` measures the no-CRC margin rule for the low-rate path's frames: decoded
commands of the table's low-rate cells and false records of other noisy (8-12 dB) low-rate
streams, noise-only and carrier-only envelopes, for thresholds 0.05-0.2 (the block uses 0.2;
frames the evidence test drops are not counted).

``--false`` (also part of the full and --quick runs) gives the false-command tables: records
per minute of carrier-only stream at per-sample SNR 6-20 dB and of noise-only stream, at 0.4,
0.5, 1, 2 and 10 MS/s (20 s per cell, 6 s at 10 MS/s: 8.6 min in all; --quick 2 s / 1 s), and
false records among noisy (8-12 dB) command streams (300 commands per cell), each named with
its command and decoder path, beside what the no-CRC margin rule alone emitted (the rule before
the evidence test of ``dsp.gen2.pie_evidence.frame_evidence``). Measured (seed 1): 0 false records with
the evidence test, 32 with the margin rule alone (QueryReps, 31 from the trigger path, all at
0.4-2 MS/s); command streams: 0 false (1 with the margin rule alone), 4702/10800 decoded, 10
fewer than the margin rule alone (0.5-1 MS/s, Tari 6.25 us, 8-12 dB: pulses of 1.5-3 samples
whose evidence does not clear the one-per-hour bound). In the main table the evidence test
costs 7 commands of the weakest cells (QueryReps/ACKs at 0.5-1 MS/s, Tari 6.25 us, 8-12 dB,
and one at 0.5 MS/s Tari 12.5 us 8 dB).

    python benchmarks/gen2_commands.py                  # full tables
    python benchmarks/gen2_commands.py --quick          # fewer configurations, shorter streams
    python benchmarks/gen2_commands.py --speed          # speed tables only
    python benchmarks/gen2_commands.py --lowrate-margin # the margin study only (~2 min)
    python benchmarks/gen2_commands.py --false          # the false-command tables only (~2 min)
"""

import argparse
import math
import sys
import time
from fractions import Fraction
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dsp.gen2 import commands as C  # noqa: E402
from dsp.gen2.pie import LOW_PW, PieTiming, pie_command_waveform  # noqa: E402
from sdr_reader.gen2.command_block import _NO_CRC, Gen2CommandBlock  # noqa: E402
from sdr_reader.runtime import Chunk  # noqa: E402
from sdr_reader.timebase import TimeAnchor  # noqa: E402


def command_mix(n, rng):
    out = []
    for i in range(n):
        k = i % 6
        if k == 0:
            out.append(C.Ack(0x0000))
        elif k == 1:
            out.append(C.Select(target=4, action=0, membank=1, pointer=32, mask="0" * 32))
        elif k == 2:
            out.append(C.Query(dr=8, m=2, trext=True, q=0))
        elif k == 3:
            out.append(C.Ack(int(rng.integers(0, 1 << 16))))
        elif k == 4:
            out.append(C.QueryRep(int(rng.integers(0, 4))))
        else:
            out.append(C.QueryAdjust(0, int(rng.choice([-1, 0, 1]))))
    return out


#: oversampling of the band-limited ("fir") model: the envelope is synthesised at OS x the rate
FIR_OS = 8


def anti_alias_taps(os_factor=FIR_OS, span=8, cutoff=0.8):
    """A decimating SDR's anti-alias FIR for the "fir" model: windowed-sinc low-pass (Hamming)
    designed at ``os_factor`` x the output rate, passband edge ``cutoff`` x the output Nyquist,
    ``span`` output samples long, unit DC gain."""
    from scipy.signal import firwin
    return firwin(span * os_factor + 1, cutoff / os_factor, window="hamming")


def make_capture(cmds, rate, timing, snr_db, rng, gap_s=(300e-6, 600e-6), model="area"):
    """Complex IQ of ``cmds`` and the truth [(start position, bits)].

    ``model``: "area" (each sample holds its interval's mean envelope: ideal edges integrated by
    the sample hold, :func:`dsp.gen2.pie.pie_waveform`'s default) or "fir" (the same synthesised
    at FIR_OS x the rate, passed through :func:`anti_alias_taps` and decimated: the band-limited
    envelope of an SDR's decimation filter). Complex white noise is added at the output rate."""
    os_ = FIR_OS if model == "fir" else 1
    parts, truth, pos = [], [], 0
    for c in cmds:
        gap = float(rng.uniform(*gap_s))
        w = pie_command_waveform(c, rate * os_, timing, lead_s=gap, tail_s=0.0)
        truth.append(((pos + w.start) / os_, C.bits_str(c.bits())))
        parts.append(w.samples)
        pos += w.samples.size
    parts.append(np.ones(int(500e-6 * rate * os_)))
    env = np.concatenate(parts)
    if model == "fir":
        env = np.convolve(env, anti_alias_taps(), mode="same")[::os_]      # odd taps: no delay
    sigma = 10 ** (-snr_db / 20) / np.sqrt(2)
    phase = rng.uniform(0, 2 * np.pi)
    x = env * np.exp(1j * phase) + sigma * (rng.normal(size=env.size) + 1j * rng.normal(size=env.size))
    return x.astype(np.complex64), truth


def cell_rng(seed, rate, tari, depth, snr, model):
    """The random stream of one table cell (the same capture whatever other cells run)."""
    return np.random.default_rng([seed, int(rate), int(round(tari * 1e9)), int(round(depth * 100)),
                                  int(round(snr * 10)), 0 if model == "area" else 1])


def run_block(x, rate, chunk=65536, **kw):
    blk = Gen2CommandBlock(**kw)
    out = []
    blk._emit = lambda port, item: out.append(item)
    blk.start({"in": Fraction(rate).limit_denominator(1000)})
    anchor = TimeAnchor(0, Fraction(rate).limit_denominator(1000))
    for s in range(0, x.size, chunk):
        blk.process("in", Chunk(x[s:s + chunk], s, anchor))
    blk.finish()
    return out, blk.D


def timed_block(x, rate, chunk=65536, **kw):
    """(records, CPU s of the block only): each chunk is copied (untimed) before the block
    sees it, as a file source hands over freshly read buffers (in cache, whatever the capture
    length), and only ``process``/``finish`` are timed."""
    blk = Gen2CommandBlock(**kw)
    out = []
    blk._emit = lambda port, item: out.append(item)
    blk.start({"in": Fraction(rate).limit_denominator(1000)})
    anchor = TimeAnchor(0, Fraction(rate).limit_denominator(1000))
    cpu = 0.0
    for s in range(0, x.size, chunk):
        c = Chunk(x[s:s + chunk].copy(), s, anchor)
        t0 = time.process_time()
        blk.process("in", c)
        cpu += time.process_time() - t0
    t0 = time.process_time()
    blk.finish()
    return out, cpu + time.process_time() - t0


def score(recs, truth, D, rate=None):
    """(decoded, flagged, false): records with the sent bits at the sent place (start within
    2 input samples + 1 envelope sample, plus 3 us when ``rate`` is given: the delimiter edge
    moves by a few us at 8 dB); other records flagged invalid by a failing CRC (``crc_ok``
    False); other records (wrong or invented commands reported as valid)."""
    ok = 0
    used = set()
    tol = 2 + D + (3e-6 * rate if rate else 0.0)
    for start, bits in truth:
        for i, r in enumerate(recs):
            if i not in used and r.bits == bits and abs(r.sample - start) <= tol:
                ok += 1
                used.add(i)
                break
    rest = [r for i, r in enumerate(recs) if i not in used]
    flagged = sum(1 for r in rest if r.crc_ok is False)
    return ok, flagged, len(rest) - flagged


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--commands", type=int, default=50)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--speed", action="store_true", help="only the speed table")
    ap.add_argument("--lowrate-margin", action="store_true",
                    help="only the low-rate path's no-CRC margin study (decoded and false records vs threshold)")
    ap.add_argument("--false", action="store_true",
                    help="only the false-command tables (carrier-only / noise-only streams, noisy command streams)")
    a = ap.parse_args(argv)
    if a.lowrate_margin:
        margin_study(a.seed, quick=a.quick)
        return
    if a.false:
        false_command_tables(a.seed, quick=a.quick)
        return
    if a.speed:
        speed_captures()
        speed_table(np.random.default_rng(a.seed), quick=a.quick)
        return
    depths = [0.8, 1.0]
    taris = [6.25e-6, 12.5e-6, 25e-6]
    rates = [0.4e6, 0.5e6, 1e6, 2e6, 10e6]
    snrs = [20.0, 12.0, 8.0]
    if a.quick:
        rates, snrs = [0.4e6, 0.5e6, 2e6], [20.0, 12.0]
    print(f"Command decoding: decoded/sent ({a.commands} commands per cell, half with long data-0 runs); "
          "flagged = other records with a failing CRC; false = other records reported valid "
          "(wrong bits or invented commands); model: area = ideal edges integrated by the sample "
          "hold, fir = band-limited by an anti-alias FIR (8 samples, passband 0.8 Nyquist)")
    print(f"{'rate MS/s':>9} {'Tari us':>7} {'depth':>5} {'SNR dB':>6} {'model':>5} {'PW smp':>6} "
          f"{'decoded':>9} {'flagged':>7} {'false':>5}")
    total_ok = total = total_false = total_flag = 0
    for rate in rates:
        for tari in taris:
            for depth in depths:
                for snr in snrs:
                    d1 = 1.5 if tari < 10e-6 else 2.0
                    rtcal = tari * (1 + d1)
                    timing = PieTiming(tari_s=tari, data1_tari=d1, depth=depth, trcal_s=2.0 * rtcal)
                    models = ["area"]
                    if timing.pw * rate < LOW_PW:
                        models.append("fir")       # the low-rate path on a band-limited envelope too
                    for model in models:
                        rng = cell_rng(a.seed, rate, tari, depth, snr, model)
                        cmds = command_mix(a.commands, rng)
                        x, truth = make_capture(cmds, rate, timing, snr, rng, model=model)
                        recs, D = run_block(x, rate)
                        ok, flagged, false = score(recs, truth, D, rate)
                        total_ok += ok
                        total += len(truth)
                        total_false += false
                        total_flag += flagged
                        print(f"{rate / 1e6:9.1f} {tari * 1e6:7.2f} {depth:5.2f} {snr:6.1f} {model:>5} "
                              f"{timing.pw * rate / D:6.2f} {ok:4d}/{len(truth):<4d} {flagged:7d} {false:5d}")
    print(f"all cells: {total_ok}/{total} decoded, {total_flag} flagged, {total_false} false")
    false_command_tables(a.seed, quick=a.quick)
    speed_captures()
    speed_table(np.random.default_rng(a.seed), quick=a.quick)


#: thresholds of the low-rate no-CRC margin rule compared by :func:`margin_study`
MARGIN_STEPS = (0.05, 0.08, 0.1, 0.12, 0.15, 0.2)


class _MarginBlock(Gen2CommandBlock):
    """The command block with every no-CRC frame emitted, each record paired with its frame's
    margin and low-rate flag in ``seen``, so one decode serves every threshold."""

    def __init__(self, **kw):
        super().__init__(min_margin=0.0, min_margin_lowrate=0.0, **kw)
        self.seen = []

    def _record(self, row, bits):
        r = super()._record(row, bits)
        if r is not None:
            self.seen.append((r, row[10], row[11] == 1.0))
        return r


def _margin_run(x, rate, chunk=65536):
    blk = _MarginBlock()
    blk._emit = lambda port, item: None
    blk.start({"in": Fraction(rate).limit_denominator(1000)})
    anchor = TimeAnchor(0, Fraction(rate).limit_denominator(1000))
    for s in range(0, x.size, chunk):
        blk.process("in", Chunk(x[s:s + chunk], s, anchor))
    blk.finish()
    return blk.seen, blk.D


def _kept(seen, thr_lowrate):
    """Records the block emits when low-rate no-CRC frames need ``thr_lowrate`` (others keep
    MIN_NO_CRC_MARGIN)."""
    from sdr_reader.gen2.command_block import _NO_CRC, MIN_NO_CRC_MARGIN
    out = []
    for r, margin, lowrate in seen:
        if r.crc_ok is None and r.name in _NO_CRC:
            if margin < (thr_lowrate if lowrate else MIN_NO_CRC_MARGIN):
                continue
        out.append(r)
    return out


def margin_study(seed=1, commands=300, noise_s=10.0, quick=False):
    """Decoded and false records of the low-rate path against the no-CRC margin threshold of its
    frames (MARGIN_STEPS): the benchmark table's low-rate cells (0.4/0.5 MS/s, Tari 6.25 us,
    depth 0.8/1.0, both models, 20/12/8 dB: decoded), then noisy command streams at 8, 10 and 12
    dB (``commands`` each, other random streams), noise-only and carrier-only envelopes
    (``noise_s`` seconds per rate) for false records. Commands with a CRC are unaffected."""
    if quick:
        commands, noise_s = 100, 2.0
    rates, depths, models = (0.4e6, 0.5e6), (0.8, 1.0), ("area", "fir")
    tari = 6.25e-6
    timing_of = {d: PieTiming(tari_s=tari, data1_tari=1.5, depth=d, trcal_s=2.0 * tari * 2.5) for d in depths}
    print()
    print("Low-rate path (Tari 6.25 us at 0.4/0.5 MS/s): records kept vs the no-CRC margin threshold of "
          "its frames (other frames keep %.2f)" % 0.2)
    hdr = " ".join(f"{t:>9.2f}" for t in MARGIN_STEPS)
    print(f"{'set':<38} {'frames':>6} {hdr}")
    def sweep(seed_, snrs, n_cmds):
        """(decoded, false, sent) per margin threshold over rates x depths x snrs x models."""
        dec = np.zeros(len(MARGIN_STEPS), dtype=int)
        fal = np.zeros(len(MARGIN_STEPS), dtype=int)
        sent = 0
        for rate in rates:
            for depth in depths:
                for snr in snrs:
                    for model in models:
                        rng = cell_rng(seed_, rate, tari, depth, snr, model)
                        x, truth = make_capture(command_mix(n_cmds, rng), rate, timing_of[depth], snr, rng,
                                                model=model)
                        seen, D = _margin_run(x, rate)
                        sent += len(truth)
                        for k, t in enumerate(MARGIN_STEPS):
                            ok, _fl, fa = score(_kept(seen, t), truth, D, rate)
                            dec[k] += ok
                            fal[k] += fa
        return dec, fal, sent

    # 1. the table's cells (same streams as the table): decoded / sent
    dec, fal, sent = sweep(seed, (20.0, 12.0, 8.0), 50)
    print(f"{'table cells: decoded':<38} {sent:6d} " + " ".join(f"{v:9d}" for v in dec))
    print(f"{'table cells: false':<38} {sent:6d} " + " ".join(f"{v:9d}" for v in fal))
    # 2. noisy streams, other random draws: false records (and decoded, for scale)
    dec, fal, sent = sweep(seed + 1000, (12.0, 10.0, 8.0), commands)
    print(f"{'8-12 dB streams: decoded':<38} {sent:6d} " + " ".join(f"{v:9d}" for v in dec))
    print(f"{'8-12 dB streams: false':<38} {sent:6d} " + " ".join(f"{v:9d}" for v in fal))
    # 3. noise only and carrier only (every record is false)
    fal[:] = 0
    rng = np.random.default_rng([seed, 77])
    for rate in rates:
        n = int(noise_s * rate)
        for kind in ("noise", "carrier 20 dB", "carrier 8 dB"):
            if kind == "noise":
                x = (rng.normal(size=n) + 1j * rng.normal(size=n)) * 0.1
            else:
                sig = 10 ** (-float(kind.split()[1]) / 20) / np.sqrt(2)
                x = 1.0 + sig * (rng.normal(size=n) + 1j * rng.normal(size=n))
            seen, _D = _margin_run(x.astype(np.complex64), rate)
            for k, t in enumerate(MARGIN_STEPS):
                fal[k] += len(_kept(seen, t))
    print(f"{'noise/carrier %.0f s: false' % (noise_s * 3 * len(rates)):<38} {'-':>6} "
          + " ".join(f"{v:9d}" for v in fal))


#: rates and per-sample carrier SNRs of the false-command table ("noise": no carrier at all)
FALSE_RATES = (0.4e6, 0.5e6, 1e6, 2e6, 10e6)
FALSE_SNRS = (6.0, 8.0, 10.0, 12.0, 20.0)


class _TapBlock(Gen2CommandBlock):
    """The command block, each emitted record paired with its frame's path ("trigger" or
    "low-rate", from the decoder row's lowrate flag) in ``seen``; the no-CRC records its
    evidence test drops (the ones the margin rule alone, before that test, emitted) in
    ``dropped``."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.seen = []
        self.dropped = []

    def _record(self, row, bits):
        thr = self.min_evidence
        self.min_evidence = -math.inf                  # the record as the margin rule alone gives it
        try:
            r = super()._record(row, bits)
        finally:
            self.min_evidence = thr
        if r is None:
            return None
        item = (r, "low-rate" if row[11] == 1.0 else "trigger")
        if r.crc_ok is None and r.name in _NO_CRC and not row[12] >= thr:
            self.rejected["evidence"] += 1
            self.dropped.append(item)
            return None
        self.seen.append(item)
        return r


def _tap_run(pieces, rate, chunk=65536):
    """Feed the IQ pieces (an iterable of consecutive complex64 arrays) to a _TapBlock in
    ``chunk``-sample chunks; (seen, D, samples fed, rejected counts)."""
    blk = _TapBlock()
    blk._emit = lambda port, item: None
    blk.start({"in": Fraction(rate).limit_denominator(1000)})
    anchor = TimeAnchor(0, Fraction(rate).limit_denominator(1000))
    pos = 0
    for x in pieces:
        for s in range(0, x.size, chunk):
            blk.process("in", Chunk(x[s:s + chunk], pos + s, anchor))
        pos += x.size
    blk.finish()
    return blk.seen, blk.D, pos, blk.dropped


def _stream_pieces(kind, snr_db, rate, seconds, rng, piece_s=0.5):
    """Carrier-only (amplitude 1, complex white noise at ``snr_db`` per-sample SNR, random phase)
    or noise-only (``kind`` "noise": complex white noise of std 0.1 per component) IQ, made
    piece by piece (flat memory at 10 MS/s)."""
    n_tot = int(seconds * rate)
    n_piece = max(1, int(piece_s * rate))
    phase = np.exp(1j * rng.uniform(0, 2 * np.pi))
    sig = 0.1 if kind == "noise" else 10 ** (-snr_db / 20) / np.sqrt(2)
    done = 0
    while done < n_tot:
        n = min(n_piece, n_tot - done)
        x = np.empty(n, dtype=np.complex64)
        x.real = rng.standard_normal(n, dtype=np.float32)
        x.imag = rng.standard_normal(n, dtype=np.float32)
        x *= np.float32(sig)
        if kind != "noise":
            x += np.complex64(phase)
        done += n
        yield x


def _describe(seen):
    """'name/path' counts of records, e.g. 'QueryRep/trigger x2'."""
    from collections import Counter
    c = Counter(f"{r.name}/{path}" for r, path in seen)
    return ", ".join(f"{k} x{v}" for k, v in sorted(c.items())) or "-"


def false_command_tables(seed=1, quick=False):
    """False command records (every record of a stream without commands is false) per minute of
    carrier-only stream at per-sample carrier SNR FALSE_SNRS and rates FALSE_RATES, and of
    noise-only stream (no carrier); then false records among noisy (8-12 dB) command streams
    (the table's mix, Tari 6.25 and 25 us, depth 0.8, both models where PW is short). Each
    false record is named with its command and the decoder path it came from; "dropped" counts
    the no-CRC frames the command block rejected by their evidence (``rejected["evidence"]``).
    Seconds per cell: 20 (6 at 10 MS/s); ``quick``: 2 (1 at 10 MS/s) and fewer commands."""
    secs_lo, secs_hi = (2.0, 1.0) if quick else (20.0, 6.0)
    n_cmds = 60 if quick else 300
    print()
    print("False command records from streams without commands (per-sample carrier SNR; noise: no carrier): "
          "false (per minute of stream) with the evidence test; margin-only = what the no-CRC margin rule "
          "alone emitted (the rule before the evidence test), each named command/decoder path")
    print(f"{'rate MS/s':>9} {'stream':>9} {'seconds':>7} {'false':>5} {'per min':>7} {'margin-only':>11}  "
          "records (margin-only)")
    total_s = 0.0
    total_false = total_old = 0
    for rate in FALSE_RATES:
        secs = secs_lo if rate < 5e6 else secs_hi
        for kind in ["noise"] + [f"{v:g} dB" for v in FALSE_SNRS]:
            snr = None if kind == "noise" else float(kind.split()[0])
            rng = np.random.default_rng([seed, int(rate), 0 if snr is None else int(snr * 10), 99])
            seen, _D, n, dropped = _tap_run(_stream_pieces("noise" if snr is None else "carrier", snr, rate, secs,
                                                           rng), rate)
            dur = n / rate
            total_s += dur
            total_false += len(seen)
            total_old += len(seen) + len(dropped)
            print(f"{rate / 1e6:9.1f} {kind:>9} {dur:7.1f} {len(seen):5d} {len(seen) / dur * 60:7.2f} "
                  f"{len(seen) + len(dropped):11d}  {_describe(seen + dropped)}")
    print(f"all streams: {total_false} false records in {total_s / 60:.1f} min "
          f"({total_false / (total_s / 60):.2f} per min); margin rule alone: {total_old}")
    print()
    print(f"False records among noisy command streams ({n_cmds} commands each, the table's mix, depth 0.8): "
          "decoded/sent, flagged (failing CRC), false (reported valid, not sent)")
    print(f"{'rate MS/s':>9} {'Tari us':>7} {'SNR dB':>6} {'model':>5} {'decoded':>9} {'flagged':>7} "
          f"{'false':>5} {'margin-only':>11} {'lost':>4}  false records (margin-only)")
    tot_ok = tot = tot_false = tot_old = tot_lost = 0
    for rate in FALSE_RATES:
        for tari in (6.25e-6, 25e-6):
            d1 = 1.5 if tari < 10e-6 else 2.0
            timing = PieTiming(tari_s=tari, data1_tari=d1, depth=0.8, trcal_s=2.0 * tari * (1 + d1))
            models = ["area"] + (["fir"] if timing.pw * rate < LOW_PW else [])
            for snr in (12.0, 10.0, 8.0):
                for model in models:
                    rng = cell_rng(seed + 2000, rate, tari, 0.8, snr, model)
                    x, truth = make_capture(command_mix(n_cmds, rng), rate, timing, snr, rng, model=model)
                    seen, D, _n, dropped = _tap_run([x], rate)
                    recs = [r for r, _p in seen]
                    ok, flagged, false = score(recs, truth, D, rate)
                    # the margin rule alone: the same records plus the dropped ones
                    both = seen + dropped
                    ok_old, _fl, false_old = score([r for r, _p in both], truth, D, rate)
                    used = set()
                    tol = 2 + D + 3e-6 * rate
                    for start, bits in truth:
                        for i, (r, _p) in enumerate(both):
                            if i not in used and r.bits == bits and abs(r.sample - start) <= tol:
                                used.add(i)
                                break
                    bad = [it for i, it in enumerate(both) if i not in used and it[0].crc_ok is not False]
                    tot_ok += ok
                    tot += len(truth)
                    tot_false += false
                    tot_old += false_old
                    tot_lost += ok_old - ok
                    print(f"{rate / 1e6:9.1f} {tari * 1e6:7.2f} {snr:6.1f} {model:>5} {ok:4d}/{len(truth):<4d} "
                          f"{flagged:7d} {false:5d} {false_old:11d} {ok_old - ok:4d}  {_describe(bad)}")
    print(f"all command streams: {tot_ok}/{tot} decoded, {tot_false} false; margin rule alone: {tot_old} false, "
          f"{tot_lost} more decoded (lost = commands the evidence test drops)")


def inventory_stream(rate, seconds, rng):
    """An inventory-like capture: Query/QueryRep/ACK with FM0 40 kHz tag replies between them
    (``drivers.simulator.gen2_capture.simulate_inventory``: 3 tags, Q=1, Tari 25 us), ~400
    commands/s. Rounds are simulated until ``seconds`` of signal exist."""
    from drivers.simulator.gen2_capture import Gen2SimConfig, default_tags, simulate_inventory
    cfg = Gen2SimConfig(rate=rate, q=1, ebn0_db=20.0)
    tags = default_tags(3, rng)
    x, truth = simulate_inventory(cfg, tags, max(1, int(seconds / 0.011)), rng)
    return x, len(truth["commands"])


def dense_stream(rate, seconds, rng):
    """Reader commands back to back (0.3-0.6 ms apart, Tari 12.5 us, 25 dB carrier SNR),
    ~1500 commands/s, no replies."""
    timing = PieTiming(tari_s=12.5e-6, depth=0.9, trcal_s=75e-6)
    n = max(6, int(seconds * 1500))
    x, truth = make_capture(command_mix(n, rng), rate, timing, 25.0, rng)
    return x, len(truth)


def dense_short_pw_stream(rate, seconds, rng):
    """As :func:`dense_stream` with Tari 6.25 us (data-1 1.5 Tari, TRcal 2 RTcal): at 0.4 MS/s
    every command takes the decoder's low-rate path (PW 1.25 samples)."""
    timing = PieTiming(tari_s=6.25e-6, data1_tari=1.5, depth=0.9, trcal_s=31.25e-6)
    n = max(6, int(seconds * 1500))
    x, truth = make_capture(command_mix(n, rng), rate, timing, 25.0, rng)
    return x, len(truth)


def carrier_stream(rate, seconds, rng):
    n = int(seconds * rate)
    return (np.ones(n) + 0.03 * (rng.normal(size=n) + 1j * rng.normal(size=n))).astype(np.complex64), 0


def speed_captures(seconds=1.0, repeats=5, cases=("1tag", "4tags")):
    """The command block alone on the captures of benchmarks/gen2_speed.py (2 MS/s cf32 SigMF
    written to a temp dir and read back; the block is fed 65536-sample chunks, see
    :func:`timed_block`), at the
    default batch (bounded by the reply block's history) and at 0.1 s. Prints CPU ms (best
    of ``repeats``), x real time and CPU ms per 0.22 s of signal (the budget is 1 ms)."""
    import tempfile

    from benchmarks import gen2_speed
    from drivers.capture import read_capture
    from sdr_reader.gen2.command_block import default_batch_s

    print()
    print("Command block alone on the gen2_speed captures (2 MS/s; CPU = process_time, best of %d; "
          "noisy on a shared machine)" % repeats)
    print(f"{'capture':<14} {'sec':>5} {'batch s':>7} {'records':>7} {'CPU ms':>7} {'ms/0.22 s':>9} {'x real':>7}")
    with tempfile.TemporaryDirectory() as d:
        for case in cases:
            base = str(Path(d) / case)
            gen2_speed.make(base, seconds, case)
            x, _ = read_capture(base + ".sigmf-meta")
            dur = x.size / 2e6
            for batch in sorted({default_batch_s(), 0.1}):
                best = None
                for _ in range(repeats):
                    recs, dt = timed_block(x, 2e6, batch_s=batch)
                    best = dt if best is None else min(best, dt)
                print(f"{gen2_speed.CASES[case]:<14} {dur:5.2f} {batch:7.3f} {len(recs):7d} {best * 1e3:7.2f} "
                      f"{best * 1e3 * 0.22 / dur:9.2f} {dur / best:7.0f}")


def speed_table(rng, quick=False, seconds=None, repeats=3):
    """x real time of Gen2CommandBlock (65536-sample chunks, best of ``repeats``)."""
    seconds = seconds or (0.5 if quick else 2.0)
    print()
    print("Speed of Gen2CommandBlock, x real time = signal duration / CPU time of the decode (one core; "
          "best of %d; a shared machine still makes the figures noisy)" % repeats)
    print(f"{'rate MS/s':>9} {'stream':>10} {'cmd/s':>7} {'decoded':>8} {'x real time':>11}")
    for rate in (0.4e6, 2e6, 10e6):
        secs = seconds if rate < 5e6 else seconds / 2
        streams = [("carrier", carrier_stream), ("inventory", inventory_stream), ("dense", dense_stream)]
        if rate < 1e6:
            streams.append(("dense 6.25", dense_short_pw_stream))
        for label, make in streams:
            x, nsent = make(rate, secs, rng)
            best = None
            for _ in range(repeats):
                t0 = time.process_time()      # CPU time of this process: less noisy on a shared machine
                recs, D = run_block(x, rate)
                dt = time.process_time() - t0
                best = dt if best is None else min(best, dt)
            dur = x.size / rate
            print(f"{rate / 1e6:9.1f} {label:>10} {nsent / dur:7.0f} {len(recs):4d}/{nsent:<4d} {dur / best:11.0f}")


if __name__ == "__main__":
    main()
