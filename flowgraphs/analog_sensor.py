"""Protocol module ``analog``: frequency-coded (555) sensor tags for ``sdr-reader process``.

``sdr-reader process CAPTURE --protocol analog [--profile FILE] [--deployment FILE] --out FILE``

* ``--profile``: an analog tag-family profile (``sdr_reader.sensors.analog_profile``;
  default ``analog-555``); ``--deployment``: the tags, their bands and calibrations
  (``sdr_reader.sensors.deployment``; a simulator's ``BASE.truth.json`` works too). Without a
  deployment one tag of the profile is searched over the whole band its sensor range spans
  (clipped below 0.45 x the sample rate).
* ``--analog-geometry auto|monostatic|bistatic`` (default auto: acquire the carrier within
  ``--analog-cfo-search`` Hz), ``--analog-window`` seconds per estimate (default: the
  profile's, 0.5 s), ``--analog-temperature`` degrees C for calibrations with a temperature term.

Records: see :mod:`sdr_reader.sensors.analog_block`. :class:`Summary` aggregates each tag's
windows with :func:`dsp.aggregate.robust_mean`.
"""

import math
from dataclasses import replace
from typing import Any, Callable, Dict, List

import numpy as np

from dsp.aggregate import robust_mean
from sdr_reader.errors import InputError
from sdr_reader.runtime import Flowgraph
from sdr_reader.sensors.analog_block import GEOMETRIES, NYQUIST_USE, AnalogSensorBlock
from sdr_reader.sensors.analog_profile import check_rate, load_analog_profile
from sdr_reader.sensors.deployment import load_deployment
from sdr_reader.sensors.summary import SensorSummary


def add_arguments(group) -> None:
    """Analog-only options; ``--profile`` and ``--deployment`` are the process command's."""
    group.add_argument("--analog-geometry", choices=GEOMETRIES, default="auto",
                       help="carrier geometry: auto (acquire within the search range), monostatic (DC), bistatic")
    group.add_argument("--analog-window", type=float, default=None,
                       help="estimate window, seconds (default: the profile's, 0.5)")
    group.add_argument("--analog-cfo-search", type=float, default=None,
                       help="carrier search range +-Hz (default: the profile's, 250000)")
    group.add_argument("--analog-ml", action="store_true",
                       help="maximum-likelihood refinement of each line (about 1.0x the Cramer-Rao bound instead of"
                            " 1.3-1.7x, ~12 %% slower)")
    group.add_argument("--analog-temperature", type=float, default=None,
                       help="temperature (deg C) for calibrations with a temperature term")


def make_block(source_rate: float, args) -> AnalogSensorBlock:
    """The configured receiver block for a stream at ``source_rate`` (InputError on bad options)."""
    profile = load_analog_profile(getattr(args, "profile", None))
    win = getattr(args, "analog_window", None)
    if win is not None:
        if not (win > 0 and math.isfinite(win)) or win > 60:
            raise InputError(f"--analog-window must be in (0, 60] seconds (got {win})")
        profile = replace(profile, window_s=float(win))
    srch = getattr(args, "analog_cfo_search", None)
    if srch is not None:
        if not (srch >= 0 and math.isfinite(srch)):
            raise InputError(f"--analog-cfo-search must be >= 0 Hz (got {srch})")
        profile = replace(profile, cfo_search_hz=float(srch))
    dep_path = getattr(args, "deployment", None)
    if dep_path:
        dep = load_deployment(dep_path, profile.tag_defaults())
        tags = list(dep.of_protocol("analog"))
        if not tags:
            raise InputError(f"{dep_path}: no analog tags (protocol = \"analog\") in this deployment")
    else:
        tags = [_default_tag(profile, float(source_rate))]
    check_rate(profile, float(source_rate), tags, str(getattr(args, "capture", "capture")))
    if profile.window_s * float(source_rate) < 64:
        raise InputError(f"--analog-window {profile.window_s:g} s is under 64 samples at this rate")
    return AnalogSensorBlock(tags, profile, getattr(args, "analog_geometry", "auto") or "auto",
                             getattr(args, "analog_temperature", None),
                             ml_refine=bool(getattr(args, "analog_ml", False)))


def _default_tag(profile, rate: float):
    """The profile's wide default band, clipped below the usable Nyquist range of this rate."""
    tag = profile.default_tag()
    lo, hi = tag.band
    top = NYQUIST_USE * rate - tag.guard_hz
    if hi > top:
        if top <= lo + 100.0:
            raise InputError(f"the {profile.name} band {lo:.0f}-{hi:.0f} Hz does not fit below the Nyquist range of "
                             f"a {rate:g} S/s capture; give a --deployment with the tags' bands")
        tag = replace(tag, center_hz=(lo + top) / 2, width_hz=top - lo)
    return tag


def build(source, args, on_record: Callable[[Any], None]) -> Flowgraph:
    """Source -> AnalogSensorBlock -> on_record."""
    return Flowgraph.records_from(source, make_block(float(source.rate), args), on_record)


class Summary(SensorSummary):
    """Per-tag summary of a run: windows, detections, robust aggregates, warnings."""

    PROTOCOL = "analog"

    def __init__(self):
        super().__init__()
        self._tags: Dict[str, Dict[str, List[float]]] = {}
        self._units: Dict[str, str] = {}

    def add_read(self, record) -> None:
        d = self._tags.setdefault(record.tag_id, {"n": [], "f": [], "c": [], "v": [], "snr": [], "cfo": []})
        d["n"].append(1)
        if record.field("detected"):
            d["f"].append(record.field("frequency_hz"))
            c = record.field("capacitance_pf")
            d["c"].append(c if c is not None else float("nan"))
            d["v"].append(record.value if record.value is not None else float("nan"))
            d["snr"].append(record.snr_db)
            d["cfo"].append(record.cfo_hz if record.cfo_hz is not None else float("nan"))
        if record.unit:
            self._units[record.tag_id] = record.unit

    def text(self) -> str:
        lines = ["analog tags: per-tag robust aggregate over windows (median/MAD outlier rejection, then mean)"]
        lines.append(f"{'tag':<14}{'windows':>8}{'found':>7}{'freq Hz':>14}{'se Hz':>8}{'C pF':>10}"
                     f"{'value':>12} {'unit':<8}{'SNR dB':>7}{'CFO Hz':>11}")
        for tag, d in self._tags.items():
            n, k = len(d["n"]), len(d["f"])
            if k:
                f = robust_mean(d["f"])
                c = robust_mean(d["c"])
                v = robust_mean(d["v"])
                snr = float(np.median(d["snr"]))
                cfo = float(np.nanmedian(d["cfo"])) if np.isfinite(d["cfo"]).any() else float("nan")
                se = f.std_err if math.isfinite(f.std_err) else float("nan")
                lines.append(f"{tag:<14}{n:>8}{k:>7}{f.value:>14.2f}{se:>8.2f}{c.value:>10.3f}"
                             f"{v.value:>12.4g} {self._units.get(tag, ''):<8}{snr:>7.1f}{cfo:>11.1f}")
            else:
                lines.append(f"{tag:<14}{n:>8}{0:>7}{'-':>14}{'':>8}{'-':>10}{'-':>12} {self._units.get(tag, ''):<8}")
        if not self._tags:
            lines.append("(no analog sensor windows)")
        lines.extend(self.warning_lines())
        return "\n".join(lines)
