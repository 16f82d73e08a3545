"""Property-based fuzzing of the SigMF metadata reader and the raw reader.

Random or mutated metadata and arbitrary byte lengths must never raise anything but
InputError; valid recordings must round-trip exactly (samples, segments, losses, UTC).
"""

import json
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.capture import open_capture, read_capture
from drivers.datatypes import lookup
from drivers.raw import SUFFIX_DATATYPES
from drivers.sigmf import SigMFWriter, sigmf_paths
from sdr_reader.errors import InputError

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

json_scalars = st.none() | st.booleans() | st.integers(-2**40, 2**70) | st.integers(2**62, 2**1100) | st.floats(allow_nan=True) | st.text(max_size=12)
json_values = st.recursive(json_scalars, lambda kids: st.lists(kids, max_size=4)
                           | st.dictionaries(st.text(max_size=8), kids, max_size=4), max_leaves=12)

CORE_KEYS = ["core:datatype", "core:sample_rate", "core:version", "core:num_channels", "core:dataset",
             "core:trailing_bytes", "core:metadata_only"]
CAPTURE_KEYS = ["core:sample_start", "core:global_index", "core:frequency", "core:datetime", "core:header_bytes"]
ANNOTATION_KEYS = ["core:sample_start", "core:sample_count", "core:label", "core:comment",
                   "core:freq_lower_edge", "core:freq_upper_edge"]
DATATYPE_NAMES = st.sampled_from(["cf32_le", "ci16_le", "ci8", "cu8", "cf64_le", "rf32_le", "cq8", "ci16_xx"])


def _valid_doc():
    return {
        "global": {"core:datatype": "ci16_le", "core:sample_rate": 1e6, "core:version": "1.0.0"},
        "captures": [{"core:sample_start": 0, "core:global_index": 0, "core:frequency": 915e6,
                      "core:datetime": "2024-01-01T00:00:00Z"},
                     {"core:sample_start": 4, "core:global_index": 10}],
        "annotations": [{"core:sample_start": 1, "core:sample_count": 3, "core:label": "a"}],
    }


def _exercise(meta_text: str, data: bytes) -> None:
    """Write the pair, open it and stream every chunk: only InputError may escape."""
    with tempfile.TemporaryDirectory() as d:
        meta_p, data_p = sigmf_paths(Path(d) / "f")
        meta_p.write_text(meta_text)
        data_p.write_bytes(data)
        try:
            src = open_capture(meta_p, chunk_samples=3)
            n = sum(len(c.data) for c in src.chunks())
        except InputError as e:
            msg = str(e)
            assert msg and "\n" not in msg
            return
        assert n == src.n_samples
        assert src.info.rate > 0


@SETTINGS
@given(doc=json_values, nbytes=st.integers(0, 64))
def test_random_json_only_raises_input_error(doc, nbytes):
    _exercise(json.dumps(doc), bytes(nbytes))


@SETTINGS
@given(text=st.text(max_size=60) | st.binary(max_size=60).map(lambda b: b.decode("latin-1")))
def test_random_text_only_raises_input_error(text):
    _exercise(text, bytes(16))


@SETTINGS
@given(section=st.sampled_from(["global", "captures", "annotations", "root"]),
       key=st.sampled_from(CORE_KEYS + CAPTURE_KEYS + ANNOTATION_KEYS + ["x"]),
       root_key=st.sampled_from(["global", "captures", "annotations"]),
       value=json_values | DATATYPE_NAMES | st.integers(-5, 40),
       delete=st.booleans(), nbytes=st.integers(0, 80), index=st.integers(0, 1))
def test_mutated_metadata_only_raises_input_error(section, key, root_key, value, delete, nbytes, index):
    doc = _valid_doc()
    if section == "root":
        target, key = doc, root_key
    elif section == "global":
        target = doc["global"]
    else:
        items = doc[section]
        target = items[min(index, len(items) - 1)]
    if delete:
        target.pop(key, None)
    else:
        target[key] = value
    _exercise(json.dumps(doc), bytes(nbytes))


@SETTINGS
@given(suffix=st.sampled_from(sorted(SUFFIX_DATATYPES) + [".bin", "", ".sigmf"]), nbytes=st.integers(0, 1100),
       rate=st.none() | st.floats(allow_nan=True) | st.integers(-3, 3) | st.integers(-2**1100, 2**1100)
       | st.sampled_from([5e-324, 1e-300, 1e300]) | st.text(max_size=5),
       datatype=st.none() | DATATYPE_NAMES, seed=st.integers(0, 2**32 - 1))
def test_raw_reader(suffix, nbytes, rate, datatype, seed):
    data = np.random.default_rng(seed).integers(0, 256, nbytes, dtype=np.uint8).tobytes()
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / ("r" + suffix)
        p.write_bytes(data)
        try:
            y, info = read_capture(p, rate=rate, datatype=datatype)
        except InputError as e:
            assert str(e) and "\n" not in str(e)
            return
    dt = lookup(info.datatype)
    assert len(data) % dt.sample_size == 0
    ref = dt.from_bytes(data)
    assert np.array_equal(y, ref, equal_nan=False) or (dt.is_float and not np.isfinite(ref).all())
    if dt.is_float:
        assert np.isfinite(y).all()  # never a silently passed NaN (error mode raises instead)
    elif dt.component.itemsize <= 2:  # 32-bit codes keep complex64's 24-bit precision only
        assert np.array_equal(dt.to_raw(y), np.frombuffer(data, dt.component))  # exact round trip


segment_plans = st.lists(st.tuples(st.integers(0, 40), st.integers(0, 1000),
                                   st.none() | st.floats(0, 2e9, allow_nan=False)), min_size=1, max_size=5)


@SETTINGS
@given(name=st.sampled_from(["ci16_le", "ci8", "cu8", "cu16_le", "ci16_be"]), plans=segment_plans,
       rate=st.integers(1, 10**9), chunk=st.integers(1, 50), seed=st.integers(0, 2**32 - 1))
def test_valid_recordings_round_trip_exactly(name, plans, rate, chunk, seed):
    """Random integer codes in random segments (lengths, losses, datetimes) round-trip."""
    dt = lookup(name)
    info = np.iinfo(dt.component)
    rng = np.random.default_rng(seed)
    total = sum(n for n, _, _ in plans)
    codes = rng.integers(info.min, info.max, 2 * total, endpoint=True).astype(dt.component)
    x = dt.from_raw(codes)
    with tempfile.TemporaryDirectory() as d:
        base = Path(d) / "rt"
        with SigMFWriter(base, rate, name, center_freq=915e6, datetime_utc=plans[0][2]) as w:
            pos = 0
            for i, (n, lost, utc) in enumerate(plans):
                if i:
                    w.new_segment(lost=lost, datetime_utc=utc)
                w.write(x[pos:pos + n])
                pos += n
        assert np.array_equal(np.fromfile(sigmf_paths(base)[1], dt.component), codes)
        src = open_capture(base, chunk_samples=chunk)
        chunks = list(src.chunks())
    y = np.concatenate([c.data for c in chunks]) if chunks else np.zeros(0, np.complex64)
    assert np.array_equal(y, x)
    assert np.array_equal(dt.to_raw(y), codes)
    # absolute index = file index + every loss that follows at least one written sample
    counted = []  # (file position of the segment, samples lost before it)
    p = 0
    for i, (n, lost, _) in enumerate(plans):
        if i and p > 0 and lost:
            counted.append((p, lost))
        p += n
    assert src.info.lost_samples == sum(lost for _, lost in counted)
    f = 0
    for c in chunks:
        assert 1 <= len(c.data) <= chunk
        assert c.start == f + sum(lost for q, lost in counted if q <= f)
        assert c.lost_before == sum(lost for q, lost in counted if q == f)
        f += len(c.data)
    if plans[0][2] is not None and plans[0][0] > 0:
        assert abs(chunks[0].anchor.utc_at(0) - plans[0][2]) < 2e-6  # written with microseconds
    assert src.rate == rate
    assert src.info.duration_s * rate == pytest.approx(total + src.info.lost_samples)
