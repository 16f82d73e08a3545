"""``sdr-reader simulate KIND``: write a synthetic SigMF capture plus a truth JSON.

Kinds are command modules ``sdr_reader.commands.simulate_<kind>``; each writes
``BASE.sigmf-meta``, ``BASE.sigmf-data`` and ``BASE.truth.json`` for ``--out BASE``.
"""

import importlib

from ..errors import InputError

HELP = "write a synthetic capture (SigMF + truth JSON) from the channel simulator"

KINDS = {
    "channel": "sdr_reader.commands.simulate_channel",
    "gen2": "sdr_reader.commands.simulate_gen2",
    "fsk": "sdr_reader.commands.simulate_fsk",
    "analog": "sdr_reader.commands.simulate_analog",
}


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
