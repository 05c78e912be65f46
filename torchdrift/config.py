"""Settings as dataclasses, loaded from mappings or TOML files.

Every settings dataclass in torchdrift has documented defaults (the paper's values
where the paper gives one; where torchdrift departs from it, e.g. the closed loop's
real-time ADMM budget or the curvature preview, the field's docstring says so).
:func:`from_mapping` builds one (recursively, for nested dataclasses) from a plain
mapping and rejects unknown keys and values of the wrong type with a
:class:`~torchdrift.errors.ConfigError` that names the full dotted key.
"""

from __future__ import annotations

import dataclasses
import sys
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

from torchdrift.errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

T = TypeVar("T")


def from_mapping(cls: type[T], data: Mapping[str, Any], prefix: str = "",
                 base: T | None = None) -> T:
    """Build the dataclass ``cls`` from ``data``, recursing into nested dataclasses.

    Args:
        cls: A dataclass type.
        data: Mapping of field names to values; missing fields keep the values of
            ``base`` (or the defaults). A nested section overrides the enclosing field's
            default instance, so e.g. ``[admm]`` keeps defaults chosen by the parent. An
            optional setting (one that may be ``None``) is switched off by ``"none"``.
        prefix: Dotted path of ``data`` inside a larger config (for error messages).
        base: Instance whose values the missing fields keep.

    Returns:
        An instance of ``cls``; its ``__post_init__`` validation runs as usual.

    Raises:
        ConfigError: ``data`` names a key that ``cls`` does not have, a nested
            section is not a table, or a value is rejected by the dataclass.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"config section '{prefix or cls.__name__}' must be a table")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    base = base if base is not None else _default_instance(cls)
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        if key not in fields:
            known = ", ".join(sorted(fields))
            raise ConfigError(f"unknown config key '{dotted}' (known keys here: {known})")
        hint = hints[key]
        if dataclasses.is_dataclass(hint):
            nested_base = getattr(base, key) if base is not None else None
            kwargs[key] = from_mapping(hint, value, prefix=f"{dotted}.", base=nested_base)
        else:
            if value == "none" and not _matches(value, hint) and _matches(None, hint):
                value = None                   # TOML has no null: "none" turns an option off
            _check_type(dotted, value, hint)
            kwargs[key] = tuple(value) if isinstance(value, list) else value
    try:
        return dataclasses.replace(base, **kwargs) if base is not None else cls(**kwargs)
    except ConfigError:
        raise
    except (ValueError, TypeError) as exc:
        section = prefix or cls.__name__
        raise ConfigError(f"invalid value in config section '{section}': {exc}") from exc


_TYPE_NAMES = {float: "a number", int: "an integer", bool: "true or false", str: "a string"}


def _matches(value: Any, hint: Any) -> bool:
    """Whether a TOML value fits the field annotation ``hint``."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_matches(value, h) for h in typing.get_args(hint))
    if hint is type(None):
        return value is None
    if origin is tuple:
        args = typing.get_args(hint)
        item = args[0] if args else Any
        return isinstance(value, list | tuple) and all(_matches(v, item) for v in value)
    if hint is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint in (bool, str):
        return isinstance(value, hint)
    return True                                          # anything else: the dataclass checks


def _describe(hint: Any) -> str:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(h) for h in typing.get_args(hint))
    if hint is type(None):
        return '"none"'
    if origin is tuple:
        return f"a list of {_describe(typing.get_args(hint)[0]).removeprefix('a ')}s"
    return _TYPE_NAMES.get(hint, getattr(hint, "__name__", str(hint)))


def _check_type(dotted: str, value: Any, hint: Any) -> None:
    if not _matches(value, hint):
        raise ConfigError(f"config key '{dotted}' must be {_describe(hint)}, "
                          f"got {value!r} ({type(value).__name__})")


def _default_instance(cls):
    """``cls()`` when every field has a default, else ``None``."""
    try:
        return cls()
    except TypeError:
        return None


def read_toml(path: str | Path) -> dict[str, Any]:
    """The mapping in the TOML file at ``path``.

    Raises:
        ConfigError: The file is missing or is not valid TOML.
    """
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError as exc:
        raise ConfigError(f"config file not found: {path}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path} is not valid TOML: {exc}") from exc


def read_tomls(paths) -> dict[str, Any]:
    """The TOML files at ``paths`` merged in order: a later file's keys replace an earlier
    one's, tables merged key by key (``--config base.toml --config tweak.toml``).

    Raises:
        ConfigError: A file is missing or is not valid TOML.
    """
    merged: dict[str, Any] = {}
    for path in paths:
        _merge_into(merged, read_toml(path))
    return merged


def _merge_into(data: dict, update: Mapping) -> None:
    for key, value in update.items():
        if isinstance(value, Mapping) and isinstance(data.get(key), dict):
            _merge_into(data[key], value)
        else:
            data[key] = value


def load_toml(cls: type[T], path: str | Path) -> T:
    """Load the dataclass ``cls`` from the TOML file at ``path``.

    Raises:
        ConfigError: The file is missing, is not valid TOML, or names an unknown key.
    """
    return from_mapping(cls, read_toml(path))
