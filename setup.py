"""Optional compiled kernels (``dsp/native/src/*.c``), one extension module each.

Everything else is declared in pyproject.toml. Each kernel is a plain C99 file with no Python
API (loaded through ctypes by :mod:`dsp.native`), built ``optional``: without a C compiler the
install still succeeds and the reader runs its numpy kernels instead. The build stamps each
library with a hash of its source, so :mod:`dsp.native` ignores a library older than its source
(an editable install whose C file changed since: rerun ``make native``).
"""

import hashlib
from pathlib import Path

from setuptools import Extension, setup

SRC = Path(__file__).resolve().parent / "dsp" / "native" / "src"


def _extension(path: Path) -> Extension:
    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:15]
    return Extension(
        f"dsp.native._{path.stem}",
        [str(path.relative_to(SRC.parents[2]))],
        define_macros=[("SRC_HASH", f"0x{digest}ULL")],
        extra_compile_args=["-O2", "-std=c99", "-ffp-contract=off", "-fno-strict-aliasing"],
        optional=True,
    )


setup(ext_modules=[_extension(p) for p in sorted(SRC.glob("*.c"))])
