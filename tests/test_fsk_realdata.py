"""Real LF (125 kHz) FSK tag traces (Proxmark3): the FSK demodulator recovers the Q5 payload.

The four Q5 traces carry 00 01 02 ... 0B (96 bits, repeated) with fc/8-fc/5 (FSK1) or
fc/8-fc/10 (FSK2) subcarriers at RF/50; some are inverted. The profile below describes them:
real-valued samples at 125 kS/s (one per carrier cycle), 2500 bit/s, the first 24 payload
bits as the sync word, polarity found automatically. Real data is never copied into the repo.
"""

from pathlib import Path

import numpy as np
import pytest

from dsp.fsk import FskReceiver
from sdr_reader.sensors.fsk_profile import parse_profile

REAL = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "lf_fsk_proxmark3"

TRACES = {
    "lf_Q5_mod-fsk1-50.pm3": (125e3 / 8, 125e3 / 5),
    "lf_Q5_mod-fsk1a-50.pm3": (125e3 / 8, 125e3 / 5),
    "lf_Q5_mod-fsk2-50.pm3": (125e3 / 10, 125e3 / 8),
    "lf_Q5_mod-fsk2a-50.pm3": (125e3 / 10, 125e3 / 8),
}


def _profile(f0, f1):
    return parse_profile({
        "name": "q5-rf50", "f0_hz": f0, "f1_hz": f1, "bit_rate": 125e3 / 50, "clock_tolerance": 0.01,
        "polarity": "auto", "preamble": "", "sync": "0x000102", "crc": "none",
        "id_field": "", "seq_field": "", "sensor_field": "", "vref_field": "",
        "field": [{"name": f"b{i}", "bits": 8} for i in range(3, 12)]}, "q5.toml")


@pytest.mark.parametrize("name", sorted(TRACES))
def test_q5_payload_recovered(name):
    path = REAL / name
    if not path.exists():
        pytest.skip(f"real data not present: {path}")
    x = np.loadtxt(path).astype(np.float64)
    x = ((x - x.mean()) / 128.0).astype(np.complex64)   # real-valued envelope, carrier cycle rate
    prof = _profile(*TRACES[name])
    rx = FskReceiver(125e3, [(prof.config, prof.fmt)], try_inverted=True)
    rx.max_header_errors = 0
    res = rx.process(x) + rx.flush()
    whole = [r for r in res if r.sample + 96 * 50 <= len(x)]
    assert len(whole) >= 2, [(r.sample, r.header_errors) for r in res]
    want = list(range(12))
    for r in whole:
        got = [0, 1, 2] + [r.values[f"b{i}"] for i in range(3, 12)]
        assert got == want, (name, r.sample, got)
        assert np.array_equal(r.bits, np.unpackbits(np.arange(12, dtype=np.uint8)))
    # repetitions are one payload (96 bits x 50 samples) apart
    starts = np.array(sorted(r.sample for r in whole))
    assert np.all(np.abs(np.diff(starts) - 4800) <= 3)
    # the inverted traces are found inverted and the others not (consistently per trace)
    assert len({r.inverted for r in whole}) == 1
