"""File names derived from data (an `instr_id`, a scan id): always one plain name inside the output directory."""

from __future__ import annotations

import hashlib
import re

_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]")
MAX_STEM = 100  # characters kept of a long name before its hash


def safe_stem(name: str) -> str:
    """A file-name stem for `name` that cannot leave its directory or make one.

    `name` itself when it is 1 to `MAX_STEM` letters, digits, '_', '.' or '-' and does not start with '.';
    otherwise every other character becomes '_', the result is cut to `MAX_STEM` characters, and '-' plus the
    first 10 hex digits of the sha256 of `name` are appended, so that names differing only in unsafe characters
    still get distinct stems (`a/b` -> `a_b-<hash>`, `../../escape` -> `_.._.._escape-<hash>`).
    """
    if name and len(name) <= MAX_STEM and not name.startswith(".") and not _UNSAFE.search(name):
        return name
    clean = _UNSAFE.sub("_", name)[:MAX_STEM]
    if clean.startswith("."):
        clean = "_" + clean[1:]
    return f"{clean}-{hashlib.sha256(name.encode('utf-8', 'surrogatepass')).hexdigest()[:10]}"


def check_plain_name(name: str, option: str, example: str) -> str:
    """Refuse (InputError naming `option`) a name that an input path is built from (a split, a scan id) unless it
    is a plain file-name part: not empty, no '/', not starting with '.' (no `--split ../x` leaving the folder)."""
    from pipeline.common.errors import InputError

    if not name or "/" in name or "\0" in name or name.startswith("."):
        raise InputError(option, f"expected a name such as {example}, got {name!r}")
    return name
