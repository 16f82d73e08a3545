"""Runtime: exact index/time mapping through rate changes, fan-out, messages, discontinuities."""

from fractions import Fraction

import numpy as np
import pytest

from sdr_reader.runtime import Block, Chunk, Collector, Flowgraph, Messages, Source, Stream, SyncBlock
from sdr_reader.timebase import TimeAnchor, as_rate


class ListSource(Source):
    """Yields the given arrays as consecutive chunks; ``gaps`` maps chunk number -> lost samples."""

    def __init__(self, arrays, rate, gaps=None, utc=None):
        self.arrays, self.rate, self.gaps = arrays, as_rate(rate), gaps or {}
        self.anchor = TimeAnchor(0, self.rate, 0.0, utc)

    def chunks(self):
        pos = 0
        for i, a in enumerate(self.arrays):
            lost = self.gaps.get(i, 0)
            pos += lost
            yield Chunk(np.asarray(a, np.complex64), pos, self.anchor, lost)
            pos += len(a)


class Decim(SyncBlock):
    """Keeps every D-th sample counted from the last reset (index-exact reference)."""

    def __init__(self, d):
        super().__init__()
        self.ratio = Fraction(1, d)
        self.d = d
        self.phase = 0

    def reset_state(self):
        self.phase = 0

    def work(self, x):
        y = x[(-self.phase) % self.d::self.d]
        self.phase = (self.phase + len(x)) % self.d
        return y


def test_anchor_exact_after_rate_change():
    a = TimeAnchor(0, 2_000_000, 10.0, 1.7e9)
    b = a.rescaled(Fraction(1, 5))
    assert b.rate == 400_000
    assert b.seconds(400_000) == pytest.approx(11.0, abs=1e-12)
    assert b.utc_at(3) == pytest.approx(1.7e9 + 15 / 2e6, abs=1e-6)
    # a third-rate stream keeps fractional anchors exact
    c = a.rescaled(Fraction(1, 3))
    assert c.seconds(Fraction(2_000_000, 3)) == pytest.approx(11.0, abs=1e-12)
    assert a.index_at(10.5) == 1_000_000


@pytest.mark.parametrize("bad", [0, -1, float("nan"), float("inf")])
def test_as_rate_rejects(bad):
    with pytest.raises(ValueError):
        as_rate(bad)


def test_decimation_indices_and_times_through_flowgraph():
    x = np.arange(1000).astype(np.complex64)
    src = ListSource([x[:7], x[7:8], x[8:8], x[8:501], x[501:]], 1000)
    fg = Flowgraph(src)
    out = Collector(Stream(np.complex64))
    fg.chain(Decim(5), out)
    fg.run()
    y = out.concatenated()
    assert np.array_equal(y.real, np.arange(0, 1000, 5))
    for c in out.items:
        # output index k came from input index 5k, and carries that input's time
        assert np.array_equal(c.data.real, 5 * np.arange(c.start, c.end))
        assert c.time_s(0) == pytest.approx(5 * c.start / 1000)


def test_gap_resets_state_and_keeps_absolute_indices():
    src = ListSource([np.arange(12), np.arange(9)], 100, gaps={1: 7})
    fg = Flowgraph(src)
    out = Collector(Stream(np.complex64))
    fg.chain(Decim(4), out)
    fg.run()
    first, second = out.items
    assert first.start == 0 and len(first.data) == 3
    # second chunk starts at absolute input 19 (12 + 7 lost): first output is ceil(19/4) = 5
    assert second.start == 5
    assert second.lost_before == 5 - 3  # output positions 3 and 4 were lost
    assert np.array_equal(second.data.real, [0, 4, 8])  # state was reset at the gap
    assert second.time_s(0) == pytest.approx(20 / 100)


class Burster(Block):
    """Emits a message per chunk with the absolute index of the chunk's maximum."""

    inputs = {"in": Stream(np.complex64)}
    outputs = {"bursts": Messages(tuple), "out": Stream(np.complex64)}

    def process(self, port, chunk):
        self.emit("bursts", (chunk.start + int(np.argmax(np.abs(chunk.data))),))
        self.emit("out", chunk)


def test_fanout_messages_and_type_checks():
    x = np.zeros(30, np.complex64)
    x[[3, 17, 25]] = 1
    src = ListSource([x[:10], x[10:20], x[20:]], 1)
    fg = Flowgraph(src)
    b = Burster()
    msgs = Collector(Messages(tuple))
    s1, s2 = Collector(Stream(np.complex64)), Collector(Stream(np.complex64))
    fg.connect(fg.SOURCE, b)
    fg.connect(b, msgs, "bursts")
    fg.connect(b, s1)
    fg.connect(fg.SOURCE, s2)
    fg.run()
    assert msgs.items == [(3,), (17,), (25,)]
    assert np.array_equal(s1.concatenated(), x) and np.array_equal(s2.concatenated(), x)
    with pytest.raises(TypeError):
        Flowgraph(src).connect(Burster(), Collector(Stream(np.float32)), "out")
    with pytest.raises(ValueError):
        Flowgraph(src).connect(Burster(), Collector(), "nope")


def test_should_stop_and_health_callback():
    class HealthySource(ListSource):
        def health(self):
            return ["h"]

    src = HealthySource([np.ones(4)] * 10, 1)
    fg = Flowgraph(src)
    out = Collector(Stream(np.complex64))
    fg.chain(out)
    seen = []
    fg.run(should_stop=lambda: len(out.items) >= 3, on_health=seen.append)
    assert len(out.items) == 3
    assert len(seen) == 4  # one drain per chunk and a final one after the stop


class _Late(Block):
    """Emits one message per chunk, declaring that messages may trail their samples."""

    inputs = {"in": Stream(np.complex64)}
    outputs = {"out": Messages(object)}

    def __init__(self, lag_s):
        super().__init__()
        self.latency_s = {"out": lag_s}

    def process(self, port, chunk):
        self.emit("out", chunk.start)


class _Holder(Block):
    """Accepts messages pointing back at most ``hist_s`` of stream."""

    inputs = {"in": Stream(np.complex64), "events": Messages(object)}
    outputs = {}

    def __init__(self, hist_s):
        super().__init__()
        self.history_s = {"events": hist_s}
        self.got = []

    def process(self, port, item):
        if port == "events":
            self.got.append(item)


@pytest.mark.parametrize("lag,hist,ok", [(0.03, 0.05, True), (0.05, 0.05, False), (0.1, 0.05, False)])
def test_message_latency_must_fit_the_consumers_history(lag, hist, ok):
    src = ListSource([np.zeros(10, np.complex64)] * 3, 100)
    fg = Flowgraph(src)
    late, hold = _Late(lag), _Holder(hist)
    fg.connect(fg.SOURCE, late)
    fg.connect(fg.SOURCE, hold)
    fg.connect(late, hold, "out", "events")
    if ok:
        fg.run()
        assert hold.got == [0, 10, 20]
    else:
        with pytest.raises(ValueError, match="trail its samples"):
            fg.run()


def test_run_raises_the_gc_threshold_and_restores_it():
    """While a flowgraph runs the collector's first threshold is RUN_GC_GEN0 (the other two
    and a lower caller setting come back after, also when a block raises)."""
    import gc

    from sdr_reader import runtime

    class Probe(SyncBlock):
        ratio = Fraction(1)

        def __init__(self, fail=False):
            super().__init__()
            self.seen, self.fail = [], fail

        def work(self, x):
            self.seen.append(gc.get_threshold())
            if self.fail:
                raise RuntimeError("block failed")
            return x

    old = gc.get_threshold()
    try:
        gc.set_threshold(700, 7, 9)
        for fail in (False, True):
            probe = Probe(fail)
            fg = Flowgraph(ListSource([np.ones(4)] * 3, 1))
            fg.chain(probe, Collector(Stream(np.complex64)))
            if fail:
                with pytest.raises(RuntimeError, match="block failed"):
                    fg.run()
            else:
                fg.run()
            assert probe.seen and all(t == (runtime.RUN_GC_GEN0, 7, 9) for t in probe.seen)
            assert gc.get_threshold() == (700, 7, 9)
    finally:
        gc.set_threshold(*old)
