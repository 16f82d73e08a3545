"""CLI conventions: exit codes 0/1/2, one-line errors without tracebacks, no partial output."""

import subprocess
import sys
from pathlib import Path

import pytest

from sdr_reader import cli
from sdr_reader.commands import simulate_channel

ROOT = Path(__file__).resolve().parents[1]


def run_cli(*args):
    p = subprocess.run([sys.executable, "-m", "sdr_reader", *args], cwd=ROOT, capture_output=True, text=True)
    return p.returncode, p.stdout, p.stderr


def test_usage_errors_exit_2_with_one_line():
    code, out, err = run_cli("frobnicate")
    assert code == 2 and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and "invalid choice" in err
    code, _, err = run_cli()
    assert code == 2


def test_version():
    code, out, _ = run_cli("--version")
    assert code == 0 and out.startswith("sdr-reader ")


def test_missing_capture_exit_2_and_no_output(tmp_path):
    out = tmp_path / "reads.jsonl"
    code, _, err = run_cli("info", str(tmp_path / "nope.sigmf-meta"))
    assert code == 2 and "nope.sigmf-meta" in err and "Traceback" not in err
    assert not out.exists()


def test_simulate_channel_writes_capture_and_truth(tmp_path):
    base = tmp_path / "ch"
    assert cli.main(["simulate", "channel", "--out", str(base), "--duration", "0.01", "--quiet"]) == 0
    for suffix in (".sigmf-meta", ".sigmf-data", ".truth.json"):
        assert Path(str(base) + suffix).exists()
    from drivers.capture import read_capture

    x, info = read_capture(str(base) + ".sigmf-meta")
    assert len(x) == 20_000 and float(info.rate) == 2e6
    # carrier leakage 0.5 dominates the mean; the tag's +-h square wave averages out
    assert abs(x.mean() - 0.5) < 0.01


def test_internal_error_exit_1_one_line(monkeypatch, tmp_path, capsys):
    def boom(*a, **k):
        raise ZeroDivisionError("synthetic failure")

    monkeypatch.setattr(simulate_channel, "synthesize", boom)
    code = cli.main(["simulate", "channel", "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert code == 1 and "internal error: ZeroDivisionError: synthetic failure" in err
    assert "Traceback" not in err


def test_bad_option_value_exit_2(tmp_path, capsys):
    code = cli.main(["simulate", "channel", "--out", str(tmp_path / "x"), "--rate", "-5"])
    assert code == 2
    assert "--rate" in capsys.readouterr().err


def test_simulate_gen2_warns_when_the_reader_timing_is_outside_gen2(tmp_path, capsys):
    """BLF 160 kHz with DR 8 and Tari 25 us: TRcal 50 us < 1.1 RTcal (82.5 us); the capture is
    still written (off-spec captures test decoders), with a warning naming the limit."""
    base = tmp_path / "g2"
    assert cli.main(["simulate", "gen2", "--out", str(base), "--blf", "160e3", "--rounds", "1"]) == 0
    err = capsys.readouterr().err
    assert "TRcal 0.667 RTcal outside 1.1-3.0" in err and (tmp_path / "g2.sigmf-meta").exists()
    assert cli.main(["simulate", "gen2", "--out", str(base), "--blf", "160e3", "--tari", "12.5e-6",
                     "--rounds", "1"]) == 0
    assert "outside Gen2" not in capsys.readouterr().err
