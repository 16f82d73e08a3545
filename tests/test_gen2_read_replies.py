"""Replies to Read: header bit, the words (or an error code), the handle, CRC-16."""

import argparse

import numpy as np
import pytest

from dsp.crc import crc16_gen2, int_to_bits
from dsp.gen2.reply import LinkParams, decode_reply, read_frame_bits
from drivers.simulator.gen2_capture import Gen2SimConfig, default_tags, reply_window, simulate_inventory
from flowgraphs import gen2_reader
from tests.sources import ArraySource


def _frame(header, body_bits, handle):
    b = np.concatenate(([header], body_bits, int_to_bits(handle, 16))).astype(np.uint8)
    return np.concatenate((b, int_to_bits(crc16_gen2(b), 16))).astype(np.uint8)


def test_read_frame_length_follows_the_header_bit():
    assert read_frame_bits(np.array([0]), 3) == 1 + 48 + 32
    assert read_frame_bits(np.array([1]), 3) == 41


@pytest.mark.parametrize("enc", ["FM0", "M4"])
def test_read_reply_words_and_error_code(enc):
    rng = np.random.default_rng(7)
    link = LinkParams(enc, False, 40e3)
    words = int_to_bits(0xE2801160ABCD, 48)
    x, truth = reply_window(2e6, enc, _frame(0, words, 0xBEEF), 0.01 * np.exp(2j), 14.0, 40e3 * 1.03, 260e-6, rng)
    r = decode_reply(x, 2e6, link, kind="read", read_words=3)
    assert r.valid and r.crc_ok and r.data == "E2801160ABCD" and r.rn16 == "BEEF" and r.error_code is None
    assert abs(r.start - truth["start"]) < 0.1 * 2e6 / (2 * 40e3 * 1.03)
    # an error reply (header 1, code 0x03 memory overrun) has another length: found from the header
    x, _ = reply_window(2e6, enc, _frame(1, int_to_bits(0x03, 8), 0x1234), 0.01, 14.0, 40e3, 260e-6, rng)
    r = decode_reply(x, 2e6, link, kind="read", read_words=3)
    assert r.valid and r.error_code == 3 and r.data is None and r.rn16 == "1234"


def test_read_reply_with_a_bad_crc_is_never_valid():
    rng = np.random.default_rng(8)
    bits = _frame(0, int_to_bits(0x1234ABCD, 32), 0x0F0F)
    bits[5] ^= 1                                           # one word bit flipped at the tag
    x, _ = reply_window(2e6, "FM0", bits, 0.01, 16.0, 40e3, 250e-6, rng)
    r = decode_reply(x, 2e6, LinkParams("FM0", False, 40e3), kind="read", read_words=2)
    assert r.status == "ok" and r.crc_ok is False and not r.valid and r.data is None and r.rn16 is None
    with pytest.raises(ValueError, match="WordCount"):
        decode_reply(x, 2e6, LinkParams("FM0", False, 40e3), kind="read", read_words=0)


def test_reader_access_decodes_every_handle_and_read_reply():
    rng = np.random.default_rng(4)
    cfg = Gen2SimConfig(q=1, ebn0_db=15, read_words=4)
    tags = default_tags(3, rng)
    tags[1].tid = "E2801160"              # 2 words: a 4-word Read overruns -> error code 3
    x, truth = simulate_inventory(cfg, tags, 6, rng)
    p = argparse.ArgumentParser()
    gen2_reader.add_arguments(p)
    args = p.parse_args([])
    args.commands = True
    recs = []
    gen2_reader.build(ArraySource(x, cfg.rate), args, recs.append).run()
    cmds = [r for r in recs if r.TYPE == "gen2_command"]
    n_read_cmds = sum(1 for c in cmds if c.name == "Read" and c.crc_ok and c.field("WordCount") == 4)
    want = [(r["data"], r["error_code"], r["rn16"]) for r in truth["replies"] if r["kind"] == "read"]
    got = [(r.data, r.error_code, r.rn16) for r in recs if r.TYPE == "gen2" and r.kind == "read"]
    assert len(want) >= 4 and n_read_cmds == len(want)
    assert got == want
    assert any(e == 3 for _, e, _ in got) and any(d for d, _, _ in got)
    handles = [r["rn16"] for r in truth["replies"] if r["kind"] == "handle"]
    assert set(handles) <= {r.rn16 for r in recs if r.TYPE == "gen2" and r.kind == "rn16"}
    s = gen2_reader.Summary()
    for r in recs:
        s.add(r)
    assert f"{len(want)} Read replies ({sum(e is not None for _, e, _ in want)} error codes)" in s.text()
    assert "0 failed CRC" in s.text()
