"""Optional compiled kernels (``dsp/native/src/*.c``), one extension module each.

Everything else is declared in pyproject.toml. Each kernel is a plain C99 file with no Python
API (loaded through ctypes by :mod:`dsp.native`), built ``optional``: without a C compiler the
install still succeeds and the reader runs its numpy kernels instead. The build stamps each
library with a hash of its source and the headers it includes (dsp/native/stamp.py), so
:mod:`dsp.native` ignores a library older than its sources (an editable install whose C
changed since: rerun ``make native``).
"""

import importlib.util
from pathlib import Path

from setuptools import Extension, setup

SRC = Path(__file__).resolve().parent / "dsp" / "native" / "src"


def _stamp_module():
    """dsp/native/stamp.py, loaded from its file (the package needs numpy, absent at build time)."""
    spec = importlib.util.spec_from_file_location("_sdr_reader_stamp", SRC.parent / "stamp.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


STAMP = _stamp_module()


def _extension(path: Path) -> Extension:
    root = SRC.parents[2]
    return Extension(
        f"dsp.native._{path.stem}",
        [str(path.relative_to(root))],
        depends=[str(h.relative_to(root)) for h in STAMP.sources(path)[1:]],
        define_macros=[("SRC_HASH", f"0x{STAMP.digest(path)}ULL")],
        extra_compile_args=["-O2", "-std=c99", "-ffp-contract=off", "-fno-strict-aliasing"],
        optional=True,
    )


setup(ext_modules=[_extension(p) for p in sorted(SRC.glob("*.c"))])
