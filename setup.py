"""Optional compiled kernels (``dsp/native/src/*.c``), one extension module each.

Everything else is declared in pyproject.toml. Each kernel is a plain C99 file with no Python
API (loaded through ctypes by :mod:`dsp.native`), built ``optional``: without a C compiler the
install still succeeds and the reader runs its numpy kernels instead. The build stamps each
library with a hash of its source (and the shared headers in ``src/``), so :mod:`dsp.native` ignores a library older than its source
(an editable install whose C file changed since: rerun ``make native``).
"""

import hashlib
from pathlib import Path

from setuptools import Extension, setup

SRC = Path(__file__).resolve().parent / "dsp" / "native" / "src"


def source_digest(path: Path) -> str:
    """First 15 hex digits of the SHA-256 of a kernel's source and of every header in
    ``src/`` (sorted by name; a kernel may include any of them): dsp.native.source_hash."""
    h = hashlib.sha256(path.read_bytes())
    for hdr in sorted(SRC.glob("*.h")):
        h.update(hdr.read_bytes())
    return h.hexdigest()[:15]


def _extension(path: Path) -> Extension:
    root = SRC.parents[2]
    return Extension(
        f"dsp.native._{path.stem}",
        [str(path.relative_to(root))],
        depends=[str(h.relative_to(root)) for h in sorted(SRC.glob("*.h"))],
        define_macros=[("SRC_HASH", f"0x{source_digest(path)}ULL")],
        extra_compile_args=["-O2", "-std=c99", "-ffp-contract=off", "-fno-strict-aliasing"],
        optional=True,
    )


setup(ext_modules=[_extension(p) for p in sorted(SRC.glob("*.c"))])
