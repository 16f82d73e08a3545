"""Streaming FSK sensor-tag receiver block: carrier handling + multi-tag FSK decoding -> records.

``FskSensorBlock`` (input ``in``: complex64 stream at the capture rate; output ``out``:
records) runs :class:`dsp.carrier.CarrierTracker` (acquire within +-``search_hz``, track drift,
shift the carrier to DC with a phase-continuous NCO; monostatic: carrier assumed at DC) and
:class:`dsp.fsk.FskReceiver` (one FFT filter bank for every line of every subcarrier pair,
detection, decoding). Packets spanning chunk seams are decoded exactly once: the receiver
keeps a packet of channel history and finalizes a detection only when its whole span is in.

Records:

* :class:`~sdr_reader.sensors.records.SensorRead` per detected packet: ``sample`` = absolute
  index (capture input rate) of the first preamble bit's start, ``time_s``/``utc`` from the
  stream's anchor; ``tag_id`` (decimal text of the packet's id field), ``seq``, ``fields``
  (raw codes by name) and ``value``/``unit``/``vref_ok`` through
  :class:`~sdr_reader.sensors.decoder.SensorDecoder` with the deployment's calibration;
  ``subcarrier_hz`` = the tag's measured F0 (nominal F0 x (1 + clock error));
  ``cfo_hz`` = carrier offset (0 monostatic); ``rssi_dbfs`` = 20 log10 of the estimated
  modulation amplitude (full-scale square wave = 0 dBFS); ``snr_db`` = per-bit SNR of the
  fundamental lines. A packet whose CRC fails, or that collided with another on the same
  pair (``collided`` True), carries no fields, tag_id or value -- never a wrong value.
* :class:`~sdr_reader.records.WarningRecord` ``no_carrier`` / ``carrier_out_of_range`` when
  acquisition fails (then no sensor records until a discontinuity re-acquires).

A discontinuity (``lost_before``) flushes the pending packets, then resets everything.
"""

import math
from typing import Optional

import numpy as np

from dsp.carrier import STATUS_NO_CARRIER, STATUS_OK, STATUS_OUT_OF_RANGE, CarrierTracker
from dsp.fsk import FskReceiver, PacketResult

from ..records import Record, WarningRecord
from ..runtime import Block, Messages, Stream
from .decoder import SensorDecoder
from .fsk_profile import FskProfile, check_rate, fsk_v1
from .records import SensorRead

GEOMETRIES = ("auto", "monostatic", "bistatic")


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
        self.tracker = CarrierTracker(self.rate, mode=self.geometry, search_hz=self.search_hz)
        self.rx = FskReceiver(self.rate, tags, try_inverted=self.profile.polarity == "auto")
        self._i0 = None          # absolute index of the first sample since the last reset
        self._anchor = None
        self._warned = False

    # -- stream
    def process(self, port, chunk) -> None:
        if chunk.lost_before and self._i0 is not None:
            self._drain(final=True)
            self._make()
        if self._i0 is None:
            self._i0 = chunk.start
        self._anchor = chunk.anchor
        y = self.tracker.process(chunk.data)
        self._feed(y)

    def finish(self) -> None:
        if self._i0 is None:
            return
        self._drain(final=True)

    def _drain(self, final: bool) -> None:
        y = self.tracker.flush()
        self._feed(y)
        if self.tracker.status == STATUS_OK:
            for r in self.rx.flush():
                self._emit_packet(r)

    def _feed(self, y: np.ndarray) -> None:
        st = self.tracker.status
        if st in (STATUS_NO_CARRIER, STATUS_OUT_OF_RANGE):
            if not self._warned:
                self._warned = True
                est = self.tracker.estimate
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
            cfo_hz=float(self.tracker.cfo_hz), rssi_dbfs=rssi, snr_db=float(r.snr_db)))
