"""Protocol module ``fsk``: digital FSK sensor tags for ``sdr-reader process``.

``sdr-reader process CAPTURE --protocol fsk [--profile FILE] [--deployment FILE] --out FILE``

* ``--profile``: an FSK tag-family profile in TOML (:mod:`sdr_reader.sensors.fsk_profile`;
  default ``fsk-v1``); ``--deployment``: the tags, their subcarrier pairs (FDMA) and
  calibrations (:mod:`sdr_reader.sensors.deployment`); without one the profile's own tags
  or its single pair are used.
* ``--fsk-geometry auto|monostatic|bistatic`` (default auto: acquire the carrier within
  ``--fsk-cfo-search`` Hz, default 250000), monostatic: carrier at DC.

Records: :mod:`sdr_reader.sensors.fsk_block`. :class:`Summary` prints one line per tag.
"""

import math
from typing import Any, Callable, Dict

import numpy as np

from sdr_reader.errors import InputError
from sdr_reader.runtime import Flowgraph
from sdr_reader.sensors.deployment import load_deployment
from sdr_reader.sensors.summary import SensorSummary

GEOMETRIES = ("auto", "monostatic", "bistatic")  # as sdr_reader.sensors.fsk_block.GEOMETRIES


def add_arguments(group) -> None:
    """FSK options (``--profile``/``--deployment`` are defined by sdr_reader.commands.process)."""
    group.add_argument("--fsk-geometry", choices=GEOMETRIES, default="auto",
                       help="carrier geometry: auto (acquire within the search range), monostatic (DC), bistatic")
    group.add_argument("--fsk-cfo-search", type=float, default=250e3,
                       help="carrier search range +-Hz (default 250000)")


def make_block(args):
    """The configured FskSensorBlock (InputError on bad options or files).

    The receiver (dsp.fsk, scipy.signal) is imported here, not at module load, so other
    protocols' runs do not pay for it."""
    from sdr_reader.sensors.fsk_block import FskSensorBlock
    from sdr_reader.sensors.fsk_profile import load_profile

    profile = load_profile(getattr(args, "profile", None))
    dep = None
    dep_path = getattr(args, "deployment", None)
    if dep_path:
        dep = load_deployment(dep_path)
        if not dep.of_protocol("fsk"):
            raise InputError(f"{dep_path}: no fsk tags (protocol = \"fsk\") in this deployment")
    srch = getattr(args, "fsk_cfo_search", 250e3)
    if srch is None:
        srch = 250e3
    if not (srch >= 0 and math.isfinite(srch)):
        raise InputError(f"--fsk-cfo-search must be >= 0 Hz (got {srch})")
    return FskSensorBlock(profile, dep, getattr(args, "fsk_geometry", "auto") or "auto", srch)


def build(source, args, on_record: Callable[[Any], None]) -> Flowgraph:
    """Source -> FskSensorBlock -> on_record."""
    return Flowgraph.records_from(source, make_block(args), on_record)


class Summary(SensorSummary):
    """Per-tag summary: packets, CRC-good reads, last value, median SNR/RSSI, clock, CFO."""

    PROTOCOL = "fsk"

    def __init__(self):
        super().__init__()
        self._tags: Dict[str, Dict[str, list]] = {}
        self._bad = 0
        self._collided = 0

    def add_read(self, record) -> None:
        if record.collided:
            self._collided += 1
            return
        if not record.crc_ok or record.tag_id is None:
            self._bad += 1
            return
        d = self._tags.setdefault(record.tag_id, {"seq": [], "v": [], "snr": [], "rssi": [], "cfo": [], "f0": [],
                                                  "vref_bad": [], "unit": []})
        d["seq"].append(record.seq)
        d["v"].append(record.value if record.value is not None else float("nan"))
        d["snr"].append(record.snr_db)
        d["rssi"].append(record.rssi_dbfs if record.rssi_dbfs is not None else float("nan"))
        d["cfo"].append(record.cfo_hz)
        d["f0"].append(record.subcarrier_hz)
        d["vref_bad"].append(record.vref_ok is False)
        d["unit"].append(record.unit or "")

    def text(self) -> str:
        lines = ["fsk tags: CRC-good reads per tag"]
        lines.append(f"{'tag':<8}{'reads':>6}{'missed':>7}{'vref!':>6}{'last value':>12} {'unit':<8}{'median':>10}"
                     f"{'SNR dB':>7}{'RSSI dBFS':>10}{'F0 Hz':>11}{'CFO Hz':>11}")
        for tag, d in sorted(self._tags.items()):
            n = len(d["seq"])
            seqs = [s for s in d["seq"] if s is not None]
            missed = 0
            for a, b in zip(seqs, seqs[1:]):
                missed += (b - a - 1) % 256
            v = np.array(d["v"], float)
            last = v[-1]
            med = float(np.nanmedian(v)) if np.isfinite(v).any() else float("nan")
            lines.append(f"{tag:<8}{n:>6}{missed:>7}{sum(d['vref_bad']):>6}{last:>12.4g} {d['unit'][-1]:<8}{med:>10.4g}"
                         f"{np.median(d['snr']):>7.1f}{np.nanmedian(d['rssi']):>10.1f}{np.median(d['f0']):>11.1f}"
                         f"{np.median(d['cfo']):>11.1f}")
        if not self._tags:
            lines.append("(no CRC-good FSK reads)")
        lines.append(f"packets with a bad CRC: {self._bad}; collided: {self._collided}")
        lines.extend(self.warning_lines())
        return "\n".join(lines)
