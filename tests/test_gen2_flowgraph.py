"""End to end: the gen2 protocol module on the bundled capture and on small simulated captures."""

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from drivers.capture import open_capture
from drivers.simulator.gen2_capture import Gen2SimConfig, TagModel, simulate_inventory
from drivers.sigmf import write_sigmf
from flowgraphs import gen2_reader
from sdr_reader.runtime import Chunk, Source
from sdr_reader.timebase import TimeAnchor

DEMO = Path(__file__).resolve().parents[1] / "captures" / "gen2_demo"


def _args(**kw):
    p = argparse.ArgumentParser()
    gen2_reader.add_arguments(p)
    a = p.parse_args([])
    for k, v in kw.items():
        setattr(a, k, v)
    return a


class ArraySource(Source):
    def __init__(self, x, rate, chunk=65536):
        self.x, self.rate, self.chunk = x, rate, chunk
        self.center_freq = 866.9e6

    def chunks(self):
        anchor = TimeAnchor(0, self.rate)
        sizes = self.chunk if callable(self.chunk) else (lambda i: self.chunk)
        i, k = 0, 0
        while i < len(self.x):
            n = max(sizes(k), 1)
            yield Chunk(self.x[i:i + n], i, anchor)
            i += n
            k += 1


def _run(source, **kw):
    out = []
    fg = gen2_reader.build(source, _args(**kw), out.append)
    fg.run()
    return out


def test_demo_capture_decodes_every_epc_with_phase_and_sample():
    truth = json.loads(Path(str(DEMO) + ".truth.json").read_text())
    recs = _run(open_capture(str(DEMO) + ".sigmf-meta"), commands=True)
    reads = [r for r in recs if r.TYPE == "gen2"]
    epcs = [r for r in reads if r.kind == "epc" and r.epc]
    want = [r for r in truth["replies"] if r["kind"] == "epc"]
    assert len(epcs) == len(want) == 14
    by_sample = {w["sample"]: w for w in want}
    for r in epcs:
        w = min(by_sample.values(), key=lambda w: abs(w["sample"] - r.sample))
        assert abs(w["sample"] - r.sample) <= 1
        assert r.epc == w["epc"] and r.crc_ok and not r.collided and r.status == "ok"
        assert abs(np.angle(np.exp(1j * (r.phase_rad - w["phase_rad"])))) < 0.1
        assert abs(r.rssi_dbfs - w["rssi_dbfs"]) < 0.5
        assert abs(r.t1_s - w["t1_s"]) < 2e-6 and abs(r.blf_hz / w["blf_hz"] - 1) < 0.005
        assert r.encoding == "FM0" and r.time_s == pytest.approx(r.sample / 2e6)
    rn16_true = {w["sample"]: w["rn16"] for w in truth["replies"] if w["kind"] == "rn16" and not w["collided"]}
    rn16 = [r for r in reads if r.kind == "rn16" and r.rn16]
    assert len(rn16) >= len(rn16_true) - 1
    for r in rn16:
        s = min(rn16_true, key=lambda s: abs(s - r.sample))
        assert rn16_true[s] == r.rn16
    # collided RN16 slots are never reported as an RN16; status says why a read is not valid
    assert all(r.status == "collided" for r in reads if r.collided)
    assert all(r.status == "ok" for r in rn16)
    assert any(r.status == "collided" for r in reads)
    coll = [w for w in truth["replies"] if w["collided"]]
    for w in coll:
        assert not any(abs(r.sample - w["sample"]) < 5 and r.rn16 == w["rn16"] and not r.collided for r in rn16)
    assert sum(1 for r in recs if r.TYPE == "gen2_command") == len(truth["commands"])
    s = gen2_reader.Summary()
    for r in recs:
        s.add(r)
    text = s.text()
    for t in truth["tags"]:
        assert t["epc"] in text


def test_chunking_does_not_change_the_reads():
    cfg = Gen2SimConfig(q=1, ebn0_db=16)
    tags = [TagModel(epc="E2801160600002040A1B2C3D", h=0.01 * np.exp(1j), blf_error=0.02),
            TagModel(epc="300833B2DDD9014000000000", h=0.008 * np.exp(2j), blf_error=-0.03)]
    x, truth = simulate_inventory(cfg, tags, 2, np.random.default_rng(3))
    base = [(r.sample, r.epc, r.rn16, round(r.phase_rad, 9)) for r in _run(ArraySource(x, 2e6)) if r.TYPE == "gen2"]
    rng = np.random.default_rng(4)
    sizes = rng.integers(1, 30000, 1000)
    odd = [(r.sample, r.epc, r.rn16, round(r.phase_rad, 9))
           for r in _run(ArraySource(x, 2e6, chunk=lambda k: int(sizes[k % 1000]))) if r.TYPE == "gen2"]
    assert base == odd
    assert sum(1 for b in base if b[1]) == sum(1 for w in truth["replies"] if w["kind"] == "epc")


def test_miller_trext_capture_with_gain_calibration(tmp_path):
    cfg = Gen2SimConfig(m=4, trext=True, q=0, ebn0_db=15, blf_hz=80e3, tari_s=12.5e-6)
    tags = [TagModel(epc="AAAA5555", h=0.02 * np.exp(0.5j), blf_error=0.05)]
    x, truth = simulate_inventory(cfg, tags, 2, np.random.default_rng(8))
    write_sigmf(tmp_path / "m4", x, 2e6, center_freq=915e6, datatype="ci16_le")
    recs = _run(open_capture(str(tmp_path / "m4.sigmf-meta")), gen2_gain_db=-20.0)
    epcs = [r for r in recs if r.TYPE == "gen2" and r.epc]
    assert len(epcs) == 2 and all(r.epc == "AAAA5555" and r.encoding == "M4" and r.trext for r in epcs)
    assert all(r.rssi_dbm == pytest.approx(r.rssi_dbfs - 20.0) and r.freq_hz == 915e6 for r in epcs)


def test_cut_by_end_of_file_no_carrier_and_clipping():
    cfg = Gen2SimConfig(q=0, ebn0_db=20)
    tags = [TagModel(epc="E2801160600002040A1B2C3D", h=0.01)]
    x, truth = simulate_inventory(cfg, tags, 1, np.random.default_rng(9))
    epc = [w for w in truth["replies"] if w["kind"] == "epc"][0]
    cut = x[: epc["sample"] + 2000]
    recs = _run(ArraySource(cut, 2e6))
    assert not any(r.TYPE == "gen2" and (r.epc or r.status == "ok") and r.kind == "epc" for r in recs)
    assert any(r.TYPE == "warning" and r.code == "reply_truncated" for r in recs)
    rng = np.random.default_rng(1)
    noise = (1e-5 * (rng.standard_normal(50000) + 1j * rng.standard_normal(50000))).astype(np.complex64)
    recs = _run(ArraySource(noise, 2e6))
    assert [r.code for r in recs if r.TYPE == "warning"] == ["no_carrier"]
    clipped = np.clip(x.real * 3, -1, 1) + 1j * x.imag
    recs = _run(ArraySource(clipped.astype(np.complex64), 2e6))
    assert any(r.TYPE == "health" and r.event == "clipping" for r in recs)


def test_bad_options_are_input_errors():
    from sdr_reader.errors import InputError
    src = ArraySource(np.zeros(10, np.complex64), 2e6)
    for kw in ({"gen2_pfa": 2.0}, {"gen2_blf_range": 0.9}, {"gen2_link": "X:1"}):
        with pytest.raises(InputError):
            gen2_reader.build(src, _args(**kw), lambda r: None)
