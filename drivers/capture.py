"""Open any capture file (SigMF or raw) as a streaming runtime Source.

>>> src = open_capture("rec.sigmf-meta")                 # or "rec", or "rec.sigmf-data"
>>> src = open_capture("rec.sigmf")                      # SigMF archive (uncompressed tar)
>>> src = open_capture("x.cf32", rate=2e6, freq=915e6)   # raw: rate required
>>> for chunk in src.chunks(): ...                       # complex64 Chunks

Memory stays constant for any file length: each chunk is read with one ``readinto`` of at
most ``chunk_samples`` samples (a scratch buffer is reused for integer types) and handed
downstream as a new complex64 array. Chunks never straddle a SigMF capture segment: the
first chunk of a segment carries its ``lost_before`` and, when the segment has its own
``core:datetime``, a new TimeAnchor. Indices are as in :mod:`drivers.sigmf` (absolute index
= file index + samples lost before it; raw files have no losses).

NaN/Inf samples (float datatypes): ``nonfinite="error"`` raises InputError when the chunk
holding the first one is read (so a run can stop part-way), counting every non-finite sample
in the file; ``nonfinite="zero"`` replaces them with 0 and reports each affected chunk through
``health()`` as ``StreamHealth(event="nonfinite")``; ``nonfinite_count`` is the running total.
Segments that follow lost samples are reported as ``StreamHealth(event="gap")``.
"""

import math
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any, Iterator, List, Optional, Tuple

import numpy as np

from sdr_reader.errors import InputError
from sdr_reader.records import StreamHealth
from sdr_reader.runtime import Chunk, Source
from sdr_reader.timebase import TimeAnchor

from .datatypes import DataType, lookup, parse_freq, parse_rate
from .raw import check_readable, open_raw
from .sigmf import Annotation, Segment, SegmentPlan, is_sigmf, read_archive, read_meta, sigmf_paths

NONFINITE_POLICIES = ("error", "zero")


@dataclass
class CaptureInfo:
    """What a capture holds.

    ``path``: the data file; ``meta_path``: the SigMF metadata file or None (raw);
    ``format``: "sigmf" | "raw"; ``datatype``: SigMF datatype name; ``rate``: samples/s
    (Fraction); ``center_freq``: Hz of the first segment, or None; ``n_samples``: samples in
    the file; ``lost_samples``: samples lost between segments; ``duration_s``: span on the
    sample clock, ``(n_samples + lost_samples) / rate``; ``utc_start``: POSIX seconds of the
    first sample or None; ``segments``: :class:`drivers.sigmf.Segment` (sample_start,
    global_index, frequency, datetime) per capture segment; ``annotations``.
    """

    path: Path
    format: str
    datatype: str
    rate: Fraction
    center_freq: Optional[float]
    n_samples: int
    duration_s: float
    utc_start: Optional[float]
    segments: List[Segment]
    annotations: List[Annotation] = field(default_factory=list)
    lost_samples: int = 0
    meta_path: Optional[Path] = None


def _close_enough(a: float, b: float) -> bool:
    return abs(a - b) <= 1e-9 * max(abs(a), abs(b)) + 1e-6


class CaptureSource(Source):
    """A capture file as a runtime Source (see module docstring).

    Attributes: ``rate`` (Fraction S/s), ``center_freq`` (Hz or None), ``utc_start`` (POSIX s
    or None), ``n_samples`` (samples in the file), ``datatype`` (DataType), ``info``
    (CaptureInfo), ``nonfinite_count``.
    """

    dtype = np.complex64

    def __init__(self, info: CaptureInfo, datatype: DataType, plans: List[SegmentPlan],
                 chunk_samples: int = 65536, nonfinite: str = "error"):
        if isinstance(chunk_samples, bool) or not isinstance(chunk_samples, (int, np.integer)) or chunk_samples < 1:
            raise ValueError(f"chunk_samples must be a positive integer, not {chunk_samples!r}")
        if nonfinite not in NONFINITE_POLICIES:
            raise InputError(f"nonfinite policy {nonfinite!r}: expected one of {', '.join(NONFINITE_POLICIES)}")
        self.info = info
        self.path = info.path
        self.rate = info.rate
        self.center_freq = info.center_freq
        self.utc_start = info.utc_start
        self.n_samples = info.n_samples
        self.datatype = datatype
        self.plans = plans
        self.chunk_samples = int(chunk_samples)
        self.nonfinite = nonfinite
        self.nonfinite_count = 0
        self.total_lost = 0
        self._health: List[StreamHealth] = []
        self._file = None

    # ------------------------------------------------------------------ reading
    def _open(self):
        try:
            return open(self.path, "rb", buffering=0)
        except OSError as e:
            raise InputError(f"{self.path}: cannot read ({e.strerror or e})") from None

    def _read_into(self, f, byte_offset: int, buf: np.ndarray, file_index: int) -> None:
        """Fill ``buf`` from ``byte_offset``; InputError if the file ended early."""
        f.seek(byte_offset)
        view = memoryview(buf).cast("B")
        got = 0
        while got < len(view):
            n = f.readinto(view[got:])
            if not n:
                missing = (len(view) - got) // self.datatype.sample_size
                raise InputError(f"{self.path}: file ended {missing} samples early near sample "
                                 f"{file_index} (truncated while being read?)")
            got += n

    def _read(self, f, plan: SegmentPlan, file_start: int, n: int, scratch: Optional[np.ndarray]) -> np.ndarray:
        dt = self.datatype
        offset = plan.byte_offset + file_start * dt.sample_size
        if scratch is None:  # native complex64: read straight into the chunk's array
            out = np.empty(n, np.complex64)
            self._read_into(f, offset, out, file_start)
            return out
        comps = scratch[: n * (2 if dt.is_complex else 1)]
        self._read_into(f, offset, comps, file_start)
        return dt.from_raw(comps)

    def _scratch(self) -> Optional[np.ndarray]:
        dt = self.datatype
        if dt.is_complex and dt.component == np.dtype("<f4"):
            return None
        per = 2 if dt.is_complex else 1
        return np.empty(self.chunk_samples * per, dt.component)

    def _anchors(self) -> List[TimeAnchor]:
        anchors: List[TimeAnchor] = []
        for i, p in enumerate(self.plans):
            if i == 0 or p.new_datetime:
                anchors.append(TimeAnchor(p.abs_start, self.rate, float(Fraction(p.abs_start) / self.rate), p.utc))
            else:
                anchors.append(anchors[-1])
        return anchors

    def _check_finite(self, x: np.ndarray, abs_start: int, anchor: TimeAnchor, f, plan_i: int,
                      file_start: int) -> None:
        # fast path: a float sum is finite iff every term is (barring overflow, rechecked);
        # a NaN or inf sample is reported below, not as numpy's warning (ARM numpy warns)
        with np.errstate(invalid="ignore", over="ignore"):
            total = float(np.add.reduce(x.view(np.float32)))
        if math.isfinite(total):
            return
        bad = ~np.isfinite(x)
        count = int(np.count_nonzero(bad))
        if not count:
            return
        first = int(np.argmax(bad))
        if self.nonfinite == "zero":
            x[bad] = 0
            self.nonfinite_count += count
            self._health.append(StreamHealth(
                sample=abs_start + first, time_s=anchor.seconds(abs_start + first),
                utc=anchor.utc_at(abs_start + first), event="nonfinite", lost_samples=0,
                total_lost=self.total_lost,
                detail=f"{count} NaN/Inf samples zeroed in samples {abs_start}..{abs_start + len(x) - 1}"))
            return
        total = count + self._count_nonfinite_after(f, plan_i, file_start + len(x))
        raise InputError(f"{self.path}: {total} NaN/Inf samples (first at sample {abs_start + first}); "
                         f"use --nonfinite zero to zero them and continue")

    def _count_nonfinite_after(self, f, plan_i: int, file_index: int) -> int:
        """Non-finite samples in the file from ``file_index`` on (for the error message)."""
        total = 0
        scratch = self._scratch()
        for p in self.plans[plan_i:]:
            pos = max(file_index, p.file_start)
            while pos < p.file_end:
                n = min(self.chunk_samples, p.file_end - pos)
                total += int(np.count_nonzero(~np.isfinite(self._read(f, p, pos, n, scratch))))
                pos += n
        return total

    def chunks(self) -> Iterator[Chunk]:
        """complex64 Chunks of at most ``chunk_samples``, in file order (see module doc)."""
        check_float = self.datatype.is_float
        anchors = self._anchors()
        scratch = self._scratch()
        self.total_lost = 0
        with self._open() as f:
            for i, plan in enumerate(self.plans):
                anchor = anchors[i]
                lost = plan.lost_before
                if lost:
                    self.total_lost += lost
                    self._health.append(StreamHealth(
                        sample=plan.abs_start, time_s=anchor.seconds(plan.abs_start),
                        utc=anchor.utc_at(plan.abs_start), event="gap", lost_samples=lost,
                        total_lost=self.total_lost,
                        detail=f"{lost} samples lost before capture segment {i} (core:global_index)"))
                pos = plan.file_start
                while pos < plan.file_end:
                    n = min(self.chunk_samples, plan.file_end - pos)
                    x = self._read(f, plan, pos, n, scratch)
                    abs_start = plan.abs_start + (pos - plan.file_start)
                    if check_float:
                        self._check_finite(x, abs_start, anchor, f, i, pos)
                    yield Chunk(x, abs_start, anchor, lost)
                    lost = 0
                    pos += n

    def read(self, file_start: int, count: int) -> np.ndarray:
        """``count`` samples from file index ``file_start`` as complex64, across segments
        (lost samples are not filled in), with the source's non-finite policy."""
        if file_start < 0 or count < 0 or file_start + count > self.n_samples:
            raise ValueError(f"samples {file_start}..{file_start + count} outside 0..{self.n_samples}")
        out = np.empty(count, np.complex64)
        scratch = np.empty(count * 2, self.datatype.component) if self._scratch() is not None else None
        with self._open() as f:
            for i, p in enumerate(self.plans):
                a, b = max(file_start, p.file_start), min(file_start + count, p.file_end)
                if a >= b:
                    continue
                out[a - file_start: b - file_start] = self._read(f, p, a, b - a, scratch)
        if self.datatype.is_float:
            bad = ~np.isfinite(out)
            k = int(np.count_nonzero(bad))
            if k and self.nonfinite == "error":
                raise InputError(f"{self.path}: {k} NaN/Inf samples in samples {file_start}.."
                                 f"{file_start + count - 1}; use --nonfinite zero to zero them")
            out[bad] = 0
            self.nonfinite_count += k
        return out

    def health(self) -> List[StreamHealth]:
        out, self._health = self._health, []
        return out


# --------------------------------------------------------------------------- opening
def _check_override(path: Path, rate: Any, freq: Any, datatype: Optional[str], meta) -> Optional[float]:
    """Given rate/freq/datatype must agree with the SigMF metadata; returns the centre freq."""
    if rate is not None:
        r = parse_rate(rate, f"{path}: --rate")
        if not _close_enough(float(r), float(meta.rate)):
            raise InputError(f"{meta.meta_path}: --rate {float(r):g} disagrees with core:sample_rate "
                             f"{float(meta.rate):g}; drop --rate or fix the metadata")
    if datatype is not None:
        dt = lookup(datatype, f"{path}: --datatype")
        if dt.name != meta.datatype.name:
            raise InputError(f"{meta.meta_path}: --datatype {dt.name} disagrees with core:datatype "
                             f"{meta.datatype.name}")
    center = meta.center_freq
    if freq is not None:
        f = parse_freq(freq, f"{path}: --freq")
        if center is not None and not _close_enough(f, center):
            raise InputError(f"{meta.meta_path}: --freq {f:g} disagrees with core:frequency {center:g}; "
                             f"drop --freq or fix the metadata")
        if center is None:
            center = f
    return center


def _sigmf_source(path: Any, rate, freq, datatype, chunk_samples, nonfinite,
                  archive: bool = False) -> CaptureSource:
    meta = read_archive(path) if archive else read_meta(path)
    center = _check_override(Path(path), rate, freq, datatype, meta)
    total = meta.n_samples + meta.lost_samples
    info = CaptureInfo(
        path=meta.data_path, format="sigmf", datatype=meta.datatype.name, rate=meta.rate,
        center_freq=center, n_samples=meta.n_samples, duration_s=float(Fraction(total) / meta.rate),
        utc_start=meta.utc_start, segments=list(meta.segments), annotations=list(meta.annotations),
        lost_samples=meta.lost_samples, meta_path=meta.meta_path)
    return CaptureSource(info, meta.datatype, meta.plans, chunk_samples, nonfinite)


def _raw_source(path: Any, rate, freq, datatype, chunk_samples, nonfinite) -> CaptureSource:
    raw = open_raw(path, rate, freq, datatype)
    seg = Segment(0, None, raw.center_freq, None)
    plan = SegmentPlan(seg, 0, raw.n_samples, 0, 0, 0, None, False)
    info = CaptureInfo(
        path=raw.path, format="raw", datatype=raw.datatype.name, rate=raw.rate,
        center_freq=raw.center_freq, n_samples=raw.n_samples,
        duration_s=float(Fraction(raw.n_samples) / raw.rate), utc_start=None, segments=[seg])
    return CaptureSource(info, raw.datatype, [plan], chunk_samples, nonfinite)


def open_capture(path: Any, rate: Any = None, freq: Any = None, datatype: Optional[str] = None,
                 chunk_samples: int = 65536, nonfinite: str = "error") -> CaptureSource:
    """Open a SigMF recording (base, ``.sigmf-meta``, ``.sigmf-data`` or a ``.sigmf`` archive)
    or a raw file.

    ``rate`` S/s, ``freq`` Hz, ``datatype`` SigMF name: required/used for raw files; for SigMF
    they may only confirm the metadata (a disagreement is an InputError; ``freq`` fills in a
    missing ``core:frequency``). ``nonfinite``: "error" | "zero" (see module doc).
    """
    if nonfinite not in NONFINITE_POLICIES:
        raise InputError(f"nonfinite policy {nonfinite!r}: expected one of {', '.join(NONFINITE_POLICIES)}")
    p = Path(path)
    if not p.exists() and Path(str(p) + ".sigmf").is_file() and not is_sigmf(p):
        p = Path(str(p) + ".sigmf")  # a base name whose recording is an archive
    if p.suffix.lower() == ".sigmf":
        return _sigmf_source(p, rate, freq, datatype, chunk_samples, nonfinite, archive=True)
    if is_sigmf(p):
        meta_path, _ = sigmf_paths(p)
        if str(p).endswith(".sigmf-data") and not meta_path.exists():
            check_readable(p)
            raise InputError(f"{meta_path}: no such file (the SigMF metadata for {p.name} is missing)")
        return _sigmf_source(p, rate, freq, datatype, chunk_samples, nonfinite)
    return _raw_source(p, rate, freq, datatype, chunk_samples, nonfinite)


def read_capture(path: Any, rate: Any = None, freq: Any = None, datatype: Optional[str] = None,
                 nonfinite: str = "error") -> Tuple[np.ndarray, CaptureInfo]:
    """A whole (small) capture in memory: ``(samples, info)``; samples are complex64 file
    samples in order (samples lost between segments are not filled in)."""
    src = open_capture(path, rate, freq, datatype, 1 << 20, nonfinite)
    out = np.empty(src.n_samples, np.complex64)
    pos = 0
    for c in src.chunks():
        out[pos:pos + len(c.data)] = c.data
        pos += len(c.data)
    return out, src.info
