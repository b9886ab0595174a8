"""The one root of covfleet's errors a user can act on.

Every error that means "this input (a file, a field, an option, a recording) is wrong" or "this
resource cannot be reached" derives from CovfleetError; its message names the field and the
value (or the thing and the reason). The `covfleet` command turns any of them into
`covfleet COMMAND: message` and the error's exit_status in one place (services/cli.py); a
library caller catches CovfleetError or the specific class. A CovfleetError subclass keeps its
older builtin base (ValueError, RuntimeError) so `except ValueError` callers still see it."""
from __future__ import annotations


class CovfleetError(Exception):
    """Bad input or an unusable resource, said in words; the CLI prints it with no traceback."""

    exit_status = 2  # a bad config or bad input refuses to start with the reason (exit 2)


class UsageError(CovfleetError):
    """Bad command-line input or input file; printed without a traceback, exit status 2."""
