"""Raw (headerless) IQ files: the format comes from the suffix, the rate from the caller.

Suffixes (inspectrum / GNU Radio conventions): ``.cf32`` ``.cfile`` ``.fc32`` -> cf32_le;
``.cf64`` ``.fc64`` -> cf64_le; ``.cs32`` ``.ci32`` ``.sc32`` -> ci32_le; ``.cs16`` ``.ci16``
``.sc16`` -> ci16_le; ``.cs8`` ``.ci8`` ``.sc8`` -> ci8; ``.cu8`` ``.uc8`` -> cu8; ``.cu16`` ->
cu16_le; ``.rf32`` ``.f32`` -> rf32_le; ``.ri16`` ``.s16`` -> ri16_le. Any other suffix needs
``datatype=``. A raw file has one segment starting at sample 0 and no UTC.
"""

from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any, Optional

from sdr_reader.errors import InputError
from sdr_reader.fileio import readable_size

from .datatypes import DataType, lookup, parse_freq, parse_rate

SUFFIX_DATATYPES = {
    ".cf32": "cf32_le", ".cfile": "cf32_le", ".fc32": "cf32_le",
    ".cf64": "cf64_le", ".fc64": "cf64_le",
    ".cs32": "ci32_le", ".ci32": "ci32_le", ".sc32": "ci32_le",
    ".cs16": "ci16_le", ".ci16": "ci16_le", ".sc16": "ci16_le",
    ".cs8": "ci8", ".ci8": "ci8", ".sc8": "ci8",
    ".cu8": "cu8", ".uc8": "cu8",
    ".cu16": "cu16_le",
    ".rf32": "rf32_le", ".f32": "rf32_le",
    ".ri16": "ri16_le", ".s16": "ri16_le",
}


@dataclass(frozen=True)
class RawFile:
    """A validated raw file: ``n_samples`` whole samples of ``datatype`` at ``rate`` (S/s)."""

    path: Path
    datatype: DataType
    rate: Fraction
    center_freq: Optional[float]
    n_samples: int


def datatype_for_suffix(path: Any) -> Optional[str]:
    """The datatype name a raw file's suffix implies (case-insensitive), or None."""
    return SUFFIX_DATATYPES.get(Path(path).suffix.lower())


def check_readable(path: Path) -> int:
    """Size in bytes of the regular, readable file ``path``; InputError otherwise."""
    return readable_size(path)


def open_raw(path: Any, rate: Any = None, freq: Any = None, datatype: Optional[str] = None,
             size: Optional[int] = None) -> RawFile:
    """Validate a raw file. ``rate`` (S/s) is required; ``freq`` (Hz) optional; ``datatype``
    overrides the suffix. ``size`` (bytes) replaces the file's size (tests). InputError on a
    missing/unreadable file, unknown suffix without datatype, missing or bad rate, or a size
    that is not a whole number of samples."""
    p = Path(path)
    nbytes = check_readable(p) if size is None else size
    where = str(p)
    if datatype is None:
        name = datatype_for_suffix(p)
        if name is None:
            known = " ".join(sorted(SUFFIX_DATATYPES))
            raise InputError(f"{where}: unknown capture format (suffix {p.suffix or 'none'!r}); "
                             f"give --datatype, or use a SigMF recording or one of: {known}")
    else:
        name = datatype
    dt = lookup(name, where)
    if rate is None:
        raise InputError(f"{where}: a raw {dt.name} file has no sample rate; give --rate")
    r = parse_rate(rate, f"{where}: --rate")
    f = parse_freq(freq, f"{where}: --freq")
    if nbytes % dt.sample_size:
        raise InputError(f"{where}: size {nbytes} bytes is not a multiple of the "
                         f"{dt.sample_size}-byte {dt.name} sample size")
    return RawFile(p, dt, r, f, nbytes // dt.sample_size)
