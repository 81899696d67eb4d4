"""One exception type for bad input; the CLI prints it as one line and exits with code 2."""

from __future__ import annotations

from pathlib import Path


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
