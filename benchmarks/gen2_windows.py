"""What the Gen2 reply benchmarks share: the link they simulate and how they decode windows."""

from dsp.gen2.batch import decode_replies
from dsp.gen2.reply import decode_reply, noise_stats, t1_search_range_s

RATE = 2e6     # samples/s of the simulated reply windows
BLF = 40e3     # nominal backscatter link frequency, Hz


def decode_all(xs, link, kind, decoder="batch", rate: float = RATE):
    """``decode_reply`` on every window (``decoder="single"``), or all windows together through
    the batched fast path ``dsp.gen2.batch.decode_replies`` (default; the reply block's path),
    each with ``decode_reply``'s default noise reference (the samples before the search range)."""
    if decoder == "single":
        return [decode_reply(x, rate, link, kind=kind) for x in xs]
    lo = t1_search_range_s(link)[0] * rate
    ell0 = rate / (2.0 * link.blf_hz)
    refs = [noise_stats(x[:max(int(lo) - 1, 0)], ell0) for x in xs]
    return decode_replies(xs, rate, link, kind, refs)
