"""Live path: driver thread + bounded queue with the simulator device; losses are counted."""

import time

import numpy as np
import pytest

from drivers.device import BufferedDeviceSource
from drivers.sim_device import SimulatedDevice
from sdr_reader.errors import DeviceError


def ramp(n):
    return np.arange(n).astype(np.complex64)


def collect(src, delay=0.0):
    chunks = []
    for c in src.chunks():
        chunks.append(c)
        if delay:
            time.sleep(delay)
    return chunks


def test_all_samples_in_order():
    src = BufferedDeviceSource(SimulatedDevice(1e6, ramp(10_000), realtime=True), chunk_samples=1000, n_buffers=16)
    chunks = collect(src)
    x = np.concatenate([c.data for c in chunks])
    assert np.array_equal(x.real, np.arange(10_000))
    assert [c.start for c in chunks] == list(range(0, 10_000, 1000))
    assert all(c.lost_before == 0 for c in chunks) and src.total_lost == 0


def test_hardware_overflow_counted_from_timestamps():
    dev = SimulatedDevice(1e6, ramp(10_000), overflow_at={3: 250}, realtime=True)
    src = BufferedDeviceSource(dev, chunk_samples=1000, n_buffers=16)  # a pool the reads cannot exhaust
    chunks = collect(src)
    c = chunks[3]
    assert c.lost_before == 250 and c.start == 3250
    assert c.data[0].real == 3250  # the sample's absolute index is its device-clock index
    health = src.health()
    assert [(h.event, h.lost_samples) for h in health] == [("overflow", 250)]
    assert src.total_lost == 250


def test_overflow_flag_without_timestamps_marks_discontinuity():
    dev = SimulatedDevice(1e6, ramp(5000), overflow_at={2: 100}, timestamps=False, realtime=True)
    chunks = collect(BufferedDeviceSource(dev, chunk_samples=1000))
    assert chunks[2].lost_before >= 1


def test_slow_dsp_drops_and_counts():
    dev = SimulatedDevice(1e6, ramp(40_000), read_delay_s=0.001)
    src = BufferedDeviceSource(dev, chunk_samples=500, n_buffers=2)
    chunks = collect(src, delay=0.02)
    delivered = sum(len(c.data) for c in chunks)
    dropped = sum(h.lost_samples for h in src.health() if h.event == "queue_drop")
    assert src.queue_drops > 0 and dropped > 0
    assert delivered + dropped == 40_000
    # every loss is announced on the next chunk; losses after the last chunk only in health
    assert sum(c.lost_before for c in chunks) + (40_000 - chunks[-1].end) == dropped
    for c in chunks:  # indices stay absolute: data values equal their index
        assert np.array_equal(c.data.real, np.arange(c.start, c.end))


def test_vanishing_device_raises_after_delivering_everything_read():
    src = BufferedDeviceSource(SimulatedDevice(1e6, ramp(10_000), vanish_after=5), chunk_samples=1000)
    got = []
    with pytest.raises(DeviceError, match="No such device"):
        for c in src.chunks():
            got.append(c)
    assert len(got) == 5 and got[-1].end == 5000


def test_device_timeouts_give_a_clear_error():
    dev = SimulatedDevice(1e6, ramp(10_000), timeout_reads=set(range(2, 100)))
    src = BufferedDeviceSource(dev, chunk_samples=1000, max_timeouts=3, read_timeout_s=0.01)
    with pytest.raises(DeviceError, match="no samples"):
        collect(src)


def test_stop_ends_an_endless_device():
    dev = SimulatedDevice(1e6, gen=lambda s, n: np.zeros(n, np.complex64), realtime=True)
    src = BufferedDeviceSource(dev, chunk_samples=1000, n_buffers=32, max_samples=25_500)
    chunks = collect(src)
    assert chunks[-1].end == 25_500
