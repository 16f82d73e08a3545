"""``sdr-reader simulate analog``: frequency-coded (555) sensor tags, monostatic or bistatic.

Writes ``BASE.sigmf-meta`` + ``BASE.sigmf-data`` (streamed: memory does not grow with the
duration), ``BASE.truth.json`` (every parameter and, per tag and window, the true mean
frequency, sensor capacitance and calibrated value) and ``BASE.deployment.toml`` (the tags'
bands, 555 parts and calibrations, ready for ``process --protocol analog --deployment``).

Band plan: ``--tags N`` adjacent bands (1.5 kHz + 1 kHz guard, ``--spacing`` apart from
``--first-center``); each tag's R2 puts its mid-range sensor capacitance at the band centre,
and its sensor value is drawn inside the band, ramping by ``--ramp-pf`` over the capture.
"""

import math

import numpy as np

from drivers.sigmf import SigMFWriter
from drivers.simulator.analog_capture import (AnalogScene, AnalogTagSim, band_plan, generate, r2_for_center,
                                              sensor_span_for_band, truth)
from drivers.simulator.channel import write_truth

from ..errors import InputError
from ..sensors.deployment import Calibration, Deployment, TagSpec, dump_deployment
from .simulate import add_output_arguments

HELP = "frequency-coded (analog-555) sensor tags: square waves with harmonics, jitter, CFO/drift"

DEMO_CALIBRATION = Calibration((-10.0, 0.25), "capacitance", "%VWC")  # value = 0.25 C - 10


def add_arguments(p) -> None:
    add_output_arguments(p, rate=1e6, freq=868e6, duration=2.0, datatypes=("cf32_le", "ci16_le"), seed=1,
                         extra_outputs=", BASE.deployment.toml")
    p.add_argument("--tags", type=int, default=3, help="number of tags (default 3)")
    p.add_argument("--first-center", type=float, default=60e3, help="first band centre, Hz (default 60000)")
    p.add_argument("--spacing", type=float, default=2500.0, help="band centre spacing, Hz (default 2500)")
    p.add_argument("--geometry", choices=("monostatic", "bistatic"), default="monostatic")
    p.add_argument("--cfo", type=float, default=40e3, help="bistatic carrier offset, Hz (default 40000)")
    p.add_argument("--drift", type=float, default=20.0, help="bistatic carrier drift, Hz/s (default 20)")
    p.add_argument("--carrier-linewidth", type=float, default=0.0, help="carrier Wiener phase noise linewidth, Hz")
    p.add_argument("--carrier-dbfs", type=float, default=-6.0, help="carrier power, dBFS (default -6)")
    p.add_argument("--no-carrier", action="store_true", help="omit the carrier (tests the no-carrier warning)")
    p.add_argument("--line-dbfs", type=float, default=-60.0, help="power of one fundamental sideband, dBFS (default -60)")
    p.add_argument("--noise-dbfs", type=float, default=-40.0, help="complex noise power per sample, dBFS (default -40)")
    p.add_argument("--jitter", type=float, default=0.05, help="tag clock Wiener phase-noise linewidth, Hz (default 0.05)")
    p.add_argument("--ramp-pf", type=float, default=0.02, help="sensor capacitance change over the capture, pF")
    p.add_argument("--window", type=float, default=0.5, help="truth window, seconds (default 0.5)")


def make_scene(a):
    """(AnalogScene, Deployment) for parsed options ``a`` (InputError for impossible options)."""
    if not (a.rate > 0 and a.duration > 0 and a.window > 0):
        raise InputError("simulate analog: --rate, --duration and --window must be positive")
    if not 1 <= a.tags <= 64:
        raise InputError(f"simulate analog: --tags must be 1..64 (got {a.tags})")
    if a.spacing < 2500.0:
        raise InputError(f"simulate analog: --spacing must be >= 2500 Hz (1.5 kHz band + 1 kHz guard; got {a.spacing:g})")
    centers = band_plan(a.tags, a.first_center, a.spacing)
    top = centers[-1] + 1250.0 + (abs(a.cfo) if a.geometry == "bistatic" else 0.0)
    if top >= 0.45 * a.rate:
        raise InputError(f"simulate analog: the highest band reaches {top:.0f} Hz, above 0.45 x --rate")
    rng = np.random.default_rng(a.seed)
    sims, specs = [], []
    for i, fc in enumerate(centers):
        c_mid = float(rng.uniform(40.0, 200.0))
        r2 = float(r2_for_center(fc, c_mid))
        span = sensor_span_for_band(1500.0, r2, c_mid)
        cs = c_mid + float(rng.uniform(-0.6, 0.6)) * span
        tid = f"soil-{i + 1}"
        sims.append(AnalogTagSim(tid, cs, cs + a.ramp_pf, r2_ohm=r2, line_dbfs=a.line_dbfs - 1.5 * i,
                                 phase_rad=float(rng.uniform(0, 2 * math.pi)), jitter_hz=a.jitter))
        specs.append(TagSpec(id=tid, protocol="analog", center_hz=fc, r2_ohm=r2, calibration=DEMO_CALIBRATION))
    scene = AnalogScene(tags=sims, rate=a.rate, duration_s=a.duration, geometry=a.geometry, cfo_hz=a.cfo,
                        drift_hz_per_s=a.drift, carrier_dbfs=a.carrier_dbfs, carrier_linewidth_hz=a.carrier_linewidth,
                        noise_dbfs=a.noise_dbfs, carrier=not a.no_carrier, seed=a.seed, window_s=a.window)
    return scene, Deployment(tuple(specs), name="simulated analog tags")


def run(args, ui) -> int:
    scene, dep = make_scene(args)
    base = args.out
    bar = ui.progress(scene.n_samples, "S")
    with SigMFWriter(base, args.rate, args.datatype, center_freq=args.freq,
                     global_extra={"core:description": f"simulated analog-555 tags ({scene.geometry})"}) as w:
        for blk in generate(scene):
            w.write(blk)
            bar.update(len(blk))
    bar.close()
    tr = truth(scene)
    for t in tr["tags"]:
        for win in t["windows"]:
            win["value"] = DEMO_CALIBRATION.apply(win["capacitance_pf"])
    tr["deployment"] = dep.to_dict()
    write_truth(base, tr)
    dump_deployment(dep, str(base) + ".deployment.toml")
    ui.info(f"wrote {base}.sigmf-meta/.sigmf-data ({scene.n_samples} samples), {base}.truth.json, "
            f"{base}.deployment.toml ({len(dep.tags)} tags, {scene.geometry})")
    return 0
