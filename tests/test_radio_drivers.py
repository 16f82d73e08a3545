"""SoapySDR and UHD wrappers against stand-ins of their Python APIs (no radio on CI).

The stand-ins reproduce the documented return conventions (SoapySDR StreamResult ret/flags/
timeNs; UHD RXMetadata error codes and time specs) so the mapping to ReadResult is checked.
"""

import types

import numpy as np
import pytest

from drivers.device import BufferedDeviceSource
from drivers.soapy import SoapyDevice
from drivers.uhd_device import UhdDevice
from sdr_reader.errors import DeviceError


class FakeSoapy(types.SimpleNamespace):
    SOAPY_SDR_RX, SOAPY_SDR_TX, SOAPY_SDR_CF32 = 1, 0, "CF32"
    SOAPY_SDR_TIMEOUT, SOAPY_SDR_OVERFLOW, SOAPY_SDR_STREAM_ERROR = -1, -4, -2
    SOAPY_SDR_HAS_TIME = 1 << 2

    def __init__(self, script):
        super().__init__()
        self.script = list(script)
        outer = self

        class Device:
            def __init__(self, args):
                self.rate = None

            def setSampleRate(self, d, ch, r):
                self.rate = r

            def getSampleRate(self, d, ch):
                return self.rate

            def setFrequency(self, d, ch, f):
                self.f = f

            def getFrequency(self, d, ch):
                return self.f

            def setGain(self, *a):
                pass

            def setupStream(self, *a):
                return "stream"

            def activateStream(self, s):
                pass

            def deactivateStream(self, s):
                pass

            def closeStream(self, s):
                pass

            def readStream(self, s, buffs, n, timeoutUs=0):
                ret, flags, t = outer.script.pop(0)
                if ret > 0:
                    buffs[0][:ret] = np.arange(ret)
                return types.SimpleNamespace(ret=ret, flags=flags, timeNs=t)

        self.Device = Device

    @staticmethod
    def errToStr(code):
        return {-2: "STREAM_ERROR"}.get(code, "?")


def test_soapy_codes_and_hardware_time():
    T = FakeSoapy.SOAPY_SDR_HAS_TIME
    script = [(100, T, 0), (-1, 0, 0), (100, T, 100_000), (-4, 0, 0), (100, T, 250_000), (-2, 0, 0)]
    dev = SoapyDevice("driver=fake", 1e6, 915e6, gain=30, soapy_module=FakeSoapy(script))
    src = BufferedDeviceSource(dev, chunk_samples=100, n_buffers=8)
    got = []
    with pytest.raises(DeviceError, match="STREAM_ERROR"):
        for c in src.chunks():
            got.append(c)
    # 100 samples at t=0, a timeout, 100 at 100 us, an overflow, 100 at 250 us (50 lost)
    assert [(c.start, c.lost_before) for c in got] == [(0, 0), (100, 0), (250, 50)]
    assert src.total_lost == 50


class FakeUhd:
    def __init__(self, script):
        codes = types.SimpleNamespace(none=0, timeout=1, overflow=8, late=2)
        outer = self
        self.script = list(script)

        class Meta:
            error_code = 0
            has_time_spec = False
            time_spec = None

            def strerror(self):
                return f"error code {self.error_code}"

        class Streamer:
            def issue_stream_cmd(self, cmd):
                pass

            def recv(self, buf, md, timeout):
                n, err, t = outer.script.pop(0)
                md.error_code = err
                md.has_time_spec = t is not None
                md.time_spec = types.SimpleNamespace(get_real_secs=lambda: t)
                return n

        class USRP:
            def __init__(self, args):
                pass

            def set_rx_rate(self, r, ch):
                self.r = r

            def get_rx_rate(self, ch):
                return self.r

            def set_rx_freq(self, tr, ch):
                self.f = tr.f

            def get_rx_freq(self, ch):
                return self.f

            def get_rx_stream(self, st):
                return Streamer()

        class StreamArgs:
            def __init__(self, a, b):
                self.channels = []

        self.usrp = types.SimpleNamespace(MultiUSRP=USRP, StreamArgs=StreamArgs)
        self.types = types.SimpleNamespace(
            RXMetadata=Meta, RXMetadataErrorCode=codes,
            TuneRequest=lambda f: types.SimpleNamespace(f=f),
            StreamCMD=lambda mode: types.SimpleNamespace(mode=mode, stream_now=False),
            StreamMode=types.SimpleNamespace(start_cont=1, stop_cont=2))


def test_uhd_codes_and_time_spec():
    script = [(200, 0, 0.0), (0, 1, None), (200, 0, 200e-6), (0, 8, None), (200, 0, 500e-6), (0, 2, None)]
    dev = UhdDevice("type=fake", 1e6, 915e6, uhd_module=FakeUhd(script))
    src = BufferedDeviceSource(dev, chunk_samples=200)
    got = []
    with pytest.raises(DeviceError, match="error code 2"):
        for c in src.chunks():
            got.append(c)
    assert [(c.start, c.lost_before) for c in got] == [(0, 0), (200, 0), (500, 100)]
