"""``sdr-reader simulate KIND``: write a synthetic SigMF capture plus a truth JSON.

Kinds are command modules ``sdr_reader.commands.simulate_<kind>``; each writes
``BASE.sigmf-meta``, ``BASE.sigmf-data`` and ``BASE.truth.json`` for ``--out BASE``.
"""

import importlib
from typing import Optional, Sequence

from ..errors import InputError

HELP = "write a synthetic capture (SigMF + truth JSON) from the channel simulator"

KINDS = {
    "channel": "sdr_reader.commands.simulate_channel",
    "gen2": "sdr_reader.commands.simulate_gen2",
    "fsk": "sdr_reader.commands.simulate_fsk",
    "analog": "sdr_reader.commands.simulate_analog",
}


def add_output_arguments(p, rate: float, freq: float, duration: Optional[float] = None,
                         datatypes: Sequence[str] = ("ci16_le", "cf32_le"), seed: int = 0,
                         extra_outputs: str = "") -> None:
    """The options every simulate kind shares: --out, --rate, --freq, [--duration], --datatype, --seed."""
    p.add_argument("--out", required=True,
                   help=f"output base path (BASE.sigmf-meta/-data, BASE.truth.json{extra_outputs})")
    p.add_argument("--rate", type=float, default=rate, help=f"sample rate, samples/s (default {rate:g})")
    p.add_argument("--freq", type=float, default=freq, help=f"RF centre frequency, Hz (default {freq:g})")
    if duration is not None:
        p.add_argument("--duration", type=float, default=duration, help=f"seconds (default {duration:g})")
    p.add_argument("--datatype", choices=tuple(datatypes), default=datatypes[0],
                   help=f"sample format written (default {datatypes[0]})")
    p.add_argument("--seed", type=int, default=seed, help=f"random seed (default {seed})")


def _kind_modules():
    for kind, name in KINDS.items():
        try:
            yield kind, importlib.import_module(name)
        except ModuleNotFoundError as e:
            if not (e.name and name.startswith(e.name)):
                raise


def add_arguments(parser) -> None:
    from ..cli import common_options  # late import: cli imports this module

    sub = parser.add_subparsers(dest="kind", metavar="KIND", parser_class=type(parser))
    for kind, mod in _kind_modules():
        p = sub.add_parser(kind, help=mod.HELP, description=mod.HELP, parents=[common_options()])
        mod.add_arguments(p)
        p.set_defaults(_kind_module=mod)


def run(args, ui) -> int:
    mod = getattr(args, "_kind_module", None)
    if mod is None:
        raise InputError("simulate: choose a kind: " + ", ".join(k for k, _ in _kind_modules()))
    return mod.run(args, ui)
