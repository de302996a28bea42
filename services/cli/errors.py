"""The one-line error plumbing every ``capstan`` command shares.

Kept free of numpy, pydantic and the numerical core: a command that fails on its arguments
imports only this, so the error comes back without the start-up cost of what it never ran.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, NoReturn

import typer

if TYPE_CHECKING:
    from pydantic import ValidationError

EXIT_BAD_INPUT = 2
EXIT_INTERNAL = 1


class InputError(Exception):
    """A problem with the user's input, reported as one line."""


def fail(message: str, code: int = EXIT_BAD_INPUT) -> NoReturn:
    """Print ``Error: <message>`` (whitespace folded to one line) on stderr and exit."""
    one_line = " ".join(message.split())
    typer.echo(f"Error: {one_line}", err=True)
    raise typer.Exit(code)


def reject_constant(name: str) -> Any:
    """``json.loads`` hook: NaN and Infinity are not numbers in the contract."""
    raise InputError(f"invalid JSON: {name} is not a valid number (finite values only)")


def format_validation_error(exc: ValidationError, root: str = "input") -> str:
    """One line for a pydantic error: first problem with its location, plus a count."""
    errors = exc.errors(include_url=False)
    first = errors[0]
    loc = ".".join(str(p) for p in first["loc"]) or root
    msg = first["msg"]
    more = len(errors) - 1
    suffix = f" (and {more} more problem{'s' if more > 1 else ''})" if more else ""
    return f"{loc}: {msg}{suffix}"
