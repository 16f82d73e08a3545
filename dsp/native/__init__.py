"""Optional compiled kernels, loaded through ctypes, with the numpy kernels as the fallback.

Each kernel is one C99 file ``dsp/native/src/NAME.c`` (no Python API, no numpy headers), built
by ``setup.py`` into the extension-suffixed shared library ``dsp/native/_NAME*.so`` when the
package is installed (``pip install [-e] .``, ``make native``). A library exports
``NAME_abi()`` (the interface version its Python wrapper expects) and ``NAME_src_hash()`` (the
stamp of the source it was built from and the headers it includes, :mod:`dsp.native.stamp`).

:func:`library` returns the loaded library, or None (the caller then runs its numpy path) when:

* the library was not built (no C compiler at install time) or cannot be loaded;
* its ABI differs from the wrapper's, or its source hash differs from the source file beside
  it (an editable checkout whose C changed since the build): a ``RuntimeWarning`` says so once;
* native kernels are switched off: environment ``SDR_READER_NATIVE=0`` or :func:`set_enabled`.

``SDR_READER_NATIVE=require`` turns a missing or stale library into a RuntimeError instead
(CI uses it, so a build that silently fell back is noticed). Every wrapper states that its
kernel returns the numpy kernel's values (to float rounding) and has a test comparing both.
"""

import ctypes
import importlib.machinery
import os
import warnings
from pathlib import Path
from typing import Dict, Optional

import numpy as np

from . import stamp

HERE = Path(__file__).resolve().parent
SRC = HERE / "src"

_cache: Dict[str, Optional[ctypes.CDLL]] = {}
_enabled = os.environ.get("SDR_READER_NATIVE", "1").strip().lower() not in ("0", "off", "no", "false")


def required() -> bool:
    """True when ``SDR_READER_NATIVE=require``: a missing or stale kernel is an error."""
    return os.environ.get("SDR_READER_NATIVE", "").strip().lower() == "require"


def set_enabled(flag: bool) -> bool:
    """Switch the native kernels on or off for this process (benchmarks' A/B runs, tests of
    the numpy path); returns the previous setting."""
    global _enabled
    prev, _enabled = _enabled, bool(flag)
    return prev


def enabled() -> bool:
    return _enabled


def _find(name: str) -> Optional[Path]:
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        p = HERE / f"_{name}{suffix}"
        if p.is_file():
            return p
    return None


def _source_hash(name: str) -> Optional[int]:
    """setup.py's stamp for ``NAME.c`` (:func:`dsp.native.stamp.digest`), None without the source."""
    src = SRC / f"{name}.c"
    if not src.is_file():
        return None                       # an installed wheel ships the library only
    return int(stamp.digest(src), 16)


def _unusable(name: str, why: str) -> None:
    if required():
        raise RuntimeError(f"native kernel {name!r}: {why}")
    warnings.warn(f"native kernel {name!r} not used ({why}); the numpy kernel runs instead",
                  RuntimeWarning, stacklevel=3)


def _load(name: str, abi: int, signatures: dict) -> Optional[ctypes.CDLL]:
    path = _find(name)
    if path is None:
        if required():
            raise RuntimeError(f"native kernel {name!r}: not built (run `make native`)")
        return None                       # no compiler at install time: numpy, silently
    try:
        lib = ctypes.CDLL(str(path))
        got_abi = getattr(lib, f"{name}_abi")
        got_abi.restype = ctypes.c_int
        got_hash = getattr(lib, f"{name}_src_hash")
        got_hash.restype = ctypes.c_uint64
    except (OSError, AttributeError) as exc:
        _unusable(name, f"cannot load {path.name}: {exc}")
        return None
    if got_abi() != abi:
        _unusable(name, f"built for interface {got_abi()}, this code expects {abi}: run `make native`")
        return None
    want = _source_hash(name)
    if want is not None and got_hash() != want:
        _unusable(name, "built from an older source: run `make native`")
        return None
    for fname, (restype, argtypes) in signatures.items():
        f = getattr(lib, fname)
        f.restype = restype
        f.argtypes = argtypes
    return lib


def library(name: str, abi: int, signatures: dict) -> Optional[ctypes.CDLL]:
    """The native kernel library ``name`` with its functions' ctypes ``signatures``
    (``{function: (restype, [argtypes])}``), or None (see the module docstring). Loaded once
    per process; the enable switch is read at every call."""
    if not _enabled:
        return None
    if name not in _cache:
        _cache[name] = _load(name, abi, signatures)
    return _cache[name]


def array(dtype, ndim: Optional[int] = None, nullable: bool = False):
    """ctypes argument type of a C-contiguous, aligned numpy array of ``dtype`` (a wrong
    dtype or layout raises ``ctypes.ArgumentError`` instead of reading garbage);
    ``nullable``: None is also accepted and passed as NULL."""
    base = np.ctypeslib.ndpointer(dtype=dtype, ndim=ndim, flags="C_CONTIGUOUS,ALIGNED")
    if not nullable:
        return base

    class _Nullable(base):
        @classmethod
        def from_param(cls, obj):
            return None if obj is None else base.from_param(obj)

    return _Nullable


#: ctypes argument type of an array passed by address (see :func:`ptr`): numpy's ndpointer
#: checks cost ~40-70 us per call, as much as a kernel on a small batch, so wrappers convert
#: with :func:`c_array` and pass :func:`ptr` instead
VOIDP = ctypes.c_void_p


def c_array(a, dtype) -> np.ndarray:
    """``a`` as a C-contiguous, aligned array of ``dtype`` (no copy when it already is one;
    a contiguous view at an odd offset into a byte buffer is copied)."""
    a = np.ascontiguousarray(a, dtype=dtype)
    return a if a.flags.aligned else a.copy()


_char_from_buffer = ctypes.c_char.from_buffer
_addressof = ctypes.addressof


def ptr(a: Optional[np.ndarray]) -> Optional[int]:
    """Data address of a C-contiguous array made by :func:`c_array` (or None for NULL). The
    caller must hold the array in a variable until the call returns: ``ptr(f(x))`` of a
    temporary dangles as soon as ``ptr`` returns.

    Through the buffer protocol (~0.4 us; ``__array_interface__`` builds a dict, ~1.8 us, and
    a decode can pass thousands of arrays); read-only or empty arrays, which that refuses,
    through ``__array_interface__``."""
    if a is None:
        return None
    try:
        return _addressof(_char_from_buffer(a))
    except (TypeError, ValueError):
        return a.__array_interface__["data"][0]


def addresses(arrays) -> np.ndarray:
    """int64 array of the data addresses of ``arrays`` (each already contiguous, of the
    dtype the kernel expects: the caller keeps them alive for the call)."""
    return np.array([ptr(a) for a in arrays], dtype=np.int64)


c_int64 = ctypes.c_int64
c_double = ctypes.c_double
c_int = ctypes.c_int
