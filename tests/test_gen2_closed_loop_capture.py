"""Closed-loop inventory rendered to IQ (``simulate gen2 --inventory``), decoded by the product path.

The InventoryEngine runs against the tag emulator; the air log is rendered by the same
renderer as the scripted rounds; ``sdr-reader process --protocol gen2`` (or
``flowgraphs.gen2_reader``) must then find every command where the truth puts it, with
the fields the engine sent, and exactly the EPCs the engine inventoried.
"""

import argparse
import json

import numpy as np
import pytest

from drivers.simulator.gen2_capture import (Gen2SimConfig, TagModel, render_capture,
                                            simulate_closed_loop)
from dsp.gen2 import commands as C
from dsp.gen2 import timing as T
from flowgraphs import gen2_reader
from sdr_reader import cli
from tests.sources import ArraySource

SELECTED = ["E2001111222233334444AAAA", "E2005555666677778888BBBB"]
OTHERS = ["3000AAAABBBBCCCCDDDDEEEE", "300012345678123456781234"]
SLOT_OPENERS = ("Query", "QueryRep", "QueryAdjust")


def _read_jsonl(path):
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _check_commands_at_truth(decoded, truth_cmds):
    """Every truth command decoded, in order, with its bits, at its delimiter (record sample =
    ceil of the edge position, so within 1 sample of the exact fractional start)."""
    assert len(decoded) == len(truth_cmds)
    for d, t in zip(decoded, truth_cmds):
        assert d["name"] == t["name"]
        assert d["bits"] == t["bits"]
        assert abs(d["sample"] - t["start"]) <= 1.0
        assert abs(d["end_sample"] - t["end"]) <= 1.0
        assert d["crc_ok"] in (True, None)


def test_select_sl_session1_reads_exactly_the_selected_tags(tmp_path):
    base = tmp_path / "sel"
    argv = ["simulate", "gen2", "--out", str(base), "--inventory", "--seed", "3", "--q", "1", "--quiet"]
    for e in SELECTED[:1] + OTHERS[:1] + SELECTED[1:] + OTHERS[1:]:     # interleaved population
        argv += ["--epc", e]
    argv += ["--select", "SL:0:EPC:0x20:E200", "--sel", "SL", "--session", "S1", "--target", "A"]
    assert cli.main(argv) == 0
    out = tmp_path / "sel.jsonl"
    assert cli.main(["process", str(base) + ".sigmf-meta", "--protocol", "gen2", "--commands",
                     "--out", str(out), "--quiet"]) == 0
    truth = json.loads((tmp_path / "sel.truth.json").read_text())
    recs = _read_jsonl(out)
    cmds = [r for r in recs if r["type"] == "gen2_command"]
    reads = [r for r in recs if r["type"] == "gen2"]

    assert truth["mode"] == "closed_loop" and truth["inventory"]["air"]["violations"] == []
    # nothing cut: the capture runs past the reply window of the last (empty) slot
    assert not [r for r in recs if r["type"] == "warning" or (r["type"] == "health" and r["event"] != "summary")]
    _check_commands_at_truth(cmds, truth["commands"])

    # the Select: what the command line asked for, as sent and as decoded
    sel_truth = [c for c in truth["commands"] if c["name"] == "Select"]
    sel_dec = [c for c in cmds if c["name"] == "Select"]
    assert len(sel_truth) == len(sel_dec) == 1 and sel_dec[0]["crc_ok"] is True
    for k, want in (("Target", 4), ("Action", 0), ("MemBank", 1), ("Pointer", 0x20),
                    ("Mask", format(0xE200, "016b")), ("Length", 16)):
        assert sel_dec[0]["fields"][k] == sel_truth[0]["fields"][k] == want, k
    # the Select comes first; every Query carries Sel=SL, Session S1, Target A
    assert cmds[0]["name"] == "Select"
    queries = [c for c in cmds if c["name"] == "Query"]
    q_truth = [c for c in truth["commands"] if c["name"] == "Query"]
    assert len(queries) == len(q_truth) >= 2
    for d, t in zip(queries, q_truth):
        assert d["crc_ok"] is True
        for k, want in (("Sel", 3), ("Session", 1), ("Target", "A")):
            assert d["fields"][k] == t["fields"][k] == want, k
    # QueryRep/QueryAdjust in session S1 too
    assert all(c["fields"]["Session"] == 1 for c in cmds if c["name"] in ("QueryRep", "QueryAdjust"))

    # exactly the selected tags' EPCs are read, the others never (not even an RN16 from them)
    epcs = [r["epc"] for r in reads if r["kind"] == "epc" and r["epc"]]
    assert set(epcs) == set(SELECTED)
    assert all(r["crc_ok"] and r["status"] == "ok" for r in reads if r["kind"] == "epc" and r["epc"])
    assert not any(e in json.dumps(r) for r in reads for e in OTHERS)
    other_idx = {i for i, t in enumerate(truth["tags"]) if t["epc"] in OTHERS}
    assert other_idx and not any(r["tag"] in other_idx for r in truth["replies"])
    # the engine's own result: the same EPCs, each read once per ACK that got its EPC
    inv = truth["inventory"]["result"]
    assert inv["epcs"] == sorted(SELECTED)
    assert len(epcs) == sum(t["reads"] for t in inv["tags"].values())
    # each decoded reply is a truth reply (same kind, sample, RN16 / EPC)
    for r in reads:
        t = min(truth["replies"], key=lambda w: abs(w["sample"] - r["sample"]))
        assert abs(t["sample"] - r["sample"]) <= 1 and t["kind"] == r["kind"]
        if r["collided"]:
            assert t["collided"] and r["rn16"] is None and r["epc"] is None
        elif r["kind"] == "rn16":
            assert r["rn16"] == t["rn16"] and not t["collided"]
        else:
            assert r["epc"] == t["epc"]
    # the RN16 of every single (not collided) slot is decoded
    singles = [w for w in truth["replies"] if w["kind"] == "rn16" and not w["collided"]]
    assert sorted(w["rn16"] for w in singles) == sorted(r["rn16"] for r in reads if r["kind"] == "rn16" and r["rn16"])


def _decode(x, rate):
    p = argparse.ArgumentParser()
    gen2_reader.add_arguments(p)
    args = p.parse_args(["--commands"])
    out = []
    gen2_reader.build(ArraySource(x, rate, chunk=50000), args, out.append).run()
    return out


def _population(n, seed):
    rng = np.random.default_rng(seed)
    tags = []
    for i in range(n):
        epc = "".join(format(int(v), "04X") for v in rng.integers(0, 1 << 16, 6))
        amp = 0.01 * 10 ** (-0.3 * i / 20)
        tags.append(TagModel(epc=epc, h=complex(amp * np.exp(1j * rng.uniform(0, 2 * np.pi))),
                             h0=complex(0.004 * np.exp(1j * rng.uniform(0, 2 * np.pi))),
                             blf_error=float(rng.uniform(-0.035, 0.035)), t1_jitter_s=2e-6))
    return tags


def test_no_select_every_tag_inventoried_with_query_adjust_and_collisions():
    cfg = Gen2SimConfig(rate=2e6, ebn0_db=20.0)
    tags = _population(6, 11)
    x, truth, res = simulate_closed_loop(cfg, tags, np.random.default_rng(11), q_start=1.0)
    assert truth["inventory"]["air"]["violations"] == []
    x2, truth2, _ = simulate_closed_loop(cfg, tags, np.random.default_rng(11), q_start=1.0)
    assert np.array_equal(x, x2) and truth2 == truth          # a seed fixes the whole capture
    recs = _decode(x, cfg.rate)
    assert not [r for r in recs if r.TYPE in ("warning", "health")]
    cmds = [r.to_dict() for r in recs if r.TYPE == "gen2_command"]
    reads = [r for r in recs if r.TYPE == "gen2"]
    _check_commands_at_truth(cmds, truth["commands"])
    assert not any(c["name"] == "Select" for c in cmds)

    # every tag inventoried, by the engine and in the capture; EPC reads = the engine's ACK successes
    all_epcs = {t.epc for t in tags}
    assert set(res.tags) == all_epcs
    epc_reads = [r.epc for r in reads if r.kind == "epc" and r.epc]
    assert set(epc_reads) == all_epcs and len(epc_reads) == sum(t.reads for t in res.tags.values())
    # the loop collided (the engine raised Q) and the capture holds the overlapping replies
    assert res.collisions > 0 and any(r["collided"] for r in truth["replies"])
    assert not any(r.epc for r in reads if r.collided)

    # QueryAdjust present whenever Q changes: the Q in force at every decoded slot-opening
    # command (Query sets it, QueryAdjust steps it by UpDn) is the engine's Q trace
    q, q_seen = None, []
    for c in cmds:
        f = dict(c["fields"])
        if c["name"] == "Query":
            q = f["Q"]
        elif c["name"] == "QueryAdjust":
            q += f["UpDn"]
        if c["name"] in SLOT_OPENERS:
            q_seen.append(q)
    assert q_seen == res.q_trace
    changes = sum(1 for a, b in zip(res.q_trace, res.q_trace[1:]) if a != b)
    n_adjust = sum(1 for c in cmds if c["name"] == "QueryAdjust")
    assert changes > 0 and n_adjust == res.commands["QueryAdjust"] >= changes

    # air timing as logged: T1 in spec for every reply (with jitter), T2 = 10 nominal Tpri after
    # the last reply of a command, T4 >= 2 RTcal between commands with no reply between them
    link = T.link_timing(cfg.dr, truth["rtcal_s"], truth["trcal_s"])
    t1 = np.array([r["t1_s"] for r in truth["replies"]])
    assert np.all((t1 >= link.t1_min_s) & (t1 <= link.t1_max_s)) and np.std(t1) > 0.5e-6
    tc = truth["commands"]
    reply_end = {}
    for r in truth["replies"]:
        reply_end[r["command"]] = max(reply_end.get(r["command"], 0.0), r["end_s"])
        # FM0 without pilot: the preamble starts T1 after the end of the command it answers
        assert r["start"] == pytest.approx((tc[r["command"]]["end_s"] + r["t1_s"]) * cfg.rate, abs=1e-6)
    for k in range(len(tc) - 1):
        if k in reply_end:
            assert tc[k + 1]["start_s"] - reply_end[k] == pytest.approx(cfg.t2_tpri * link.tpri_s, abs=1e-9)
        else:
            assert tc[k + 1]["start_s"] - tc[k]["end_s"] >= 2 * truth["rtcal_s"] - 1e-9


def test_renderer_is_shared_and_reply_collisions_add():
    """Two replies at the same time render as the sum of the two single-reply captures."""
    from drivers.simulator.gen2_capture import TimedCommand, TimedReply

    cfg = Gen2SimConfig(ebn0_db=300.0, leakage=0.5)
    tags = [TagModel(epc="AAAA", h=0.01, h0=0.0), TagModel(epc="BBBB", h=0.01j, h0=0.0)]
    cmd = [TimedCommand(C.Query(q=1), 100e-6)]
    b0 = C.as_bits(format(0x1234, "016b"))
    b1 = C.as_bits(format(0xBEEF, "016b"))
    r0, r1 = TimedReply(0, b0, 1.2e-3, 40e3), TimedReply(1, b1, 1.2e-3, 41e3)
    both, _ = render_capture(cfg, tags, cmd, [r0, r1], 3e-3, np.random.default_rng(0))
    one, _ = render_capture(cfg, tags, cmd, [r0], 3e-3, np.random.default_rng(0))
    other, _ = render_capture(cfg, tags, cmd, [r1], 3e-3, np.random.default_rng(0))
    none, _ = render_capture(cfg, tags, cmd, [], 3e-3, np.random.default_rng(0))
    np.testing.assert_allclose(both - none, (one - none) + (other - none), atol=1e-6)
    assert np.max(np.abs(one - none)) == pytest.approx(0.02, rel=1e-3)     # b: -1 -> +1 swings 2 |h|


def test_cli_refuses_closed_loop_options_without_inventory_and_bad_selects(tmp_path, capsys):
    base = str(tmp_path / "x")
    assert cli.main(["simulate", "gen2", "--out", base, "--sel", "SL"]) == 2
    assert "--inventory" in capsys.readouterr().err
    for spec in ("SX:0:EPC:0x20:E2", "SL:9:EPC:0:E2", "SL:0:EPC:0x20:XYZ", "SL:0:EPC"):
        assert cli.main(["simulate", "gen2", "--out", base, "--inventory", "--select", spec]) == 2
        assert spec in capsys.readouterr().err
    assert cli.main(["simulate", "gen2", "--out", base, "--inventory", "--read-words", "2"]) == 2
