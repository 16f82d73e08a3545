"""The build stamp of a compiled kernel: the first 60 bits of the SHA-256 of its source file
followed by the headers it includes (``#include "NAME.h"`` from ``dsp/native/src``, recursively,
each once, in first-include order). ``setup.py`` compiles it into the library
(``NAME_src_hash()``) and :mod:`dsp.native` compares it with the sources beside the library, so
a library older than its source (or than a header it uses) is refused.

Standard library only: setup.py loads this file directly (numpy is not importable at build
time).
"""

import hashlib
import re
from pathlib import Path
from typing import List

_INCLUDE = re.compile(r'^\s*#\s*include\s+"([^"]+)"', re.MULTILINE)


def sources(path: Path) -> List[Path]:
    """``path`` and the local headers it includes, recursively, each once."""
    path = Path(path)
    seen: List[Path] = []
    todo = [path]
    while todo:
        p = todo.pop(0)
        if p in seen or not p.is_file():
            continue
        seen.append(p)
        todo.extend(p.parent / name for name in _INCLUDE.findall(p.read_text(errors="replace")))
    return seen


def digest(path: Path) -> str:
    """15 hex digits: the stamp of the kernel source ``path``."""
    h = hashlib.sha256()
    for p in sources(path):
        h.update(p.read_bytes())
    return h.hexdigest()[:15]
