"""``sdr-reader process CAPTURE --protocol P --out FILE``: decode a capture into records.

Generic over protocols: it opens the capture (SigMF or raw), opens the sink chosen by the
output suffix, and asks the *protocol module* (``flowgraphs.<module>``, see ``PROTOCOLS``) to
build the flowgraph. A protocol module exposes ``add_arguments(parser)``,
``build(source, args, on_record) -> Flowgraph`` and ``Summary`` (``add(record)``, ``text()``).

Bad input is reported before the output file is created; a bad-input error found mid-run
(e.g. NaN samples) removes the partial output. Ctrl-C stops between chunks, flushes the
blocks and keeps every record written. The run ends with a ``health`` summary record.
"""

import importlib
import signal
import time

from ..errors import InputError
from ..records import StreamHealth
from ..storage import open_sink

HELP = "decode a capture (SigMF or raw IQ) into records (.jsonl, .csv or .db)"

PROTOCOLS = {
    "gen2": "flowgraphs.gen2_reader",
    "fsk": "flowgraphs.fsk_sensor",
    "analog": "flowgraphs.analog_sensor",
}


def available_protocols():
    """(name, module) for every protocol whose module is installed."""
    out = []
    for name, mod_name in PROTOCOLS.items():
        try:
            out.append((name, importlib.import_module(mod_name)))
        except ModuleNotFoundError as e:
            if not (e.name and mod_name.startswith(e.name)):
                raise
    return out


def add_capture_arguments(p) -> None:
    """Options shared by every command that reads a capture."""
    p.add_argument("capture", help="capture file (.sigmf-meta/.sigmf-data, raw .cf32/.cfile/.cs16/.cs8/.cu8)"
                                   " or a live device: soapy:ARGS (e.g. soapy:driver=lime) or uhd:ARGS")
    p.add_argument("--rate", type=float, help="sample rate of a raw file, samples/s")
    p.add_argument("--freq", type=float, help="RF centre frequency of a raw file, Hz")
    p.add_argument("--datatype", help="override the raw datatype (e.g. ci16_le)")
    p.add_argument("--nonfinite", choices=("error", "zero"), default="error",
                   help="NaN/Inf samples: stop with an error (default) or zero them and report the count")
    live = p.add_argument_group("live device options")
    live.add_argument("--gain", type=float, help="RX gain, dB (live devices)")
    live.add_argument("--duration", type=float, help="stop after this many seconds (live devices; default: Ctrl-C)")
    live.add_argument("--tx-carrier", action="store_true", help="transmit the carrier from the same SDR (monostatic)")


def add_arguments(p) -> None:
    add_capture_arguments(p)
    protos = available_protocols()
    p.add_argument("--protocol", required=True, choices=[n for n, _ in protos] or None,
                   help="what to decode")
    p.add_argument("--out", required=True, help="output records: .jsonl, .csv or .db (SQLite)")
    p.add_argument("--chunk", type=int, default=1 << 16, help="samples per chunk (default 65536)")
    sensors = p.add_argument_group("sensor tag options (fsk, analog)")
    sensors.add_argument("--profile", help="tag profile file (TOML/JSON); default fsk-v1 / analog-555")
    sensors.add_argument("--deployment", help="deployment file (TOML/JSON, or a simulator's .truth.json):"
                                              " tags, subcarriers/bands, calibrations")
    for name, mod in protos:
        mod.add_arguments(p.add_argument_group(f"{name} options"))


def open_source(args):
    """Open the capture or live device named in ``args`` (InputError on any problem)."""
    from drivers.capture import open_capture
    from drivers.live import is_device_uri, open_device

    if args.chunk <= 0:
        raise InputError(f"--chunk must be positive (got {args.chunk})")
    if is_device_uri(args.capture):
        return open_device(args.capture, args.rate, args.freq, gain=args.gain, duration_s=args.duration,
                           chunk_samples=args.chunk, tx_carrier=args.tx_carrier)
    return open_capture(args.capture, rate=args.rate, freq=args.freq, datatype=args.datatype,
                        chunk_samples=args.chunk, nonfinite=args.nonfinite)


class _Stop:
    """SIGINT handler: the first Ctrl-C asks the flowgraph to stop between chunks."""

    def __init__(self):
        self.requested = False
        self._old = None

    def __enter__(self):
        def handler(signum, frame):
            if self.requested:  # second Ctrl-C: give up at once
                raise KeyboardInterrupt
            self.requested = True

        try:
            self._old = signal.signal(signal.SIGINT, handler)
        except ValueError:  # not the main thread
            self._old = None
        return self

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
        return False

    def __call__(self) -> bool:
        return self.requested


def run(args, ui) -> int:
    proto = dict(available_protocols())[args.protocol]
    source = open_source(args)
    sink = open_sink(args.out)
    summary = proto.Summary()
    counts = {}

    def on_record(rec):
        sink.write(rec)
        summary.add(rec)
        counts[rec.TYPE] = counts.get(rec.TYPE, 0) + 1

    processed = [0]
    bar = ui.progress(getattr(source, "n_samples", None), "S")

    def progress(chunk):
        processed[0] = chunk.end
        bar.update(len(chunk.data))

    try:
        fg = proto.build(source, args, on_record)
        t0 = time.monotonic()  # speed counts processing, not the receiver's start-up imports
        with _Stop() as stop:
            fg.run(progress=progress, should_stop=stop, on_health=on_record)
    except InputError:
        bar.close()
        sink.abort()
        raise
    except BaseException:
        bar.close()
        sink.close()  # keep what was recorded
        raise
    bar.close()
    elapsed = time.monotonic() - t0
    rate = float(source.rate)
    dur = processed[0] / rate
    speed = dur / elapsed if elapsed > 0 else float("inf")
    sink.write(StreamHealth(sample=processed[0], time_s=dur, utc=None, event="summary",
                            detail=f"processed {processed[0]} samples ({dur:.3f} s) in {elapsed:.2f} s,"
                                   f" {speed:.1f}x real time" + (", stopped by user" if stop.requested else "")))
    sink.close()
    ui.result(summary.text())
    ui.info(f"{args.out}: " + (", ".join(f"{n} {t}" for t, n in sorted(counts.items())) or "no records")
            + f"; {dur:.3f} s of capture in {elapsed:.2f} s ({speed:.1f}x real time)")
    return 0
