"""An in-memory runtime Source for tests that run a flowgraph on an array (import from any test).

    from tests.sources import ArraySource
    fg = gen2_reader.build(ArraySource(x, 2e6), args, out.append)
"""

from sdr_reader.runtime import Chunk, Source
from sdr_reader.timebase import TimeAnchor


class ArraySource(Source):
    """Yields ``x`` in chunks with absolute start indices from 0 (one TimeAnchor at index 0,
    no UTC, no lost samples). ``chunk``: samples per chunk, or a callable k -> size of the
    k-th chunk (sizes below 1 count as 1); ``center_freq`` in Hz (None: unknown)."""

    def __init__(self, x, rate, chunk=65536, center_freq=866.9e6):
        self.x, self.rate, self.chunk = x, rate, chunk
        self.center_freq = center_freq

    def chunks(self):
        anchor = TimeAnchor(0, self.rate)
        sizes = self.chunk if callable(self.chunk) else (lambda k: self.chunk)
        i, k = 0, 0
        while i < len(self.x):
            n = max(int(sizes(k)), 1)
            yield Chunk(self.x[i:i + n], i, anchor)
            i += n
            k += 1
