"""TOML reading for profiles and deployments: ``tomllib`` (Python >= 3.11), else ``tomli``.

``loads(text, where)`` / ``load(path)`` return plain dicts; every problem (missing parser on
old Pythons, unreadable file, invalid TOML) is an :class:`~sdr_reader.errors.InputError`
whose one-line message names the file.
"""

from pathlib import Path
from typing import Any, Dict, Union

from ..errors import InputError


def _parser():
    try:
        import tomllib as toml  # Python >= 3.11
        return toml
    except ImportError:
        pass
    try:
        import tomli as toml  # type: ignore
        return toml
    except ImportError:
        return None


def loads(text: str, where: str = "TOML") -> Dict[str, Any]:
    """Parse TOML ``text``; ``where`` (file name) prefixes error messages."""
    toml = _parser()
    if toml is None:
        raise InputError(f"{where}: reading TOML on Python < 3.11 needs the 'tomli' package: pip install tomli")
    try:
        return toml.loads(text)
    except Exception as e:  # TOMLDecodeError
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise InputError(f"{where}: not valid TOML: {msg}") from None


def load(path: Union[str, Path]) -> Dict[str, Any]:
    """Read and parse a TOML file (InputError naming ``path`` on any problem)."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{p}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{p}: cannot read ({type(e).__name__}: {e})") from None
    return loads(text, str(p))
