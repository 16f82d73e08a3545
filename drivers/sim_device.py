"""The project's own simulated receive device, for tests and demos of the live path.

It plays samples from an array (e.g. a simulated capture) or a callable ``gen(start, n)``
with the same interface as the SoapySDR/UHD drivers, optionally paced in real time, and can
inject faults: overflows at chosen reads (with or without a hardware-timestamp jump), reads
that time out, and a device that vanishes (raises) after a given number of reads.
"""

import time
from typing import Callable, Dict, Optional, Set

import numpy as np

from .device import ReadResult


class SimulatedDevice:
    """A receive device backed by ``samples`` (array) or ``gen(start_index, n) -> array``.

    ``overflow_at``: read number -> samples the "hardware" lost before that read (the
    timestamp jumps by that much when ``timestamps`` is True, else only the flag is set);
    ``vanish_after``: raise OSError on that read, as a USB device unplugged does;
    ``timeout_reads``: read numbers that return nothing; ``realtime``: sleep so reads arrive
    at the sample rate; ``read_delay_s``: extra delay per read.
    """

    def __init__(self, rate: float, samples: Optional[np.ndarray] = None,
                 gen: Optional[Callable[[int, int], np.ndarray]] = None, center_freq: float = 866.9e6,
                 overflow_at: Optional[Dict[int, int]] = None, vanish_after: Optional[int] = None,
                 timeout_reads: Optional[Set[int]] = None, timestamps: bool = True,
                 realtime: bool = False, read_delay_s: float = 0.0):
        if samples is None and gen is None:
            raise ValueError("give samples or gen")
        self.rate, self.center_freq = float(rate), center_freq
        self.samples = None if samples is None else np.asarray(samples, np.complex64)
        self.gen = gen
        self.overflow_at = dict(overflow_at or {})
        self.vanish_after = vanish_after
        self.timeout_reads = set(timeout_reads or ())
        self.timestamps = timestamps
        self.realtime, self.read_delay_s = realtime, read_delay_s
        self.reads = 0
        self.pos = 0  # device-clock sample index
        self.running = False
        self._t0 = None

    def start(self) -> None:
        self.running = True
        self._t0 = time.monotonic()

    def stop(self) -> None:
        self.running = False

    def close(self) -> None:
        self.running = False

    def read(self, buf: np.ndarray, timeout_s: float) -> ReadResult:
        k = self.reads
        self.reads += 1
        if self.vanish_after is not None and k >= self.vanish_after:
            raise OSError("[Errno 19] No such device")
        if k in self.timeout_reads:
            return ReadResult(0)
        lost = self.overflow_at.get(k, 0)
        self.pos += lost
        n = len(buf)
        if self.samples is not None:
            if self.pos >= len(self.samples):
                return ReadResult(0, end=True)
            n = min(n, len(self.samples) - self.pos)
            buf[:n] = self.samples[self.pos:self.pos + n]
        else:
            buf[:n] = self.gen(self.pos, n)
        t_ns = int(round(self.pos * 1e9 / self.rate)) if self.timestamps else None
        self.pos += n
        if self.realtime:
            due = self._t0 + self.pos / self.rate
            time.sleep(max(0.0, due - time.monotonic()))
        if self.read_delay_s:
            time.sleep(self.read_delay_s)
        return ReadResult(n, overflow=lost > 0, time_ns=t_ns)
