"""Exceptions that the CLI turns into one-line messages and exit codes.

``InputError`` means the user's input is bad (file, metadata, option): exit code 2.
Anything else escaping a command is an internal failure: exit code 1.
"""


class InputError(Exception):
    """Bad input or usage. ``str(err)`` is the one-line message shown to the user.

    Name the file (or option) and the problem, e.g.
    ``InputError("capture.sigmf-meta: core:sample_rate is missing")``.
    """


class DeviceError(Exception):
    """A radio or serial device failed or vanished; the run stops cleanly, records kept."""
