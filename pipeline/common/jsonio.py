"""Reading JSON inputs with one-line errors, and writing JSON outputs atomically, to regular files only."""

from __future__ import annotations

import json
import os
import stat
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from pipeline.common.errors import InputError


def check_input_file(path: str | Path, expected: str = "a regular file") -> Path:
    """Refuse (InputError, one line) an input that is missing or not a regular file after following symlinks: a
    FIFO would block the read forever and a device such as /dev/zero never ends."""
    path = Path(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise InputError(path, "file not found") from None
    except OSError as e:
        raise InputError(path, f"cannot read file ({e.strerror})") from None
    if stat.S_ISDIR(st.st_mode):
        raise InputError(path, f"expected {expected}, found a directory")
    if not stat.S_ISREG(st.st_mode):
        raise InputError(path, f"expected {expected}, found a FIFO, socket or device")
    return path


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    obj = dict(pairs)
    if len(obj) != len(pairs):
        seen: set[str] = set()
        dup = next(k for k, _ in pairs if k in seen or seen.add(k))
        raise ValueError(f"duplicate key {dup!r} in one object")
    return obj


def read_json(path: str | Path, *, nonfinite: bool = False, pairs_hook: Callable | None = None) -> Any:
    """Parse a strict JSON file into Python values, or raise one InputError naming the file: missing, not a regular
    file, not UTF-8 (a UTF-8 byte-order mark is allowed), invalid JSON, NaN or Infinity, a key repeated in one
    object (Python would keep the last silently), nesting too deep or an integer too long to parse.

    For a checker that reports such values per record instead: `nonfinite` parses NaN and Infinity to floats, and
    `pairs_hook` (an `object_pairs_hook`) replaces the refusal of repeated keys."""
    path = check_input_file(path, "a JSON file")
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise InputError(path, f"cannot read file ({e.strerror})") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise InputError(path, f"not UTF-8 text (byte {e.start})") from None
    try:
        constant = float if nonfinite else _no_constant
        return json.loads(text, parse_constant=constant, object_pairs_hook=pairs_hook or _unique_keys)
    except json.JSONDecodeError as e:
        raise InputError(path, f"invalid JSON at line {e.lineno} column {e.colno}: {e.msg}") from None
    except RecursionError:
        raise InputError(path, "invalid JSON: nested too deeply to parse") from None
    except ValueError as e:  # NaN/Infinity, a repeated key, an integer over Python's digit limit
        raise InputError(path, f"invalid JSON: {e}") from None


def check_output_file(
    path: str | Path, inputs: Iterable[str | Path | None] = (), input_dirs: Iterable[str | Path | None] = ()
) -> None:
    """Refuse (InputError, one line) an output file that writing would break: a symlink, an existing entry that is
    not a regular file (a directory, a device such as /dev/null, a FIFO), the same file as one of `inputs`, or a
    path inside one of `input_dirs`. An absent path or an existing regular file passes."""
    path = Path(path)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        st = None
    if st is not None and stat.S_ISLNK(st.st_mode):
        raise InputError(path, "is a symlink; expected a regular file or a new path to write")
    if st is not None and not stat.S_ISREG(st.st_mode):
        raise InputError(path, "exists and is not a regular file; expected a regular file or a new path to write")
    o = path.resolve()
    for src in (Path(p) for p in inputs if p is not None):
        if src.resolve() == o or (st is not None and src.exists() and os.path.samefile(src, path)):
            raise InputError(path, f"is the input {src}; write the output to another file")
    for d in (Path(p) for p in input_dirs if p is not None):
        if d.resolve() in o.parents:
            raise InputError(path, f"is inside the input directory {d}; write the output outside it")


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write to a temp file in the same directory, fsync, then rename: readers never see half a file. Only a new
    path or an existing regular file is replaced (`check_output_file`), never a symlink, a device or a FIFO."""
    path = Path(path)
    check_output_file(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_json(path: str | Path, obj: Any, *, indent: int | None = 2) -> None:
    """JSON with sorted-free, stable formatting (insertion order kept) written atomically."""
    text = json.dumps(obj, indent=indent, ensure_ascii=False)
    atomic_write_bytes(path, (text + "\n").encode("utf-8"))
