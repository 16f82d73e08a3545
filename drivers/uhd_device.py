"""UHD receive device (USRP B2xx/N2xx/X3xx) through the distro's ``python3-uhd`` bindings.

Implements the device interface of :mod:`drivers.device`. ``RXMetadata`` error codes map to
:class:`ReadResult`: ``overflow`` -> ``overflow=True`` (the next packet's time spec then tells
how many samples were lost), ``timeout`` -> ``n=0``, anything else raises. Time specs are
passed as hardware time in ns.
"""

from typing import Optional

import numpy as np

from sdr_reader.errors import DeviceError

from .device import ReadResult


def _uhd():
    try:
        import uhd
    except ImportError:
        raise DeviceError("UHD Python bindings not found: apt install python3-uhd, then use a venv "
                          "made with --system-site-packages (PyPI has no uhd wheel)") from None
    return uhd


class UhdDevice:
    """One RX channel of a USRP (``args`` like ``"type=b200"``)."""

    def __init__(self, args: str, rate: float, center_freq: float, gain: Optional[float] = None,
                 channel: int = 0, antenna: Optional[str] = None, uhd_module=None):
        self.uhd = uhd_module or _uhd()
        u = self.uhd
        try:
            self.usrp = u.usrp.MultiUSRP(args)
        except Exception as e:
            raise DeviceError(f"cannot open USRP {args!r}: {e}") from None
        self.channel = channel
        self.usrp.set_rx_rate(float(rate), channel)
        self.usrp.set_rx_freq(u.types.TuneRequest(float(center_freq)), channel)
        if gain is not None:
            self.usrp.set_rx_gain(float(gain), channel)
        if antenna:
            self.usrp.set_rx_antenna(antenna, channel)
        self.rate = float(self.usrp.get_rx_rate(channel))
        self.center_freq = float(self.usrp.get_rx_freq(channel))
        self.streamer = None
        self.md = u.types.RXMetadata()

    def start(self) -> None:
        u = self.uhd
        st = u.usrp.StreamArgs("fc32", "sc16")
        st.channels = [self.channel]
        self.streamer = self.usrp.get_rx_stream(st)
        cmd = u.types.StreamCMD(u.types.StreamMode.start_cont)
        cmd.stream_now = True
        self.streamer.issue_stream_cmd(cmd)

    def read(self, buf: np.ndarray, timeout_s: float) -> ReadResult:
        codes = self.uhd.types.RXMetadataErrorCode
        n = self.streamer.recv(buf.reshape(1, -1), self.md, timeout_s)
        err = self.md.error_code
        if err == codes.timeout:
            return ReadResult(0)
        if err == codes.overflow:
            return ReadResult(int(n), overflow=True)
        if err != codes.none:
            raise DeviceError(f"UHD recv failed: {self.md.strerror()}")
        t_ns = None
        if self.md.has_time_spec:
            t_ns = int(round(self.md.time_spec.get_real_secs() * 1e9))
        return ReadResult(int(n), time_ns=t_ns)

    def stop(self) -> None:
        if self.streamer is not None:
            cmd = self.uhd.types.StreamCMD(self.uhd.types.StreamMode.stop_cont)
            self.streamer.issue_stream_cmd(cmd)
            self.streamer = None

    def close(self) -> None:
        self.stop()
        self.usrp = None
