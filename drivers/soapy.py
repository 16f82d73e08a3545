"""SoapySDR receive device (LimeSDR Mini, RTL-SDR, HackRF, USRP via SoapyUHD, ...).

Uses the distro's bindings (``apt install python3-soapysdr soapysdr-module-lms7``; a venv made
with ``--system-site-packages`` sees them). Implements the device interface of
:mod:`drivers.device`: ``read()`` maps SoapySDR's return codes to :class:`ReadResult`
(``SOAPY_SDR_OVERFLOW`` -> ``overflow=True``, ``SOAPY_SDR_TIMEOUT`` -> ``n=0``; any other
negative code raises, which the buffered source reports as a DeviceError) and passes the
hardware time (``SOAPY_SDR_HAS_TIME``) so gaps are counted exactly.

``tx_carrier``: also transmit an unmodulated carrier (monostatic reading) at ``tx_amplitude``
of full scale from a background thread, on the same device.
"""

import threading
from typing import Optional

import numpy as np

from sdr_reader.errors import DeviceError

from .device import ReadResult


def _soapy():
    try:
        import SoapySDR  # noqa: N813 (the binding's own name)
    except ImportError:
        raise DeviceError("SoapySDR Python bindings not found: apt install python3-soapysdr "
                          "(and a module such as soapysdr-module-lms7), then use a venv made with "
                          "--system-site-packages") from None
    return SoapySDR


class SoapyDevice:
    """One RX channel of a SoapySDR device (``args`` like ``"driver=lime"``)."""

    def __init__(self, args: str, rate: float, center_freq: float, gain: Optional[float] = None,
                 channel: int = 0, antenna: Optional[str] = None, bandwidth: Optional[float] = None,
                 tx_carrier: bool = False, tx_amplitude: float = 0.7, tx_gain: Optional[float] = None,
                 soapy_module=None):
        self.S = soapy_module or _soapy()
        S = self.S
        try:
            self.dev = S.Device(args)
        except Exception as e:
            raise DeviceError(f"cannot open SoapySDR device {args!r}: {e}") from None
        self.channel = channel
        self.dev.setSampleRate(S.SOAPY_SDR_RX, channel, float(rate))
        self.dev.setFrequency(S.SOAPY_SDR_RX, channel, float(center_freq))
        if bandwidth:
            self.dev.setBandwidth(S.SOAPY_SDR_RX, channel, float(bandwidth))
        if antenna:
            self.dev.setAntenna(S.SOAPY_SDR_RX, channel, antenna)
        if gain is not None:
            self.dev.setGain(S.SOAPY_SDR_RX, channel, float(gain))
        self.rate = float(self.dev.getSampleRate(S.SOAPY_SDR_RX, channel))
        self.center_freq = float(self.dev.getFrequency(S.SOAPY_SDR_RX, channel))
        self.stream = None
        self.tx_carrier, self.tx_amplitude, self.tx_gain = tx_carrier, tx_amplitude, tx_gain
        self._tx_thread = None
        self._tx_stop = threading.Event()

    def start(self) -> None:
        S = self.S
        self.stream = self.dev.setupStream(S.SOAPY_SDR_RX, S.SOAPY_SDR_CF32, [self.channel])
        self.dev.activateStream(self.stream)
        if self.tx_carrier:
            self._start_tx()

    def _start_tx(self) -> None:
        S = self.S
        self.dev.setSampleRate(S.SOAPY_SDR_TX, self.channel, self.rate)
        self.dev.setFrequency(S.SOAPY_SDR_TX, self.channel, self.center_freq)
        if self.tx_gain is not None:
            self.dev.setGain(S.SOAPY_SDR_TX, self.channel, float(self.tx_gain))
        tx = self.dev.setupStream(S.SOAPY_SDR_TX, S.SOAPY_SDR_CF32, [self.channel])
        self.dev.activateStream(tx)
        cw = np.full(8192, self.tx_amplitude, np.complex64)  # allocated once

        def loop():
            try:
                while not self._tx_stop.is_set():
                    self.dev.writeStream(tx, [cw], len(cw), timeoutUs=100000)
            finally:
                self.dev.deactivateStream(tx)
                self.dev.closeStream(tx)

        self._tx_thread = threading.Thread(target=loop, name="sdr-tx-carrier", daemon=True)
        self._tx_thread.start()

    def read(self, buf: np.ndarray, timeout_s: float) -> ReadResult:
        S = self.S
        sr = self.dev.readStream(self.stream, [buf], len(buf), timeoutUs=int(timeout_s * 1e6))
        if sr.ret == S.SOAPY_SDR_TIMEOUT:
            return ReadResult(0)
        if sr.ret == S.SOAPY_SDR_OVERFLOW:
            return ReadResult(0, overflow=True)
        if sr.ret < 0:
            raise DeviceError(f"SoapySDR readStream failed: {S.errToStr(sr.ret)} ({sr.ret})")
        t_ns = int(sr.timeNs) if (sr.flags & S.SOAPY_SDR_HAS_TIME) else None
        return ReadResult(int(sr.ret), time_ns=t_ns)

    def stop(self) -> None:
        self._tx_stop.set()
        if self._tx_thread is not None:
            self._tx_thread.join(timeout=2)
            self._tx_thread = None
        if self.stream is not None:
            self.dev.deactivateStream(self.stream)
            self.dev.closeStream(self.stream)
            self.stream = None

    def close(self) -> None:
        self.stop()
        self.dev = None
