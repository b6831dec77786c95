"""Errors that carry a message meant for the user (the CLI prints them without a traceback)."""


class TopoptGranError(Exception):
    """Base class of the errors the CLI reports as plain messages."""


class InputError(TopoptGranError, ValueError):
    """Bad input: the message names the offending item and the fix."""


class ConvergenceError(TopoptGranError, RuntimeError):
    """A solver did not converge; the message says when, where and what to try."""


class InstabilityError(TopoptGranError, RuntimeError):
    """A run became unstable (NaN/inf, or a time step above the stability limit)."""


class OutputError(TopoptGranError, OSError):
    """A result or state file could not be written (e.g. a full disk); what was there is intact."""


class RunFailed(TopoptGranError, RuntimeError):
    """The command ran but produced nothing usable (e.g. every sweep row failed); CLI exit status 1."""

    exit_status = 1


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the main thread is, so that it is handled like Ctrl-C (state saved); exit 143."""


class TopoptGranWarning(UserWarning):
    """Something the user must know about a result or a setting (the CLI prints it as one line)."""
