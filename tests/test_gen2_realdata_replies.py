"""Real USRP capture (gen2_usrp_ibk23, 400 kS/s after a 25-tap boxcar, Miller-2, TRext=1, BLF 40 kHz).

What the file holds (see the README beside it and the G2 report): after every Query the tag's
Miller-2 RN16 reply with pilot starts T1 ~ 250 us later, but the reader sends its ACK about
1.3 ms after the Query, *before* the RN16 data begin (pilot 800 us + preamble 300 us), so within the
Query windows no RN16 decodes completely (one holds 6 data bits). The tests assert: a reply
is detected after every Query (108 of 108) with T1 and BLF where the README puts them, from
one static tag phase; no cut reply is reported as an RN16; and the reply block, decoding
again through the ACK with its carrier dips masked, decodes all 108 RN16s.
"""

from pathlib import Path

import numpy as np
import pytest

from dsp.gen2.channel_fit import circular_mean
from dsp.gen2.reply import decode_reply, t1_search_range_s

REAL = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "gen2_usrp_ibk23" / "matched_filter_400ksps.cf32"
RATE = 400e3


@pytest.fixture(scope="module")
def windows():
    if not REAL.exists():
        pytest.skip(f"real capture not found at {REAL} (needs the shared/ directory beside the repo)")
    from drivers.capture import open_capture
    from sdr_reader.gen2.command_block import Gen2CommandBlock
    from sdr_reader.gen2.reply_block import link_from_query
    from sdr_reader.runtime import Collector, Flowgraph

    fg = Flowgraph(open_capture(str(REAL), rate=RATE))
    col = Collector()
    fg.connect(Flowgraph.SOURCE, Gen2CommandBlock())
    fg.connect(fg.blocks[0], col)
    fg.run()
    cmds = col.items
    x = np.fromfile(str(REAL), dtype=np.complex64)
    out = []
    for i, c in enumerate(cmds):
        if c.name != "Query" or not c.crc_ok:
            continue
        link = link_from_query(c)
        nxt = cmds[i + 1] if i + 1 < len(cmds) else None
        w = x[c.end_sample:(nxt.sample if nxt is not None else len(x))]
        lo, hi = t1_search_range_s(link)
        gap = slice(2, int(lo * RATE) - 1)
        wd = w - w[gap].mean()
        # BLF searched over +-5 % (FT is 4 % at 40 kHz, DR 8) to keep the test fast
        r = decode_reply(wd, RATE, link, kind="rn16", search_s=(lo, hi), noise=wd[gap],
                         blf_range=0.05, max_candidates=1)
        out.append((link, nxt.name if nxt is not None else None, r))
    return out


def test_a_reply_is_detected_after_every_query(windows):
    assert len(windows) >= 100
    link = windows[0][0]
    assert link.encoding == "M2" and link.trext and abs(link.blf_hz - 40e3) < 200
    for _, _, r in windows:
        assert r.status in ("ok", "truncated") and r.detect_stat > 100 * r.detect_threshold
    t1 = np.array([r.reply_start / RATE for _, _, r in windows])
    blf = np.array([r.blf_hz for _, _, r in windows])
    assert np.all((t1 > 235e-6) & (t1 < 260e-6)) and abs(np.median(t1) - 250e-6) < 3e-6
    assert np.all(np.abs(blf / 40e3 - 1) < 0.005)
    # a static tag: most reads share one phase
    ph = np.array([r.phase_rad for _, _, r in windows])
    mean = circular_mean(ph)
    assert np.mean(np.abs(np.angle(np.exp(1j * (ph - mean)))) < 0.3) > 0.9


def test_replies_cut_by_the_ack_are_never_reported_as_rn16(windows):
    """The reader's ACK starts ~1.3 ms after the Query, inside the reply's pilot/preamble:
    every window is cut, none may yield an RN16; a window with room decodes fully."""
    n_full = 0
    for link, nxt, r in windows:
        if r.status == "truncated":
            assert not r.valid and r.rn16 is None
            assert r.bits is None or len(r.bits) < 16
        else:
            n_full += 1
            assert r.valid and len(r.rn16) == 4 and r.eye > 3 * r.eye_threshold
    n_cut = sum(1 for _, _, r in windows if r.status == "truncated")
    assert n_cut + n_full == len(windows)
    assert n_cut >= len(windows) - 10          # 108 of 108 with the current command decoder


def test_flowgraph_decodes_the_rn16s_through_the_ack(monkeypatch):
    """The reply block re-decodes a reply overlapped by the next command with that command's
    carrier dips masked: every RN16 after a Query decodes (108 of 108), from one tag phase,
    with an eye hundreds of noise standard deviations open; nothing after the ACKs is valid.
    The batch hands each cut RN16 over as "truncated" with its BLF, so the only per-window
    decodes are the masked ones, each searching the template's BLF ridge around that BLF."""
    if not REAL.exists():
        pytest.skip(f"real capture not found at {REAL}")
    import argparse

    from drivers.capture import open_capture
    from flowgraphs import gen2_reader
    from sdr_reader.gen2 import reply_block

    one_by_one = []
    real = reply_block.decode_reply

    def spy(*a, **k):
        one_by_one.append((k.get("mask") is not None, k.get("search_blf")))
        return real(*a, **k)
    monkeypatch.setattr(reply_block, "decode_reply", spy)

    p = argparse.ArgumentParser()
    gen2_reader.add_arguments(p)
    args = p.parse_args(["--gen2-blf-range", "0.05", "--commands"])
    recs = []
    gen2_reader.build(open_capture(str(REAL), rate=RATE), args, recs.append).run()
    queries = [r for r in recs if r.TYPE == "gen2_command" and r.name == "Query" and r.crc_ok]
    rn16 = [r for r in recs if r.TYPE == "gen2" and r.kind == "rn16" and r.rn16]
    assert len(queries) == 108 and len(rn16) == len(queries)        # every RN16 of the recording
    assert all(len(r.rn16) == 4 and r.encoding == "M2" and r.trext for r in rn16)
    under = [r for r in recs if r.TYPE == "warning" and r.code == "reply_under_command"]
    assert len(under) >= len(rn16)
    ph = np.array([r.phase_rad for r in rn16])
    assert np.all(np.abs(np.angle(np.exp(1j * (ph - circular_mean(ph))))) < 0.1)
    assert not any(r.TYPE == "gen2" and r.epc for r in recs)
    assert len(one_by_one) == len(rn16)
    span = reply_block.MASKED_SEARCH_STEPS * reply_block.template_blf_step(reply_block.LinkParams("M2", True, 40e3))
    assert all(masked and blf is not None and abs(blf[1] / blf[0] - (1 + span) / (1 - span)) < 1e-9
               for masked, blf in one_by_one)
    # each read's preamble sample lies inside its Query window
    ends = sorted(q.end_sample for q in queries)
    for r in rn16:
        prev = max(e for e in ends if e < r.sample)
        assert 0.9e-3 < (r.sample - prev) / RATE < 1.2e-3     # T1 + pilot (800 us)
