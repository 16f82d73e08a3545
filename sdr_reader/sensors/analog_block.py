"""Streaming receiver for frequency-coded (analog, 555) sensor tags: one record per tag and window.

Pipeline per stream (single block, no threads):

1. **Carrier** -- :class:`dsp.carrier.CarrierTracker` acquires the carrier within
   ``+-cfo_search_hz`` (``geometry="auto"``/``"bistatic"``) or takes it at DC
   (``"monostatic"``), tracks its drift and shifts it to DC with a phase-continuous NCO. Its
   output sample k is input sample k, so absolute indices are kept by counting.
2. **Windows** of ``window_s`` (default 0.5 s) on a grid starting at the stream's first
   sample (restarted after a gap: a window never spans lost samples). A strong carrier's
   phase noise is stripped block by block (the carrier is its own reference), and the
   window is FFT'd once for all tags.
3. **Per tag** (:func:`dsp.tone.estimate_subcarrier`): the line pairs ``+-k F`` (odd k from
   the profile's ``harmonics``, minus the harmonics whose search interval would overlap another
   tag's lines or Nyquist) give F with the residual CFO cancelled; the decoder turns F into
   Ceff, Csens (pF) and the calibrated value.

Output (``"out"`` port, messages): :class:`~sdr_reader.sensors.records.SensorRead` with
``protocol="analog"``, ``sample`` = first sample of the window (input-rate index),
``seq`` = window number since the stream start, ``fields`` = frequency_hz, capacitance_pf,
ceff_pf, in_band, detected, harmonics; ``value``/``unit`` through the tag's calibration
(None when not detected or not physical); ``subcarrier_hz`` = F; ``cfo_hz`` = carrier
offset (0 monostatic); ``rssi_dbfs`` = total power of the two fundamental lines; ``snr_db``
= mean fundamental line SNR in one FFT bin (``1 / window_s`` Hz). When the carrier is
missing or outside the search range: one :class:`~sdr_reader.records.WarningRecord`
(code ``no_carrier`` / ``carrier_out_of_range``) per run of such windows and no sensor
values.
"""

from fractions import Fraction
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from dsp.carrier import STATUS_NO_CARRIER, STATUS_OK, STATUS_OUT_OF_RANGE, STATUS_PENDING, CarrierTracker
from dsp.tone import band_noise, estimate_subcarrier, remove_carrier_phase, spectrum

from ..records import Record, WarningRecord
from ..runtime import Block, Chunk, Messages, Stream
from .analog_profile import ANALOG_555, AnalogProfile
from .decoder import decode_analog
from .deployment import TagSpec
from .records import SensorRead

GEOMETRIES = ("auto", "monostatic", "bistatic")
NYQUIST_USE = 0.45
CARRIER_MARGIN_DB = 10.0  # a carrier is at least this much stronger than any one tag line
PLAUSIBILITY_EVERY = 8    # windows between whole-spectrum carrier plausibility checks  # fraction of the sample rate usable below the anti-alias roll-off


def usable_harmonics(tags: Sequence[TagSpec], harmonics: Sequence[int], rate: float,
                     cfo_search_hz: float = 0.0) -> Dict[str, Tuple[int, ...]]:
    """Per tag id, the harmonics whose line intervals ``k * occupied`` stay clear of every other
    tag's line intervals and of ``NYQUIST_USE * rate`` (the fundamental is always kept).

    The carrier is shifted to DC before estimation, so only the tag offsets matter; with
    ``geometry="monostatic"`` this is exact and bistatic residuals are a few Hz.
    """
    out: Dict[str, Tuple[int, ...]] = {}
    for t in tags:
        keep = [1]
        for k in harmonics:
            if k == 1:
                continue
            lo, hi = t.occupied[0] * k, t.occupied[1] * k
            if hi >= NYQUIST_USE * rate:
                continue
            clash = False
            for o in tags:
                if o is t:
                    continue
                for j in harmonics:
                    olo, ohi = o.occupied[0] * j, o.occupied[1] * j
                    if lo < ohi and olo < hi:
                        clash = True
            if not clash:
                keep.append(k)
        out[t.id] = tuple(keep)
    return out


class AnalogSensorBlock(Block):
    """Carrier handling + windowed subcarrier estimation for a list of analog tags.

    ``tags``: the deployment's analog tags (or ``[profile.default_tag()]``); ``profile``:
    receiver settings; ``geometry``: "auto" (acquire the carrier anywhere in the search range;
    right for both geometries), "monostatic" (carrier taken at DC, no acquisition) or
    "bistatic" (like auto). ``temperature_c``: optional temperature for calibrations that
    have a temperature term. ``strip_phase``: remove a strong carrier's phase noise from each
    window before the FFT (:func:`dsp.tone.remove_carrier_phase`, blocks of ``10 rate / f_low``
    samples with ``f_low`` the lowest tag band edge).
    """

    inputs = {"in": Stream(np.complex64)}
    outputs = {"out": Messages(Record)}

    def __init__(self, tags: Sequence[TagSpec], profile: AnalogProfile = ANALOG_555, geometry: str = "auto",
                 temperature_c: Optional[float] = None, strip_phase: bool = True):
        super().__init__()
        if geometry not in GEOMETRIES:
            raise ValueError(f"geometry must be one of {GEOMETRIES} (got {geometry!r})")
        if not tags:
            raise ValueError("AnalogSensorBlock needs at least one tag")
        self.tags = list(tags)
        self.profile = profile
        self.geometry = geometry
        self.temperature_c = temperature_c
        self.strip_phase = bool(strip_phase)
        self.rate: Optional[float] = None
        self.windows_done = 0
        self.warnings = 0

    # -- lifecycle
    def start(self, rates):
        self.rate = float(rates["in"])
        self.window = max(64, int(round(self.profile.window_s * self.rate)))
        self.harmonics = usable_harmonics(self.tags, self.profile.harmonics, self.rate, self.profile.cfo_search_hz)
        mode = "monostatic" if self.geometry == "monostatic" else "auto"
        self.tracker = CarrierTracker(self.rate, mode=mode, search_hz=self.profile.cfo_search_hz,
                                      min_snr_db=self.profile.carrier_min_snr_db)
        self._buf = np.empty(self.window, dtype=np.complex64)
        self._carrier_zone_hz = 0.5 * min(t.occupied[0] for t in self.tags)
        # carrier phase-noise stripping: blocks short enough to follow the phase noise, long
        # enough that the lowest tag band sits beyond the boxcar's 10th null
        lowest = min(t.occupied[0] for t in self.tags)
        self.phase_block = int(self.rate * 10.0 / lowest) if self.strip_phase else 0
        self.reset()
        return {}

    def reset(self) -> None:
        """After a gap: forget the partial window and re-acquire the carrier."""
        if self.rate is None:
            return
        self.tracker.reset()
        self._fill = 0
        self._next_out: Optional[int] = None   # absolute index of the tracker's next output sample
        self._in_next: Optional[int] = None    # absolute index of the next input sample
        self._grid0: Optional[int] = None      # first input index since the reset
        self._win_start: Optional[int] = None
        self._seq = 0
        self._warned: Optional[str] = None
        self._anchor = None
        self._checked = 0

    def process(self, port: str, chunk: Chunk) -> None:
        if chunk.lost_before:
            self.reset()
        if self._next_out is None:
            self._next_out = chunk.start
            self._in_next = chunk.start
            self._grid0 = chunk.start
        self._anchor = chunk.anchor
        # Feed the tracker in pieces that end on window ends (and on the end of its acquisition),
        # so that its state (the CFO read per window) does not depend on the chunking.
        data = chunk.data
        pos = 0
        while pos < len(data):
            rel = self._in_next - self._grid0
            bound = (rel // self.window + 1) * self.window
            if self.tracker.status == STATUS_PENDING and rel < self.tracker.acquire_samples:
                bound = min(bound, self.tracker.acquire_samples)
            take = min(len(data) - pos, bound - rel)
            self._consume(self.tracker.process(data[pos:pos + take]))
            pos += take
            self._in_next += take

    def finish(self) -> None:
        if self.rate is None:
            return
        self._consume(self.tracker.flush())
        if self.tracker.status in (STATUS_NO_CARRIER, STATUS_OUT_OF_RANGE) and self._warned is None and self._anchor is not None:
            self._warn(self._next_out or 0)  # capture shorter than a window without a carrier
        self._fill = 0

    # -- windows
    def _consume(self, y: np.ndarray) -> None:
        pos = 0
        while pos < len(y):
            if self._fill == 0:
                self._win_start = self._next_out + pos
            take = min(self.window - self._fill, len(y) - pos)
            self._buf[self._fill:self._fill + take] = y[pos:pos + take]
            self._fill += take
            pos += take
            if self._fill == self.window:
                self._window(self._buf, self._win_start)
                self._fill = 0
        self._next_out += len(y)

    def _times(self, sample: int):
        a = self._anchor
        return a.seconds(sample), a.utc_at(sample)

    def _warn(self, sample: int, weak: bool = False) -> None:
        st = self.tracker.status
        est = self.tracker.estimate
        if weak:
            code = "no_carrier"
            msg = (f"no carrier at least {self.profile.carrier_min_snr_db:g} dB above the noise and "
                   f"{CARRIER_MARGIN_DB:g} dB above every other line in this window; no analog sensor values")
        elif st == STATUS_OUT_OF_RANGE:
            code = "carrier_out_of_range"
            msg = est.message() if est is not None else "carrier outside the search range"
            msg += f" (+-{self.profile.cfo_search_hz:.0f} Hz); no analog sensor values"
        else:
            code = "no_carrier"
            msg = (est.message() if est is not None else "no carrier at DC") + "; no analog sensor values"
        t, utc = self._times(sample)
        self.warnings += 1
        self._warned = code
        self.emit("out", WarningRecord(sample=int(sample), time_s=t, utc=utc, code=code, message=msg))

    def _window(self, buf: np.ndarray, start: int) -> None:
        self.windows_done += 1
        seq = self._seq
        self._seq += 1
        n = len(buf)
        if self.phase_block:
            remove_carrier_phase(buf, self.phase_block)   # strong carrier only; in place
        X = spectrum(buf, overwrite=True)  # carrier at DC (bin 0); buf is refilled afterwards
        # the carrier must be there (the tracker holds its frequency through fades and takes
        # monostatic on trust) and be clearly stronger than any tag line: a "carrier" no
        # stronger than the sidebands is a tag line picked up by the acquisition
        floor = band_noise(X, n // 8, n // 8 + min(4096, n // 8)) + 1e-30
        near = X[np.arange(-2, 3) % n]
        carrier_p = float(np.max(near.real.astype(np.float64) ** 2 + near.imag.astype(np.float64) ** 2))
        carrier_ok = (self.tracker.status == STATUS_OK
                      and carrier_p / floor >= 10 ** (self.profile.carrier_min_snr_db / 10))
        if carrier_ok and (self._checked % PLAUSIBILITY_EVERY == 0 or self._warned is not None):
            # an O(N) look at the whole spectrum: on the first window after (re)acquisition and
            # then every PLAUSIBILITY_EVERY windows (a lost carrier is caught by the SNR test)
            # (outside the carrier's own neighbourhood: its phase-noise skirt is no other line)
            ex = max(3, int(self._carrier_zone_hz * n / self.rate))
            p = np.abs(X[ex:n - ex + 1])
            strongest_other = float(np.max(p)) ** 2 if len(p) else 0.0
            carrier_ok = strongest_other * 10 ** (CARRIER_MARGIN_DB / 10) <= carrier_p
        self._checked += 1
        ests = []
        if carrier_ok:
            for tag in self.tags:
                lo, hi = tag.occupied
                ests.append(estimate_subcarrier(X, self.rate, 0.0, max(lo, 1.0), hi, harmonics=self.harmonics[tag.id],
                                                min_snr_db=self.profile.min_snr_db))
        if not carrier_ok:
            if self._warned is None:
                self._warn(start, weak=self.tracker.status == STATUS_OK)
            return
        self._warned = None
        # the NCO frequency now is the carrier at the window's end: refer it to the window centre
        cfo = (float(self.tracker.cfo_hz) - 0.5 * float(self.tracker.drift_hz_per_s) * n / self.rate
               if self.geometry != "monostatic" else 0.0)
        t, utc = self._times(start)
        for tag, est in zip(self.tags, ests):
            if est.detected:
                av = decode_analog(est.frequency_hz, tag, self.temperature_c)
                fields = (("frequency_hz", est.frequency_hz), ("capacitance_pf", av.capacitance_pf),
                          ("ceff_pf", av.ceff_pf), ("in_band", av.in_band), ("detected", True),
                          ("harmonics", est.harmonics_used))
                value, unit, sub = av.value, av.unit, est.frequency_hz
            else:
                fields = (("frequency_hz", None), ("capacitance_pf", None), ("ceff_pf", None),
                          ("in_band", None), ("detected", False), ("harmonics", ()))
                value, unit, sub = None, tag.effective_calibration.unit, None
            self.emit("out", SensorRead(sample=int(start), time_s=t, utc=utc, protocol="analog",
                                        profile=self.profile.name, tag_id=tag.id, seq=seq, fields=fields,
                                        value=value, unit=unit, subcarrier_hz=sub,
                                        cfo_hz=cfo + (est.cfo_hz if est.detected else 0.0),
                                        rssi_dbfs=est.power_dbfs, snr_db=est.snr_db))
