"""``sdr-reader info``: reported metadata, streamed power summary, bad input -> exit 2."""

import json
from pathlib import Path

import numpy as np
import pytest

from drivers.sigmf import SigMFWriter, write_sigmf
from sdr_reader.cli import main
from sdr_reader.commands.info import BLOCK, PowerSummary

REALDATA = Path(__file__).resolve().parents[2] / "shared" / "realdata"


def _info_json(capsys, *argv):
    code = main(["info", *map(str, argv), "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    return json.loads(out)


def _signal(n=64 * BLOCK):
    """Quiet first 20 % (noise at 1e-3 rms per component), then a 0.5-amplitude tone + DC."""
    rng = np.random.default_rng(7)
    x = (1e-3 * (rng.standard_normal(n) + 1j * rng.standard_normal(n))).astype(np.complex64)
    loud = np.arange(n) >= n // 5
    x[loud] += (0.5 * np.exp(2j * np.pi * 0.0123 * np.arange(n)) + (0.1 - 0.05j))[loud]
    return x


def test_sigmf_cf32_summary(tmp_path, capsys):
    x = _signal()
    write_sigmf(tmp_path / "a", x, 2e6, 915e6, datetime_utc=1.7e9,
                annotations=[{"sample_start": 0, "sample_count": 10}, {"sample_start": 5}])
    d = _info_json(capsys, tmp_path / "a.sigmf-meta")
    assert d["datatype"] == "cf32_le" and d["rate"] == 2e6 and d["center_freq"] == 915e6
    assert d["n_samples"] == len(x) and d["duration_s"] == pytest.approx(len(x) / 2e6)
    assert d["utc_start"] == "2023-11-14T22:13:20.000000Z" and d["annotations"] == 2
    p = d["power"]
    ref = np.mean(np.abs(x.astype(np.complex128)) ** 2)
    assert p["mean_power_dbfs"] == pytest.approx(10 * np.log10(ref), abs=1e-6)
    assert p["peak_abs"] == pytest.approx(np.abs(x).max(), rel=1e-6)
    dc = x.astype(np.complex128).mean()
    assert p["dc_i"] == pytest.approx(dc.real, abs=1e-9) and p["dc_q"] == pytest.approx(dc.imag, abs=1e-9)
    # noise floor: quiet blocks hold 2e-6 power = -57.0 dBFS; median block: tone + DC
    assert p["noise_floor_dbfs"] == pytest.approx(10 * np.log10(2e-6), abs=0.3)
    loud_power = 0.25 + abs(0.1 - 0.05j) ** 2
    assert p["median_block_power_dbfs"] == pytest.approx(10 * np.log10(loud_power), abs=0.2)
    assert p["clipped_fraction"] is None  # float samples have no full scale


def test_sigmf_ci16_text_and_clipping(tmp_path, capsys):
    x = _signal()
    x[100:110] = 3.0 + 0j          # 10 samples clip on I
    x[200:205] = -0.2 - 1.0j       # 5 samples at the negative Q code (-32768)
    write_sigmf(tmp_path / "q", x, 1e6, 868e6, datatype="ci16_le")
    d = _info_json(capsys, tmp_path / "q")
    assert d["datatype"] == "ci16_le" and d["sample_size"] == 4
    assert d["power"]["clipped_fraction"] == pytest.approx(15 / len(x))
    assert main(["info", str(tmp_path / "q.sigmf-data")]) == 0
    out = capsys.readouterr().out
    assert "ci16_le" in out and "1,000,000 S/s" in out and "868.000000 MHz" in out
    assert f"duration      {len(x) / 1e6:.6f} s" in out and "start UTC     unknown" in out
    assert "clipping      0.0229% of samples at full scale" in out


def test_raw_cf32_needs_rate(tmp_path, capsys):
    x = _signal(10 * BLOCK)
    x.tofile(tmp_path / "r.cf32")
    d = _info_json(capsys, tmp_path / "r.cf32", "--rate", "2.5e6", "--freq", "915e6")
    assert d["format"] == "raw" and d["rate"] == 2.5e6 and d["center_freq"] == 915e6
    assert d["duration_s"] == pytest.approx(len(x) / 2.5e6)
    assert main(["info", str(tmp_path / "r.cf32")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "r.cf32: a raw cf32_le file has no sample rate; give --rate" in err


def test_segments_listed(tmp_path, capsys):
    with SigMFWriter(tmp_path / "s", 1e6, "ci8", 915e6, datetime_utc=100.0) as w:
        w.write(np.zeros(3000, np.complex64))
        w.new_segment(lost=500, datetime_utc=200.0, frequency=916e6)
        w.write(np.ones(2000, np.complex64) * 0.5)
    d = _info_json(capsys, tmp_path / "s")
    assert d["lost_samples"] == 500 and d["duration_s"] == pytest.approx(5500e-6)
    assert d["segments"] == [
        {"sample_start": 0, "global_index": 0, "frequency": 915e6, "datetime": "1970-01-01T00:01:40.000000Z"},
        {"sample_start": 3000, "global_index": 3500, "frequency": 916e6, "datetime": "1970-01-01T00:03:20.000000Z"}]
    main(["info", str(tmp_path / "s")])
    out = capsys.readouterr().out
    assert "(+500 lost between segments)" in out and "[1] sample 3000 global 3500, 916.000000 MHz" in out


def test_bad_inputs_exit_2(tmp_path, capsys):
    x = _signal(4 * BLOCK)
    x[[10, 2000, 3000]] = np.nan
    x.tofile(tmp_path / "n.cf32")
    (tmp_path / "bad.sigmf-meta").write_text("{oops")
    (tmp_path / "bad.sigmf-data").write_bytes(b"")
    cases = [
        ([str(tmp_path / "nope.cf32"), "--rate", "1e6"], "nope.cf32: no such file"),
        ([str(tmp_path / "n.cf32"), "--rate", "1e6"], "n.cf32: 3 NaN/Inf samples (first at sample 10)"),
        ([str(tmp_path / "n.cf32"), "--rate", "-1"], "must be positive"),
        ([str(tmp_path / "bad.sigmf-meta")], "bad.sigmf-meta: not JSON"),
    ]
    for argv, msg in cases:
        assert main(["info", *argv]) == 2
        out, err = capsys.readouterr()
        assert msg in err and err.strip().count("\n") == 0 and "Traceback" not in err and out == ""
    d = _info_json(capsys, tmp_path / "n.cf32", "--rate", "1e6", "--nonfinite", "zero")
    assert d["power"]["nonfinite_zeroed"] == 3


def test_power_summary_is_chunk_invariant():
    x = _signal(20 * BLOCK + 77)
    whole = PowerSummary(32767 / 32768)
    whole.add(x)
    rng = np.random.default_rng(0)
    cuts = np.sort(rng.integers(0, len(x), 40))
    parts = PowerSummary(32767 / 32768)
    for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(x)]):
        parts.add(x[a:b])
    dw, dp = whole.to_dict(), parts.to_dict()
    assert whole.n_blocks == parts.n_blocks == 20
    assert np.array_equal(whole.hist, parts.hist)
    for k in dw:
        assert dw[k] == pytest.approx(dp[k], rel=1e-9, abs=1e-12), k


def test_real_usrp_capture(capsys):
    p = REALDATA / "gen2_usrp_ibk23" / "matched_filter_400ksps.cf32"
    if not p.exists():
        pytest.skip(f"real data not available at {p}")
    d = _info_json(capsys, p, "--rate", "400000", "--freq", "910e6")
    assert d["n_samples"] == 508224 and d["duration_s"] == pytest.approx(1.27056)
    # carrier off for the first ~10.7 ms at |x|~0.47 (-6.6 dBFS), CW at |x|~6.3 (16 dBFS)
    assert d["power"]["noise_floor_dbfs"] == pytest.approx(20 * np.log10(0.47), abs=1.0)
    assert d["power"]["median_block_power_dbfs"] == pytest.approx(20 * np.log10(6.3), abs=1.0)
