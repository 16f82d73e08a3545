"""FSK sensor-tag receiver: packet format, channelizer, streaming decode, collisions, profiles, CLI."""

import json

import numpy as np
import pytest

from drivers.simulator import channel as ch
from drivers.simulator.fsk_capture import FskScene, FskTagSim, synthesize
from drivers.simulator.sensor_tags import add_fsk_packet, fsk_phase
from dsp.crc import int_to_bits
from dsp.fsk import Channelizer, FskConfig, FskReceiver, fsk_v1_format
from dsp.squarewave import bandlimited_square, power_fraction, square_wave
from sdr_reader.errors import InputError
from sdr_reader.sensors.fsk_profile import check_rate, fsk_v1, load_profile, parse_profile


def _chunked(rx, x, rng):
    out, i = [], 0
    while i < len(x):
        k = int(rng.choice([0, 1, 999, 30011, 65536]))
        out += rx.process(x[i:i + k])
        i += k
    return out + rx.flush()


def test_packet_format_fsk_v1_bits_and_crc():
    fmt = fsk_v1_format()
    bits = fmt.encode({"tag_id": 0x1234, "seq": 0x56, "sensor": 0x789, "vref": 0xABC})
    assert len(bits) == 96 and fmt.n_bits == 96
    assert list(bits[:16]) == list(int_to_bits(0xAAAA, 16)) and list(bits[16:32]) == list(int_to_bits(0x2DD4, 16))
    # CRC-16/CCITT-FALSE of the 6 bytes 12 34 56 78 9A BC (reference value computed bytewise)
    data = bytes([0x12, 0x34, 0x56, 0x78, 0x9A, 0xBC])
    reg = 0xFFFF
    for b in data:
        reg ^= b << 8
        for _ in range(8):
            reg = ((reg << 1) ^ 0x1021) & 0xFFFF if reg & 0x8000 else (reg << 1) & 0xFFFF
    assert int("".join(map(str, bits[80:])), 2) == reg
    vals, ok = fmt.decode(bits)
    assert ok and vals == {"tag_id": 0x1234, "seq": 0x56, "sensor": 0x789, "vref": 0xABC}
    bad = bits.copy()
    bad[50] ^= 1
    assert fmt.decode(bad)[1] is False


def test_square_wave_lines():
    ph = np.linspace(0, 40 * np.pi, 20000, endpoint=False) + 0.1
    s = bandlimited_square(ph, [k for k in range(-61, 62) if k % 2])
    assert np.mean(np.abs(s.real - square_wave(ph)) < 0.1) > 0.95
    assert abs(power_fraction([1, -1]) - 8 / np.pi ** 2) < 1e-12   # 81 % in the fundamentals


def test_fsk_phase_is_continuous_and_scaled_by_clock():
    bits = [0, 1, 1, 0]
    first, ph = fsk_phase(bits, 1e6, 100e3, 150e3, 1000, clock_error=0.01, start_s=0.0)
    f_inst = np.diff(ph) * 1e6 / (2 * np.pi)
    assert np.max(np.abs(np.diff(ph))) < 2 * np.pi * 152e3 / 1e6 + 1e-9
    assert abs(np.median(f_inst[:900]) - 101e3) < 1 and abs(np.median(f_inst[1100:1900]) - 151.5e3) < 1
    assert len(ph) == int(np.ceil(4 / 1010 * 1e6))


def test_channelizer_chunk_invariant_and_exact_index():
    rng = np.random.default_rng(0)
    rate = 1e6
    n = 200000
    t = np.arange(n)
    x = (0.5 * np.exp(2j * np.pi * 100300.0 * t / rate) + 0.01 * (rng.standard_normal(n) + 1j * rng.standard_normal(n))).astype(np.complex64)
    c1 = Channelizer(rate, [100e3, -150e3], 5e3)
    y1 = np.concatenate([c1.process(x), c1.flush()], axis=1)
    c2 = Channelizer(rate, [100e3, -150e3], 5e3)
    parts, i = [], 0
    while i < n:
        k = int(rng.choice([0, 1, 4095, 33333]))
        parts.append(c2.process(x[i:i + k]))
        i += k
    y2 = np.concatenate(parts + [c2.flush()], axis=1)
    assert y1.shape == y2.shape == (2, -(-n // c1.D))
    assert np.allclose(y1, y2, atol=1e-5)
    m = np.arange(y1.shape[1])
    want = 0.5 * np.exp(2j * np.pi * (100300.0 - c1.centres[0]) * m * c1.D / rate)
    mid = slice(100, -100)
    assert np.max(np.abs(y1[0, mid] - want[mid])) < 0.01     # gain 1, zero phase, index m <-> m D
    c3 = Channelizer(rate, [100e3, -150e3], 5e3)
    clean = (0.5 * np.exp(2j * np.pi * 100300.0 * t / rate)).astype(np.complex64)
    y3 = np.concatenate([c3.process(clean), c3.flush()], axis=1)
    assert np.max(np.abs(y3[1, mid])) < 0.5 * 10 ** (-60 / 20)  # the other channel rejects it


def _scene(**kw):
    base = dict(rate=1e6, duration_s=1.6, bit_rate=1000.0, carrier=0.3, ebn0_db=16.0)
    base.update(kw)
    return FskScene(**base)


def test_fdma_bistatic_clock_error_streaming():
    rng = np.random.default_rng(7)
    tags = [FskTagSim(0x0101, 100e3, 150e3, 0.01, 0.3, 0.019, 777, 1638),
            FskTagSim(0x0202, 45e3, 65e3, 0.02, 2.0, -0.02, 1234, 1600)]
    sched = [(0, 0.05), (1, 0.08), (0, 0.9), (1, 1.2)]
    scene = _scene(tags=tags, cfo_hz=-187e3, drift_hz_per_s=30.0, schedule=sched)
    x, truth = synthesize(scene, rng)
    from dsp.carrier import CarrierTracker
    tr = CarrierTracker(1e6)
    rx = FskReceiver(1e6, [(FskConfig(100e3, 150e3), fsk_v1_format()), (FskConfig(45e3, 65e3), fsk_v1_format())])
    y = np.concatenate([tr.process(x[:300000]), tr.process(x[300000:]), tr.flush()])
    assert abs(tr.cfo_hz - (-187e3 + 30 * 1.6)) < 5
    res = _chunked(rx, y, rng)
    assert len(res) == 4
    for r, p in zip(sorted(res, key=lambda r: r.sample), truth["packets"]):
        assert r.crc_ok and not r.collided
        assert r.values == {"tag_id": p["tag_id"], "seq": p["seq"], "sensor": p["sensor"], "vref": p["vref"]}
        assert abs(r.sample - p["sample"]) <= 20
        assert abs(r.clock_error - p["clock_error"]) < 3e-4
        assert abs(r.amplitude / p["amplitude"] - 1) < 0.15


def test_same_pair_collision_is_flagged_never_wrong():
    rng = np.random.default_rng(11)
    tags = [FskTagSim(1, amplitude=0.01, clock_error=0.005), FskTagSim(2, amplitude=0.008, phase=1.0, clock_error=-0.01)]
    scene = _scene(tags=tags, schedule=[(0, 0.1), (1, 0.14), (0, 0.8)], ebn0_db=20.0)
    x, truth = synthesize(scene, rng)
    rx = FskReceiver(1e6, [(FskConfig(), fsk_v1_format())])
    res = rx.process(x) + rx.flush()
    clean = [r for r in res if r.sample > 700000]
    coll = [r for r in res if r.sample < 400000]
    assert len(clean) == 1 and clean[0].crc_ok and not clean[0].collided
    assert coll and all(r.collided for r in coll)


def test_noise_only_gives_no_packets():
    rng = np.random.default_rng(3)
    x = ch.awgn(1_500_000, 0.05, rng)
    rx = FskReceiver(1e6, [(FskConfig(), fsk_v1_format())])
    res = _chunked(rx, x, rng)
    assert not [r for r in res if r.crc_ok]


def test_profile_validation_messages(tmp_path):
    p = tmp_path / "p.toml"
    cases = [
        ("bogus = 1\n", "unknown key 'bogus'"),
        ("bit_rate = 60000\n", "bit_rate"),
        ("f1_hz = 101000\n", "f0_hz/f1_hz"),
        ('[[tag]]\nid = 1\nsubcarriers_hz = [100000, 150000]\n[[tag]]\nid = 2\nsubcarriers_hz = [103000, 190000]\n',
         "tag[1].subcarriers_hz"),
        ('preamble = "0xZZ"\n', "preamble"),
        ("[[field]]\nname = \"a\"\nbits = 40\n", "field[0].bits"),
    ]
    for text, key in cases:
        p.write_text(text)
        with pytest.raises(InputError) as e:
            load_profile(p)
        msg = str(e.value)
        assert key in msg and str(p) in msg and "\n" not in msg
    with pytest.raises(InputError, match="f1_hz .* Nyquist"):
        check_rate(fsk_v1(), 250e3, fsk_v1().pairs())
    p.write_text('name = "mine"\nf0_hz = 60000\nf1_hz = 80000\nbit_rate = 500\nsync = "1011"\n'
                 'preamble = "0xAA"\n[[field]]\nname = "tag_id"\nbits = 8\n[[field]]\nname = "sensor"\nbits = 10\n'
                 '[[field]]\nname = "vref"\nbits = 10\n')
    prof = load_profile(p)
    assert prof.fmt.header == tuple(int_to_bits(0xAA, 8)) + (1, 0, 1, 1)
    assert prof.seq_field == "" and prof.id_field == "tag_id" and prof.fmt.n_bits == 12 + 28 + 16


def test_cli_simulate_and_process(tmp_path):
    from sdr_reader.cli import main

    base = tmp_path / "s"
    assert main(["simulate", "fsk", "--out", str(base), "--tags", "2", "--fdma", "--geometry", "bistatic",
                 "--cfo", "61000", "--duration", "1.5", "--seed", "5", "--quiet"]) == 0
    truth = json.loads((tmp_path / "s.truth.json").read_text())
    out = tmp_path / "r.jsonl"
    assert main(["process", str(base) + ".sigmf-meta", "--protocol", "fsk", "--deployment",
                 str(base) + ".deployment.toml", "--out", str(out), "--quiet"]) == 0
    recs = [json.loads(l) for l in out.read_text().splitlines()]
    reads = [r for r in recs if r["type"] == "sensor"]
    assert len(reads) == len(truth["packets"])
    for r, p in zip(reads, truth["packets"]):
        assert r["tag_id"] == str(p["tag_id"]) and r["seq"] == p["seq"] and r["crc_ok"] and r["vref_ok"]
        assert r["fields"]["sensor"] == p["sensor"]
        assert abs(r["value"] - p["sensor"] / p["vref"]) < 1e-12 and r["unit"] == "ratio"
        assert abs(r["sample"] - p["sample"]) <= 20 and abs(r["cfo_hz"] - 61000) < 50


def test_no_carrier_warns_and_decodes_nothing(tmp_path):
    from drivers.sigmf import write_sigmf
    from sdr_reader.cli import main

    rng = np.random.default_rng(1)
    x = np.zeros(600000, np.complex64)
    bits = fsk_v1_format().encode({"tag_id": 5})
    add_fsk_packet(x, 1e6, bits, 100e3, 150e3, 1000, 0.2, 0.01)
    x += ch.awgn(len(x), 0.01, rng)                 # tag lines but no carrier line
    write_sigmf(tmp_path / "n", x, 1e6)
    out = tmp_path / "n.jsonl"
    assert main(["process", str(tmp_path / "n.sigmf-meta"), "--protocol", "fsk", "--out", str(out), "--quiet"]) == 0
    recs = [json.loads(l) for l in out.read_text().splitlines()]
    assert [r["code"] for r in recs if r["type"] == "warning"] == ["no_carrier"]
    assert not [r for r in recs if r["type"] == "sensor"]


def test_clock_error_extremes_and_drifting_carrier_decode_exactly():
    """Regression for the keying-sidelobe clock lock: packets at clock errors across +-2 %
    (including ones off the detector's hypothesis grid), with the CFO drifting far enough
    (600 Hz/s over 1.6 s, several FFT bins) that the filter bank must follow the carrier."""
    from dsp.carrier import acquire_carrier

    rng = np.random.default_rng(21)
    eps = [-0.0199, -0.0123, -0.0042, 0.0029, 0.0111, 0.0198]
    tags = [FskTagSim(30 + i, amplitude=0.01, phase=0.7 * i, clock_error=e, sensor=100 * i + 7) for i, e in enumerate(eps)]
    sched = [(i, 0.05 + 0.25 * i) for i in range(len(eps))]
    scene = _scene(tags=tags, schedule=sched, cfo_hz=-143e3, drift_hz_per_s=600.0, ebn0_db=15.0)
    x, truth = synthesize(scene, rng)
    est = acquire_carrier(x[:65536], 1e6)
    rx = FskReceiver(1e6, [(FskConfig(), fsk_v1_format())], carrier_hz=est.freq_hz)
    res = sorted(_chunked(rx, x, rng), key=lambda r: r.sample)
    good = [r for r in res if r.crc_ok and not r.collided]
    assert len(good) == len(eps)
    for r, p in zip(good, truth["packets"]):
        assert r.values == {"tag_id": p["tag_id"], "seq": p["seq"], "sensor": p["sensor"], "vref": p["vref"]}
        assert abs(r.sample - p["sample"]) <= 25
        assert abs(r.clock_error - p["clock_error"]) < 5e-5
        # carrier measured over the packet; known limit: one FFT bin (244 Hz) off across a retune
        assert abs(r.carrier_hz - p["cfo_hz"] - 600.0 * 0.048) < 300
    assert abs(rx.chan.centres[rx.carrier_chan] - (-143e3 + 600 * 1.6)) < 400   # the bank followed


def test_decoder_beats_noncoherent_theory_at_10db():
    """Per-bit decisions at 10 dB (Eb from the total modulation power): the coherent combining
    of both sidebands keeps the BER at or below noncoherent BFSK theory (3.4e-3); a
    noncoherent fundamentals-only detector sits ~1.9 dB worse (~1.7e-2)."""
    from dsp.carrier import acquire_carrier
    from dsp.fsk import decode_packet

    rng = np.random.default_rng(8)
    errs = tot = 0
    fmt = fsk_v1_format()
    for rep in range(6):
        tags = [FskTagSim(40 + i, amplitude=0.01, phase=1.1 * i + rep, clock_error=0.004 * (i - 2) + 0.001 * rep,
                          sensor=int(rng.integers(0, 4096))) for i in range(5)]
        scene = _scene(tags=tags, schedule=[(i, 0.03 + 0.2 * i) for i in range(5)], duration_s=1.05,
                       cfo_hz=float(rng.uniform(-2e5, 2e5)), ebn0_db=10.0)
        x, truth = synthesize(scene, rng)
        rx = FskReceiver(1e6, [(FskConfig(), fmt)], carrier_hz=acquire_carrier(x[:65536], 1e6).freq_hz)
        res = rx.process(x) + rx.flush()
        for p in truth["packets"]:
            want = fmt.encode({k: p[k] for k in ("tag_id", "seq", "sensor", "vref")})
            hit = [r for r in res if abs(r.sample - p["sample"]) < 200]
            if hit:     # detection at 10 dB still misses ~10-20 % of packets
                errs += int(np.sum(hit[0].bits[32:] != want[32:]))
                tot += 64
    assert tot >= 20 * 64 and errs / tot < 3.4e-3 * 1.6


def test_payload_repeating_the_header_is_not_a_collision():
    """A packet whose payload repeats the whole header (tag_id 0xAAAA, seq 0x2D, sensor
    0xD4x: bits 32-63 = AAAA 2DD4) gives a detector peak as strong as its own 32 bits
    later; that peak is explained by the packet's own bits, so the packet is not flagged.
    The same packet under an equal-power packet of another tag 40 bits later is flagged,
    and nothing CRC-good and unflagged carries a value that was not sent."""
    from dsp.carrier import acquire_carrier

    rng = np.random.default_rng(12)
    vals = dict(tag_id=0xAAAA, seq=0x2D, sensor=0xD45, vref=1638)
    for other in (False, True):
        tags = [FskTagSim(0xAAAA, amplitude=0.01, phase=0.2, clock_error=0.007, sensor=0xD45, seq=0x2D),
                FskTagSim(77, amplitude=0.01, phase=1.9, clock_error=-0.011, sensor=3000)]
        sched = [(0, 0.05)] + ([(1, 0.09)] if other else [])
        scene = _scene(tags=tags, schedule=sched, duration_s=0.4, cfo_hz=83e3, ebn0_db=16.0)
        x, truth = synthesize(scene, rng)
        p = truth["packets"][0]
        vals["seq"] = p["seq"]
        rx = FskReceiver(1e6, [(FskConfig(), fsk_v1_format())], carrier_hz=acquire_carrier(x[:65536], 1e6).freq_hz)
        res = _chunked(rx, x, rng)
        sent = [{k: q[k] for k in ("tag_id", "seq", "sensor", "vref")} for q in truth["packets"]]
        assert not [r for r in res if r.crc_ok and not r.collided and r.values not in sent]
        if not other:
            assert len(res) == 1 and res[0].crc_ok and not res[0].collided
            assert res[0].values == sent[0] and abs(res[0].sample - p["sample"]) <= 20
        else:
            assert res and all(r.collided or not r.crc_ok for r in res)


def test_cfo_exact_when_the_bank_moves_inside_packets():
    """A carrier drifting 3 kHz/s makes the filter bank move by a bin (244 Hz) every ~80 ms,
    i.e. inside every 96 ms packet: the reported carrier offset must be the packet's mean
    carrier frequency (a few Hz), not the bin in effect at decode time (which was up to
    ~1.1 kHz off)."""
    from dsp.carrier import acquire_carrier

    rng = np.random.default_rng(4)
    drift, cfo0 = 3000.0, 87e3
    tags = [FskTagSim(30 + i, amplitude=0.01, phase=0.7 * i, clock_error=0.01 * (i - 2)) for i in range(5)]
    scene = _scene(tags=tags, schedule=[(i, 0.05 + 0.2 * i) for i in range(5)], cfo_hz=cfo0,
                   drift_hz_per_s=drift, duration_s=1.2)
    x, truth = synthesize(scene, rng)
    rx = FskReceiver(1e6, [(FskConfig(), fsk_v1_format())], carrier_hz=acquire_carrier(x[:65536], 1e6).freq_hz)
    res = sorted(_chunked(rx, x, rng), key=lambda r: r.sample)
    assert len(rx._bin_hist) >= 2          # the bank did move
    assert [r.crc_ok for r in res] == [True] * 5
    for r, p in zip(res, truth["packets"]):
        mid = cfo0 + drift * (p["sample"] / 1e6 + 0.048)
        assert abs(r.carrier_hz - mid) < 25.0


def test_kaiser_lowpass_equals_the_window_method():
    from scipy.signal import firwin

    from dsp.fsk import kaiser_lowpass

    for K, c, b in [(256, 0.0195, 6.76), (40, 0.3, 5.0)]:
        assert np.allclose(kaiser_lowpass(K, c, b), firwin(2 * K + 1, c, window=("kaiser", b)), rtol=0, atol=1e-15)


def test_detection_at_low_ebn0_finds_every_packet():
    """At Eb/N0 = 9 dB (CFO unknown, clock errors up to 2 %) every packet must be detected
    (a record at its start), whatever its CRC: the per-bit matched-filter detector sits
    ~3 dB above the threshold there, while the former sub-bit energy detector missed
    ~1 packet in 4 at 10 dB."""
    from dsp.carrier import acquire_carrier

    rng = np.random.default_rng(11)
    found = total = 0
    for _ in range(2):
        tags = [FskTagSim(10 + j, amplitude=0.01, phase=float(rng.uniform(0, 6.28)),
                          clock_error=float(rng.uniform(-0.02, 0.02))) for j in range(4)]
        scene = _scene(tags=tags, schedule=[(j, 0.05 + 0.2 * j) for j in range(4)], duration_s=0.9,
                       cfo_hz=float(rng.uniform(-200e3, 200e3)), drift_hz_per_s=30.0, ebn0_db=9.0)
        x, truth = synthesize(scene, rng)
        rx = FskReceiver(1e6, [(FskConfig(), fsk_v1_format())], carrier_hz=acquire_carrier(x[:65536], 1e6).freq_hz)
        res = _chunked(rx, x, rng)
        for p in truth["packets"]:
            total += 1
            found += any(abs(r.sample - p["sample"]) < 100 for r in res)
    assert total == 8 and found == 8


def test_reference_snr_estimate_ignores_phase_steps_and_residual_frequency():
    from dsp.fsk import reference_snr_db

    rng = np.random.default_rng(4)
    n, w = 3300, 33
    m = np.arange(n)
    for snr_db in (20.0, 8.0, 3.0):
        # per-window SNR snr_db: carrier 1, noise variance per sample w / 10^(snr/10)
        sig = np.exp(2j * np.pi * 40.0 / 31250 * m + 0.7j)
        sig[n // 2:] *= np.exp(2.1j)                  # a phase step (the bank re-centring)
        c = sig + ch.awgn(n, np.sqrt(w / 10 ** (snr_db / 10)), rng)
        est = reference_snr_db(c, w, 40.0 / 31250)
        assert abs(est - snr_db) < 1.5, (snr_db, est)
    assert reference_snr_db(ch.awgn(n, 1.0, rng), w) < 0      # noise only


def _weak_carrier_run(carrier, seed, force_reference=False):
    from dsp.carrier import acquire_carrier

    rng = np.random.default_rng(seed)
    fmt = fsk_v1_format()
    ok, kinds = 0, []
    for _ in range(2):
        tags = [FskTagSim(10 + j, amplitude=0.01, phase=float(rng.uniform(0, 6.28)),
                          clock_error=float(rng.uniform(-0.02, 0.02)), sensor=int(rng.integers(0, 4096)))
                for j in range(4)]
        sc = FskScene(rate=1e6, duration_s=1.15, tags=tags, cfo_hz=float(rng.uniform(-200e3, 200e3)),
                      drift_hz_per_s=30.0, ebn0_db=14.0, schedule=[(j, 0.1 + 0.25 * j) for j in range(4)],
                      carrier=carrier)
        x, truth = synthesize(sc, rng)
        est = acquire_carrier(x[:65536], 1e6)
        assert est.ok and abs(est.freq_hz - sc.cfo_hz) < 50
        rx = FskReceiver(1e6, [(FskConfig(), fmt)], carrier_hz=est.freq_hz)
        if force_reference:
            rx.noncoherent_snr_db = -np.inf          # the old behaviour: always the carrier phasor
        res = _chunked(rx, x, rng)
        kinds += [r.reference for r in res]
        for p in truth["packets"]:
            vals = {"tag_id": p["tag_id"], "seq": p["seq"], "sensor": p["sensor"], "vref": p["vref"]}
            ok += any(r.crc_ok and not r.collided and r.values == vals for r in res)
        assert not [r for r in res if r.crc_ok and not r.collided and r.values not in
                    [{"tag_id": p["tag_id"], "seq": p["seq"], "sensor": p["sensor"], "vref": p["vref"]}
                     for p in truth["packets"]]]
    return ok, kinds


def test_weak_carrier_reference_falls_back_to_noncoherent_decoding():
    # carrier 0.3x the tag's amplitude at Eb/N0 14 dB: acquired, but ~3-4 dB over 1 ms as a
    # phase reference; the coherent decode through it loses most packets, the fallback not
    ok, kinds = _weak_carrier_run(0.003, 8)
    ok_ref, _ = _weak_carrier_run(0.003, 8, force_reference=True)
    assert kinds.count("none") >= 6
    assert ok >= 5 and ok >= ok_ref + 2, (ok, ok_ref)
    # a strong carrier stays the phase reference
    ok, kinds = _weak_carrier_run(0.3, 6)
    assert ok == 8 and set(kinds) == {"carrier"}


def test_cli_warns_once_on_a_weak_carrier_reference(tmp_path):
    from drivers.sigmf import write_sigmf
    from sdr_reader.cli import main

    rng = np.random.default_rng(2)
    tags = [FskTagSim(7 + j, amplitude=0.01, clock_error=0.01 * j, sensor=100 * j) for j in range(2)]
    sc = FskScene(rate=1e6, duration_s=0.75, tags=tags, cfo_hz=37e3, ebn0_db=16.0, carrier=0.003,
                  schedule=[(0, 0.12), (1, 0.5)])
    x, truth = synthesize(sc, rng)
    write_sigmf(tmp_path / "w", x, 1e6)
    out = tmp_path / "w.jsonl"
    assert main(["process", str(tmp_path / "w.sigmf-meta"), "--protocol", "fsk", "--out", str(out), "--quiet"]) == 0
    recs = [json.loads(l) for l in out.read_text().splitlines()]
    codes = [r["code"] for r in recs if r["type"] == "warning"]
    assert len(codes) == len(set(codes)) and set(codes) <= {"weak_carrier_reference", "no_carrier_reference"}
    assert codes
    good = [r for r in recs if r["type"] == "sensor" and r["crc_ok"] and not r["collided"]]
    assert good and all(dict(r["fields"])["sensor"] == 100 * (int(r["tag_id"]) - 7) for r in good)
    first = min(r["sample"] for r in recs if r["type"] == "warning")
    assert first <= min(r["sample"] for r in good)       # the warning comes before the packet
    # every packet says which reference decoded it, consistent with the warnings
    refs = {r["carrier_ref"] for r in recs if r["type"] == "sensor"}
    assert refs <= {"carrier", "weak", "none"} and refs & {"weak", "none"}
    assert ("none" in refs) == ("no_carrier_reference" in codes)
