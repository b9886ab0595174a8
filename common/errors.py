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


def describe_field_errors(errors: list[dict], *, skip: frozenset[str] = frozenset(), width: int = 120,
                          limit: int | None = None) -> list[str]:
    """One line per validation error (pydantic's `ValidationError.errors()` dicts), the one
    format of the lab file, the scenario file and the wire models:

        robots[0].sensing_radius = -0.3: Input should be greater than 0
        robots[0]: uncertainty 0.4 m must be smaller than sensing_radius 0.3 m

    The field path uses [i] for list positions and leaves out the names in `skip` (tags of
    discriminated unions, which the user did not write); the value is shown (repr, cut to
    `width`) unless the field is missing or the value is a whole object, whose check names
    its own values. A check of the whole document gives its message alone."""
    lines = []
    for err in errors[:limit]:
        loc = ""
        for part in err.get("loc", ()):
            if isinstance(part, int):
                loc += f"[{part}]"
            elif part not in skip:
                loc += f".{part}" if loc else str(part)
        msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
        value = err.get("input")
        if not loc:
            lines.append(msg)
        elif err.get("type") == "missing" or "input" not in err or isinstance(value, dict):
            lines.append(f"{loc}: {msg}")
        else:
            shown = repr(value)
            lines.append(f"{loc} = {shown if len(shown) <= width else shown[:width - 3] + '...'}: {msg}")
    if limit is not None and len(errors) > limit:
        lines.append(f"(+{len(errors) - limit} more)")
    return lines
