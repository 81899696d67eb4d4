"""Typed configs from JSON presets and `--set` overrides: the frozen dataclass is the only source of defaults.

A preset file holds a diff: fields of the dataclass (nested dataclasses as nested objects) plus two meta keys,
`"base"` (a preset name or a path; the diff applies on top of it, else on top of the defaults) and `"about"`
(one line for the reader). `load(cls, preset, overrides)` is the one way a config is built from files; an
unknown key, a wrong type or a value `__post_init__` refuses is an `InputError` naming the file (or the
`--set` option) and the field.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

from pipeline.common.errors import InputError
from pipeline.common.jsonio import read_json

MANIFESTS = Path(__file__).resolve().parents[2] / "manifests"
META_KEYS = ("base", "about")
C = TypeVar("C")


def preset_path(preset: str | Path, prefix: str, relative_to: Path = MANIFESTS) -> Path:
    """A preset name ("demo" -> manifests/<prefix>_demo.json) or a path to a JSON file."""
    text = str(preset)
    if text.endswith(".json") or "/" in text:
        path = Path(text)
        return path if path.is_absolute() or relative_to == MANIFESTS else relative_to / path
    path = MANIFESTS / f"{prefix}_{text}.json"
    if not path.is_file():
        have = ", ".join(sorted(p.stem.removeprefix(prefix + "_") for p in MANIFESTS.glob(f"{prefix}_*.json")))
        raise InputError(path, f"no preset {text!r} (presets: {have}; or give a JSON path)")
    return path


def read_preset(preset: str | Path, prefix: str) -> tuple[dict[str, Any], list[tuple[str, Path]]]:
    """The merged diff of a preset and its chain of bases, and which file set each top-level key."""
    chain: list[Path] = []
    path = preset_path(preset, prefix)
    while True:
        if path.resolve() in [p.resolve() for p in chain]:
            cycle = " -> ".join(str(p) for p in (*chain, path))
            raise InputError(chain[0], f"its bases form a cycle ({cycle})", field="base")
        data = read_json(path)
        if not isinstance(data, dict):
            raise InputError(path, "expected a JSON object of config fields")
        chain.append(path)
        base = data.get("base")
        if base is None:
            break
        if not isinstance(base, str) or not base:
            raise InputError(path, f"expected a preset name or a JSON path, got {base!r}", field="base")
        path = preset_path(base, prefix, relative_to=path.parent)
    merged: dict[str, Any] = {}
    origin: list[tuple[str, Path]] = []
    for path in reversed(chain):  # the base first, each diff on top
        data = {k: v for k, v in read_json(path).items() if k not in META_KEYS}
        merged = _merge(merged, data)
        origin.extend((key, path) for key in data)
    return merged, origin


def _merge(base: dict[str, Any], diff: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in diff.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def load(
    cls: type[C],
    preset: str | Path | None,
    overrides: Mapping[str, Any] | None = None,
    *,
    prefix: str = "",
    flags: Mapping[str, Any] | None = None,
) -> C:
    """`cls` from its defaults, then the preset's chain of diffs (None: none), then `overrides` (a `parse_sets`
    result, named `--set <field>` in errors), then `flags` (top-level fields given as named options `--<field>`)."""
    data, origin = read_preset(preset, prefix) if preset is not None else ({}, [])
    sources = {key: path for key, path in origin}  # the last file that set each key
    where = str(preset_path(preset, prefix)) if preset is not None else cls.__name__
    overrides, flags = dict(overrides or {}), dict(flags or {})

    def source(field: str) -> str:
        if field in flags:
            return "--" + field.replace("_", "-")
        if _has_path(overrides, field):
            return f"--set {field}"
        return str(sources.get(field.split(".")[0], where))

    return build(cls, _merge(_merge(data, overrides), flags), source)


def _has_path(tree: Mapping[str, Any], dotted: str) -> bool:
    node: Any = tree
    for part in dotted.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return False
        node = node[part]
    return True


def _check_keys(cls: type, data: Mapping[str, Any], source, prefix: str = "") -> None:
    fields = [f.name for f in dataclasses.fields(cls)]
    hints = typing.get_type_hints(cls)
    for key, value in data.items():
        name = prefix + key
        if key not in fields:
            raise _named(source, name, f"unknown field ({cls.__name__} has: {', '.join(fields)})")
        sub = hints[key]
        if dataclasses.is_dataclass(sub):
            if not isinstance(value, Mapping):
                raise _named(source, name, f"expected an object of {sub.__name__} fields")
            _check_keys(sub, value, source, prefix=name + ".")


def build(cls: type[C], data: Mapping[str, Any], source=lambda field: "config", prefix: str = "") -> C:
    """`cls(**data)` with nested dataclasses built from objects, JSON lists made tuples, and every refusal an
    InputError naming `source(dotted field)` (a file, or the `--set` option that gave the value)."""
    _check_keys(cls, data, source, prefix)
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        sub = hints[key]
        if dataclasses.is_dataclass(sub):
            value = build(sub, value, source, prefix=f"{prefix}{key}.")
        elif isinstance(value, list) and typing.get_origin(sub) is tuple:
            value = tuple(value)
        kwargs[key] = value
    try:
        return cls(**kwargs)
    except InputError as e:
        if e.field is None:  # not about a field of ours (e.g. an environment variable a default reads)
            raise
        raise _named(source, prefix + e.field, e.what) from None


def _named(source, field: str, what: str) -> InputError:
    where = source(field)
    return InputError(where, what, field=None if where.startswith("--") else field)


def to_dict(cfg: Any) -> dict[str, Any]:
    """The JSON form of a config: `dataclasses.asdict` with tuples as lists (what `build` reads back)."""
    return json.loads(json.dumps(dataclasses.asdict(cfg)))


def override(cfg: C, changes: Mapping[str, Any]) -> C:
    """A copy of `cfg` with `changes` (nested objects for nested dataclasses), validated as `build` does."""
    return build(type(cfg), _merge(to_dict(cfg), changes), lambda field: type(cfg).__name__)


def parse_sets(cls: type, items: Sequence[str]) -> dict[str, Any]:
    """`["policy.match_bins=8", "lr=1e-4"]` -> `{"policy": {"match_bins": 8}, "lr": 0.0001}`, each value typed
    by its dataclass field (int, float, bool, str, optional, tuple of str as a comma list)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise InputError(f"--set {item}", "expected key=value, e.g. --set policy.match_bins=8")
        owner, node = cls, out
        parts = key.split(".")
        for i, part in enumerate(parts):
            fields = [f.name for f in dataclasses.fields(owner)]
            if part not in fields:
                raise InputError(f"--set {key}", f"unknown field ({owner.__name__} has: {', '.join(fields)})")
            hint = typing.get_type_hints(owner)[part]
            if i < len(parts) - 1:
                if not dataclasses.is_dataclass(hint):
                    raise InputError(f"--set {key}", f"{'.'.join(parts[: i + 1])} is not a group of fields")
                owner, node = hint, node.setdefault(part, {})
            elif dataclasses.is_dataclass(hint):
                raise InputError(f"--set {key}", f"is a group of fields; set one of them, e.g. {key}.<field>=...")
            else:
                if part in node:  # a second value for one field is a typo more often than an override
                    raise InputError(f"--set {key}", "is given twice; give each field once")
                node[part] = _parse_value(hint, text.strip(), f"--set {key}")
    return out


def _parse_value(hint: Any, text: str, where: str) -> Any:
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        if text.lower() in ("none", "null", "") and type(None) in args:
            return None
        return _parse_value(next(a for a in args if a is not type(None)), text, where)
    if typing.get_origin(hint) is tuple:
        return tuple(x.strip() for x in text.split(",") if x.strip())
    if hint is bool:
        low = text.lower()
        if low in ("true", "1", "yes", "on"):
            return True
        if low in ("false", "0", "no", "off"):
            return False
        raise InputError(where, f"expected true or false, got {text!r}")
    if hint is int:
        try:
            return int(text)
        except ValueError:
            raise InputError(where, f"expected an int, got {text!r}") from None
    if hint is Path:
        return Path(text)
    if hint is float:
        try:
            return float(text)
        except ValueError:
            raise InputError(where, f"expected a number, got {text!r}") from None
    return text


def field_docs(cls: type) -> list[tuple[str, str, str]]:
    """(name, default as JSON, comment) of every field, nested dataclasses dotted: what docs/training.md lists.
    The comment is the source's: the `# ...` lines directly above the field and the one at its end."""
    import inspect

    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    out: list[tuple[str, str, str]] = []
    above: list[str] = []
    for line in inspect.getsource(cls).splitlines()[1:]:
        stripped = line.strip()
        if stripped.startswith("#"):
            above.append(stripped.lstrip("#").strip())
            continue
        name = stripped.split(":")[0].strip()
        if name in fields and line.startswith("    ") and not line.startswith("     "):
            inline = stripped.split("  # ", 1)[1] if "  # " in stripped else ""
            comment = " ".join([*above, inline]).strip()
            if dataclasses.is_dataclass(hints[name]):
                out.extend((f"{name}.{n}", d, c) for n, d, c in field_docs(hints[name]))
            else:
                out.append((name, _default(fields[name]), comment))
        above = []
    return out


def _default(f: dataclasses.Field) -> str:
    if f.default is not dataclasses.MISSING:
        value = f.default
    elif f.default_factory is not dataclasses.MISSING:  # machine-dependent (e.g. bf16_is_fast): name the rule
        return f"{f.default_factory.__name__}()"
    else:
        return "(required)"
    return json.dumps(list(value) if isinstance(value, tuple) else value if not isinstance(value, Path) else str(value))


def from_cli(cls: type[C], sets: Sequence[str] | None, preset: str | None = None, prefix: str = "", **flags) -> C:
    """`load` for a command: `--set` strings, and the named options given (None = not given)."""
    flags = {k: v for k, v in flags.items() if v is not None}
    overrides = parse_sets(cls, sets or [])
    for key in overrides:
        if key in flags:  # the option would win without a word
            raise InputError(f"--set {key}", f"is the option --{key.replace('_', '-')}; give it there, once")
    return load(cls, preset, overrides, prefix=prefix, flags=flags)
