"""Ranges of numeric arguments: one validator for the library and the command line.

    check_number("--lr", lr, minimum=0, minimum_open=True, maximum=1)   # raises UserError
    lr: float = typer.Option(None, callback=number_range(minimum=0, minimum_open=True, maximum=1))

`check_number` refuses NaN, infinities and values outside the range with a `UserError` whose one
line names the option, the range and the value given (the CLI prints it, exit code 2).
`number_range(...)` is the same check as a typer/click option callback: it takes the option's
name from the command line's parameter and lets an option left out (None) through.
"""

from __future__ import annotations

import math
from typing import Any

from vsfl.errors import UserError


def describe_range(minimum: float | None = None, maximum: float | None = None, *, minimum_open: bool = False,
                   maximum_open: bool = False) -> str:
    """"in (0, 1]", ">= 0", "<= 2" ... (the words of a range)."""
    if minimum is not None and maximum is not None:
        return f"in {'(' if minimum_open else '['}{minimum:g}, {maximum:g}{')' if maximum_open else ']'}"
    if minimum is not None:
        return f"{'>' if minimum_open else '>='} {minimum:g}"
    if maximum is not None:
        return f"{'<' if maximum_open else '<='} {maximum:g}"
    return "finite"


def check_number(name: str, value: Any, minimum: float | None = None, maximum: float | None = None, *,
                 minimum_open: bool = False, maximum_open: bool = False) -> Any:
    """`value` when it is a finite number in the range; otherwise `UserError`
    "NAME must be a finite number RANGE, got VALUE" ("an integer" for int values). None passes
    (an option left out)."""
    if value is None:
        return value
    words = describe_range(minimum, maximum, minimum_open=minimum_open, maximum_open=maximum_open)
    noun = "an integer" if isinstance(value, int) and not isinstance(value, bool) else "a finite number"
    what = noun if words == "finite" else f"{noun} {words}"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise UserError(f"{name} must be {what}, got {value!r}")
    if not math.isfinite(value):
        raise UserError(f"{name} must be {what}, got {value}")
    low = minimum is not None and (value <= minimum if minimum_open else value < minimum)
    high = maximum is not None and (value >= maximum if maximum_open else value > maximum)
    if low or high:
        raise UserError(f"{name} must be {what}, got {value:g}")
    return value


def option_name(param: Any) -> str:
    """The longest spelling of a click parameter (`--max-tokens` rather than `-t`)."""
    opts = list(getattr(param, "opts", None) or [])
    if opts:
        return max(opts, key=len)
    return f"--{str(getattr(param, 'name', 'value')).replace('_', '-')}"


def number_range(minimum: float | None = None, maximum: float | None = None, *, minimum_open: bool = False,
                 maximum_open: bool = False):
    """A typer option callback running `check_number` on the option's value (its name from the
    command line), for every int and float option of the commands."""

    def callback(ctx, param, value):  # untyped: typer passes (context, parameter, value) by position
        if getattr(ctx, "resilient_parsing", False):
            return value
        return check_number(option_name(param), value, minimum, maximum, minimum_open=minimum_open,
                            maximum_open=maximum_open)

    return callback


LEARNING_RATE = dict(minimum=0.0, minimum_open=True, maximum=1.0)
"""Adam's learning rate: in (0, 1]."""
TEMPERATURE = dict(minimum=0.0, maximum=2.0)
"""A sampling temperature: in [0, 2] (OpenAI's range)."""
TIMEOUT = dict(minimum=0.0, minimum_open=True, maximum=86_400.0)
"""Seconds of a request timeout: in (0, 86400] (0 would make the socket non-blocking)."""
PRICE = dict(minimum=0.0)
"""US$ per 1M tokens: >= 0."""
AT_LEAST_ONE = dict(minimum=1)
AT_LEAST_ZERO = dict(minimum=0)


__all__ = ["AT_LEAST_ONE", "AT_LEAST_ZERO", "LEARNING_RATE", "PRICE", "TEMPERATURE", "TIMEOUT", "check_number",
           "describe_range", "number_range", "option_name"]
