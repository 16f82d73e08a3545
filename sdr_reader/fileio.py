"""Opening user files with one-line errors: the checks every reader of user input shares."""

import os
from pathlib import Path

from .errors import InputError


def readable_size(path, missing_hint: str = "") -> int:
    """Size in bytes of the regular, readable file ``path``; InputError naming it otherwise.

    ``missing_hint`` is appended to the "no such file" message (e.g. which file of a pair).
    """
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise InputError(f"{p}: no such file{missing_hint}") from None
    except OSError as e:
        raise InputError(f"{p}: cannot read ({e.strerror or e})") from None
    if p.is_dir():
        raise InputError(f"{p}: is a directory, not a file")
    if not p.is_file():
        raise InputError(f"{p}: not a regular file")
    if not os.access(p, os.R_OK):
        raise InputError(f"{p}: cannot read (permission denied)")
    return st.st_size


def read_text(path) -> str:
    """The UTF-8 text of ``path``; InputError for a missing, unreadable or non-UTF-8 file."""
    p = Path(path)
    try:
        return p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{p}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{p}: cannot read ({type(e).__name__}: {e})") from None
