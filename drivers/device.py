"""Live receive devices behind one bounded queue.

A *device* (SoapySDR, UHD, the simulator device) implements::

    rate: float                    # samples/s actually set
    center_freq: float             # Hz
    start() / stop() / close()
    read(buf: np.ndarray[complex64], timeout_s) -> ReadResult

``BufferedDeviceSource`` runs one driver thread that reads the device into a preallocated
pool of buffers and hands them over a bounded queue to the DSP thread (the flowgraph). When
the DSP thread falls behind and no buffer is free, the driver thread keeps reading into a
scratch buffer and *drops and counts* those samples: an SDR cannot be slowed. Device
overflows (reported by the driver, or seen as a jump of the hardware timestamp) are counted
too. Every loss shows up as ``lost_before`` on the next chunk (absolute indices keep counting
the lost samples) and as a ``StreamHealth`` record. A device that fails or vanishes raises
:class:`~sdr_reader.errors.DeviceError` in the DSP thread after every sample read so far has
been delivered, so nothing already recorded is lost.

Chunk data is copied out of the pool in the DSP thread, so blocks may keep views of it.
"""

import queue
import threading
import time
from dataclasses import dataclass
from typing import Iterator, List, Optional

import numpy as np

from sdr_reader.errors import DeviceError
from sdr_reader.records import StreamHealth
from sdr_reader.runtime import Chunk, Source
from sdr_reader.timebase import TimeAnchor, as_rate


@dataclass
class ReadResult:
    """What one device read returned.

    ``n``: samples written to the buffer (0 on timeout); ``overflow``: the device reported
    lost samples before these; ``time_ns``: hardware time of the first sample (device clock,
    ns) when known; ``end``: the device has no more samples (files, finite simulations).
    """

    n: int
    overflow: bool = False
    time_ns: Optional[int] = None
    end: bool = False


_END = object()


class BufferedDeviceSource(Source):
    """A runtime Source fed by a device through a driver thread and a bounded queue.

    ``chunk_samples``: samples per device read; ``n_buffers``: pool size (queue depth, the
    latency bound is n_buffers * chunk_samples / rate); ``max_samples``: stop after this many
    (None: until the device ends or ``stop()``); ``utc_start``: POSIX time of the first sample
    (default: the host clock at start).
    """

    dtype = np.complex64
    live = True

    def __init__(self, device, chunk_samples: int = 65536, n_buffers: int = 16,
                 max_samples: Optional[int] = None, read_timeout_s: float = 1.0,
                 max_timeouts: int = 5, utc_start: Optional[float] = None):
        self.device = device
        self.rate = as_rate(device.rate)
        self.center_freq = getattr(device, "center_freq", None)
        self.chunk_samples = int(chunk_samples)
        self.max_samples = max_samples
        self.n_samples = max_samples
        self.read_timeout_s = read_timeout_s
        self.max_timeouts = max_timeouts
        self.utc_start = utc_start
        self._pool: "queue.Queue[np.ndarray]" = queue.Queue()
        for _ in range(n_buffers):
            self._pool.put(np.empty(self.chunk_samples, np.complex64))
        self._scratch = np.empty(self.chunk_samples, np.complex64)
        self._q: "queue.Queue" = queue.Queue(maxsize=n_buffers)
        self._health: List[StreamHealth] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self.total_lost = 0
        self.queue_drops = 0
        self.overflows = 0

    # -- driver thread
    def _note(self, event: str, index: int, lost: int, detail: str) -> None:
        with self._lock:
            self.total_lost += lost
            self._health.append(StreamHealth(
                sample=index, time_s=float(index / self.rate), utc=None, event=event,
                lost_samples=lost, total_lost=self.total_lost, detail=detail))

    def _driver(self) -> None:
        index = 0  # absolute index of the next sample the device delivers
        pending_drop = 0  # samples lost (overflow or queue drop) since the last chunk handed over
        t0_ns = None
        timeouts = 0
        try:
            self.device.start()
            while not self._stop.is_set():
                if self.max_samples is not None and index >= self.max_samples:
                    break
                try:
                    buf = self._pool.get_nowait()
                    have_buf = True
                except queue.Empty:
                    buf, have_buf = self._scratch, False
                want = self.chunk_samples
                if self.max_samples is not None:
                    want = min(want, self.max_samples - index)
                res = self.device.read(buf[:want], self.read_timeout_s)
                lost = 0
                if res.time_ns is not None:
                    if t0_ns is None:
                        t0_ns = res.time_ns - int(round(index * 1e9 / float(self.rate)))
                    expect = int(round((res.time_ns - t0_ns) * float(self.rate) / 1e9))
                    if expect > index:
                        lost = expect - index
                if res.overflow and lost == 0 and t0_ns is None:
                    lost = 1  # loss of unknown size and no clock to measure it: mark the discontinuity
                if res.overflow or lost:
                    self.overflows += 1
                if lost:
                    self._note("overflow", index + lost, lost, "device reported lost samples")
                    index += lost
                    pending_drop += lost
                if res.n == 0:
                    if have_buf:
                        self._pool.put(buf)
                    if res.end:
                        break
                    timeouts += 1
                    if timeouts >= self.max_timeouts:
                        raise DeviceError(f"no samples from the device for {timeouts} reads"
                                          f" of {self.read_timeout_s} s")
                    continue
                timeouts = 0
                if not have_buf:
                    self.queue_drops += 1
                    pending_drop += res.n
                    self._note("queue_drop", index, res.n, "DSP fell behind: samples dropped")
                    index += res.n
                    continue
                self._q.put((buf, res.n, index, pending_drop))
                pending_drop = 0
                index += res.n
                if res.end:
                    break
        except DeviceError as e:
            self._q.put(e)
        except Exception as e:  # a vanished device raises whatever its binding raises
            self._q.put(DeviceError(f"device failed: {type(e).__name__}: {e}"))
        finally:
            try:
                self.device.stop()
            except Exception:
                pass
            self._q.put(_END)

    # -- DSP thread
    def chunks(self) -> Iterator[Chunk]:
        utc = self.utc_start if self.utc_start is not None else time.time()
        anchor = TimeAnchor(0, self.rate, 0.0, utc, time.monotonic())
        self._thread = threading.Thread(target=self._driver, name="sdr-driver", daemon=True)
        self._thread.start()
        while True:
            item = self._q.get()
            if item is _END:
                return
            if isinstance(item, DeviceError):
                raise item
            buf, n, index, lost = item
            data = buf[:n].copy()
            self._pool.put(buf)
            yield Chunk(data, index, anchor, lost)

    def health(self):
        with self._lock:
            out, self._health = self._health, []
        return out

    def stop(self) -> None:
        """Ask the driver thread to stop after its current read."""
        self._stop.set()

    def close(self) -> None:
        self.stop()
        if self._thread is not None:
            # let the driver thread finish its read and exit; drain so its put() cannot block
            while self._thread.is_alive():
                try:
                    self._q.get(timeout=0.05)
                except queue.Empty:
                    pass
            self._thread.join()
        try:
            self.device.close()
        except Exception:
            pass
