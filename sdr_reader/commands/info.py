"""``sdr-reader info CAPTURE``: what a capture holds and a streamed power summary.

Prints datatype, rate, centre frequency, sample count, duration, start UTC, capture
segments, the number of annotations, and a power summary computed in one streaming pass
(constant memory): mean power, peak |x|, DC vector, the fraction of samples at full scale
(clipping) and a noise-floor estimate (10th percentile of the powers of consecutive
1024-sample blocks). ``--json`` prints the same as one JSON object.

Levels are dBFS relative to a full-scale complex sample of magnitude 1.0 (the normalized
scaling of :mod:`drivers.datatypes`; a full-scale complex tone reads 0 dBFS). Clipping counts
samples with either component at the datatype's extreme code; float datatypes have no full
scale, so their clipping is reported as unknown (their dBFS is relative to magnitude 1.0).
"""

import json
import math
from typing import Any, Dict, Optional

import numpy as np

from dsp.indexing import ix
from ..records import utc_iso

HELP = "describe a capture (SigMF or raw IQ): format, rate, frequency, duration, segments, power"

BLOCK = 1024               # samples per block for the noise-floor estimate
_DB_LO, _DB_STEP = -300.0, 0.01   # histogram of block powers: 0.01 dB bins from -300 dBFS
_NBINS = int(400 / _DB_STEP)      # up to +100 dBFS


def add_arguments(p) -> None:
    p.add_argument("capture", help="capture file: SigMF (.sigmf-meta/.sigmf-data, .sigmf archive) or raw "
                                   "(.cf32/.cfile/.cs16/.cs8/.cu8, others with --datatype)")
    p.add_argument("--rate", help="sample rate of a raw file, samples/s (SigMF: must agree with the metadata)")
    p.add_argument("--freq", help="RF centre frequency of a raw file, Hz")
    p.add_argument("--datatype", help="datatype of a raw file when its suffix does not say (e.g. ci16_le)")
    p.add_argument("--nonfinite", choices=("error", "zero"), default="error",
                   help="NaN/Inf samples: stop with an error (default) or zero them and count them")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def _db(power: Optional[float]) -> Optional[float]:
    if power is None or not math.isfinite(power) or power <= 0:
        return None
    return 10.0 * math.log10(power)


class PowerSummary:
    """Streaming statistics of complex64 samples (feed chunks with :meth:`add`).

    ``clip_level``: component magnitude counted as full scale (None: no full scale, clipping
    not counted). Block powers are formed over
    consecutive ``BLOCK`` samples; a discontinuity (``new_segment=True``) starts a new block.
    """

    def __init__(self, clip_level: Optional[float]):
        self.clip_level = clip_level
        self.clip_threshold = math.inf if clip_level is None else clip_level * (1.0 - 1e-6)
        self.n = 0
        self.sum_power = 0.0
        self.peak_power = 0.0
        self.sum_x = 0j
        self.clipped = 0
        self.hist = np.zeros(_NBINS, np.int64)
        self.n_blocks = 0
        self._carry_sum, self._carry_n = 0.0, 0

    def _add_blocks(self, block_means: np.ndarray) -> None:
        if not len(block_means):
            return
        with np.errstate(divide="ignore"):
            db = 10.0 * np.log10(block_means.astype(np.float64))
        idx = np.clip(np.floor((db - _DB_LO) / _DB_STEP), 0, _NBINS - 1).astype(np.int64)
        self.hist += np.bincount(ix(idx), minlength=_NBINS)
        self.n_blocks += len(block_means)

    def add(self, x: np.ndarray, new_segment: bool = False) -> None:
        if new_segment:
            self._carry_sum, self._carry_n = 0.0, 0
        if not len(x):
            return
        v = x.view(np.float32)
        sq = v * v
        p = sq[0::2] + sq[1::2]
        self.n += len(x)
        pk = float(p.max())
        self.peak_power = max(self.peak_power, pk)
        self.sum_x += complex(np.sum(x, dtype=np.complex128))
        if math.sqrt(pk) >= self.clip_threshold:
            a = np.abs(v)
            self.clipped += int(np.count_nonzero(np.maximum(a[0::2], a[1::2]) >= self.clip_threshold))
        # block powers, carrying a partial block across chunks; their sums give the total
        need = BLOCK - self._carry_n
        if len(p) < need:
            part = float(np.sum(p, dtype=np.float64))
            self.sum_power += part
            self._carry_sum += part
            self._carry_n += len(p)
            return
        head = float(np.sum(p[:need], dtype=np.float64))
        rest = p[need:]
        m = len(rest) // BLOCK
        sums = rest[: m * BLOCK].reshape(m, BLOCK).sum(axis=1, dtype=np.float64)
        tail = float(np.sum(rest[m * BLOCK:], dtype=np.float64))
        self.sum_power += head + float(sums.sum()) + tail
        first = (self._carry_sum + head) / BLOCK
        self._add_blocks(np.concatenate([[first], sums / BLOCK]))
        self._carry_sum, self._carry_n = tail, len(rest) - m * BLOCK

    def _percentile_db(self, q: float) -> Optional[float]:
        if self.n_blocks == 0:
            if self._carry_n:  # shorter than one block: the partial block is all there is
                return _db(self._carry_sum / self._carry_n)
            return None
        k = int(np.searchsorted(np.cumsum(self.hist), q * self.n_blocks, side="left"))
        if k == 0 and self.hist[0]:
            return None if self.hist[0] == self.n_blocks else _DB_LO
        return _DB_LO + (k + 0.5) * _DB_STEP

    def to_dict(self) -> Dict[str, Any]:
        if not self.n:
            return {"samples": 0}
        mean_p = self.sum_power / self.n
        dc = self.sum_x / self.n
        d = {
            "samples": self.n,
            "mean_power_dbfs": _db(mean_p),
            "peak_abs": math.sqrt(self.peak_power),
            "peak_dbfs": _db(self.peak_power),
            "dc_i": dc.real,
            "dc_q": dc.imag,
            "dc_dbfs": _db(abs(dc) ** 2),
            "clipped_fraction": None if self.clip_level is None else self.clipped / self.n,
            "clip_level": self.clip_level,
            "noise_floor_dbfs": self._percentile_db(0.10),
            "median_block_power_dbfs": self._percentile_db(0.50),
            "block_samples": BLOCK,
        }
        # float32 squares of absurd samples (> 1.8e19) overflow: report them as unknown
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def describe(src, ui=None) -> Dict[str, Any]:
    """Stream ``src`` (a drivers.capture.CaptureSource) and return the info as a JSON-ready dict."""
    info = src.info
    summary = PowerSummary(None if src.datatype.is_float else src.datatype.clip_level)
    bar = ui.progress(total=info.n_samples, unit="S") if ui is not None else None
    try:
        for chunk in src.chunks():
            summary.add(chunk.data, new_segment=chunk.lost_before > 0)
            if bar is not None:
                bar.update(len(chunk.data))
    finally:
        if bar is not None:
            bar.close()
    power = summary.to_dict()
    power["nonfinite_zeroed"] = src.nonfinite_count
    return {
        "path": str(info.path),
        "meta_path": None if info.meta_path is None else str(info.meta_path),
        "format": info.format,
        "datatype": info.datatype,
        "sample_size": src.datatype.sample_size,
        "rate": float(info.rate),
        "center_freq": info.center_freq,
        "n_samples": info.n_samples,
        "lost_samples": info.lost_samples,
        "duration_s": info.duration_s,
        "utc_start": utc_iso(info.utc_start),
        "segments": [{"sample_start": s.sample_start, "global_index": s.global_index,
                      "frequency": s.frequency, "datetime": utc_iso(s.datetime)} for s in info.segments],
        "annotations": len(info.annotations),
        "power": power,
    }


def _hz(f: Optional[float]) -> str:
    if f is None:
        return "unknown"
    for div, unit in ((1e9, "GHz"), (1e6, "MHz"), (1e3, "kHz")):
        if abs(f) >= div:
            return f"{f / div:.6f} {unit}"
    return f"{f:g} Hz"


def _fmt_db(v: Optional[float]) -> str:
    return "-inf dBFS" if v is None else f"{v:.1f} dBFS"


def _rate(r: float) -> str:
    text = f"{r:,.0f}" if r == int(r) else f"{r:,.3f}"
    return f"{text} S/s ({r / 1e6:g} MS/s)" if r >= 1e5 else f"{text} S/s"


def _num(v: Optional[float], spec: str = ".6g") -> str:
    return "unknown" if v is None else format(v, spec)


def format_text(d: Dict[str, Any], max_segments: int = 20) -> str:
    """The human-readable form of :func:`describe`'s dict."""
    lines = [
        f"file          {d['path']} ({d['format']})",
        f"datatype      {d['datatype']} ({d['sample_size']} bytes/sample)",
        f"sample rate   {_rate(d['rate'])}",
        f"centre freq   {_hz(d['center_freq'])}",
        f"samples       {d['n_samples']:,}" + (f" (+{d['lost_samples']:,} lost between segments)"
                                               if d["lost_samples"] else ""),
        f"duration      {d['duration_s']:.6f} s",
        f"start UTC     {d['utc_start'] or 'unknown'}",
        f"segments      {len(d['segments'])}",
    ]
    for i, s in enumerate(d["segments"][:max_segments]):
        gi = "" if s["global_index"] is None else f" global {s['global_index']}"
        lines.append(f"  [{i}] sample {s['sample_start']}{gi}, {_hz(s['frequency'])}"
                     + (f", {s['datetime']}" if s["datetime"] else ""))
    if len(d["segments"]) > max_segments:
        lines.append(f"  ... {len(d['segments']) - max_segments} more (see --json)")
    lines.append(f"annotations   {d['annotations']}")
    p = d["power"]
    if not p.get("samples"):
        lines.append("power         no samples")
        return "\n".join(lines)
    lines += [
        f"mean power    {_fmt_db(p['mean_power_dbfs'])}",
        f"peak |x|      {_num(p['peak_abs'])} ({_fmt_db(p['peak_dbfs'])})",
        f"DC            I {_num(p['dc_i'], '+.6g')}, Q {_num(p['dc_q'], '+.6g')} ({_fmt_db(p['dc_dbfs'])})",
        (f"clipping      {100 * p['clipped_fraction']:.4f}% of samples at full scale "
         f"(|I| or |Q| >= {p['clip_level']:.6g})" if p["clip_level"] is not None else
         "clipping      unknown (float samples have no full scale)"),
        f"noise floor   {_fmt_db(p['noise_floor_dbfs'])} (10th percentile of {p['block_samples']}-sample "
        f"block powers; median {_fmt_db(p['median_block_power_dbfs'])})",
    ]
    if p.get("nonfinite_zeroed"):
        lines.append(f"non-finite    {p['nonfinite_zeroed']:,} NaN/Inf samples zeroed")
    return "\n".join(lines)


def run(args, ui) -> int:
    from drivers.capture import open_capture

    src = open_capture(args.capture, rate=args.rate, freq=args.freq, datatype=args.datatype,
                       nonfinite=getattr(args, "nonfinite", "error"))
    d = describe(src, ui)
    out = getattr(ui, "result", None) or print
    if args.json:
        out(json.dumps(d, allow_nan=False))
    else:
        out(format_text(d))
    return 0
