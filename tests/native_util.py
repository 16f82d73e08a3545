"""Helpers for the compiled-kernel tests: run a callable with the native kernels off (the
numpy reference) and skip when a kernel library is not built."""

import contextlib

import pytest

from dsp import native


@contextlib.contextmanager
def numpy_only():
    """The numpy kernels for the duration (the reference the C kernels must reproduce)."""
    prev = native.set_enabled(False)
    try:
        yield
    finally:
        native.set_enabled(prev)


def require(available) -> None:
    """Skip the calling test when ``available()`` (a wrapper module's) is False."""
    if not available():
        pytest.skip("native kernel not built (no C compiler at install time, or SDR_READER_NATIVE=0)")
