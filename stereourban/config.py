"""Typed settings: dataclasses loaded from TOML, checked at load, saved next to outputs.

This module is the machinery only. Each concern declares its own settings dataclass next to
the code that uses it (``RectifyConfig`` in ``stages/rectify.py``, ``VOSettings`` in
``odometry/stereo_vo.py``, ...); ``runner/pipeline.py`` nests them into the pipeline config, one table
per stage. Every key is checked when a file is loaded: an unknown key, a wrong type, a value
outside its declared choices or range is an error naming the file and the key.

Declare a checked field with ``setting``::

    codec: str = setting("h264", choices=("h264", "ffvhuff"), what="codec")
    rate_hz: float = setting(10.0, above=0)
    arrived_steps: list[int] = setting(factory=lambda: [6, 11], pair=True)
"""

from __future__ import annotations

import dataclasses
import difflib
import tomllib
import types
import typing
from pathlib import Path
from typing import Any, Callable

import tomli_w


class ConfigError(ValueError):
    """A config that cannot be used; the message names the file and key."""


def setting(default: Any = dataclasses.MISSING, *, factory: Callable[[], Any] | None = None,
            choices: tuple | None = None, what: str = "value", at_least: float | None = None,
            above: float | None = None, at_most: float | None = None, pair: bool = False,
            multiple_of: int | None = None, size: int | None = None,
            rule: Callable[[Any], str] | None = None, doc: str = "") -> Any:
    """A dataclass field whose value is checked at load (``validate``): ``choices`` (for a list:
    each element), ``at_least`` / ``above`` / ``at_most`` (each element of a list), ``pair``
    (two numbers, low <= high), ``multiple_of``, ``size`` (a list's length), ``rule`` (a
    module-level function returning what is wrong, or ""). ``doc``: the meaning, for a field
    declared in code (``make_dataclass``); elsewhere the comment beside the field says it."""
    meta = {k: v for k, v in dict(choices=choices, what=what, at_least=at_least, above=above, at_most=at_most,
                                  pair=pair, multiple_of=multiple_of, size=size, rule=rule, doc=doc).items()
            if v is not None and v is not False}  # 0 is a bound, not an absent rule
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _type_ok(value: Any, tp: Any) -> bool:
    origin = typing.get_origin(tp)
    if tp is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if origin is list:
        (inner,) = typing.get_args(tp)
        return isinstance(value, list) and all(_type_ok(v, inner) for v in value)
    if origin is dict:
        k, v = typing.get_args(tp)
        return isinstance(value, dict) and all(_type_ok(a, k) and _type_ok(b, v) for a, b in value.items())
    if origin in (typing.Union, types.UnionType):
        return any(_type_ok(value, a) for a in typing.get_args(tp))
    if tp is type(None):
        return value is None
    return isinstance(value, tp)


def _check_value(key: str, value: Any, meta: dict) -> None:
    """Raise ConfigError (naming ``key``) when ``value`` breaks the field's declared rules."""
    items = value if isinstance(value, list) else [value]
    if "choices" in meta:
        bad = [v for v in items if v not in meta["choices"]]
        if bad:
            shown = ", ".join(map(repr, bad)) if isinstance(value, list) else repr(value)
            raise ConfigError(f"{key}: unknown {meta['what']} {shown} (choose from {', '.join(map(str, meta['choices']))})")
    for rule, ok, says in (("at_least", lambda v, b: v >= b, ">="), ("above", lambda v, b: v > b, ">"),
                           ("at_most", lambda v, b: v <= b, "<=")):
        if rule in meta and not all(ok(v, meta[rule]) for v in items):
            raise ConfigError(f"{key} must be {says} {meta[rule]:g}, got {value!r}")
    if meta.get("pair") and (len(value) != 2 or value[0] > value[1]):
        raise ConfigError(f"{key} must be two numbers (low <= high), got {value!r}")
    if "multiple_of" in meta and any(v % meta["multiple_of"] for v in items):
        raise ConfigError(f"{key} must be a multiple of {meta['multiple_of']}, got {value!r}")
    if "size" in meta and len(value) != meta["size"]:
        raise ConfigError(f"{key} must hold {meta['size']} values, got {value!r}")
    wrong = meta["rule"](value) if "rule" in meta else ""
    if wrong:
        raise ConfigError(f"{key} {wrong}, got {value!r}")


def validate(cfg: Any, prefix: str = "") -> None:
    """Check every declared rule of dataclass ``cfg`` and its nested tables (for configs built in
    code; ``from_dict`` runs the same checks while loading)."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            validate(value, f"{prefix}{f.name}.")
        elif f.metadata:
            _check_value(f"{prefix}{f.name}", value, dict(f.metadata))


def from_dict(cls: type, data: dict[str, Any], where: str, prefix: str = "") -> Any:
    """Build dataclass ``cls`` from ``data``, rejecting unknown keys, wrong types and values
    outside a field's declared rules."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: '{prefix.rstrip('.') or '<root>'}' must be a table")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in fields:
            close = difflib.get_close_matches(key, list(fields), n=1)
            hint = f" (did you mean '{prefix}{close[0]}'?)" if close else ""
            raise ConfigError(f"{where}: unknown config key '{prefix}{key}'{hint}")
        tp = hints[key]
        if dataclasses.is_dataclass(tp):
            kwargs[key] = from_dict(tp, value, where, f"{prefix}{key}.")
            continue
        if not _type_ok(value, tp):
            name = getattr(tp, "__name__", str(tp))
            raise ConfigError(f"{where}: '{prefix}{key}' must be {name}, got {value!r}")
        value = float(value) if tp is float else value
        try:
            _check_value(f"{prefix}{key}", value, dict(fields[key].metadata))
        except ConfigError as e:
            raise ConfigError(f"{where}: {e}") from None
        kwargs[key] = value
    return cls(**kwargs)


def to_dict(cfg: Any) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


def load_config(path: str | Path | None, cls: type) -> Any:
    """Load a TOML file into dataclass ``cls``; ``None`` gives the defaults."""
    if path is None:
        return cls()
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read config: {e.strerror}") from None
    return from_dict(cls, raw, str(path))


def dump_config(cfg: Any) -> str:
    return tomli_w.dumps(to_dict(cfg))
