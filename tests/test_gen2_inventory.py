"""Closed-loop inventory: engine + tag emulator + simulated air (timing checked)."""

import numpy as np
import pytest

from dsp.crc import crc16_gen2_ok
from dsp.gen2 import commands as C
from dsp.gen2 import timing as T
from dsp.gen2.pie import PieTiming
from drivers.simulator.gen2_tag_logic import SimTag, SimulatedAir, TagLogic, ideal_reply_decoder
from sdr_reader.gen2.inventory import InventoryConfig, InventoryEngine, parse_epc_reply


def make_epcs(n, rng):
    lengths = [96] * n
    lengths[0], lengths[1], lengths[2] = 64, 128, 496   # PC-length honoured, not assumed 96
    return ["".join(f"{v:X}" for v in rng.integers(0, 16, L // 4)) for L in lengths]


def population(n, seed, ft=0.04):
    rng = np.random.default_rng(seed)
    epcs = make_epcs(n, rng)
    tags = [SimTag(TagLogic(e, np.random.default_rng(seed * 100 + i)),
                   blf_error=float(rng.uniform(-0.95, 0.95) * ft), t1_jitter=float(rng.uniform(-0.9, 0.9) * ft))
            for i, e in enumerate(epcs)]
    return epcs, tags


def check_air(air, timing):
    assert air.violations == []
    link = T.link_timing(8, timing.rtcal, timing.trcal_s)
    t1 = np.array(air.t1_measured)
    assert t1.size and np.all((t1 >= link.t1_min_s) & (t1 <= link.t1_max_s))
    t2 = np.array(air.t2_measured)
    assert t2.size and np.all(t2[:, 0] >= 3 * t2[:, 1]) and np.all(t2[:, 0] <= 20 * t2[:, 1])
    ev = sorted(air.log, key=lambda e: e.start_s)
    reader = [e for e in ev if e.who == "reader"]
    tags = [e for e in ev if e.who != "reader"]
    for r in reader:   # the reader never talks over a reply
        assert not any(t.start_s < r.end_s and r.start_s < t.end_s for t in tags)


@pytest.mark.parametrize("n,seed,m", [(5, 1, 1), (12, 2, 4), (20, 3, 2)])
def test_inventory_finds_every_tag_bit_level(n, seed, m):
    epcs, tags = population(n, seed)
    timing = PieTiming.with_blf(12.5e-6, 8, 40e3 if m == 1 else 80e3, depth=0.9)
    air = SimulatedAir(tags, timing, phy="bits", rng=np.random.default_rng(seed))
    res = InventoryEngine(air, InventoryConfig(timing=timing, m=m, q_start=2.0)).run()
    assert set(res.tags) == set(epcs)
    assert res.collisions > 0 and res.empty > 0
    assert res.commands.get("QueryAdjust", 0) > 0 and res.commands["QueryRep"] > 0
    assert all(res.tags[e].pc == f"{(len(e) // 4) << 11:04X}" for e in epcs)
    check_air(air, timing)


def test_inventory_through_pie_waveforms_at_80_percent_depth():
    epcs, tags = population(8, 7)
    timing = PieTiming.with_blf(25e-6, 8, 40e3, depth=0.8)
    air = SimulatedAir(tags, timing, phy="pie", rate=1.7e6, depth_noise=0.03, rng=np.random.default_rng(7))
    res = InventoryEngine(air, InventoryConfig(timing=timing, m=2, trext=True, q_start=3.0)).run()
    assert air.pie_failures == 0
    assert set(res.tags) == set(epcs)
    check_air(air, timing)


def test_bit_errors_trigger_nak_and_inventory_still_completes():
    epcs, tags = population(10, 11)
    timing = PieTiming.with_blf(12.5e-6, 8, 160e3, depth=0.9)
    rng = np.random.default_rng(5)
    air = SimulatedAir(tags, timing, reply_decoder=ideal_reply_decoder(ber=0.004, rng=rng), rng=rng)
    res = InventoryEngine(air, InventoryConfig(timing=timing, q_start=4.0, empty_rounds_to_stop=3)).run()
    assert res.nak > 0 and res.commands["NAK"] == res.nak
    assert set(res.tags) == set(epcs)    # every reported EPC passed its CRC: no corrupted EPC
    check_air(air, timing)


def test_select_restricts_inventory_to_matching_tags():
    rng = np.random.default_rng(4)
    epcs = ["3000" + "".join(f"{v:X}" for v in rng.integers(0, 16, 20)) for _ in range(4)] + \
           ["E200" + "".join(f"{v:X}" for v in rng.integers(0, 16, 20)) for _ in range(5)]
    tags = [SimTag(TagLogic(e, np.random.default_rng(i))) for i, e in enumerate(epcs)]
    timing = PieTiming.with_blf(12.5e-6, 8, 80e3)
    # EPC bank bit 0x20 is the first EPC bit: tags starting E200 -> S2 flag A, others -> B
    sel = C.Select(target=2, action=0, membank=1, pointer=0x20, mask=C.bits_str(C.as_bits(bin(0xE200)[2:])))
    air = SimulatedAir(tags, timing)
    res = InventoryEngine(air, InventoryConfig(timing=timing, session=2, target="A", selects=(sel,))).run()
    assert set(res.tags) == set(epcs[4:])
    check_air(air, timing)
    # the inventoried tags now sit in B for S2: a second inventory of target A finds none
    res2 = InventoryEngine(air, InventoryConfig(timing=timing, session=2, target="A")).run()
    assert res2.tags == {}
    # target B holds the non-matching tags (Select put them there) and the inventoried ones
    res3 = InventoryEngine(air, InventoryConfig(timing=timing, session=2, target="B")).run()
    assert set(res3.tags) == set(epcs)


def test_tag_state_machine_details():
    tag = TagLogic("300833B2DDD9014000000000", np.random.default_rng(0))
    assert tag.on_command(C.Query(q=0), 0.0).kind == "rn16"
    rn = tag.rn16
    assert tag.on_command(C.Ack((rn + 1) & 0xFFFF), 0.001) is None     # wrong RN16: silent
    assert tag.state == "arbitrate"
    r = tag.on_command(C.Query(q=0), 0.002)
    rn = tag.rn16
    r = tag.on_command(C.Ack(rn), 0.003)
    assert r.kind == "epc" and crc16_gen2_ok(C.as_bits(r.bits))
    assert parse_epc_reply(r.bits) == ("3000", "300833B2DDD9014000000000")
    h = tag.on_command(C.ReqRN(rn), 0.004)
    assert h.kind == "handle" and crc16_gen2_ok(C.as_bits(h.bits)) and tag.state == "open"
    rd = tag.on_command(C.Read(membank=1, wordptr=2, wordcount=2, rn16=tag.handle), 0.005)
    b = C.as_bits(rd.bits)
    assert crc16_gen2_ok(b) and b[0] == 0 and C.bits_str(b[1:33]) == format(0x300833B2, "032b")
    # QueryRep in the same session flips S0 to B; a Query for A then ignores the tag
    tag.on_command(C.QueryRep(0), 0.006)
    assert tag.inventoried[0] == "B" and tag.on_command(C.Query(q=0, target="A"), 0.007) is None
    assert tag.on_command(C.Query(q=0, target="B"), 0.008).kind == "rn16"


def test_s1_flag_persistence_expires():
    tag = TagLogic("1234", np.random.default_rng(1))
    tag.on_command(C.Query(q=0, session=1), 0.0)
    tag.on_command(C.Ack(tag.rn16), 0.001)
    tag.on_command(C.QueryRep(1), 0.002)
    assert tag.inventoried[1] == "B"
    assert tag.on_command(C.Query(q=0, session=1, target="A"), 1.0) is None
    assert tag.on_command(C.Query(q=0, session=1, target="A"), 3.0).kind == "rn16"   # > 2 s later


def test_two_tags_in_one_slot_collide():
    tags = [SimTag(TagLogic("AAAA", np.random.default_rng(0))), SimTag(TagLogic("BBBB", np.random.default_rng(1)))]
    timing = PieTiming.with_blf(12.5e-6, 8, 40e3)
    air = SimulatedAir(tags, timing)
    start, end = air.transmit(C.Query(q=0))
    from sdr_reader.gen2.inventory import ReplyExpectation
    lp = C.query_link(C.Query(q=0), timing.rtcal, timing.trcal_s)
    w0, w1 = T.reply_window(lp.timing)
    rx = air.receive(end + w0, end + w1, ReplyExpectation("rn16", lp, 16))
    assert rx.status == "collision" and sorted(rx.detail["tags"]) == [0, 1]


def test_air_flags_reader_timing_violations():
    tags = [SimTag(TagLogic("AAAA", np.random.default_rng(0)))]
    timing = PieTiming.with_blf(12.5e-6, 8, 40e3)
    air = SimulatedAir(tags, timing)
    s, e = air.transmit(C.Query(q=0))
    air.transmit(C.QueryRep(0), e + 300e-6)     # during the RN16 reply (T1 = 250 us), T2 < 0
    assert any("on the air" in v for v in air.violations) and any("T2" in v for v in air.violations)
    air2 = SimulatedAir([], timing)
    s, e = air2.transmit(C.QueryRep(0))
    air2.transmit(C.QueryRep(0), e + 10e-6)     # T4 = 2 RTcal = 75 us
    assert any("T4" in v for v in air2.violations)


def test_xpc_reply_and_per_reply_t1_jitter_logged_for_rendering():
    tag = TagLogic("300833B2DDD90140", np.random.default_rng(0), xpc=0x1234)
    tag.on_command(C.Query(q=0), 0.0)
    r = tag.on_command(C.Ack(tag.rn16), 0.001)
    b = C.as_bits(r.bits)
    assert C.bits_str(b[:16]) == format((4 << 11) | 0x0200, "016b")      # 4 EPC words, XI set
    assert C.bits_str(b[16:32]) == format(0x1234, "016b") and crc16_gen2_ok(b)
    assert parse_epc_reply(r.bits) == (f"{(4 << 11) | 0x0200:04X}", "300833B2DDD90140")
    timing = PieTiming.with_blf(12.5e-6, 8, 40e3)
    tags = [SimTag(TagLogic(f"{i:04X}AAAA", np.random.default_rng(i)), blf_error=0.02 * (i - 1),
                   t1_jitter=0.01, t1_jitter_std=0.01) for i in range(3)]
    air = SimulatedAir(tags, timing, rng=np.random.default_rng(2))
    InventoryEngine(air, InventoryConfig(timing=timing, q_start=2.0)).run()
    assert air.violations == []
    t1 = np.array(air.t1_measured)
    nom = max(timing.rtcal, 10 / 40e3)
    assert abs(np.mean(t1) / nom - 1.01) < 0.006 and 0.005 < np.std(t1) / nom < 0.02
    reps = [e for e in air.log if e.who != "reader"]
    assert all(air.log[e.answers].who == "reader" and e.answers < air.log.index(e) for e in reps)
    for e in reps:
        assert e.blf_hz == pytest.approx(40e3 * (1 + 0.02 * (e.tag - 1)))
        assert e.start_s == pytest.approx(air.log[e.answers].end_s + e.t1_s)
    assert all(e.command is not None and C.bits_str(e.command.bits()) == e.bits for e in air.log if e.who == "reader")
