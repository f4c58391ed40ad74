"""Settings over a config: ``KEY=VALUE`` pairs from the command line, applied by dotted path to
nested frozen dataclasses (``update.velocity_iters=50``), and configs to and from plain dicts (JSON,
checkpoints, cache keys). The world model's and the policy's configs both go through here."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import types
import typing
from collections.abc import Mapping
from typing import Any


def parse_overrides(pairs, example: str) -> dict[str, Any]:
    """``("KEY=VALUE", ...)`` with JSON values (a bare word is a string) -> a dict; ``example`` is a
    valid pair, shown in the error for a malformed one."""
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"invalid setting {pair!r}; allowed: KEY=VALUE, e.g. {example}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def setting_names(config) -> list[str]:
    """Every leaf setting of ``config`` by dotted path, in field order."""
    names = []
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        names += [f"{f.name}.{sub}" for sub in setting_names(value)] if dataclasses.is_dataclass(value) else [f.name]
    return names


def setting(config, path: str):
    """The value at dotted ``path`` of ``config``."""
    for name in path.split("."):
        config = getattr(config, name)
    return config


def differences(config, base) -> dict[str, Any]:
    """The dotted settings whose values in ``config`` differ from ``base``'s (same config class)."""
    return {name: setting(config, name) for name in setting_names(config) if setting(config, name) != setting(base, name)}


def apply_overrides(config, overrides: Mapping[str, Any]):
    """``config`` with each dotted path of ``overrides`` set (``{"update.velocity_iters": 50}``);
    a whole sub-config may be given as one value. A list becomes a tuple where the field holds one."""
    for key, value in overrides.items():
        config = _set(config, key.split("."), value, key)
    return config


def _set(config, path: list[str], value, key: str, prefix: str = ""):
    names = {f.name: f for f in dataclasses.fields(config)}
    head = path[0]
    allowed = ", ".join(prefix + n for n in setting_names(config))
    if head not in names:
        raise ValueError(f"unknown setting {key!r}; allowed: {allowed}")
    current = getattr(config, head)
    if len(path) > 1:
        if not dataclasses.is_dataclass(current):
            raise ValueError(f"unknown setting {key!r}; {prefix + head!r} is one setting; allowed: {allowed}")
        return dataclasses.replace(config, **{head: _set(current, path[1:], value, key, f"{prefix}{head}.")})
    if dataclasses.is_dataclass(current):
        if not isinstance(value, Mapping):
            raise ValueError(f"invalid value {value!r} for {key!r}; allowed: its settings by dotted path, "
                             f"{', '.join(f'{prefix}{head}.{n}' for n in setting_names(current))}")
        return dataclasses.replace(config, **{head: apply_overrides(current, value)})  # over the preset's, not the defaults
    return dataclasses.replace(config, **{head: _checked(value, typing.get_type_hints(type(config))[head], key)})


def _checked(value, hint, key: str):
    """``value`` as the field typed ``hint`` holds it (an int for a float, lists as tuples), or a
    one-line error naming the allowed types."""
    kinds = typing.get_args(hint) if isinstance(hint, types.UnionType) else (hint,)
    if value is None and type(None) in kinds:
        return None
    if bool in kinds and isinstance(value, bool):
        return value
    if int in kinds and isinstance(value, int) and not isinstance(value, bool):
        return value
    if float in kinds and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if str in kinds and isinstance(value, str):
        return value
    if any(typing.get_origin(k) is tuple for k in kinds) and isinstance(value, (list, tuple)):
        return _as_tuples(list(value))
    names = ", ".join("null" if k is type(None) else getattr(k, "__name__", str(k)) for k in kinds)
    raise ValueError(f"invalid value {value!r} for {key!r}; allowed: {names}")


def _as_tuples(value):
    return tuple(_as_tuples(v) for v in value) if isinstance(value, (list, tuple)) else value


def config_to_dict(config) -> dict:
    """A (nested) config dataclass as a plain dict of JSON values."""
    return dataclasses.asdict(config)


def config_from_dict(cls, values: Mapping[str, Any]):
    """``cls`` built from :func:`config_to_dict`'s output (lists back to tuples, sub-configs
    rebuilt); an unknown field is an error naming it."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ValueError(f"{cls.__name__} has no fields {unknown}; allowed: {', '.join(sorted(names))} "
                         "(the config is from another version)")
    kwargs = {}
    for name, value in values.items():
        kind = hints[name]
        kwargs[name] = (config_from_dict(kind, value) if dataclasses.is_dataclass(kind) and isinstance(value, Mapping)
                        else _as_tuples(value))
    return cls(**kwargs)


def config_key(config) -> str:
    """A short stable hash of the config's settings (12 hex digits), for cache folders."""
    text = json.dumps(config_to_dict(config), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:12]
