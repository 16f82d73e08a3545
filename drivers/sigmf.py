"""SigMF recordings: ``BASE.sigmf-meta`` (JSON) + ``BASE.sigmf-data`` (samples).

Reading (:func:`read_meta`) validates the metadata and returns a :class:`SigMFMeta` with
every capture segment and annotation; :mod:`drivers.capture` streams the samples.

Conventions
-----------
* *File index*: index of a sample in the ``.sigmf-data`` file (0-based), which is what
  SigMF's ``core:sample_start`` of captures and annotations counts.
* *Absolute index* (the runtime's ``Chunk.start``): file index plus every sample lost before
  it. Samples are lost where a segment's ``core:global_index`` advances further than its
  ``core:sample_start``; the jump minus the file advance is that segment's ``lost_before``.
  A segment without ``core:global_index`` (or after one without) is taken as contiguous.
* A segment's ``core:datetime`` (ISO 8601 UTC) is POSIX seconds at its first sample; a
  segment without one inherits UTC by extrapolating the previous one on the sample clock.
* Seconds since capture start (``time_s``) run on the sample clock over absolute indices.

Archives (``.sigmf``, an uncompressed tar of one recording) are read in place by
:func:`read_archive`: the plans' byte offsets point into the tar.

Writing: :func:`write_sigmf` for a whole array, :class:`SigMFWriter` to stream (data written
as it comes, metadata written last, atomically).
"""

import calendar
import json
import math
import os
import re
import tarfile
import time
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any, Dict, Iterable, List, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np

from sdr_reader.errors import InputError
from sdr_reader.fileio import readable_size

from .datatypes import DataType, lookup, parse_freq, parse_rate

SIGMF_VERSION = "1.0.0"
META_SUFFIX = ".sigmf-meta"
DATA_SUFFIX = ".sigmf-data"

PathLike = Union[str, "os.PathLike[str]"]


# --------------------------------------------------------------------------- paths
def sigmf_paths(path: PathLike) -> Tuple[Path, Path]:
    """``(meta_path, data_path)`` for ``BASE``, ``BASE.sigmf-meta``, ``BASE.sigmf-data`` or
    ``BASE.`` (shell completion leftovers)."""
    p = Path(path)
    s = str(p)
    for suffix in (META_SUFFIX, DATA_SUFFIX, "."):
        if s.endswith(suffix):
            s = s[: -len(suffix)]
            break
    return Path(s + META_SUFFIX), Path(s + DATA_SUFFIX)


def is_sigmf(path: PathLike) -> bool:
    """True if ``path`` names a SigMF recording (either file, or a base with a meta beside it)."""
    s = str(path)
    if s.endswith(META_SUFFIX) or s.endswith(DATA_SUFFIX):
        return True
    return Path(s + META_SUFFIX).is_file()


# --------------------------------------------------------------------------- time
_ISO = re.compile(
    r"^(\d{4})-(\d{2})-(\d{2})[T ](\d{2}):(\d{2}):(\d{2})(?:[.,](\d+))?"
    r"(Z|[+-]\d{2}:?\d{2})?$"
)


def parse_datetime(text: Any, where: str) -> float:
    """ISO 8601 date-time (SigMF ``core:datetime``, e.g. ``2024-05-01T12:00:00.123456789Z``)
    -> POSIX seconds (float, UTC). A missing zone is taken as UTC (SigMF requires UTC).
    Raises InputError naming ``where`` for anything else."""
    if not isinstance(text, str):
        raise InputError(f"{where}: datetime {text!r} is not a string")
    m = _ISO.match(text.strip())
    if not m:
        raise InputError(f"{where}: datetime {text!r} is not ISO 8601 (YYYY-MM-DDTHH:MM:SS[.f]Z)")
    y, mo, d, h, mi, s = (int(g) for g in m.groups()[:6])
    frac, zone = m.group(7), m.group(8)
    if not (y >= 1 and 1 <= mo <= 12 and 1 <= d <= calendar.monthrange(y, mo)[1] and h <= 23 and mi <= 59 and s <= 60):
        raise InputError(f"{where}: datetime {text!r} is not a valid date and time")
    t = float(calendar.timegm((y, mo, d, h, mi, s, 0, 0, 0)))
    if frac:
        t += int(frac) / 10 ** len(frac)
    if zone and zone != "Z":
        sign = -1 if zone[0] == "+" else 1
        digits = zone[1:].replace(":", "")
        zh, zm = int(digits[:2]), int(digits[2:])
        if zh > 23 or zm > 59:
            raise InputError(f"{where}: datetime {text!r} has an invalid UTC offset")
        t += sign * (zh * 3600 + zm * 60)
    return t


def format_datetime(utc: float) -> str:
    """POSIX seconds -> ISO 8601 UTC with microseconds and ``Z`` (SigMF ``core:datetime``)."""
    if not isinstance(utc, (int, float)) or not math.isfinite(utc):
        raise ValueError(f"datetime {utc!r} is not a finite POSIX time")
    whole = math.floor(utc)
    micro = int(round((utc - whole) * 1e6))
    if micro >= 1_000_000:
        whole, micro = whole + 1, micro - 1_000_000
    tm = time.gmtime(whole)
    return "%04d-%02d-%02dT%02d:%02d:%02d.%06dZ" % (tm[:6] + (micro,))


# --------------------------------------------------------------------------- model
class Segment(NamedTuple):
    """One SigMF capture segment: ``sample_start`` (file index), ``global_index`` (or None),
    ``frequency`` (Hz or None), ``datetime`` (POSIX seconds UTC from ``core:datetime``, or None)."""

    sample_start: int
    global_index: Optional[int]
    frequency: Optional[float]
    datetime: Optional[float]


@dataclass(frozen=True)
class Annotation:
    """A SigMF annotation over file samples ``[sample_start, sample_start + sample_count)``.

    ``sample_count`` None means "to the end"; edges in Hz; ``extra`` keeps every other key.
    """

    sample_start: int
    sample_count: Optional[int] = None
    label: Optional[str] = None
    comment: Optional[str] = None
    freq_lower_edge: Optional[float] = None
    freq_upper_edge: Optional[float] = None
    extra: Dict[str, Any] = field(default_factory=dict, compare=False)

    def to_sigmf(self) -> Dict[str, Any]:
        d: Dict[str, Any] = {"core:sample_start": int(self.sample_start)}
        if self.sample_count is not None:
            d["core:sample_count"] = int(self.sample_count)
        for key, v in (("core:label", self.label), ("core:comment", self.comment),
                       ("core:freq_lower_edge", self.freq_lower_edge),
                       ("core:freq_upper_edge", self.freq_upper_edge)):
            if v is not None:
                d[key] = v
        d.update(self.extra)
        return d


@dataclass
class SegmentPlan:
    """How to read one segment: file samples ``[file_start, file_end)`` at byte ``byte_offset``
    of the data file; absolute index ``abs_start``; ``lost_before`` samples lost just before;
    ``utc`` at its first sample (given or extrapolated); ``new_datetime`` if its own."""

    segment: Segment
    file_start: int
    file_end: int
    byte_offset: int
    abs_start: int
    lost_before: int
    utc: Optional[float]
    new_datetime: bool


@dataclass
class SigMFMeta:
    """Validated metadata of one recording (see module conventions for the indices)."""

    meta_path: Path
    data_path: Path
    datatype: DataType
    rate: Fraction
    version: Optional[str]
    segments: List[Segment]
    plans: List[SegmentPlan]
    annotations: List[Annotation]
    global_: Dict[str, Any]
    n_samples: int

    @property
    def center_freq(self) -> Optional[float]:
        return self.segments[0].frequency if self.segments else None

    @property
    def utc_start(self) -> Optional[float]:
        """UTC of file sample 0 (from the first segment's datetime), or None."""
        return self.plans[0].utc if self.plans else None  # plans[0] starts at file index 0

    @property
    def lost_samples(self) -> int:
        return sum(p.lost_before for p in self.plans)


# --------------------------------------------------------------------------- reading
def _int(value: Any, where: str, key: str, minimum: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"{where}: {key} {value!r} is not an integer")
    if isinstance(value, float):
        if not (math.isfinite(value) and value == int(value)):
            raise InputError(f"{where}: {key} {value!r} is not an integer")
        value = int(value)
    if value < minimum:
        raise InputError(f"{where}: {key} {value} must be >= {minimum}")
    if value >= 2 ** 63:
        raise InputError(f"{where}: {key} {value} is too large")
    return value


def _text(value: Any, where: str, key: str) -> Optional[str]:
    if value is None or isinstance(value, str):
        return value
    raise InputError(f"{where}: {key} {value!r} is not a string")


def _load_json(meta_path: Path) -> Dict[str, Any]:
    try:
        raw = meta_path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{meta_path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{meta_path}: is a directory, not a SigMF metadata file") from None
    except OSError as e:
        raise InputError(f"{meta_path}: cannot read ({e.strerror or e})") from None
    return _decode_json(raw, str(meta_path))


def _decode_json(raw: bytes, where: str) -> Dict[str, Any]:
    try:
        doc = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise InputError(f"{where}: not JSON (not UTF-8 text)") from None
    except json.JSONDecodeError as e:
        raise InputError(f"{where}: not JSON ({e.msg} at line {e.lineno} column {e.colno})") from None
    except RecursionError:
        raise InputError(f"{where}: not JSON (nested too deeply)") from None
    if not isinstance(doc, dict):
        raise InputError(f"{where}: not a SigMF metadata object (top level is {type(doc).__name__})")
    return doc


def _parse_segments(doc: Dict[str, Any], where: str) -> Tuple[List[Segment], List[int]]:
    caps = doc.get("captures", [])
    if caps is None:
        caps = []
    if not isinstance(caps, list):
        raise InputError(f"{where}: captures is not a list")
    segs: List[Segment] = []
    headers: List[int] = []
    for i, c in enumerate(caps):
        w = f"{where}: captures[{i}]"
        if not isinstance(c, dict):
            raise InputError(f"{w} is not an object")
        ss = _int(c.get("core:sample_start", 0), w, "core:sample_start")
        gi = c.get("core:global_index")
        gi = None if gi is None else _int(gi, w, "core:global_index")
        freq = parse_freq(c.get("core:frequency"), f"{w} core:frequency")
        dt = c.get("core:datetime")
        dt = None if dt is None else parse_datetime(dt, f"{w} core:datetime")
        hb = _int(c.get("core:header_bytes", 0), w, "core:header_bytes")
        if segs and ss < segs[-1].sample_start:
            raise InputError(f"{w}: core:sample_start {ss} is before the previous segment's "
                             f"{segs[-1].sample_start} (captures must be sorted)")
        segs.append(Segment(ss, gi, freq, dt))
        headers.append(hb)
    if not segs:
        segs, headers = [Segment(0, None, None, None)], [0]
    return segs, headers


def _parse_annotations(doc: Dict[str, Any], where: str) -> List[Annotation]:
    anns = doc.get("annotations", [])
    if anns is None:
        anns = []
    if not isinstance(anns, list):
        raise InputError(f"{where}: annotations is not a list")
    out = []
    known = {"core:sample_start", "core:sample_count", "core:label", "core:comment",
             "core:freq_lower_edge", "core:freq_upper_edge"}
    for i, a in enumerate(anns):
        w = f"{where}: annotations[{i}]"
        if not isinstance(a, dict):
            raise InputError(f"{w} is not an object")
        if "core:sample_start" not in a:
            raise InputError(f"{w}: core:sample_start is missing")
        ss = _int(a["core:sample_start"], w, "core:sample_start")
        cnt = a.get("core:sample_count")
        cnt = None if cnt is None else _int(cnt, w, "core:sample_count")
        lo = parse_freq(a.get("core:freq_lower_edge"), f"{w} core:freq_lower_edge")
        hi = parse_freq(a.get("core:freq_upper_edge"), f"{w} core:freq_upper_edge")
        extra = {k: v for k, v in a.items() if k not in known}
        out.append(Annotation(ss, cnt, _text(a.get("core:label"), w, "core:label"),
                              _text(a.get("core:comment"), w, "core:comment"), lo, hi, extra))
    return out


def _data_size(data_path: Path) -> int:
    return readable_size(data_path, " (the SigMF data file is missing)")


def _plan(segs: List[Segment], headers: List[int], n_samples: int, rate: Fraction,
          where: str, base_offset: int = 0) -> List[SegmentPlan]:
    plans: List[SegmentPlan] = []
    byte_offset = base_offset
    total_lost = 0
    utc: Optional[float] = None
    for i, seg in enumerate(segs):
        end = segs[i + 1].sample_start if i + 1 < len(segs) else n_samples
        lost = 0
        if i > 0 and seg.global_index is not None and segs[i - 1].global_index is not None:
            advance = seg.sample_start - segs[i - 1].sample_start
            jump = seg.global_index - segs[i - 1].global_index
            if jump < advance:
                raise InputError(
                    f"{where}: captures[{i}]: core:global_index advances by {jump} over "
                    f"{advance} samples of data (global indices cannot overlap)")
            lost = jump - advance
        total_lost += lost
        start = 0 if i == 0 else seg.sample_start
        abs_start = start + total_lost
        new_dt = seg.datetime is not None
        if new_dt:
            # core:datetime refers to the segment's sample_start; express it at ``start``.
            seg_utc = seg.datetime - float(Fraction(seg.sample_start - start) / rate)
        elif utc is not None:
            prev = plans[-1]
            seg_utc = utc + float(Fraction(abs_start - prev.abs_start) / rate)
        else:
            seg_utc = None
        byte_offset += headers[i]
        plans.append(SegmentPlan(seg, start, end, byte_offset, abs_start, lost, seg_utc, new_dt))
        utc = seg_utc
    return plans


def read_meta(path: PathLike, data_size: Optional[int] = None) -> SigMFMeta:
    """Read and validate ``path`` (base name, ``.sigmf-meta`` or ``.sigmf-data``).

    Checks: JSON object; ``global`` with ``core:datatype`` (known) and ``core:sample_rate``
    (positive number); one channel; captures sorted with consistent global indices; data
    file present, readable, a whole number of samples, and at least as long as every
    capture and annotation claims. Raises InputError naming the file and the problem.
    ``data_size`` (bytes) replaces the data file's size (tests; in-memory data).
    """
    meta_path, data_path = sigmf_paths(path)
    doc = _load_json(meta_path)
    return _parse_doc(doc, str(meta_path), meta_path, data_path, data_size)


def _parse_doc(doc: Dict[str, Any], where: str, meta_path: Path, data_path: Path,
               data_size: Optional[int], data_offset: int = 0, in_archive: bool = False) -> SigMFMeta:
    """Validate a metadata document whose samples are ``data_size`` bytes (None: the size of
    ``data_path``) at byte ``data_offset`` of ``data_path``."""
    g = doc.get("global")
    if not isinstance(g, dict):
        raise InputError(f"{where}: the 'global' object is missing" if g is None
                         else f"{where}: 'global' is not an object")
    if "core:datatype" not in g:
        raise InputError(f"{where}: core:datatype is missing")
    dtype = lookup(g["core:datatype"], where)
    if "core:sample_rate" not in g:
        raise InputError(f"{where}: core:sample_rate is missing")
    rate = parse_rate(g["core:sample_rate"], f"{where}: core:sample_rate")
    version = g.get("core:version")
    if version is not None and not isinstance(version, str):
        raise InputError(f"{where}: core:version {version!r} is not a string")
    nch = g.get("core:num_channels", 1)
    if nch is not None and _int(nch, where, "core:num_channels", 1) != 1:
        raise InputError(f"{where}: core:num_channels {nch} is not supported (only 1 channel)")
    if g.get("core:metadata_only") is True:
        raise InputError(f"{where}: core:metadata_only recording has no samples")
    dataset = g.get("core:dataset")
    if dataset is not None and in_archive:
        raise InputError(f"{where}: core:dataset (a non-conforming dataset) is not supported in an archive")
    if dataset is not None:
        if not isinstance(dataset, str) or not dataset or os.sep in dataset or dataset in (".", ".."):
            raise InputError(f"{where}: core:dataset {dataset!r} is not a file name")
        data_path = meta_path.parent / dataset
    trailing = _int(g.get("core:trailing_bytes", 0), where, "core:trailing_bytes")
    segs, headers = _parse_segments(doc, where)
    anns = _parse_annotations(doc, where)

    size = _data_size(data_path) if data_size is None else data_size
    payload = size - trailing - sum(headers)
    if payload < 0:
        raise InputError(f"{data_path}: {size} bytes is shorter than the {sum(headers) + trailing} "
                         f"header/trailing bytes the metadata declares")
    if payload % dtype.sample_size:
        raise InputError(f"{data_path}: {payload} bytes of samples is not a multiple of the "
                         f"{dtype.sample_size}-byte {dtype.name} sample size")
    n = payload // dtype.sample_size
    if segs[-1].sample_start > n:
        raise InputError(f"{data_path}: has {n} samples but captures[{len(segs) - 1}] starts at "
                         f"sample {segs[-1].sample_start} (data file shorter than the metadata claims)")
    for i, a in enumerate(anns):
        end = a.sample_start + (a.sample_count or 0)
        if end > n:
            raise InputError(f"{data_path}: has {n} samples but annotations[{i}] ends at sample "
                             f"{end} (data file shorter than the metadata claims)")
    plans = _plan(segs, headers, n, rate, where, data_offset)
    return SigMFMeta(meta_path, data_path, dtype, rate, version, segs, plans, anns, g, n)


def read_archive(path: PathLike) -> SigMFMeta:
    """Read a SigMF archive (``.sigmf``: an uncompressed tar holding one ``.sigmf-meta`` and
    its ``.sigmf-data``). The samples are streamed from inside the tar (the plans' byte
    offsets point into it), so ``meta_path`` and ``data_path`` are both the archive."""
    p = Path(path)
    size = _data_size(p)
    try:
        with tarfile.open(p, mode="r:") as tf:
            members = [m for m in tf.getmembers() if m.isfile()]
            metas = [m for m in members if m.name.endswith(META_SUFFIX)]
            if len(metas) != 1:
                raise InputError(f"{p}: holds {len(metas)} SigMF recordings; "
                                 f"sdr-reader opens archives with exactly one (extract it with tar xf)")
            meta_m = metas[0]
            data_name = meta_m.name[: -len(META_SUFFIX)] + DATA_SUFFIX
            data_m = next((m for m in members if m.name == data_name), None)
            if data_m is None:
                raise InputError(f"{p}: {data_name} is missing from the archive")
            f = tf.extractfile(meta_m)
            raw = f.read() if f is not None else b""
    except (tarfile.TarError, EOFError) as e:
        raise InputError(f"{p}: not a SigMF archive (an uncompressed tar file): {e}") from None
    if data_m.offset_data + data_m.size > size:
        raise InputError(f"{p}: archive is truncated ({data_name} ends past the end of the file)")
    where = f"{p}[{meta_m.name}]"
    return _parse_doc(_decode_json(raw, where), where, p, p, data_m.size, data_m.offset_data, in_archive=True)


# --------------------------------------------------------------------------- writing
def _capture_dict(sample_start: int, global_index: Optional[int], frequency: Optional[float],
                  datetime_utc: Optional[float]) -> Dict[str, Any]:
    d: Dict[str, Any] = {"core:sample_start": int(sample_start)}
    if global_index is not None:
        d["core:global_index"] = int(global_index)
    if frequency is not None:
        d["core:frequency"] = float(frequency)
    if datetime_utc is not None:
        d["core:datetime"] = format_datetime(float(datetime_utc))
    return d


_CORE_ANNOTATION_KEYS = ("sample_start", "sample_count", "label", "comment",
                         "freq_lower_edge", "freq_upper_edge", "generator", "uuid")


def annotation_dict(a: Any) -> Dict[str, Any]:
    """An Annotation, or a dict with SigMF keys (``core:`` may be omitted for core fields),
    -> a SigMF annotation object. Raises ValueError without a sample start."""
    if isinstance(a, Annotation):
        return a.to_sigmf()
    if not isinstance(a, dict):
        raise ValueError(f"annotation {a!r} is neither an Annotation nor a dict")
    d = {}
    for k, v in a.items():
        key = f"core:{k}" if k in _CORE_ANNOTATION_KEYS else k
        if isinstance(v, np.generic):
            v = v.item()
        d[key] = v
    if "core:sample_start" not in d:
        raise ValueError(f"annotation {a!r} has no sample_start")
    return d


def _meta_doc(datatype: DataType, rate: Any, captures: List[Dict[str, Any]],
              annotations: Iterable[Any], global_extra: Optional[Dict[str, Any]]) -> Dict[str, Any]:
    g: Dict[str, Any] = {
        "core:datatype": datatype.name,
        "core:sample_rate": float(rate),
        "core:version": SIGMF_VERSION,
        "core:num_channels": 1,
        "core:recorder": "sdr-reader",
    }
    if global_extra:
        g.update(global_extra)
    anns = sorted((annotation_dict(a) for a in annotations), key=lambda d: d["core:sample_start"])
    return {"global": g, "captures": captures, "annotations": anns}


def _write_json_atomic(path: Path, doc: Dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(doc, f, indent=2, allow_nan=False)
            f.write("\n")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_sigmf(base_path: PathLike, samples: np.ndarray, rate: Any, center_freq: Optional[float] = None,
                datatype: str = "cf32_le", datetime_utc: Optional[float] = None,
                annotations: Iterable[Any] = (), global_extra: Optional[Dict[str, Any]] = None,
                captures: Optional[Sequence[Dict[str, Any]]] = None) -> Tuple[Path, Path]:
    """Write ``samples`` as ``BASE.sigmf-meta`` + ``BASE.sigmf-data``; returns both paths.

    ``rate`` in samples/s; ``center_freq`` Hz; ``datetime_utc`` POSIX seconds of sample 0;
    ``annotations``: Annotation objects or dicts with SigMF keys (``core:`` optional);
    ``global_extra``: more ``global`` keys; ``captures``: explicit SigMF capture objects
    (replacing the single default segment built from ``center_freq`` and ``datetime_utc``).
    Integer datatypes are scaled as in :mod:`drivers.datatypes`, rounded and clipped.
    """
    dt = lookup(datatype)
    rate_f = parse_rate(rate, "write_sigmf rate")
    meta_path, data_path = sigmf_paths(base_path)
    x = np.asarray(samples)
    if captures is None:
        caps = [_capture_dict(0, None, center_freq, datetime_utc)]
    else:
        caps = [dict(c) for c in captures]
        starts = [c.get("core:sample_start", 0) for c in caps]
        if starts != sorted(starts):
            raise ValueError("captures must be sorted by core:sample_start")
    doc = _meta_doc(dt, rate_f, caps, annotations, global_extra)
    json.dumps(doc, allow_nan=False)  # fail on unserializable metadata before writing any data
    data_path.parent.mkdir(parents=True, exist_ok=True)
    with open(data_path, "wb") as f:
        step = 1 << 20
        for i in range(0, max(len(x), 1), step):
            f.write(dt.to_bytes(x[i:i + step]))
    _write_json_atomic(meta_path, doc)
    return meta_path, data_path


class SigMFWriter:
    """Stream samples into a SigMF recording.

    >>> w = SigMFWriter("out/rec", rate=2e6, datatype="ci16_le", center_freq=915e6)
    >>> w.write(x0); w.new_segment(lost=1200); w.write(x1); w.annotate(10, 50, "rn16")
    >>> w.close()       # writes out/rec.sigmf-meta

    ``new_segment(lost=n)`` starts a capture segment after ``n`` lost samples; every segment
    carries ``core:global_index`` = file index + samples lost so far. Also a context manager.
    """

    def __init__(self, base_path: PathLike, rate: Any, datatype: str = "cf32_le",
                 center_freq: Optional[float] = None, datetime_utc: Optional[float] = None,
                 global_extra: Optional[Dict[str, Any]] = None):
        self.datatype = lookup(datatype)
        self.rate = parse_rate(rate, "SigMFWriter rate")
        self.meta_path, self.data_path = sigmf_paths(base_path)
        self._global_extra = dict(global_extra or {})
        json.dumps(_meta_doc(self.datatype, self.rate, [_capture_dict(0, 0, center_freq, datetime_utc)], (),
                             self._global_extra), allow_nan=False)  # fail now, not at close()
        self.data_path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.data_path, "wb")
        self.n_written = 0
        self.total_lost = 0
        self._freq = center_freq
        self._captures = [_capture_dict(0, 0, center_freq, datetime_utc)]
        self._last_utc = datetime_utc
        self._annotations: List[Dict[str, Any]] = []
        self.closed = False

    def write(self, samples: np.ndarray) -> None:
        """Append samples (complex; converted to the writer's datatype)."""
        if self.closed:
            raise ValueError("SigMFWriter is closed")
        x = np.asarray(samples)
        self._f.write(self.datatype.to_bytes(x))
        self.n_written += len(x)

    def new_segment(self, lost: int = 0, datetime_utc: Optional[float] = None,
                    frequency: Optional[float] = None) -> None:
        """Start a capture segment at the next sample: ``lost`` samples were lost before it;
        ``datetime_utc`` POSIX seconds of its first sample; ``frequency`` Hz (default: the
        previous segment's)."""
        if lost < 0:
            raise ValueError("lost must be >= 0")
        self.total_lost += int(lost)
        if frequency is not None:
            self._freq = frequency
        cap = _capture_dict(self.n_written, self.n_written + self.total_lost, self._freq, datetime_utc)
        last = self._captures[-1]
        if last["core:sample_start"] == self.n_written:
            # the previous segment holds no samples: this one replaces it; without a new
            # datetime, the previous one moves on by the lost samples (sample clock)
            if datetime_utc is None and self._last_utc is not None:
                datetime_utc = self._last_utc + float(Fraction(int(lost)) / self.rate)
                cap = _capture_dict(self.n_written, self.n_written + self.total_lost, self._freq, datetime_utc)
            self._captures[-1] = cap
        else:
            self._captures.append(cap)
        self._last_utc = datetime_utc

    def annotate(self, start: int, count: Optional[int], label: Optional[str] = None,
                 comment: Optional[str] = None, **extra: Any) -> None:
        """Annotate file samples ``[start, start + count)``; ``extra`` keys are written as given
        (``freq_lower_edge``/``freq_upper_edge`` get the ``core:`` prefix)."""
        self._annotations.append(annotation_dict(dict(
            {"sample_start": int(start)},
            **({"sample_count": int(count)} if count is not None else {}),
            **({"label": label} if label is not None else {}),
            **({"comment": comment} if comment is not None else {}),
            **extra)))

    def close(self) -> None:
        """Flush the data and write the metadata (idempotent)."""
        if self.closed:
            return
        self._f.close()
        self.closed = True
        caps = self._captures
        if self.total_lost == 0:
            caps = [{k: v for k, v in c.items() if k != "core:global_index"} for c in caps]
        doc = _meta_doc(self.datatype, self.rate, caps, self._annotations, self._global_extra)
        _write_json_atomic(self.meta_path, doc)

    def __enter__(self) -> "SigMFWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
