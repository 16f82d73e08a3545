"""Raw IQ files: suffixes, rate/freq/datatype from the caller, streaming, non-finite samples."""

import os
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

from drivers.capture import open_capture, read_capture
from drivers.raw import datatype_for_suffix
from sdr_reader.errors import InputError
from sdr_reader.runtime import Collector, Flowgraph

REALDATA = Path(__file__).resolve().parents[2] / "shared" / "realdata"


def _x(n, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.standard_normal(2 * n).astype(np.float32) * 0.2).view(np.complex64)


@pytest.mark.parametrize("suffix, name", [
    (".cf32", "cf32_le"), (".cfile", "cf32_le"), (".fc32", "cf32_le"), (".CF32", "cf32_le"),
    (".cs16", "ci16_le"), (".ci16", "ci16_le"), (".sc16", "ci16_le"),
    (".cs8", "ci8"), (".ci8", "ci8"), (".cu8", "cu8"), (".dat", None),
])
def test_suffixes(suffix, name):
    assert datatype_for_suffix("capture" + suffix) == name


def test_cf32_exact_and_chunked(tmp_path):
    x = _x(10007)
    x.tofile(tmp_path / "a.cf32")
    src = open_capture(tmp_path / "a.cf32", rate="2e6", freq=915e6, chunk_samples=1000)
    assert src.rate == 2000000 and src.center_freq == 915e6 and src.n_samples == 10007
    assert src.utc_start is None and src.info.duration_s == pytest.approx(10007 / 2e6)
    chunks = list(src.chunks())
    assert [c.start for c in chunks] == list(range(0, 10007, 1000))
    assert all(c.data.dtype == np.complex64 and c.lost_before == 0 for c in chunks)
    assert len(chunks[-1].data) == 7
    assert np.array_equal(np.concatenate([c.data for c in chunks]), x)
    assert chunks[5].time_s() == pytest.approx(5000 / 2e6)
    assert np.array_equal(src.read(995, 10), x[995:1005])


@pytest.mark.parametrize("suffix, dtype, scale, offset", [
    (".cs16", "<i2", 1 / 32768, 0.0), (".cs8", "i1", 1 / 128, 0.0), (".cu8", "u1", 1 / 128, 127.5)])
def test_integer_raw_scaling(tmp_path, suffix, dtype, scale, offset):
    info = np.iinfo(np.dtype(dtype))
    codes = np.random.default_rng(3).integers(info.min, info.max, 2 * 3001, endpoint=True).astype(dtype)
    codes.tofile(tmp_path / ("b" + suffix))
    y, ci = read_capture(tmp_path / ("b" + suffix), rate=1e6)
    ref = (codes.astype(np.float64) - offset) * scale
    assert np.allclose(y.real, ref[0::2], rtol=0, atol=1e-7)
    assert np.allclose(y.imag, ref[1::2], rtol=0, atol=1e-7)
    assert ci.n_samples == 3001


def test_datatype_override(tmp_path):
    codes = np.arange(-8, 8, dtype="<i2")
    codes.tofile(tmp_path / "c.bin")
    y, info = read_capture(tmp_path / "c.bin", rate=100, datatype="ci16_le")
    assert info.datatype == "ci16_le" and len(y) == 8 and y[0] == np.complex64((-8 - 7j) / 32768)
    # the override beats the suffix: the same bytes read as cu8 give 16 samples
    codes.tofile(tmp_path / "c.cf32")
    y, info = read_capture(tmp_path / "c.cf32", rate=100, datatype="cu8")
    assert len(y) == 16 and info.datatype == "cu8"


def test_bad_raw_inputs(tmp_path):
    (tmp_path / "odd.cs16").write_bytes(b"\0" * 6)
    with pytest.raises(InputError, match="odd.cs16: size 6 bytes is not a multiple of the 4-byte ci16_le"):
        open_capture(tmp_path / "odd.cs16", rate=1e6)
    (tmp_path / "ok.cf32").write_bytes(b"\0" * 16)
    with pytest.raises(InputError, match="ok.cf32: a raw cf32_le file has no sample rate; give --rate"):
        open_capture(tmp_path / "ok.cf32")
    for bad, msg in [(0, "must be positive"), (-2e6, "must be positive"), ("two", "not a number"),
                     ("nan", "not finite")]:
        with pytest.raises(InputError, match=f"ok.cf32: --rate: sample rate .* {msg}"):
            open_capture(tmp_path / "ok.cf32", rate=bad)
    with pytest.raises(InputError, match="ok.cf32: --freq: frequency 'x' is not a number"):
        open_capture(tmp_path / "ok.cf32", rate=1, freq="x")
    (tmp_path / "what.xyz").write_bytes(b"\0" * 16)
    with pytest.raises(InputError, match="what.xyz: unknown capture format .*give --datatype"):
        open_capture(tmp_path / "what.xyz", rate=1)
    with pytest.raises(InputError, match="ok.cf32: unknown datatype 'cf12'"):
        open_capture(tmp_path / "ok.cf32", rate=1, datatype="cf12")
    with pytest.raises(InputError, match="missing.cf32: no such file"):
        open_capture(tmp_path / "missing.cf32", rate=1)
    (tmp_path / "d.cf32").mkdir()
    with pytest.raises(InputError, match="d.cf32: is a directory"):
        open_capture(tmp_path / "d.cf32", rate=1)
    with pytest.raises(InputError, match="nonfinite policy 'skip'"):
        open_capture(tmp_path / "ok.cf32", rate=1, nonfinite="skip")


@pytest.mark.skipif(os.geteuid() == 0, reason="root can read files without read permission")
def test_unreadable(tmp_path):
    p = tmp_path / "locked.cf32"
    p.write_bytes(b"\0" * 8)
    p.chmod(0)
    with pytest.raises(InputError, match="locked.cf32: cannot read"):
        open_capture(p, rate=1)


def test_empty_file_is_valid(tmp_path):
    (tmp_path / "e.cf32").write_bytes(b"")
    src = open_capture(tmp_path / "e.cf32", rate=1e6)
    assert src.n_samples == 0 and list(src.chunks()) == []


def _with_nonfinite(tmp_path):
    x = _x(5000, 1)
    x[1234] = np.nan
    x[1235] = complex(0, np.inf)
    x[4321] = complex(-np.inf, 1)
    x.tofile(tmp_path / "n.cf32")
    return x


def test_nonfinite_error_mid_stream_with_total_count(tmp_path):
    _with_nonfinite(tmp_path)
    src = open_capture(tmp_path / "n.cf32", rate=1e6, chunk_samples=1000)
    seen = []
    with pytest.raises(InputError, match=r"n.cf32: 3 NaN/Inf samples \(first at sample 1234\)") as e:
        for c in src.chunks():
            seen.append(c.start)
    assert seen == [0]  # the error came mid-run, after the first clean chunk
    assert "--nonfinite zero" in str(e.value)


def test_nonfinite_zero_reports_health(tmp_path):
    x = _with_nonfinite(tmp_path)
    src = open_capture(tmp_path / "n.cf32", rate=1e6, chunk_samples=1000, nonfinite="zero")
    fg = Flowgraph(src)
    data, health = Collector(), Collector()
    fg.connect(fg.SOURCE, data)
    fg.connect(fg.SOURCE, health, "health")
    fg.run()
    y = data.concatenated()
    ref = x.copy()
    ref[[1234, 1235, 4321]] = 0
    assert np.array_equal(y, ref)
    assert [(h.event, h.sample) for h in health.items] == [("nonfinite", 1234), ("nonfinite", 4321)]
    assert "2 NaN/Inf samples zeroed" in health.items[0].detail
    assert src.nonfinite_count == 3


def test_truncated_while_reading(tmp_path):
    p = tmp_path / "t.cf32"
    _x(3000).tofile(p)
    src = open_capture(p, rate=1, chunk_samples=1000)
    it = src.chunks()
    next(it)
    with open(p, "r+b") as f:
        f.truncate(8 * 1500)
    with pytest.raises(InputError, match="t.cf32: file ended 500 samples early"):
        list(it)


def test_streaming_memory_is_constant(tmp_path):
    n = 1 << 20  # 8 MB of cf32, 4 MB of ci16
    _x(n).tofile(tmp_path / "big.cf32")
    np.zeros(2 * n, np.int16).tofile(tmp_path / "big.cs16")
    for name in ("big.cf32", "big.cs16"):
        src = open_capture(tmp_path / name, rate=1e6, chunk_samples=8192)
        tracemalloc.start()
        total = 0
        for c in src.chunks():
            total += len(c.data)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert total == n
        assert peak < 600_000, f"{name}: peak {peak} bytes while streaming"


def test_real_usrp_capture():
    p = REALDATA / "gen2_usrp_ibk23" / "matched_filter_400ksps.cf32"
    if not p.exists():
        pytest.skip(f"real data not available at {p}")
    src = open_capture(p, rate=400e3, freq=910e6)
    assert src.n_samples == 508224
    assert src.info.duration_s == pytest.approx(1.27056)
    a = np.concatenate([np.abs(c.data) for c in src.chunks()])
    # README check run: carrier off for the first ~10.7 ms (|x|~0.468), CW |x| median ~6.318
    assert np.median(a[:4000]) == pytest.approx(0.468, rel=0.1)
    assert np.median(a[a > 4]) == pytest.approx(6.318, rel=0.02)


def test_cf64_beyond_float32_range_is_reported_as_nonfinite_without_a_numpy_warning(tmp_path):
    """A cf64 value beyond float32's range becomes inf on reading: the reader's one-line error
    (or, with nonfinite="zero", a zeroed sample) reports it, and numpy's cast warning does not
    leak to the user."""
    import warnings
    x = np.zeros(2000, dtype=np.complex128)
    x[777] = 1e300 + 0j
    (tmp_path / "big.cf64").write_bytes(x.tobytes())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(InputError, match=r"1 NaN/Inf samples \(first at sample 777\)"):
            read_capture(tmp_path / "big.cf64", rate=1e6)
        y, _ = read_capture(tmp_path / "big.cf64", rate=1e6, nonfinite="zero")
    assert y[777] == 0 and np.all(np.isfinite(y))
