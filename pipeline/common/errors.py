"""One exception type for bad input; the CLI prints it as one line and exits with code 2."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any


class InputError(Exception):
    """A file, record or field that is not what navgpt2 expects.

    The message names the file, the record (an index, an instr_id, a viewpoint) and the field, then says what
    was expected, so that a user can fix the input without reading a traceback.
    """

    def __init__(
        self,
        path: str | Path,
        what: str,
        *,
        record: str | int | None = None,
        field: str | None = None,
    ) -> None:
        self.path = str(path)
        self.what = what
        self.record = record
        self.field = field
        parts = [self.path]
        if record is not None:
            parts.append(f"record {record}")
        if field is not None:
            parts.append(f"field '{field}'")
        super().__init__(": ".join(parts) + ": " + " ".join(what.split()))


INT_MAX = 2**63 - 1  # torch and numpy take counts and seeds as int64: a larger one overflows deep inside them


def check_int(value: Any, where: str | Path, field: str, minimum: int) -> None:
    """Raise the one-line InputError for config `field` of `where` unless `value` is an int in [`minimum`,
    `INT_MAX`]."""
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        expected = "a positive int" if minimum == 1 else f"an int >= {minimum}"
        raise InputError(where, f"expected {expected}, got {value!r}", field=field)
    if value > INT_MAX:
        raise InputError(where, f"expected an int <= 2**63 - 1, got {value}", field=field)


def check_bool(value: Any, where: str | Path, field: str) -> None:
    """Raise the one-line InputError for config `field` of `where` unless `value` is true or false (not 0 or 1)."""
    if not isinstance(value, bool):
        raise InputError(where, f"expected true or false, got {value!r}", field=field)


def check_number(
    value: Any,
    where: str | Path,
    field: str,
    expected: str,
    low: float = 0.0,
    high: float = math.inf,
    *,
    low_open: bool = False,
    high_open: bool = False,
) -> None:
    """Raise the one-line InputError for config `field` of `where` unless `value` is a finite real in the interval.

    NaN and infinities are refused (no learning rate or weight means them); so is a bool (an int subclass).
    """
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if ok:
        ok = (low < value if low_open else low <= value) and (value < high if high_open else value <= high)
    if not ok:
        raise InputError(where, f"expected {expected}, got {value!r}", field=field)


def error_line(e: InputError | OSError) -> str:
    """The one line a command prints for a bad input or an OS error: `<file>: <what>`."""
    if isinstance(e, InputError):
        return str(e)
    return f"{e.filename or 'output'}: {e.strerror or e}"


def command_boundary(fn):
    """Run a command under the numerics `NAVGPT2_NUMERICS` asks for, with INFO logging on stderr; an InputError or OS error (unwritable dir, full disk) becomes
    `error: <file>: <what>` on stderr and exit code 2, never a traceback. The writes before it were atomic, so
    nothing is half-written."""
    import functools
    import logging
    import sys

    @functools.wraps(fn)
    def run(*args, **kwargs):
        from pipeline.common import numerics

        logging.basicConfig(level=logging.INFO, format="%(message)s", stream=sys.stderr)
        try:
            numerics.apply()  # before anything loads torch (`pipeline.common.numerics`)
            return fn(*args, **kwargs)
        except (InputError, OSError) as e:
            print(f"error: {error_line(e)}", file=sys.stderr)
            raise SystemExit(2) from None

    return run
