"""SigMF datatypes, reader, writer, segments/anchors, overrides and bad metadata."""

import json
from fractions import Fraction

import numpy as np
import pytest

from drivers.capture import open_capture, read_capture
from drivers.datatypes import lookup, parse_rate
from drivers.sigmf import (Annotation, SigMFWriter, format_datetime, parse_datetime,
                           sigmf_paths, write_sigmf)
from sdr_reader.errors import InputError

INT_TYPES = ["ci16_le", "ci16_be", "ci8", "cu8", "cu16_le", "ri16_le"]  # <= 16 bits: exact


def _tone(n, amp=0.5, f=0.01):
    return (amp * np.exp(2j * np.pi * f * np.arange(n))).astype(np.complex64)


# --------------------------------------------------------------------------- datatypes
def test_datatype_scaling_conventions():
    ci16 = lookup("ci16_le")
    y = ci16.from_bytes(np.array([32767, -32768, 0, 16384], "<i2").tobytes())
    assert y[0] == np.complex64(32767 / 32768 - 1j)
    assert y[1] == np.complex64(0.5j)
    ci8 = lookup("ci8")
    assert ci8.from_bytes(np.array([-128, 64], "i1").tobytes())[0] == np.complex64(-1 + 0.5j)
    cu8 = lookup("cu8")
    y = cu8.from_bytes(np.array([0, 255, 127, 128], "u1").tobytes())
    assert y[0] == np.complex64(-127.5 / 128 + 127.5j / 128)
    assert y[1] == np.complex64(-0.5 / 128 + 0.5j / 128)
    rf32 = lookup("rf32_le")
    y = rf32.from_bytes(np.array([1.5, -2.0], "<f4").tobytes())
    assert y.dtype == np.complex64 and list(y) == [1.5 + 0j, -2.0 + 0j]
    be = lookup("ci16_be")
    assert be.from_bytes(np.array([256], ">i2").tobytes() * 2)[0] == np.complex64(256 / 32768 * (1 + 1j))
    assert lookup("CI16").name == "ci16_le" and lookup("cf32").sample_size == 8
    assert lookup("cu8").sample_size == 2 and lookup("ri16_le").sample_size == 2
    assert lookup("ci16_le").clip_level == pytest.approx(32767 / 32768)
    assert lookup("cu8").clip_level == pytest.approx(127.5 / 128)


@pytest.mark.parametrize("name", INT_TYPES)
def test_integer_codes_round_trip_exactly(name):
    dt = lookup(name)
    info = np.iinfo(dt.component)
    rng = np.random.default_rng(1)
    codes = rng.integers(info.min, info.max, 1000, endpoint=True).astype(dt.component)
    codes[:2] = [info.min, info.max]
    assert np.array_equal(dt.to_raw(dt.from_raw(codes)), codes)


def test_writer_clips_and_rounds():
    dt = lookup("ci16_le")
    codes = dt.to_raw(np.array([2.0 - 2.0j, 0.49999 / 32768 + 0.50001j / 32768], np.complex128))
    assert list(codes) == [32767, -32768, 0, 1]
    with pytest.raises(ValueError):
        dt.to_raw(np.array([np.nan], np.complex64))


@pytest.mark.parametrize("bad", ["cf16_le", "ci64_le", "ci8_le", "cx32", "", 5, None])
def test_unknown_datatype(bad):
    with pytest.raises(InputError, match="datatype"):
        lookup(bad, "f.sigmf-meta")


@pytest.mark.parametrize("bad", [0, -1, "abc", float("nan"), float("inf"), True, None, [2e6], 5e-324, 10**400])
def test_bad_rates(bad):
    with pytest.raises(InputError, match="f.cf32"):
        parse_rate(bad, "f.cf32")


def test_rate_exact():
    assert parse_rate("2e6", "x") == Fraction(2000000)
    assert parse_rate(2.5e6, "x") == Fraction(2500000)


# --------------------------------------------------------------------------- datetime
def test_datetime_parsing():
    assert parse_datetime("1970-01-01T00:00:10Z", "m") == 10.0
    assert parse_datetime("2024-02-29T12:00:00.123456789Z", "m") == pytest.approx(1709208000.123456789, abs=1e-6)
    assert parse_datetime("2024-02-29T13:00:00+01:00", "m") == 1709208000.0
    assert format_datetime(1709208000.25) == "2024-02-29T12:00:00.250000Z"
    for bad in ["2024-02-30T00:00:00Z", "yesterday", "2024-01-01", 17, "2024-13-01T00:00:00Z"]:
        with pytest.raises(InputError, match="m: datetime"):
            parse_datetime(bad, "m")


# --------------------------------------------------------------------------- round trip
def test_round_trip_cf32_exact_and_metadata(tmp_path):
    x = (np.random.default_rng(0).standard_normal(5000) * 0.3).astype(np.float32).view(np.complex64)
    anns = [Annotation(100, 50, "rn16", "tag reply", 914.9e6, 915.1e6, {"sdr_reader:epc": "E200"}),
            {"sample_start": 10, "sample_count": 5, "label": "query"}]
    write_sigmf(tmp_path / "rec", x, 2e6, 915e6, datetime_utc=1.7e9 + 0.5, annotations=anns,
                global_extra={"core:description": "test"})
    meta = json.loads((tmp_path / "rec.sigmf-meta").read_text())
    assert meta["global"]["core:version"] == "1.0.0"
    assert meta["captures"] == [{"core:sample_start": 0, "core:frequency": 915e6,
                                 "core:datetime": "2023-11-14T22:13:20.500000Z"}]
    assert [a["core:sample_start"] for a in meta["annotations"]] == [10, 100]
    for form in ("rec", "rec.sigmf-meta", "rec.sigmf-data"):
        y, info = read_capture(tmp_path / form)
        assert np.array_equal(y, x)
        assert info.rate == 2000000 and info.center_freq == 915e6 and info.n_samples == 2500
        assert info.duration_s == pytest.approx(2500 / 2e6)
        assert info.utc_start == pytest.approx(1.7e9 + 0.5)
        assert info.datatype == "cf32_le" and info.format == "sigmf"
    assert info.annotations[1] == Annotation(100, 50, "rn16", "tag reply", 914.9e6, 915.1e6)
    assert info.annotations[1].extra == {"sdr_reader:epc": "E200"}
    assert info.annotations[0].label == "query"


def test_round_trip_ci16_quantization(tmp_path):
    x = _tone(4096, 0.7)
    write_sigmf(tmp_path / "q", x, 1e6, datatype="ci16_le")
    assert (tmp_path / "q.sigmf-data").stat().st_size == 4096 * 4
    y, info = read_capture(tmp_path / "q")
    assert info.center_freq is None and info.utc_start is None
    err = np.abs(y - x).max()
    assert 0 < err <= np.sqrt(2) * 0.5 / 32768 + 1e-9


def _segmented(tmp_path, chunk=100):
    x = _tone(1000)
    with SigMFWriter(tmp_path / "s", 1e6, "cf32_le", 915e6, datetime_utc=1000.0) as w:
        w.write(x[:300])
        w.new_segment(lost=50)
        w.write(x[300:700])
        w.new_segment(datetime_utc=2000.0, frequency=916e6)
        w.write(x[700:])
        w.annotate(310, 20, "reply", "after gap", freq_lower_edge=1.0)
    return x, open_capture(tmp_path / "s", chunk_samples=chunk)


def test_segments_lost_samples_and_anchors(tmp_path):
    x, src = _segmented(tmp_path, chunk=128)
    chunks = list(src.chunks())
    # no chunk straddles a segment boundary (file indices 300 and 700)
    spans = [(c.start, c.end) for c in chunks]
    assert spans[:3] == [(0, 128), (128, 256), (256, 300)]
    assert spans[3] == (350, 478) and chunks[3].lost_before == 50
    assert [c.lost_before for c in chunks].count(50) == 1 and sum(c.lost_before for c in chunks) == 50
    assert spans[-1][1] == 1050
    seg2 = [c for c in chunks if c.start >= 750]
    assert seg2[0].start == 750
    # the first segment's UTC extends over the gap on the sample clock; a new datetime re-anchors
    assert chunks[3].anchor.utc_at(350) == pytest.approx(1000.0 + 350e-6)
    assert seg2[0].anchor is not chunks[3].anchor and seg2[0].anchor.utc_at(750) == 2000.0
    assert seg2[0].time_s() == pytest.approx(750e-6)
    assert np.array_equal(np.concatenate([c.data for c in chunks]), x)
    info = src.info
    assert info.lost_samples == 50 and info.duration_s == pytest.approx(1050e-6)
    assert [s.sample_start for s in info.segments] == [0, 300, 700]
    assert [s.global_index for s in info.segments] == [0, 350, 750]
    assert [s.frequency for s in info.segments] == [915e6, 915e6, 916e6]
    assert info.annotations[0].freq_lower_edge == 1.0 and info.annotations[0].comment == "after gap"


def test_gap_reported_as_health(tmp_path):
    _, src = _segmented(tmp_path, chunk=1000)
    events = []
    for c in src.chunks():
        events += [(h.event, h.sample, h.lost_samples, h.total_lost) for h in src.health()]
    assert events == [("gap", 350, 50, 50)]


def test_first_segment_datetime_refers_to_its_sample_start(tmp_path):
    write_sigmf(tmp_path / "d", _tone(100), 1000, captures=[
        {"core:sample_start": 10, "core:datetime": "1970-01-01T00:01:00Z"}])
    src = open_capture(tmp_path / "d")
    assert src.utc_start == pytest.approx(60.0 - 0.01)
    c = next(iter(src.chunks()))
    assert c.anchor.utc_at(10) == pytest.approx(60.0)


def test_header_and_trailing_bytes(tmp_path):
    x = _tone(64)
    base = tmp_path / "h"
    meta_p, data_p = sigmf_paths(base)
    data_p.write_bytes(b"HDR!" * 4 + x.tobytes() + b"TAIL")
    meta_p.write_text(json.dumps({
        "global": {"core:datatype": "cf32_le", "core:sample_rate": 8, "core:trailing_bytes": 4},
        "captures": [{"core:sample_start": 0, "core:header_bytes": 16}], "annotations": []}))
    y, info = read_capture(base)
    assert np.array_equal(y, x) and info.n_samples == 64


# --------------------------------------------------------------------------- overrides
def test_rate_freq_datatype_must_agree(tmp_path):
    write_sigmf(tmp_path / "o", _tone(10), 2e6, 915e6)
    assert open_capture(tmp_path / "o", rate="2e6", freq=915e6, datatype="cf32_le").rate == 2000000
    with pytest.raises(InputError, match="--rate 1e.06 disagrees"):
        open_capture(tmp_path / "o", rate=1e6)
    with pytest.raises(InputError, match="--freq .* disagrees"):
        open_capture(tmp_path / "o", freq=868e6)
    with pytest.raises(InputError, match="--datatype ci16_le disagrees"):
        open_capture(tmp_path / "o", datatype="ci16_le")
    write_sigmf(tmp_path / "nf", _tone(10), 2e6)
    assert open_capture(tmp_path / "nf", freq=868e6).center_freq == 868e6


# --------------------------------------------------------------------------- bad input
def _meta(tmp_path, doc, data=b"\0" * 80, name="bad"):
    meta_p, data_p = sigmf_paths(tmp_path / name)
    meta_p.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    if data is not None:
        data_p.write_bytes(data)
    return meta_p


GOOD_GLOBAL = {"core:datatype": "cf32_le", "core:sample_rate": 1e6, "core:version": "1.0.0"}


@pytest.mark.parametrize("doc, pattern", [
    ("{not json", "not JSON"),
    ("[1, 2]", "not a SigMF metadata object"),
    ({"captures": []}, "'global' object is missing"),
    ({"global": {"core:sample_rate": 1e6}}, "core:datatype is missing"),
    ({"global": {"core:datatype": "cf32_le"}}, "core:sample_rate is missing"),
    ({"global": {"core:datatype": "cq32", "core:sample_rate": 1}}, "unknown datatype 'cq32'"),
    ({"global": {"core:datatype": "cf32_le", "core:sample_rate": 0}}, "must be positive"),
    ({"global": {"core:datatype": "cf32_le", "core:sample_rate": -5}}, "must be positive"),
    ({"global": {"core:datatype": "cf32_le", "core:sample_rate": "fast"}}, "not a number"),
    ({"global": GOOD_GLOBAL, "captures": [{"core:sample_start": 11}]}, "shorter than the metadata claims"),
    ({"global": GOOD_GLOBAL, "annotations": [{"core:sample_start": 5, "core:sample_count": 6}]},
     "annotations\\[0\\] ends at sample 11"),
    ({"global": GOOD_GLOBAL, "captures": [{"core:sample_start": 0, "core:global_index": 100},
                                          {"core:sample_start": 5, "core:global_index": 102}]},
     "global_index advances by 2 over 5"),
    ({"global": GOOD_GLOBAL, "captures": [{"core:sample_start": 5}, {"core:sample_start": 2}]},
     "must be sorted"),
    ({"global": GOOD_GLOBAL, "captures": [{"core:datetime": "noon"}]}, "not ISO 8601"),
    ({"global": dict(GOOD_GLOBAL, **{"core:num_channels": 2})}, "num_channels 2 is not supported"),
])
def test_bad_metadata(tmp_path, doc, pattern):
    meta_p = _meta(tmp_path, doc)
    with pytest.raises(InputError, match=pattern) as e:
        open_capture(meta_p)
    assert "bad.sigmf" in str(e.value) and "\n" not in str(e.value)


def test_data_size_not_multiple(tmp_path):
    meta_p = _meta(tmp_path, {"global": GOOD_GLOBAL}, data=b"\0" * 81)
    with pytest.raises(InputError, match="bad.sigmf-data: 81 bytes .* not a multiple of the 8-byte"):
        open_capture(meta_p)


def test_missing_files(tmp_path):
    with pytest.raises(InputError, match="nothere.sigmf-meta: no such file"):
        open_capture(tmp_path / "nothere.sigmf-meta")
    meta_p = _meta(tmp_path, {"global": GOOD_GLOBAL}, data=None, name="nodata")
    with pytest.raises(InputError, match="nodata.sigmf-data: no such file"):
        open_capture(meta_p)
    (tmp_path / "orphan.sigmf-data").write_bytes(b"\0" * 8)
    with pytest.raises(InputError, match="orphan.sigmf-meta: no such file"):
        open_capture(tmp_path / "orphan.sigmf-data")
    (tmp_path / "dir.sigmf-meta").mkdir()
    with pytest.raises(InputError, match="is a directory"):
        open_capture(tmp_path / "dir.sigmf-meta")


# --------------------------------------------------------------------------- interop
def test_interop_with_sigmf_package(tmp_path):
    sigmf = pytest.importorskip("sigmf", reason="optional 'sigmf' package not installed")
    from sigmf import SigMFFile, sigmffile

    x = _tone(2000, 0.6)
    write_sigmf(tmp_path / "ours", x, 2e6, 915e6, datatype="ci16_le", datetime_utc=1.7e9,
                annotations=[{"sample_start": 10, "sample_count": 20, "label": "x"}])
    theirs = sigmffile.fromfile(str(tmp_path / "ours.sigmf-meta"))
    theirs.validate()
    assert theirs.get_global_field("core:sample_rate") == 2e6
    assert theirs.get_captures()[0]["core:frequency"] == 915e6
    assert theirs.get_annotations()[0]["core:label"] == "x"
    ours, _ = read_capture(tmp_path / "ours")
    assert np.allclose(theirs.read_samples(), ours, atol=1e-6)

    data = _tone(1500, 0.3)
    data.tofile(tmp_path / "pkg.sigmf-data")
    meta = SigMFFile(data_file=str(tmp_path / "pkg.sigmf-data"), global_info={
        "core:datatype": "cf32_le", "core:sample_rate": 48000,
        "core:version": sigmf.__specification__})
    meta.add_capture(0, metadata={"core:frequency": 433.92e6,
                                  "core:datetime": "2021-06-01T00:00:00.5Z"})
    meta.add_annotation(100, 200, metadata={"core:label": "burst"})
    meta.tofile(str(tmp_path / "pkg.sigmf-meta"))
    y, info = read_capture(tmp_path / "pkg")
    assert np.array_equal(y, data)
    assert info.rate == 48000 and info.center_freq == 433.92e6
    assert info.utc_start == pytest.approx(1622505600.5)
    assert info.annotations[0].sample_count == 200 and info.annotations[0].label == "burst"


def test_writer_rejects_bad_metadata_before_writing(tmp_path):
    with pytest.raises(ValueError):
        write_sigmf(tmp_path / "w", _tone(8), 1e6, center_freq=float("nan"))
    with pytest.raises(ValueError):
        SigMFWriter(tmp_path / "w", 1e6, global_extra={"x": float("inf")})
    with pytest.raises(InputError, match="rate"):
        SigMFWriter(tmp_path / "w", 0)
    assert list(tmp_path.iterdir()) == []


def test_writer_merges_empty_segments(tmp_path):
    with SigMFWriter(tmp_path / "m", 1000, "ci8", 915e6, datetime_utc=10.0) as w:
        w.new_segment(lost=5)              # nothing written yet: no new segment
        w.write(np.zeros(10, np.complex64))
        w.new_segment(lost=3)
        w.new_segment(lost=4, frequency=916e6)  # still empty: merged, losses add up
        w.write(np.zeros(10, np.complex64))
    meta = json.loads((tmp_path / "m.sigmf-meta").read_text())
    assert [(c["core:sample_start"], c["core:global_index"]) for c in meta["captures"]] == [(0, 5), (10, 22)]
    # the first sample came 5 samples (5 ms) after the datetime given for the writer's start
    assert meta["captures"][0]["core:datetime"] == "1970-01-01T00:00:10.005000Z"
    assert "core:datetime" not in meta["captures"][1]
    src = open_capture(tmp_path / "m")
    assert [(c.start, c.lost_before) for c in src.chunks()] == [(0, 0), (17, 7)]
    assert src.info.segments[1].frequency == 916e6


# --------------------------------------------------------------------------- archives
def _archive(tmp_path, names, arc="rec.sigmf", mode="w"):
    import tarfile

    with tarfile.open(tmp_path / arc, mode) as tf:
        for n in names:
            tf.add(tmp_path / n, arcname=f"rec/{n}")
    return tmp_path / arc


def test_archive_streams_from_inside_the_tar(tmp_path):
    x = _tone(3000, 0.4)
    write_sigmf(tmp_path / "a", x, 1e6, 915e6, datatype="ci16_le", datetime_utc=50.0,
                annotations=[{"sample_start": 1, "sample_count": 2}])
    arc = _archive(tmp_path, ["a.sigmf-meta", "a.sigmf-data"])
    src = open_capture(arc, chunk_samples=1000)
    y = np.concatenate([c.data for c in src.chunks()])
    ref, _ = read_capture(tmp_path / "a")
    assert np.array_equal(y, ref)
    assert src.info.rate == 1000000 and src.center_freq == 915e6 and src.utc_start == 50.0
    assert src.info.path == arc and len(src.info.annotations) == 1


def test_bad_archives(tmp_path):
    write_sigmf(tmp_path / "a", _tone(10), 1e6)
    write_sigmf(tmp_path / "b", _tone(10), 1e6)
    two = _archive(tmp_path, ["a.sigmf-meta", "a.sigmf-data", "b.sigmf-meta", "b.sigmf-data"], "two.sigmf")
    with pytest.raises(InputError, match="two.sigmf: holds 2 SigMF recordings"):
        open_capture(two)
    nodata = _archive(tmp_path, ["a.sigmf-meta"], "nodata.sigmf")
    with pytest.raises(InputError, match="rec/a.sigmf-data is missing from the archive"):
        open_capture(nodata)
    gz = _archive(tmp_path, ["a.sigmf-meta", "a.sigmf-data"], "gz.sigmf", "w:gz")
    with pytest.raises(InputError, match="gz.sigmf: not a SigMF archive"):
        open_capture(gz)
    (tmp_path / "junk.sigmf").write_bytes(b"\1" * 700)
    with pytest.raises(InputError, match="junk.sigmf: not a SigMF archive"):
        open_capture(tmp_path / "junk.sigmf")
    with pytest.raises(InputError, match="none.sigmf: no such file"):
        open_capture(tmp_path / "none.sigmf")


def test_archive_from_sigmf_package(tmp_path):
    pytest.importorskip("sigmf", reason="optional 'sigmf' package not installed")
    from sigmf import SigMFFile

    data = _tone(1200, 0.3)
    data.tofile(tmp_path / "pkg.sigmf-data")
    meta = SigMFFile(data_file=str(tmp_path / "pkg.sigmf-data"), global_info={
        "core:datatype": "cf32_le", "core:sample_rate": 250000, "core:version": "1.0.0"})
    meta.add_capture(0, metadata={"core:frequency": 2.4e9})
    path = meta.archive(str(tmp_path / "pkg.sigmf"))
    y, info = read_capture(path)
    assert np.array_equal(y, data) and info.rate == 250000 and info.center_freq == 2.4e9
