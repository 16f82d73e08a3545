"""Streaming runtime: chunks, blocks, flowgraphs and the single-threaded scheduler.

The model (see README "Architecture" and ``../shared/docs/architecture.md``):

* A **Chunk** is a contiguous run of samples of one stream with the absolute index of its
  first sample, the stream's :class:`~sdr_reader.timebase.TimeAnchor`, and
  ``lost_before``, the number of samples lost immediately before it (a discontinuity when
  > 0: stateful blocks are reset, and a new time anchor starts).
* A **Block** declares typed ports (``Stream(dtype)`` for sample streams, ``Messages(type)``
  for records and bursts), learns its input rates in :meth:`Block.start` and processes whole
  chunks or messages in :meth:`Block.process`, emitting with :meth:`Block.emit`.
* A **Flowgraph** connects output ports to input ports (fan-out allowed) and runs every
  block in one thread, in topological order, one source chunk at a time: deterministic,
  low-latency, and the same for files and live devices.
* Bursts leave the stream domain as messages that carry their own absolute index and time.
* A block that emits messages late (it batches its input) declares ``latency_s`` on that
  output port; a block that acts on such messages against samples it holds declares
  ``history_s`` on the input port. ``Flowgraph.start`` refuses a graph where a producer's
  latency is not below its consumer's history (messages would point at dropped samples).

Blocks never share mutable state; everything flows through ports.
"""

import gc
from contextlib import contextmanager
from dataclasses import dataclass
from fractions import Fraction
from typing import Any, Callable, Dict, Iterable, Iterator, List, Optional, Tuple

import numpy as np

from .timebase import TimeAnchor, as_rate


# --------------------------------------------------------------------------- ports
@dataclass(frozen=True)
class Stream:
    """A sample-stream port of numpy dtype ``dtype``."""

    dtype: Any

    def accepts(self, other: "Port") -> bool:
        return isinstance(other, Stream) and np.dtype(other.dtype) == np.dtype(self.dtype)


@dataclass(frozen=True)
class Messages:
    """A message port carrying instances of ``type`` (records, bursts, ...)."""

    type: Any = object

    def accepts(self, other: "Port") -> bool:
        return isinstance(other, Messages) and (
            self.type is object or (isinstance(other.type, type) and issubclass(other.type, self.type))
        )


Port = Any  # Stream | Messages


# --------------------------------------------------------------------------- chunk
@dataclass
class Chunk:
    """Contiguous samples of one stream.

    ``start``: absolute index of ``data[0]`` (lost samples are counted, see timebase).
    ``anchor``: maps indices of this stream to seconds/UTC.
    ``lost_before``: samples lost immediately before ``data[0]`` (0 = contiguous).
    """

    data: np.ndarray
    start: int
    anchor: TimeAnchor
    lost_before: int = 0

    @property
    def end(self) -> int:
        """Absolute index one past the last sample."""
        return self.start + len(self.data)

    @property
    def rate(self) -> Fraction:
        return self.anchor.rate

    def time_s(self, offset: int = 0) -> float:
        """Seconds since capture start of ``data[offset]``."""
        return self.anchor.seconds(self.start + offset)


# --------------------------------------------------------------------------- blocks
class Block:
    """Base class. Subclasses set ``inputs`` / ``outputs`` (dicts name -> port).

    Lifecycle: ``start(rates)`` once before data with the sample rate of every stream input
    (Fraction, samples/s; message inputs get ``None``) and returns the rates of its stream
    outputs; then ``process(port, item)`` for every chunk or message; ``reset()`` after a
    discontinuity; ``finish()`` at end of stream (flush held data with ``emit``).
    """

    inputs: Dict[str, Port] = {}
    outputs: Dict[str, Port] = {}
    name: str = ""
    #: per message output port: the most stream time (s) by which a message may trail the
    #: samples it describes: how far before the first sample of the chunk being processed
    #: when the message leaves those samples can lie (e.g. a decoder that batches its input)
    latency_s: Dict[str, float] = {}
    #: per message input port: how far back (s) before the end of the last chunk it received
    #: a message arriving there may point and still be handled (e.g. a block holding history)
    history_s: Dict[str, float] = {}

    def __init__(self):
        self._emit: Callable[[str, Any], None] = self._unconnected_emit
        if not self.name:
            self.name = type(self).__name__

    # -- overridable
    def start(self, rates: Dict[str, Optional[Fraction]]) -> Dict[str, Fraction]:
        """Learn input rates; return output stream rates. Default: same rate on every output."""
        stream_rates = [r for r in rates.values() if r is not None]
        rate = stream_rates[0] if stream_rates else None
        return {p: rate for p, kind in self.outputs.items() if isinstance(kind, Stream)}

    def process(self, port: str, item: Any) -> None:
        raise NotImplementedError

    def reset(self) -> None:
        """Forget carried state (called on a discontinuity)."""

    def finish(self) -> None:
        """End of stream: emit whatever is still held."""

    # -- framework
    def emit(self, port: str, item: Any) -> None:
        """Send ``item`` (a Chunk on stream ports, any message on message ports) downstream."""
        self._emit(port, item)

    def _unconnected_emit(self, port, item):  # replaced by the flowgraph
        raise RuntimeError(f"{self.name}: emit() before the flowgraph started")


class SyncBlock(Block):
    """A stream block with a fixed rate ratio whose work is a stateful kernel.

    Subclasses implement ``work(x) -> y`` (numpy in, numpy out) and ``reset_state()``; ``ratio``
    is ``out_rate / in_rate`` (e.g. ``Fraction(1, 5)`` for decimation by 5). The framework
    assigns the output's absolute indices: after a reset at input index ``i0`` the first output
    sample is index ``ceil(i0 * ratio)``, each later output follows the previous one, and the
    output anchor is the input anchor rescaled by ``ratio`` (time-exact, no drift).
    """

    inputs = {"in": Stream(np.complex64)}
    outputs = {"out": Stream(np.complex64)}
    ratio: Fraction = Fraction(1)

    def __init__(self):
        super().__init__()
        self._next_out: Optional[int] = None
        self._anchor: Optional[TimeAnchor] = None

    def work(self, x: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def reset_state(self) -> None:
        """Reset the kernel's carried history."""

    def reset(self) -> None:
        self.reset_state()
        self._next_out = None

    def on_restart(self, chunk: Chunk) -> None:
        """Called before ``work`` on the first chunk and on the first chunk after a loss, with
        the kernel already reset: align kernel state to ``chunk.start`` here (e.g. a decimator's
        phase so that output k comes from input k * down)."""

    def process(self, port: str, chunk: Chunk) -> None:
        ratio = Fraction(self.ratio)
        if chunk.lost_before:
            self.reset()
        lost_out = 0
        if self._next_out is None:
            self.on_restart(chunk)
            first = -((-chunk.start * ratio.numerator) // ratio.denominator)  # ceil(start*ratio)
            if chunk.lost_before:
                lost_out = first - (-((-(chunk.start - chunk.lost_before) * ratio.numerator) // ratio.denominator))
            self._next_out = first
            self._anchor = chunk.anchor.rescaled(ratio)
        elif chunk.anchor is not self._last_in_anchor:
            self._anchor = chunk.anchor.rescaled(ratio)
        self._last_in_anchor = chunk.anchor
        y = self.work(chunk.data)
        out = Chunk(y, self._next_out, self._anchor, lost_out)
        self._next_out += len(y)
        if len(y) or lost_out:
            self.emit("out", out)

    _last_in_anchor = None


class FunctionSink(Block):
    """Calls ``fn(item)`` for every item on its single input (stream or message)."""

    def __init__(self, fn: Callable[[Any], None], port: Port = Messages(object)):
        self.inputs = {"in": port}
        self.outputs = {}
        super().__init__()
        self._fn = fn

    def process(self, port, item):
        self._fn(item)


class Collector(FunctionSink):
    """Keeps every item it receives in ``items`` (tests, small offline runs)."""

    def __init__(self, port: Port = Messages(object)):
        self.items: List[Any] = []
        super().__init__(self.items.append, port)

    def concatenated(self) -> np.ndarray:
        """The data of all collected chunks, concatenated (stream collectors)."""
        return np.concatenate([c.data for c in self.items]) if self.items else np.zeros(0)


# --------------------------------------------------------------------------- sources
class Source:
    """A sample source: ``rate`` (Fraction), ``dtype``, and ``chunks()`` yielding Chunks.

    Sources may also yield messages (e.g. StreamHealth records) through ``messages()``; the
    flowgraph forwards them to the ``"health"`` destinations connected to the source.
    """

    rate: Fraction
    dtype: Any = np.complex64
    #: True for a source that delivers samples as a device produces them (a flowgraph then
    #: favours latency over batch size); files and arrays are not live
    live: bool = False

    def chunks(self) -> Iterator[Chunk]:
        raise NotImplementedError

    def health(self) -> Iterable[Any]:
        """Health records accumulated since the last call (overflows, drops)."""
        return ()

    def close(self) -> None:
        pass


# --------------------------------------------------------------------------- flowgraph
@dataclass
class _Edge:
    dst: Block
    dst_port: str


#: first-generation threshold of Python's cyclic garbage collector while a flowgraph runs
#: (default 700 container allocations): at the default a Gen2 run spent 3-4 % of its CPU in
#: young-generation collections (about 1 ms each, a few per second of 2 MS/s stream) that
#: found nothing to free; collections still run, every 10000 allocations
RUN_GC_GEN0 = 10000


@contextmanager
def gc_threshold(gen0: int):
    """Within the block, the collector's first-generation threshold is at least ``gen0``
    (the other thresholds and an explicit ``gc.disable()`` are left alone); restored after."""
    old = gc.get_threshold()
    gc.set_threshold(max(int(gen0), old[0]), *old[1:])
    try:
        yield
    finally:
        gc.set_threshold(*old)


class Flowgraph:
    """Blocks and the connections between them; runs single-threaded.

    >>> fg = Flowgraph(source)
    >>> fg.connect(fg.SOURCE, dc, "out", "in")     # or fg.chain(dc, decim, gate)
    >>> fg.run()
    """

    SOURCE = "source"

    def __init__(self, source: Optional[Source] = None):
        self.source = source
        self.blocks: List[Block] = []
        self._edges: Dict[Tuple[Any, str], List[_Edge]] = {}
        self._started = False

    # -- building
    def add(self, block: Block) -> Block:
        if block not in self.blocks:
            self.blocks.append(block)
        return block

    def connect(self, src, dst: Block, src_port: str = "out", dst_port: str = "in") -> "Flowgraph":
        """Connect ``src.src_port`` (``Flowgraph.SOURCE`` for the source) to ``dst.dst_port``."""
        if src is not self.SOURCE:
            self.add(src)
            if src_port not in src.outputs:
                raise ValueError(f"{src.name} has no output port {src_port!r}")
        self.add(dst)
        if dst_port not in dst.inputs:
            raise ValueError(f"{dst.name} has no input port {dst_port!r}")
        if src is not self.SOURCE:
            have, want = src.outputs[src_port], dst.inputs[dst_port]
            if not want.accepts(have):
                raise TypeError(f"{src.name}.{src_port} ({have}) cannot feed {dst.name}.{dst_port} ({want})")
        self._edges.setdefault((src, src_port), []).append(_Edge(dst, dst_port))
        return self

    @classmethod
    def records_from(cls, source: "Source", block: Block, on_record: Callable[[Any], None],
                     port: str = "out") -> "Flowgraph":
        """The common decoder shape: source -> ``block`` -> ``on_record(msg)`` for each message
        on ``block.port``."""
        fg = cls(source)
        fg.connect(cls.SOURCE, block)
        fg.connect(block, FunctionSink(on_record, Messages(object)), port)
        return fg

    def chain(self, *blocks: Block, src=SOURCE) -> Block:
        """Connect ``src`` -> blocks[0] -> blocks[1] ... on the default ports; returns the last."""
        prev = src
        for b in blocks:
            self.connect(prev, b)
            prev = b
        return prev

    # -- running
    def _order(self) -> List[Block]:
        indeg = {b: 0 for b in self.blocks}
        for (src, _), edges in self._edges.items():
            for e in edges:
                if src is not self.SOURCE:
                    indeg[e.dst] += 1
        ready = [b for b in self.blocks if indeg[b] == 0]
        order = []
        while ready:
            b = ready.pop(0)
            order.append(b)
            for port in b.outputs:
                for e in self._edges.get((b, port), []):
                    indeg[e.dst] -= 1
                    if indeg[e.dst] == 0:
                        ready.append(e.dst)
        if len(order) != len(self.blocks):
            raise ValueError("flowgraph has a cycle")
        return order

    def _make_emitter(self, block: Block):
        edges = {p: self._edges.get((block, p), []) for p in block.outputs}

        def emit(port, item):
            try:
                targets = edges[port]
            except KeyError:
                raise ValueError(f"{block.name} has no output port {port!r}") from None
            for e in targets:
                e.dst.process(e.dst_port, item)

        return emit

    def start(self) -> None:
        """Propagate rates through the graph in topological order and wire emitters."""
        rates: Dict[Tuple[Any, str], Optional[Fraction]] = {}
        if self.source is not None:
            rates[(self.SOURCE, "out")] = as_rate(self.source.rate)
        incoming: Dict[Block, Dict[str, Optional[Fraction]]] = {b: {} for b in self.blocks}
        for (src, sport), edges in self._edges.items():
            for e in edges:
                incoming[e.dst].setdefault(e.dst_port, None)
        for b in self._order():
            ins = {}
            for (src, sport), edges in self._edges.items():
                for e in edges:
                    if e.dst is b:
                        ins[e.dst_port] = rates.get((src, sport))
            out_rates = b.start(ins) or {}
            for p, r in out_rates.items():
                rates[(b, p)] = r
            b._emit = self._make_emitter(b)
        self._check_latencies()
        self._started = True

    def _check_latencies(self) -> None:
        """Every message edge whose producer declares a latency and whose consumer declares a
        history must have latency < history (checked after ``start``, when blocks know their
        rates and batch sizes): otherwise messages would point at samples already dropped."""
        for (src, sport), edges in self._edges.items():
            if src is self.SOURCE:
                continue
            lat = src.latency_s.get(sport)
            if lat is None:
                continue
            for e in edges:
                hist = e.dst.history_s.get(e.dst_port)
                if hist is not None and not lat < hist:
                    raise ValueError(f"{src.name}.{sport} may trail its samples by {lat:g} s but "
                                     f"{e.dst.name}.{e.dst_port} holds only {hist:g} s of history")

    def push(self, item: Any, port: str = "out") -> None:
        """Deliver one source item (Chunk or message) to everything connected to the source."""
        for e in self._edges.get((self.SOURCE, port), []):
            e.dst.process(e.dst_port, item)

    def finish(self) -> None:
        """Flush every block in topological order (upstream first)."""
        for b in self._order():
            b.finish()

    def run(self, progress: Optional[Callable[[Chunk], None]] = None,
            should_stop: Optional[Callable[[], bool]] = None,
            on_health: Optional[Callable[[Any], None]] = None) -> None:
        """Run the source to its end, until ``should_stop()`` is true (checked between chunks,
        e.g. set by a SIGINT handler), or until it raises; then flush every block.

        The source's health records go to blocks connected to its ``"health"`` port and to
        ``on_health`` (e.g. the output sink).
        """
        if not self._started:
            self.start()

        def drain_health():
            for h in self.source.health():
                self.push(h, "health")
                if on_health is not None:
                    on_health(h)

        with gc_threshold(RUN_GC_GEN0):
            try:
                for chunk in self.source.chunks():
                    drain_health()
                    self.push(chunk)
                    if progress is not None:
                        progress(chunk)
                    if should_stop is not None and should_stop():
                        break
                drain_health()
            finally:
                self.source.close()
            self.finish()
