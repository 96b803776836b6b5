"""Strict loading of typed dataclass configs from YAML mappings and `--set a.b=value` overrides.

Generic over any dataclass tree: experiment configs use it, and so do the sweep and pipeline
spec parsers. An unknown key, a wrong type or an out-of-range value raises a `ConfigError`
naming the source (a file or `--set`), the dotted key and, for unknown keys, the nearest valid
key. A section may accept registered extension sub-sections (platform.config.sections).
"""

from __future__ import annotations

import dataclasses
import difflib
import re
import types
import typing
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import yaml

from platform.config.sections import extension_sections
from platform.paths import resolve_path

Layer = tuple[str, dict]  # (source named in errors, nested mapping of updates)


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader with YAML 1.2 floats: `1e-4` is a number, not the string '1e-4'."""


# YAML 1.1 (PyYAML) wants a dot in an exponent float, so `lr: 1e-4` would be text
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float", re.compile(r"^[-+]?[0-9][0-9_]*(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"))


def load_yaml(text: str) -> Any:
    """Parse YAML text safely (no tags), reading `1e-4` as a float as YAML 1.2 does."""
    return yaml.load(text, Loader=_Loader)  # a SafeLoader subclass: no tags, no objects


class ConfigError(ValueError):
    """A config problem, phrased for the person who wrote the config."""


def suggest(key: str, valid: Iterable[str]) -> str:
    """`; did you mean 'x'? (valid: ...)` for an unknown `key`, or '' when nothing is valid."""
    valid = list(valid)
    close = difflib.get_close_matches(key, valid, n=1, cutoff=0.0)
    options = ", ".join(sorted(valid))
    return f"; did you mean {close[0]!r}? (valid: {options})" if close else ""


def coerce(value: Any, tp: Any, key: str, source: str) -> Any:
    """Check `value` against the annotation `tp`; return it converted (list -> tuple, int -> float)."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return coerce(value, arg, key, source)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError(errors[0])
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise _type_error(value, tp, key, source)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce(v, args[0], key, source) for v in value)
        if len(value) != len(args):
            raise ConfigError(
                f"{source}: key '{key}' needs {len(args)} values, got {len(value)}: {value!r}"
            )
        return tuple(coerce(v, a, key, source) for v, a in zip(value, args, strict=True))
    if origin is list:
        (arg,) = typing.get_args(tp) or (Any,)
        if not isinstance(value, list | tuple):
            raise _type_error(value, tp, key, source)
        return [coerce(v, arg, key, source) for v in value]
    if origin is dict or tp is Any:
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise _type_error(value, tp, key, source)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _type_error(value, tp, key, source)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise _type_error(value, tp, key, source)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise _type_error(value, tp, key, source)
        return value
    raise ConfigError(f"{source}: key '{key}' has an unsupported type {tp!r}")


def _type_error(value: Any, tp: Any, key: str, source: str) -> ConfigError:
    name = getattr(tp, "__name__", str(tp))
    return ConfigError(
        f"{source}: key '{key}' expects {name}, got {type(value).__name__} {value!r}"
    )


def merge(obj: Any, updates: dict, source: str, prefix: str = "",
          origins: dict[str, str] | None = None) -> Any:
    """Apply a nested dict of updates to dataclass `obj`, strictly; return a new instance.

    `origins` records which source set each dotted key, so a validation error raised by a
    dataclass's `__post_init__` names the file or `--set` that gave the offending value.
    """
    origins = {} if origins is None else origins
    if not isinstance(updates, dict):
        raise ConfigError(
            f"{source}: key '{prefix.rstrip('.')}' expects a mapping, got {updates!r}"
        )
    hints = typing.get_type_hints(type(obj))
    names = [f.name for f in dataclasses.fields(obj) if f.name != "ext"]
    extra = extension_sections(type(obj))
    kwargs = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj) if f.init}
    for key, value in updates.items():
        dotted = prefix + str(key)
        if key in extra:  # a registered extension section: typed like any other section
            ext = dict(kwargs["ext"])
            ext[key] = merge(ext.get(key) or extra[key](), value, source, dotted + ".", origins)
            kwargs["ext"] = ext
            continue
        if key not in names:
            valid = [prefix + n for n in names + list(extra)]
            raise ConfigError(f"{source}: unknown key '{dotted}'{suggest(dotted, valid)}")
        current = kwargs[key]
        if dataclasses.is_dataclass(current) and not isinstance(current, type):
            kwargs[key] = merge(current, value, source, dotted + ".", origins)
        else:
            kwargs[key] = coerce(value, hints[key], dotted, source)
            origins[dotted] = source
    return _rebuild(type(obj), kwargs, prefix, origins)


def _rebuild(cls: type, kwargs: dict, prefix: str, origins: dict[str, str]) -> Any:
    try:
        return cls(**kwargs)
    except ValueError as err:
        if isinstance(err, ConfigError):
            raise
        culprit = _culprit(str(err), kwargs, prefix, origins)
        raise ConfigError(f"{origins.get(culprit, 'defaults')}: invalid value for '{culprit}': {err}") from err


def _culprit(message: str, kwargs: dict, prefix: str, origins: dict[str, str]) -> str:
    """The dotted key a validation message is about (the field it names, else the last set)."""
    named = [k for k in kwargs if k in message]
    if named:
        return prefix + max(named, key=len)
    mine = [k for k in origins if k.startswith(prefix)]
    return mine[-1] if mine else prefix.rstrip(".")


def parse_overrides(items: list[str]) -> list[tuple[str, Any]]:
    """`["a.b=1", ...]` -> `[("a.b", 1), ...]`, values parsed as YAML scalars/lists."""
    out = []
    for item in items:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected key=value, e.g. model.mgf.mask_ratio=0.5")
        key, raw = item.split("=", 1)
        try:
            value = load_yaml(raw) if raw != "" else ""
        except yaml.YAMLError as err:
            raise ConfigError(f"--set {item!r}: value is not valid YAML: {err}") from err
        out.append((key.strip(), value))
    return out


def nest(dotted: str, value: Any) -> dict:
    """`("a.b.c", 1)` -> `{"a": {"b": {"c": 1}}}`."""
    out: dict = {}
    node = out
    parts = dotted.split(".")
    for part in parts[:-1]:
        node = node.setdefault(part, {})
    node[parts[-1]] = value
    return out


def read_yaml(path: str | Path) -> dict:
    """Read a YAML mapping, with errors that name the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        data = load_yaml(path.read_text())
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML: {err}") from err
    if data is None:  # an empty file meaning "all defaults" hid a wrong or truncated path
        raise ConfigError(f"{path}: the file is empty (or only comments); expected a mapping of "
                          "settings, e.g. 'name: my_run'")
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return data


def override_layers(items: list[str]) -> list[Layer]:
    """`--set key=value` items as (source, nested dict) config layers."""
    return [(f"--set {k}", nest(k, v)) for k, v in parse_overrides(items)]


def mapping_layers(source: str, mapping: dict[str, Any]) -> list[Layer]:
    """A flat `{dotted.key: value}` mapping (a pipeline's or a stage's `set:`) as layers."""
    return [(f"{source}.{key}", nest(key, value)) for key, value in mapping.items()]


def config_layers(path: str | Path | None, overrides: list[str] | None = None,
                  *extra: list[Layer]) -> list[Layer]:
    """The layers of one config: the file (relative to the repo root), `extra`, then `--set`."""
    layers: list[Layer] = []
    if path is not None:
        layers.append((str(path), read_yaml(resolve_path(path))))
    for more in extra:
        layers += more
    return layers + override_layers(overrides or [])


def to_dict(cfg: Any) -> dict:
    """A plain nested dict of a config (tuples as lists; extension sections as sections)."""

    def convert(value: Any) -> Any:
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            out = {}
            for f in dataclasses.fields(value):
                if f.name == "ext":
                    out.update({k: convert(v) for k, v in value.ext.items()})
                else:
                    out[f.name] = convert(getattr(value, f.name))
            return out
        if isinstance(value, tuple | list):
            return [convert(v) for v in value]
        return value

    return convert(cfg)


def flatten(data: dict, prefix: str = "") -> dict[str, Any]:
    """`{"a": {"b": 1}}` -> `{"a.b": 1}`."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, dict):
            out.update(flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out
