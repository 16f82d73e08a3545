"""Reader commands decoded from real recordings in ../shared/realdata (skipped when absent).

* gen2_usrp_ibk23/matched_filter_400ksps.cf32: a USRP reader at 400 kS/s after a 25-tap
  boxcar; the reader sent Query DR=8, M=2, TRext=1, Q=0 (CRC-5 10101) and an ACK after
  every RN16. Found: 108 Queries (all identical, CRC valid), 108 ACKs (RN16 0x8000 x59,
  0x0000 x49), nothing else.
* gen2_envelope_hackathon/signal.mat: an envelope of unknown sample rate holding two
  reader commands; they parse as ACK(RN16=0xFFFF) and Req_RN(RN16=0xFFFF) with a valid
  CRC-16 (data-1 = 1.5 Tari: the 107-sample spacing the README lists is data-1, not data-0).
"""

from collections import Counter
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from dsp.gen2.commands import parse_command
from dsp.gen2.pie import decode_pie
from sdr_reader.gen2.command_block import Gen2CommandBlock
from sdr_reader.runtime import Chunk
from sdr_reader.timebase import TimeAnchor

REAL = Path(__file__).resolve().parents[2] / "shared" / "realdata"
IBK = REAL / "gen2_usrp_ibk23" / "matched_filter_400ksps.cf32"
HACK = REAL / "gen2_envelope_hackathon" / "signal.mat"


@pytest.fixture(scope="module")
def ibk_records():
    if not IBK.exists():
        pytest.skip(f"real capture {IBK} not available (needs ../shared/realdata beside the repo)")
    x = np.fromfile(IBK, dtype=np.complex64)
    out, rejected = _run(x, 65536)      # chunked like a file source
    return out, rejected, x


def _run(x, chunk):
    blk = Gen2CommandBlock(freq_hz=910e6)
    out = []
    blk._emit = lambda port, item: out.append(item)
    rate = Fraction(400000)
    blk.start({"in": rate})
    anchor = TimeAnchor(0, rate)
    for s in range(0, x.size, chunk):
        blk.process("in", Chunk(x[s:s + chunk], s, anchor))
    blk.finish()
    return out, dict(blk.rejected)


def test_ibk23_every_query_and_ack(ibk_records):
    recs, rejected, _ = ibk_records
    counts = Counter(r.name for r in recs)
    assert counts == {"Query": 108, "ACK": 108}
    # nothing else was decoded and dropped: no frame failed the validity checks
    assert rejected == {"unknown": 0, "margin": 0, "updn": 0, "evidence": 0}
    d = np.array([r.field("delimiter_s") for r in recs])
    assert 10e-6 < d.min() and d.max() < 16e-6
    queries = [r for r in recs if r.name == "Query"]
    for q in queries:
        assert q.crc_ok is True and q.bits == "1000001100000000010101"
        assert (q.field("DR"), q.field("M"), q.field("TRext"), q.field("Q")) == (8.0, 2, 1, 0)
        assert (q.field("Sel"), q.field("Session"), q.field("Target")) == (0, 0, "A")
        assert q.freq_hz == 910e6
    # reader configuration (global_vars.h at the recorded commit): RTcal 72 us, TRcal 200 us -> BLF 40 kHz
    assert np.median([q.rtcal_s for q in queries]) == pytest.approx(72e-6, rel=0.02)
    assert np.median([q.trcal_s for q in queries]) == pytest.approx(200e-6, rel=0.02)
    assert np.median([q.tari_s for q in queries]) == pytest.approx(24e-6, rel=0.05)
    assert np.median([q.field("BLF_hz") for q in queries]) == pytest.approx(40e3, rel=0.02)
    # every ACK follows a Query (the reader ACKs the RN16 the tag sent after it)
    for prev, r in zip(recs, recs[1:]):
        if r.name == "ACK":
            assert prev.name == "Query" and 0 < r.sample - prev.end_sample < 0.01 * 400e3
    acks = [r for r in recs if r.name == "ACK"]
    assert all(0 <= a.field("RN16") <= 0xFFFF and len(a.bits) == 18 for a in acks)
    # the recording reader (gr-rfid) ACKs what its decoder made of the reply: always 0x0000
    # or 0x8000 here, i.e. it did not decode the Miller-2 RN16 (issue 3: it "ACKs noise")
    assert Counter(a.field("RN16") for a in acks) == {0x8000: 59, 0x0000: 49}


def test_hackathon_envelope_command_timing():
    if not HACK.exists():
        pytest.skip(f"real recording {HACK} not available (needs ../shared/realdata beside the repo)")
    scipy_io = pytest.importorskip("scipy.io")
    s = scipy_io.loadmat(str(HACK))["signal"].ravel().astype(float)
    # sample rate unknown: decode in samples (no absolute Tari limits)
    cmds = decode_pie(s, 1.0, check_absolute=False, block_samples=400)
    assert len(cmds) == 2
    p = [parse_command(c.bits) for c in cmds]
    assert p[0].name == "ACK" and p[0].fields["RN16"] == 0xFFFF
    assert p[1].name == "Req_RN" and p[1].crc_ok is True and p[1].fields["RN16"] == 0xFFFF
    for c in cmds:
        assert not c.preamble
        assert c.tari == pytest.approx(71.2, abs=1.5)
        assert c.rtcal == pytest.approx(179.5, abs=2.0)
        assert c.rtcal / c.tari == pytest.approx(2.52, abs=0.05)
        ones = np.array(c.symbols)[np.array(list(c.bits)) == "1"]
        assert np.median(ones) / c.tari == pytest.approx(1.5, abs=0.05)   # data-1 = 1.5 Tari
        assert c.delimiter == pytest.approx(124, abs=4)
        assert c.pw / c.tari == pytest.approx(0.26, abs=0.04)
        assert c.depth > 0.75
    assert cmds[0].start == pytest.approx(247, abs=2) and cmds[1].end == pytest.approx(9455, abs=2)


def test_ibk23_records_do_not_depend_on_chunking(ibk_records):
    recs, _, x = ibk_records
    assert _run(x, 9973)[0] == recs
