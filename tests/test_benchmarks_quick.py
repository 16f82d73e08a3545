"""`make bench` runs every benchmark script with --quick: each script with options must take it."""

from pathlib import Path

import pytest

BENCH = sorted((Path(__file__).resolve().parents[1] / "benchmarks").glob("*.py"))


@pytest.mark.parametrize("path", [p for p in BENCH if "argparse" in p.read_text()], ids=lambda p: p.name)
def test_benchmark_takes_quick(path):
    assert '"--quick"' in path.read_text(), f"{path.name}: no --quick option (make bench passes it)"
