"""Open a live receive device from a URI for the CLI: ``soapy:ARGS`` or ``uhd:ARGS``.

``soapy:driver=lime`` opens a LimeSDR through SoapySDR, ``uhd:type=b200`` a USRP through UHD.
Rate and centre frequency are required; ``duration_s`` bounds the run (None: until Ctrl-C).
"""

from typing import Optional

from sdr_reader.errors import InputError

from .device import BufferedDeviceSource

SCHEMES = ("soapy:", "uhd:")


def is_device_uri(text: str) -> bool:
    return str(text).startswith(SCHEMES)


def open_device(uri: str, rate: Optional[float], freq: Optional[float], gain: Optional[float] = None,
                duration_s: Optional[float] = None, chunk_samples: int = 65536,
                tx_carrier: bool = False) -> BufferedDeviceSource:
    """A BufferedDeviceSource for ``uri`` (InputError for missing rate/frequency)."""
    if not rate or rate <= 0:
        raise InputError(f"{uri}: a live device needs --rate (samples/s, > 0)")
    if not freq or freq <= 0:
        raise InputError(f"{uri}: a live device needs --freq (Hz, > 0)")
    scheme, _, args = uri.partition(":")
    if scheme == "soapy":
        from .soapy import SoapyDevice

        dev = SoapyDevice(args, rate, freq, gain=gain, tx_carrier=tx_carrier)
    else:
        from .uhd_device import UhdDevice

        dev = UhdDevice(args, rate, freq, gain=gain)
    max_samples = None if duration_s is None else int(round(duration_s * dev.rate))
    return BufferedDeviceSource(dev, chunk_samples=chunk_samples, max_samples=max_samples)
