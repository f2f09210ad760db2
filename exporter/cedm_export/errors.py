"""The one exception the exporter raises for a bad input: its message names the problem and the
fix. `python -m cedm_export` prints it as one `error: ...` line and exits with status 2; library
callers catch it like any exception."""


class CedmError(Exception):
    """A user input the exporter cannot use (file, flag, dataset), with what to do about it."""


class Interrupted(CedmError):
    """The user stopped a long command (Ctrl-C): what was kept and how to go on. The CLI exits
    with 130, as a shell does for SIGINT."""
