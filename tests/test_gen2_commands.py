"""Gen2 command layouts, EBV, CRCs, parser and link parameters."""

import numpy as np
import pytest

from dsp.crc import crc16_gen2_ok
from dsp.gen2 import commands as C
from dsp.gen2 import timing as T


def test_query_matches_reference_bits_from_real_capture():
    # phy-reference.md: DR=8, M=2, TRext=1, Sel=0, S0, A, Q=0 -> 10000011000000000 10101
    q = C.Query(dr=8, m=2, trext=True, sel=0, session=0, target="A", q=0)
    assert C.bits_str(q.bits()) == "1000001100000000010101"


@pytest.mark.parametrize("dr,m,trext,sel,session,target,q", [
    (8, 1, False, 0, 0, "A", 0), (64 / 3, 8, True, 3, 3, "B", 15), (8, 4, False, 2, 1, "B", 7)])
def test_query_roundtrip_every_field(dr, m, trext, sel, session, target, q):
    p = C.parse_command(C.Query(dr, m, trext, sel, session, target, q).bits())
    assert p.name == "Query" and p.crc_ok is True
    f = p.fields
    assert f["DR"] == pytest.approx(dr) and f["M"] == m and f["TRext"] == int(trext)
    assert f["Sel"] == sel and f["Session"] == session and f["Target"] == target and f["Q"] == q
    assert f["encoding"] == {1: "FM0", 2: "M2", 4: "M4", 8: "M8"}[m]


def test_query_crc_error_detected_on_every_single_bit_flip():
    b = C.Query(m=2, trext=True, q=3).bits()
    for i in range(4, 22):  # flips in the prefix change the command type
        x = b.copy()
        x[i] ^= 1
        p = C.parse_command(x)
        assert p.name == "Query" and p.crc_ok is False and p.command is None


def test_short_commands():
    assert C.bits_str(C.QueryRep(2).bits()) == "0010"
    assert C.bits_str(C.QueryAdjust(1, +1).bits()) == "100101110"
    assert C.bits_str(C.QueryAdjust(1, -1).bits()) == "100101011"
    assert C.bits_str(C.Nak().bits()) == "11000000"
    assert C.bits_str(C.Ack(0xA5F0).bits()) == "01" + "1010010111110000"
    p = C.parse_command(C.Ack(0xA5F0).bits())
    assert p.name == "ACK" and p.fields["RN16"] == 0xA5F0
    p = C.parse_command("100101011")
    assert p.name == "QueryAdjust" and p.fields["UpDn"] == -1 and p.fields["Session"] == 1
    p = C.parse_command("100101111")  # invalid UpDn code
    assert p.name == "QueryAdjust" and p.fields["UpDn"] is None and p.command is None
    assert C.parse_command("0011").fields["Session"] == 3
    assert C.parse_command("11000000").name == "NAK"


@pytest.mark.parametrize("value,bits", [(0, "00000000"), (127, "01111111"), (128, "1000000100000000"),
                                        (300, "1000001000101100")])
def test_ebv(value, bits):
    assert C.bits_str(C.ebv_encode(value)) == bits
    assert C.ebv_decode(bits + "101", 0) == (value, len(bits))


def test_ebv_truncated_raises():
    with pytest.raises(ValueError):
        C.ebv_decode("10000001000")


def test_select_read_reqrn_roundtrip_with_crc16():
    s = C.Select(target=1, action=3, membank=1, pointer=200, mask="1100101", truncate=True)
    b = s.bits()
    assert len(b) == 4 + 3 + 3 + 2 + 16 + 8 + 7 + 1 + 16 and crc16_gen2_ok(b)
    p = C.parse_command(b)
    assert p.name == "Select" and p.crc_ok and p.command == s
    assert p.fields["Pointer"] == 200 and p.fields["Mask"] == "1100101" and p.fields["Length"] == 7
    r = C.Read(membank=3, wordptr=130, wordcount=4, rn16=0xBEEF)
    p = C.parse_command(r.bits())
    assert p.name == "Read" and p.crc_ok and p.command == r
    rq = C.ReqRN(0x1234)
    p = C.parse_command(rq.bits())
    assert p.name == "Req_RN" and p.crc_ok and p.fields["RN16"] == 0x1234
    bad = rq.bits().copy()
    bad[20] ^= 1
    assert C.parse_command(bad).crc_ok is False


def test_unknown_lengths_are_not_guessed():
    assert C.parse_command("010101").name == "unknown"
    assert C.parse_command("1000" + "0" * 20).name == "unknown"   # 24 bits is no Query
    p = C.parse_command("11000011" + "0" * 30)
    assert p.name == "unknown" and p.fields["code"] == 0xC3


def test_query_link_parameters_and_ft_table():
    lp = C.query_link(C.Query(dr=8, m=2, trext=True, q=0), rtcal_s=72e-6, trcal_s=200e-6)
    assert lp.encoding == "M2" and lp.trext and lp.blf_hz == pytest.approx(40e3)
    t = lp.timing
    assert t.ft == 0.04 and t.tpri_s == pytest.approx(25e-6)
    assert t.t1_nom_s == pytest.approx(250e-6)           # 10 Tpri > RTcal
    assert t.t1_min_s == pytest.approx(250e-6 * 0.96 - 2e-6)
    assert t.t1_max_s == pytest.approx(250e-6 * 1.04 + 2e-6)
    assert t.t2_min_s == pytest.approx(75e-6) and t.t2_max_s == pytest.approx(500e-6)
    assert t.t4_s == pytest.approx(144e-6)
    lp = C.query_link(C.Query(dr=64 / 3, m=1), rtcal_s=62.5e-6, trcal_s=(64 / 3) / 640e3)
    assert lp.blf_hz == pytest.approx(640e3) and lp.timing.ft == 0.15
    assert lp.timing.t1_nom_s == pytest.approx(62.5e-6)   # RTcal > 10 Tpri
    assert T.frequency_tolerance(8, 300e3) == 0.12 and T.frequency_tolerance(64 / 3, 500e3) == 0.22
    assert T.frequency_tolerance(8, 150e3) == 0.07 and T.frequency_tolerance(64 / 3, 100e3) == 0.05


def test_reply_window_covers_all_in_spec_tags():
    t = T.link_timing(8, 72e-6, 200e-6)
    lo, hi = T.reply_window(t, margin_s=10e-6)
    for blf in (40e3 * 0.96, 40e3 * 1.04):
        nom = max(72e-6, 10 / blf)
        assert lo <= nom * 0.96 - 2e-6 and hi >= nom * 1.04 + 2e-6
    assert lo > 200e-6 and hi < 300e-6
