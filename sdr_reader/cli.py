"""The ``sdr-reader`` command line.

Each subcommand is a *command module* exposing ``HELP``, ``add_arguments(parser)`` and
``run(args, ui) -> int``. Exit codes: 0 success, 2 bad input or usage (one line on stderr,
no traceback), 1 internal failure (one line; the traceback only with ``--verbose``),
130 interrupted by Ctrl-C before the command could finish cleanly.
"""

import argparse
import importlib
import os
import sys

# One DSP thread by design: keep BLAS from spreading matrix products over both cores, which
# slows the small per-chunk products the filters use (must happen before numpy loads).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
import traceback
from typing import List, Optional

from . import __version__
from .errors import DeviceError, InputError
from .ui import UI

COMMANDS = {
    "info": "sdr_reader.commands.info",
    "simulate": "sdr_reader.commands.simulate",
    "process": "sdr_reader.commands.process",
    "localize": "sdr_reader.commands.localize",
    "calibrate": "sdr_reader.commands.calibrate",
}


class UsageError(InputError):
    """A command-line usage error; the message starts with the (sub)command's name."""


class _Parser(argparse.ArgumentParser):
    """argparse that reports usage errors as one line and exit code 2."""

    def error(self, message):
        raise UsageError(f"{self.prog}: error: {message} (see {self.prog} --help)")


def common_options() -> argparse.ArgumentParser:
    """Options every command accepts (before or after the command name)."""
    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("common options")
    g.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                   help="no progress bar or informational messages")
    g.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS,
                   help="more detail; tracebacks on internal errors")
    return p


def _load(module_name: str):
    try:
        return importlib.import_module(module_name)
    except ModuleNotFoundError as e:
        if e.name and module_name.startswith(e.name):
            return None
        raise


def _chosen_command(argv: List[str]) -> Optional[str]:
    """The command named in ``argv`` (the first argument that is not an option), if known."""
    for a in argv:
        if not a.startswith("-"):
            return a if a in COMMANDS else None
    return None


def build_parser(only: Optional[str] = None) -> argparse.ArgumentParser:
    """The full parser; with ``only``, just that command's module is imported (a run of
    ``process`` should not pay for importing the simulators)."""
    common = common_options()
    parser = _Parser(prog="sdr-reader", parents=[common],
                     description="Software reader for UHF backscatter: EPC Gen2 RFID and backscatter "
                                 "sensor tags, from SDRs or recorded IQ captures.")
    parser.add_argument("--version", action="version", version=f"sdr-reader {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, module_name in COMMANDS.items():
        if only is not None and name != only:
            continue
        mod = _load(module_name)
        if mod is None:
            continue
        p = sub.add_parser(name, help=mod.HELP, description=mod.HELP, parents=[common])
        mod.add_arguments(p)
        p.set_defaults(_module=mod)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    """Run the CLI; returns the exit code (the console script exits with it)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    verbose = "-v" in argv or "--verbose" in argv
    try:
        parser = build_parser(only=_chosen_command(argv))
        args = parser.parse_args(argv)
        args.quiet = getattr(args, "quiet", False)
        args.verbose = getattr(args, "verbose", False)
        if not getattr(args, "_module", None):
            parser.print_help(sys.stderr)
            return 2
        ui = UI(quiet=args.quiet, verbose=args.verbose)
        return int(args._module.run(args, ui) or 0)
    except UsageError as e:
        print(str(e), file=sys.stderr)
        return 2
    except InputError as e:
        print(f"sdr-reader: error: {e}", file=sys.stderr)
        return 2
    except DeviceError as e:
        print(f"sdr-reader: device error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("sdr-reader: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
    except Exception as e:  # internal failure: one line, traceback on request
        if verbose:
            traceback.print_exc()
        print(f"sdr-reader: internal error: {type(e).__name__}: {e} (run with --verbose for the traceback)",
              file=sys.stderr)
        return 1


def entry_point() -> None:
    sys.exit(main())


if __name__ == "__main__":
    entry_point()
