"""Index arguments that numpy casts to ``np.intp`` under the 'safe' rule go through
``dsp.indexing.ix``: with an int64 argument they raise TypeError where intp is int32 (32-bit
ARM, the drone's Odroid-XU4), which a 64-bit test run never shows. This test reads every
module of the application and checks each such call site (``.ci/armhf`` runs the suite on
a 32-bit ARM numpy itself)."""

import ast
from pathlib import Path

import numpy as np
import pytest

from dsp.indexing import ix

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("dsp", "sdr_reader", "drivers", "flowgraphs")


def _is_ix(node) -> bool:
    return isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "ix"


def _is_np(node, name: str) -> bool:
    f = node.func
    return isinstance(f, ast.Attribute) and f.attr == name and isinstance(f.value, ast.Name) and f.value.id == "np"


def _plain_count(node) -> bool:
    """An int literal or ``len(...)``: a Python int, which numpy accepts as a count anywhere."""
    return (isinstance(node, ast.Constant) and isinstance(node.value, int)) or \
        (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "len")


def _arg(node, pos: int, kw: str):
    if len(node.args) > pos:
        return node.args[pos]
    return next((k.value for k in node.keywords if k.arg == kw), None)


def violations(tree):
    """(line, what) of every index argument that does not go through ix()."""
    out = []
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call) or not isinstance(node.func, ast.Attribute):
            continue
        attr = node.func.attr
        if attr == "reduceat":
            a = _arg(node, 1, "indices")
            if a is not None and not (_is_ix(a) or isinstance(a, (ast.List, ast.Tuple))):
                out.append((node.lineno, "reduceat indices"))
        elif _is_np(node, "take") or _is_np(node, "choose"):
            a = _arg(node, 1, "indices") if attr == "take" else _arg(node, 0, "a")
            if a is not None and not _is_ix(a):
                out.append((node.lineno, f"np.{attr} indices"))
        elif attr == "take":
            a = _arg(node, 0, "indices")
            if a is not None and not _is_ix(a):
                out.append((node.lineno, ".take indices"))
        elif _is_np(node, "repeat"):
            a = _arg(node, 1, "repeats")
            if a is not None and not (_is_ix(a) or _plain_count(a)):
                out.append((node.lineno, "np.repeat counts"))
        elif _is_np(node, "bincount"):
            a = _arg(node, 0, "x")
            if a is not None and not _is_ix(a):
                out.append((node.lineno, "np.bincount values"))
    return out


def test_every_intp_index_argument_goes_through_ix():
    bad = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            for line, what in violations(ast.parse(path.read_text(), str(path))):
                bad.append(f"{path.relative_to(ROOT)}:{line}: {what}")
    assert not bad, "wrap these in dsp.indexing.ix (int64 fails on 32-bit numpy):\n" + "\n".join(bad)


@pytest.mark.parametrize("src", [
    "np.add.reduceat(x, starts)", "x.take(i)", "np.take(x, i, axis=0)", "np.repeat(a, counts)",
    "np.bincount(idx, minlength=4)", "np.repeat(a, repeats=n)"])
def test_the_check_finds_an_unwrapped_argument(src):
    assert violations(ast.parse(src))
    wrapped = src.replace("starts)", "ix(starts))").replace("(i)", "(ix(i))").replace("x, i,", "x, ix(i),") \
        .replace("counts)", "ix(counts))").replace("(idx,", "(ix(idx),").replace("repeats=n", "repeats=ix(n)")
    assert not violations(ast.parse(wrapped)), wrapped


def test_ix_is_intp_and_copies_only_when_needed():
    a = np.arange(5, dtype=np.intp)
    assert ix(a) is a
    b = ix(np.array([1, 2], dtype=np.int64))
    assert b.dtype == np.intp and b.tolist() == [1, 2]
    assert ix(3).dtype == np.intp and int(ix(3)) == 3
