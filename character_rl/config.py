"""Typed configuration: dataclasses in, TOML in, TOML-shaped dicts out, presets by name.

Every knob has its default in the dataclass that owns it (EnvConfig, RewardConfig, SafetyConfig,
TD3Config, TrainConfig); this module only turns nested dicts (from TOML) into those dataclasses, with one
clear error for an unknown key or a bad value.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from character_rl.paths import PACKAGE_DIR

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

T = TypeVar("T")
PRESET_DIR = PACKAGE_DIR / "presets"  # shipped in the package: `--preset NAME` works in any install


def _convert(tp: Any, value: Any, where: str) -> Any:
    """``value`` as type ``tp`` (dataclasses, tuples of dataclasses, optionals, scalars)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        members = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _convert(members[0], value, where)
    if dataclasses.is_dataclass(tp):
        cls = typing.cast("type[Any]", tp)  # a type hint: a dataclass type, never an instance
        if isinstance(value, cls):
            return value
        if not isinstance(value, dict):
            raise ValueError(f"{where}: expected a table, got {value!r}")
        return from_dict(cls, value, where)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise ValueError(f"{where}: expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ValueError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp in (int, str, bool) and not isinstance(value, tp):
        raise ValueError(f"{where}: expected {tp.__name__}, got {value!r}")
    if tp is int and isinstance(value, bool):
        raise ValueError(f"{where}: expected int, got {value!r}")
    return value


def from_dict(cls: type[T], data: dict[str, Any], where: str = "config") -> T:
    """Build dataclass ``cls`` from ``data``; unknown keys and bad values give one clear ValueError."""
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(fields)} (a config "
                         "written up to tag experiments-2026-12, commit dc1f3c9, may hold options removed since: "
                         "docs/results.md, 'Tried and not kept')")
    missing = [f.name for f in fields.values() if f.name not in data and f.default is dataclasses.MISSING
               and f.default_factory is dataclasses.MISSING]
    if missing:
        raise ValueError(f"{where}: missing key(s) {missing}; every {cls.__name__} needs them")
    hints = typing.get_type_hints(cls)
    kwargs = {name: _convert(hints[name], value, f"{where}.{name}") for name, value in data.items()}
    try:
        return cls(**kwargs)
    except ValueError as err:  # a check of cls's own naming one of its fields: say where in the file it is
        if str(err).split(":", 1)[0] in fields:
            raise ValueError(f"{where}.{err}") from None
        raise


def to_dict(obj: Any) -> Any:
    """A dataclass as a plain nested dict (TOML/JSON friendly: tuples become lists, None is dropped)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        out = {}
        for f in dataclasses.fields(obj):
            value = to_dict(getattr(obj, f.name))
            if value is not None:
                out[f.name] = value
        return out
    if isinstance(obj, list | tuple):
        return [to_dict(v) for v in obj]
    return obj


def _merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in override.items():
        out[key] = _merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def read_json(path: Path, where: str) -> Any:
    """The JSON document in ``path``; a file that is not JSON is one ValueError naming ``where``."""
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise ValueError(f"{where}: {path} is not valid JSON ({err})") from None


def read_toml(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A TOML file as a dict; clear error when missing or malformed."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"config: file not found: {path}")
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"config: {path} is not valid TOML ({exc})") from exc


def preset_path(name: str) -> Path:
    """The TOML file of a named preset (``quick``, ``paper``: the files of ``character_rl/presets/``)."""
    known = sorted(p.stem for p in PRESET_DIR.glob("*.toml"))
    if name not in known:
        raise ValueError(f"preset: unknown preset {name!r}; known presets: {', '.join(known)}")
    return PRESET_DIR / f"{name}.toml"


def load_config(cls: type[T], preset: str | None = None, file: str | os.PathLike[str] | None = None,
                base: dict[str, Any] | None = None) -> T:
    """A ``cls`` from a preset (TOML) or from ``base`` (a config as a dict), overridden key by key by ``file``."""
    if preset and base is not None:
        raise ValueError("preset: give a preset or a base config, not both")
    data: dict[str, Any] = base if base is not None else (read_toml(preset_path(preset)) if preset else {})
    if file:
        data = _merge(data, read_toml(file))
    return from_dict(cls, data)
