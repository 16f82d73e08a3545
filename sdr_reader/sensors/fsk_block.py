"""Streaming FSK sensor-tag receiver block: carrier handling + multi-tag FSK decoding -> records.

``FskSensorBlock`` (input ``in``: complex64 stream at the capture rate; output ``out``:
records) acquires the carrier on the first ~65 ms (:func:`dsp.carrier.acquire_carrier`, within
+-``search_hz``; monostatic: carrier assumed at DC) and runs :class:`dsp.fsk.FskReceiver` on the
raw stream with ``carrier_hz`` = the acquired offset: one FFT filter bank extracts every line
of every subcarrier pair plus the carrier itself, whose phasor is the lines' phase reference
(so the carrier's drift and phase noise cancel without a full-rate NCO) and which the bank
follows as it drifts. Packets spanning chunk seams are decoded exactly once: the receiver
keeps a packet of channel history and finalizes a detection only when its whole span is in.

Records:

* :class:`~sdr_reader.sensors.records.SensorRead` per detected packet: ``sample`` = absolute
  index (capture input rate) of the first preamble bit's start, ``time_s``/``utc`` from the
  stream's anchor; ``tag_id`` (decimal text of the packet's id field), ``seq``, ``fields``
  (raw codes by name) and ``value``/``unit``/``vref_ok`` through
  :class:`~sdr_reader.sensors.decoder.SensorDecoder` with the deployment's calibration;
  ``subcarrier_hz`` = the tag's measured F0 (nominal F0 x (1 + clock error));
  ``cfo_hz`` = carrier offset measured over the packet (from the carrier channel); ``rssi_dbfs`` = 20 log10 of the estimated
  modulation amplitude (full-scale square wave = 0 dBFS); ``snr_db`` = per-bit SNR of the
  fundamental lines. A packet whose CRC fails, or that collided with another on the same
  pair (``collided`` True), carries no fields, tag_id or value -- never a wrong value.
* :class:`~sdr_reader.records.WarningRecord` ``no_carrier`` / ``carrier_out_of_range`` when
  acquisition fails (then no sensor records until a discontinuity re-acquires);
  ``weak_carrier_reference`` / ``no_carrier_reference`` (once each, before the first packet
  concerned) when the carrier is acquired but weak as a phase reference (below 15 dB over
  1 ms: kept, the cfo measured at a 0.5 ms lag) or too weak for one (below 5 dB: the packet
  is decoded noncoherently); see ``dsp.fsk.FskReceiver._carrier_ref``.

A discontinuity (``lost_before``) flushes the pending packets, then resets everything.
"""

import math
from typing import Optional

import numpy as np

from dsp.carrier import (STATUS_NO_CARRIER, STATUS_OK, STATUS_OUT_OF_RANGE, STATUS_PENDING, CarrierEstimate,
                         acquire_carrier)
from dsp.fsk import FskReceiver, PacketResult

from ..records import Record, WarningRecord
from ..runtime import Block, Messages, Stream
from .decoder import SensorDecoder
from .fsk_profile import FskProfile, check_rate, fsk_v1
from .records import SensorRead

GEOMETRIES = ("auto", "monostatic", "bistatic")

# PacketResult.reference kinds that deserve a warning record: (code, what it means)
REFERENCE_WARNINGS = {
    "weak": ("weak_carrier_reference", "weak phase reference, packets may be lost"),
    "none": ("no_carrier_reference", "too weak for a phase reference: packets decoded noncoherently"),
}


class FskSensorBlock(Block):
    """See the module docstring. ``profile``: :class:`FskProfile` (default fsk-v1);
    ``deployment``: tags/calibrations (default: the profile's own tags, if any);
    ``geometry``: auto | monostatic | bistatic; ``search_hz``: carrier search range."""

    inputs = {"in": Stream(np.complex64)}
    outputs = {"out": Messages(Record)}

    def __init__(self, profile: Optional[FskProfile] = None, deployment=None, geometry: str = "auto",
                 search_hz: float = 250e3):
        super().__init__()
        if geometry not in GEOMETRIES:
            raise ValueError(f"geometry must be one of {GEOMETRIES}")
        self.profile = profile or fsk_v1()
        self.deployment = deployment if deployment is not None else self.profile.deployment
        self.decoder = SensorDecoder(self.deployment)
        self.geometry = geometry
        self.search_hz = float(search_hz)
        self.pairs = self.profile.pairs(self.deployment)
        self.rate = None
        self.packets = 0

    def start(self, rates):
        self.rate = float(rates["in"])
        check_rate(self.profile, self.rate, self.pairs)
        self.search_hz = min(self.search_hz, self.rate / 2)
        self._make()
        return {}

    def _make(self) -> None:
        inv = self.profile.polarity == "inverted"   # bit 0 on F1: the same as swapping the tones
        tags = [(self.profile.config_for((p[1], p[0]) if inv else p), self.profile.fmt) for p in self.pairs]
        self._tags = tags
        self.acquire_samples = int(np.clip(1 << int(round(np.log2(self.rate * 0.065))), 1 << 14, 1 << 18))
        self.status = STATUS_OK if self.geometry == "monostatic" else STATUS_PENDING
        self.estimate: Optional[CarrierEstimate] = None
        self.cfo_hz = 0.0
        self._held, self._held_n = [], 0
        self.rx = self._receiver(0.0) if self.status == STATUS_OK else None
        self._i0 = None          # absolute index of the first sample since the last reset
        self._anchor = None
        self._warned = False
        self._ref_warned = set()   # carrier-reference kinds already reported

    def _receiver(self, carrier_hz: float) -> FskReceiver:
        self.cfo_hz = float(carrier_hz)
        return FskReceiver(self.rate, self._tags, try_inverted=self.profile.polarity == "auto", carrier_hz=carrier_hz)

    def _acquire(self, x: np.ndarray, final: bool) -> np.ndarray:
        """Hold samples until ``acquire_samples`` are in (or the stream ends), then acquire;
        returns the samples to pass on (all held ones once acquired, else none)."""
        if self.status != STATUS_PENDING:
            return x
        if len(x):
            self._held.append(np.asarray(x, dtype=np.complex64))
            self._held_n += len(x)
        if self._held_n < self.acquire_samples and not final:
            return np.zeros(0, dtype=np.complex64)
        x = np.concatenate(self._held) if self._held else np.zeros(0, dtype=np.complex64)
        self._held, self._held_n = [], 0
        n = min(len(x), self.acquire_samples)
        n = 1 << int(np.floor(np.log2(n))) if n >= 16 else 0
        if n < 16:
            self.status = STATUS_NO_CARRIER
            return x
        est = acquire_carrier(x, self.rate, self.search_hz, nfft=n)
        self.estimate, self.status = est, est.status
        if est.ok:
            self.rx = self._receiver(est.freq_hz)
        return x

    # -- stream
    def process(self, port, chunk) -> None:
        if chunk.lost_before and self._i0 is not None:
            self._drain(final=True)
            self._make()
        if self._i0 is None:
            self._i0 = chunk.start
        self._anchor = chunk.anchor
        self._feed(self._acquire(chunk.data, final=False))

    def finish(self) -> None:
        if self._i0 is None:
            return
        self._drain(final=True)

    def _drain(self, final: bool) -> None:
        self._feed(self._acquire(np.zeros(0, dtype=np.complex64), final=True))
        if self.status == STATUS_OK and self.rx is not None:
            for r in self.rx.flush():
                self._emit_packet(r)

    def _feed(self, y: np.ndarray) -> None:
        st = self.status
        if st in (STATUS_NO_CARRIER, STATUS_OUT_OF_RANGE):
            if not self._warned:
                self._warned = True
                est = self.estimate
                idx = self._i0
                code = "no_carrier" if st == STATUS_NO_CARRIER else "carrier_out_of_range"
                msg = est.message() if est is not None else code
                self.emit("out", WarningRecord(sample=int(idx), time_s=self._anchor.seconds(idx),
                                               utc=self._anchor.utc_at(idx), code=code,
                                               message=f"{msg} (search +-{self.search_hz:.0f} Hz): no sensor values decoded"))
            return
        if len(y) == 0:
            return
        for r in self.rx.process(y):
            self._emit_packet(r)

    # -- records
    def _emit_packet(self, r: PacketResult) -> None:
        self.packets += 1
        idx = int(self._i0 + r.sample)
        a = self._anchor
        kind = getattr(r, "reference", "")
        if self.geometry != "monostatic" and kind in REFERENCE_WARNINGS and kind not in self._ref_warned:
            self._ref_warned.add(kind)
            code, what = REFERENCE_WARNINGS[kind]
            self.emit("out", WarningRecord(
                sample=idx, time_s=a.seconds(idx), utc=a.utc_at(idx), code=code,
                message=f"carrier reference {r.reference_snr_db:.1f} dB over 1 ms at the carrier {r.carrier_hz:.0f} Hz: "
                        f"{what} (CRC-checked values are still reported; reported once)"))
        prof = self.profile
        f0 = self.pairs[r.tag_key][0]
        good = bool(r.crc_ok) and not r.collided
        fields, tag_id, seq, value, unit, vok = (), None, None, None, None, None
        if good or (r.crc_ok is None and not r.collided):
            vals = r.values
            fields = tuple((k, int(v)) for k, v in vals.items())
            if prof.id_field:
                tag_id = str(vals[prof.id_field])
            if prof.seq_field:
                seq = int(vals[prof.seq_field])
            if prof.sensor_field and prof.vref_field:
                dv = self.decoder.fsk(int(vals[prof.id_field]) if prof.id_field else None,
                                      vals[prof.sensor_field], vals[prof.vref_field])
                value, unit, vok = dv.value, dv.unit, dv.vref_ok
        rssi = 20 * math.log10(r.amplitude) if r.amplitude > 0 else None
        self.emit("out", SensorRead(
            sample=idx, time_s=a.seconds(idx), utc=a.utc_at(idx), protocol="fsk", profile=prof.name,
            tag_id=tag_id, seq=seq, fields=fields, value=value, unit=unit, crc_ok=r.crc_ok, vref_ok=vok,
            collided=bool(r.collided), subcarrier_hz=f0 * (1 + r.clock_error),
            cfo_hz=float(r.carrier_hz if math.isfinite(r.carrier_hz) else self.cfo_hz), rssi_dbfs=rssi, snr_db=float(r.snr_db),
            carrier_ref=getattr(r, "reference", None) or None))
