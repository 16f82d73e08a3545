"""Streaming receiver for frequency-coded (analog, 555) sensor tags: one record per tag and window.

Pipeline per stream (single block, no threads), window by window:

1. **Windows** of ``window_s`` (default 0.5 s) on a grid starting at the stream's first
   sample (restarted after a gap: a window never spans lost samples). Everything below works
   on whole windows, so the output does not depend on how the input was chunked.
2. **Carrier** (``dsp.carrier``): monostatic -- at DC by construction. Otherwise
   (``"auto"``/``"bistatic"``) :func:`dsp.carrier.acquire_carrier` finds it within
   ``+-cfo_search_hz`` (retried on every window until found; ``no_carrier`` /
   ``out_of_range`` otherwise); each window is then shifted by the predicted carrier offset.
   After each window the measured residual updates the offset and a drift estimate
   (frequency-locked at the window rate).
3. **Shift + carrier phase in one pass** (:func:`dsp.tone.derotate_carrier`, in place): the
   whole-bin part of the shift is left to the spectrum's indexing, the fraction of a bin is
   applied per 16-sample sub-block, and a strong carrier is its own reference: each short
   block is derotated by the phase of its mean, which removes the emitter's phase noise,
   residual CFO and drift inside the window from the sidebands (the rule of
   :func:`dsp.tone.remove_carrier_phase`).
4. **Per tag** (:func:`dsp.tone.estimate_subcarrier`) on one spectrum of the window
   (:class:`dsp.tone.PrunedSpectrum`: a four-step FFT whose second stage is evaluated only at
   the bins read): the line pairs ``+-k F`` (odd k from the profile's ``harmonics``, minus
   those whose interval would overlap another tag's lines or Nyquist) give F with any
   residual CFO cancelled; the decoder turns F into Ceff, Csens (pF) and the calibrated value.

Output (``"out"`` port, messages): :class:`~sdr_reader.sensors.records.SensorRead` with
``protocol="analog"``, ``sample`` = first sample of the window (input-rate index),
``seq`` = window number since the stream start, ``fields`` = frequency_hz, capacitance_pf,
ceff_pf, in_band, detected, harmonics; ``value``/``unit`` through the tag's calibration
(None when not detected or not physical); ``subcarrier_hz`` = F; ``cfo_hz`` = carrier
offset at the window centre (0 monostatic); ``rssi_dbfs`` = total power of the two
fundamental lines; ``snr_db`` = mean fundamental line SNR in one FFT bin (``1 / window_s``
Hz). When the carrier is missing, too weak, not clearly the strongest line, or outside the
search range: one :class:`~sdr_reader.records.WarningRecord` (code ``no_carrier`` /
``carrier_out_of_range``) per run of such windows and no sensor values.
"""

from typing import Dict, Optional, Sequence, Tuple

import numpy as np

from dsp.carrier import STATUS_NO_CARRIER, STATUS_OK, STATUS_OUT_OF_RANGE, CarrierEstimate, acquire_carrier
from dsp.tone import PrunedSpectrum, band_noise, derotate_carrier, estimate_subcarrier, refine_line

from ..records import Record, WarningRecord
from ..runtime import Block, Chunk, Messages, Stream
from .analog_profile import ANALOG_555, AnalogProfile
from .decoder import decode_analog
from .deployment import TagSpec
from .records import SensorRead

GEOMETRIES = ("auto", "monostatic", "bistatic")
NYQUIST_USE = 0.45        # fraction of the sample rate usable below the anti-alias roll-off
CARRIER_MARGIN_DB = 10.0  # a carrier is at least this much stronger than any other line
PLAUSIBILITY_EVERY = 8    # windows between whole-spectrum carrier plausibility checks
DRIFT_SMOOTHING = 0.5     # weight of a new window-to-window drift measurement


def usable_harmonics(tags: Sequence[TagSpec], harmonics: Sequence[int], rate: float,
                     cfo_search_hz: float = 0.0) -> Dict[str, Tuple[int, ...]]:
    """Per tag id, the harmonics whose line intervals ``k * occupied`` stay clear of every other
    tag's line intervals and of ``NYQUIST_USE * rate`` (the fundamental is always kept).

    The carrier is shifted to DC before estimation, so only the tag offsets matter.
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
    have a temperature term. ``strip_phase``: derotate each window by a strong carrier's own
    phase (:func:`dsp.tone.derotate_carrier`, blocks of ``10 rate / f_low`` samples with
    ``f_low`` the lowest tag band edge, rounded to a multiple of 16). ``ml_refine``: each line's
    position by ML on the 9 bins around it (:func:`dsp.tone.refine_lines_ml`, ~1.05x the CRB)
    instead of Candan's interpolation (~1.5x); off by default: it costs ~0.3 ms of CPU per tag
    and window (~12 % of the 3-tag, 1 MS/s budget).
    """

    inputs = {"in": Stream(np.complex64)}
    outputs = {"out": Messages(Record)}

    def __init__(self, tags: Sequence[TagSpec], profile: AnalogProfile = ANALOG_555, geometry: str = "auto",
                 temperature_c: Optional[float] = None, strip_phase: bool = True, ml_refine: bool = False):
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
        self.ml_refine = bool(ml_refine)
        self.rate: Optional[float] = None
        self.windows_done = 0
        self.warnings = 0

    # -- lifecycle
    def start(self, rates):
        self.rate = float(rates["in"])
        self.window = max(64, int(round(self.profile.window_s * self.rate)))
        self.harmonics = usable_harmonics(self.tags, self.profile.harmonics, self.rate, self.profile.cfo_search_hz)
        self._buf = np.empty(self.window, dtype=np.complex64)
        lowest = min(t.occupied[0] for t in self.tags)
        self._carrier_zone_hz = 0.5 * lowest
        # phase stripping blocks: short enough to follow the phase noise, long enough that the
        # lowest tag band sits beyond the boxcar's 10th null
        # (a multiple of 16 samples, so that the fractional NCO shift is applied on 16-sample
        # sub-blocks in the same pass: dsp.tone.derotate_carrier)
        self.phase_block = max(16, int(round(self.rate * 10.0 / lowest / 16.0)) * 16)
        self.reset()
        return {}

    def reset(self) -> None:
        """After a gap: forget the partial window and the carrier, re-acquire."""
        if self.rate is None:
            return
        self._fill = 0
        self._next: Optional[int] = None      # absolute index of the next input sample
        self._win_start: Optional[int] = None
        self._seq = 0
        self._warned: Optional[str] = None
        self._anchor = None
        self._checked = 0
        self.status = STATUS_OK if self.geometry == "monostatic" else STATUS_NO_CARRIER
        self.acquired = self.geometry == "monostatic"
        self.estimate: Optional[CarrierEstimate] = None
        self.cfo_hz = 0.0                      # NCO frequency for the next window
        self.drift_hz_per_s = 0.0
        self._last_center: Optional[Tuple[float, float]] = None   # (time_s, carrier Hz)

    def process(self, port: str, chunk: Chunk) -> None:
        if chunk.lost_before:
            self.reset()
        if self._next is None:
            self._next = chunk.start
        self._anchor = chunk.anchor
        y = chunk.data
        pos = 0
        while pos < len(y):
            if self._fill == 0:
                self._win_start = self._next + pos
            take = min(self.window - self._fill, len(y) - pos)
            self._buf[self._fill:self._fill + take] = y[pos:pos + take]
            self._fill += take
            pos += take
            if self._fill == self.window:
                self._window(self._buf, self._win_start)
                self._fill = 0
        self._next += len(y)

    def finish(self) -> None:
        if self.rate is None:
            return
        if self.windows_done == 0 and self._fill >= 16 and self._anchor is not None and not self.acquired:
            # a capture shorter than one window: say whether it had a carrier at all
            self._acquire(self._buf[:self._fill])
            if self.status != STATUS_OK:
                self._warn(self._win_start)
        self._fill = 0

    # -- carrier
    def _acquire(self, x: np.ndarray) -> None:
        est = acquire_carrier(x, self.rate, self.profile.cfo_search_hz, self.profile.carrier_min_snr_db)
        self.estimate = est
        self.status = est.status
        if est.ok:
            self.acquired = True
            self.cfo_hz = float(est.freq_hz)
            self.drift_hz_per_s = 0.0
            self._last_center = None

    def _track(self, t_center: float, carrier_hz: float) -> None:
        """Window-rate frequency lock: carrier at the window centre -> NCO for the next one."""
        if self._last_center is not None:
            dt = t_center - self._last_center[0]
            if dt > 0:
                d = (carrier_hz - self._last_center[1]) / dt
                self.drift_hz_per_s += DRIFT_SMOOTHING * (d - self.drift_hz_per_s)
        self._last_center = (t_center, carrier_hz)
        self.cfo_hz = carrier_hz + self.drift_hz_per_s * self.window / self.rate

    # -- records
    def _times(self, sample: int):
        a = self._anchor
        return a.seconds(sample), a.utc_at(sample)

    def _warn(self, sample: int, weak: bool = False) -> None:
        est = self.estimate
        if weak:
            code = "no_carrier"
            msg = (f"no carrier at least {self.profile.carrier_min_snr_db:g} dB above the noise and "
                   f"{CARRIER_MARGIN_DB:g} dB above every other line in this window; no analog sensor values")
        elif self.status == STATUS_OUT_OF_RANGE:
            code = "carrier_out_of_range"
            msg = (est.message() if est is not None else "carrier outside the search range") + \
                f" (+-{self.profile.cfo_search_hz:.0f} Hz); no analog sensor values"
        else:
            code = "no_carrier"
            msg = (est.message() if est is not None else "no carrier") + "; no analog sensor values"
        t, utc = self._times(sample)
        self.warnings += 1
        self._warned = code
        self.emit("out", WarningRecord(sample=int(sample), time_s=t, utc=utc, code=code, message=msg))

    def _window(self, buf: np.ndarray, start: int) -> None:
        self.windows_done += 1
        seq = self._seq
        self._seq += 1
        n = len(buf)
        df = self.rate / n
        if self.geometry != "monostatic":
            if self.status != STATUS_OK:
                self._acquire(buf)
            if self.status != STATUS_OK:
                if self._warned is None:
                    self._warn(start)
                return
            f_nco = self.cfo_hz
        else:
            f_nco = 0.0
        # one pass over the window (in place in buf, which is refilled afterwards): NCO shift by
        # the fraction of a bin, and the carrier's block phase when strip_phase; the whole-bin
        # part of the shift is applied by the spectrum's indexing
        d = derotate_carrier(buf, self.rate, self.phase_block, f_nco,
                             min_block_snr_db=20.0 if self.strip_phase else float("inf"))
        applied, step = d.applied, d.step_rad
        X = PrunedSpectrum(buf, shift=d.shift_bins, overwrite=True)   # carrier at DC (bin 0)
        # the carrier must be there (strong enough, and clearly the strongest line: a "carrier"
        # no stronger than other lines is a tag sideband picked up by the acquisition)
        lo8 = n // 8
        D = X.dense([(lo8, lo8 + min(4096, n // 8)), (-2, 2)])
        floor = band_noise(D, lo8, lo8 + min(4096, n // 8)) + 1e-30
        near = D[np.arange(-2, 3) % n]
        carrier_p = float(np.max(near.real.astype(np.float64) ** 2 + near.imag.astype(np.float64) ** 2))
        carrier_ok = carrier_p / floor >= 10 ** (self.profile.carrier_min_snr_db / 10)
        if carrier_ok and (self._checked % PLAUSIBILITY_EVERY == 0 or self._warned is not None):
            # an O(N) look at the whole spectrum outside the carrier's own neighbourhood (its
            # phase-noise skirt is no other line): on the first window and every few after
            ex = max(3, int(self._carrier_zone_hz / df))
            carrier_ok = X.quiet_outside(ex, carrier_p / 10 ** (CARRIER_MARGIN_DB / 10))
        self._checked += 1
        if not carrier_ok:
            if self._warned is None:
                self._warn(start, weak=True)
            if self.geometry != "monostatic":
                self.status, self.acquired = STATUS_NO_CARRIER, False   # re-acquire next window
            return
        self._warned = None
        # residual carrier offset at the window centre: from the derotation phases, else the FFT
        if applied:
            resid = step * self.rate / (2 * np.pi * self.phase_block)
        else:
            pos, _ = refine_line(X, 0)
            resid = pos * df if abs(pos) < 2 else 0.0
        cfo = f_nco + resid if self.geometry != "monostatic" else 0.0
        t, utc = self._times(start)
        if self.geometry != "monostatic":
            self._track(t + 0.5 * n / self.rate, cfo)
        for tag in self.tags:
            lo, hi = tag.occupied
            est = estimate_subcarrier(X, self.rate, 0.0, max(lo, 1.0), hi, harmonics=self.harmonics[tag.id],
                                      min_snr_db=self.profile.min_snr_db, ml=self.ml_refine)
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
                                        value=value, unit=unit, subcarrier_hz=sub, cfo_hz=cfo,
                                        rssi_dbfs=est.power_dbfs, snr_db=est.snr_db))
