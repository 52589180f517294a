"""Validated, frozen configuration dataclasses.

Every config in the package is a frozen dataclass whose fields carry a docstring
(the string literal right below the field) and whose ``__post_init__`` validates
every field, so a bad value is rejected at construction, before any work starts,
with a :class:`ConfigError` that names the field and the allowed range.

``Config.from_dict`` builds a config from plain data (JSON, TOML, CLI flags) and
rejects unknown keys, naming the allowed ones; ``to_dict`` is its inverse.
"""

from __future__ import annotations

import dataclasses
import math
import typing
from numbers import Integral, Real
from typing import Any, Iterable, Mapping

import numpy as np

__all__ = [
    "Config",
    "ConfigError",
    "check_bool",
    "check_choice",
    "check_divides",
    "check_finite",
    "check_int",
    "check_nonnegative",
    "check_positive",
    "check_range",
    "check_sequence",
    "periods_ratio",
]


class ConfigError(ValueError):
    """A configuration value is outside its allowed range."""


def _where(owner: str, field: str) -> str:
    return f"{owner}.{field}" if owner else field


def check_bool(owner: str, field: str, value: Any) -> bool:
    """``value`` itself, which must be true or false (not 0 / 1 or a string)."""
    if not isinstance(value, bool):
        raise ConfigError(f"{_where(owner, field)} must be true or false, got {value!r}")
    return value


def check_finite(owner: str, field: str, value: Any, allowed: str = "") -> float:
    """Return ``value`` as a float; reject non-numbers, NaN and infinities (``allowed``: the range, for the message)."""
    if isinstance(value, bool) or not isinstance(value, Real):
        raise ConfigError(f"{_where(owner, field)} must be a finite real number{allowed}, got {value!r}")
    if not math.isfinite(float(value)):
        raise ConfigError(f"{_where(owner, field)} must be finite{allowed}, got {value!r}")
    return float(value)


def check_positive(owner: str, field: str, value: Any) -> float:
    """A finite number > 0."""
    v = check_finite(owner, field, value, " and > 0")
    if not v > 0:
        raise ConfigError(f"{_where(owner, field)} must be > 0 (finite), got {value!r}")
    return v


def check_nonnegative(owner: str, field: str, value: Any) -> float:
    """A finite number >= 0."""
    v = check_finite(owner, field, value, " and >= 0")
    if not v >= 0:
        raise ConfigError(f"{_where(owner, field)} must be >= 0 (finite), got {value!r}")
    return v


def check_range(
    owner: str, field: str, value: Any, lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False
) -> float:
    """A finite number in the interval [lo, hi] (ends open where asked)."""
    interval = f"{'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"
    v = check_finite(owner, field, value, f" in {interval}")
    ok_lo = v > lo if lo_open else v >= lo
    ok_hi = v < hi if hi_open else v <= hi
    if not (ok_lo and ok_hi):
        raise ConfigError(f"{_where(owner, field)} must lie in {interval}, got {value!r}")
    return v


def check_int(owner: str, field: str, value: Any, *, minimum: int = 1) -> int:
    """An integer >= ``minimum`` (bools rejected)."""
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise ConfigError(f"{_where(owner, field)} must be an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise ConfigError(f"{_where(owner, field)} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_sequence(owner: str, field: str, value: Any, form: str) -> tuple:
    """``value`` as a tuple; it must be a list or tuple (a number, string or None is an error; ``form``: e.g.
    (x, y))."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"{_where(owner, field)} must be a list {form}, got {value!r}")
    return tuple(value)


def check_choice(owner: str, field: str, value: Any, choices: Iterable[Any]) -> Any:
    """One of ``choices``."""
    choices = tuple(choices)
    if value not in choices:
        allowed = ", ".join(repr(c) for c in choices)
        raise ConfigError(f"{_where(owner, field)} must be one of {allowed}; got {value!r}")
    return value


def periods_ratio(fast_name: str, fast: float, slow_name: str, slow: float, *, rtol: float = 1e-9) -> int:
    """Return ``slow / fast`` as an integer; reject periods that do not divide exactly.

    Periods are floats (0.01, 0.1, ...), so "exactly" means up to ``rtol``
    relative rounding of their decimal representation.
    """
    ratio = slow / fast
    n = round(ratio)
    if n < 1 or abs(ratio - n) > rtol * max(1.0, ratio):
        raise ConfigError(
            f"{slow_name} = {slow!r} must be a positive integer multiple of {fast_name} = {fast!r} "
            f"(ratio {ratio:.6g} is not an integer)"
        )
    return int(n)


def check_divides(fast_name: str, fast: float, slow_name: str, slow: float) -> int:
    """Alias of :func:`periods_ratio` that reads better at validation sites."""
    return periods_ratio(fast_name, fast, slow_name, slow)


def _coerce(tp: Any, value: Any, where: str = "") -> Any:
    """Turn JSON-ish data into the declared field type (tuples, nested configs); ``where`` names the field.

    A tuple field needs a list (or tuple): a number or a string there is an error naming the field.
    """
    origin = typing.get_origin(tp)
    if isinstance(tp, type) and issubclass(tp, Config) and isinstance(value, Mapping):
        return tp.from_dict(value)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where} must be a list, got {value!r}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        return tuple(_coerce(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value))) + tuple(
            value[len(args):])  # a wrong length is left to the config's own check, which says what it holds
    if origin is typing.Union:
        if type(None) in typing.get_args(tp) and isinstance(value, str) and value.lower() in ("none", "null", "nil"):
            raise ConfigError(f"{where} may be unset, written null (JSON, e.g. --set section.field=null), not the "
                              f"string {value!r}")
        for arg in typing.get_args(tp):
            if arg is type(None) and value is None:
                return None
            if isinstance(arg, type) and issubclass(arg, Config) and isinstance(value, Mapping):
                return arg.from_dict(value)
    if tp is float and isinstance(value, Integral) and not isinstance(value, bool):
        return float(value)
    return value


@dataclasses.dataclass(frozen=True)
class Config:
    """Base class: ``from_dict`` / ``to_dict`` / ``replace`` for frozen configs."""

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls) if f.init)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> "Config":
        """Build from plain data; unknown keys are an error naming the allowed keys."""
        if not isinstance(data, Mapping):
            raise ConfigError(f"{cls.__name__} expects a mapping of field names to values, got {type(data).__name__}")
        allowed = cls.field_names()
        unknown = sorted(set(data) - set(allowed))
        if unknown:
            raise ConfigError(
                f"{cls.__name__}: unknown option(s) {', '.join(map(repr, unknown))}; "
                f"allowed: {', '.join(allowed)}"
            )
        hints = typing.get_type_hints(cls)
        defaults = {f.name: f.default for f in dataclasses.fields(cls)}
        kwargs = {}
        for k, v in data.items():
            if isinstance(defaults.get(k), Config) and isinstance(v, Mapping):
                # A nested config's table changes the fields it names; the others keep the field's default
                # (e.g. ReproduceConfig.rho, whose sizes differ from RhoConfig's own defaults).
                v = {**defaults[k].to_dict(), **v}
            elif isinstance(defaults.get(k), Config) and not isinstance(v, Config):
                nested = type(defaults[k])
                raise ConfigError(
                    f"{cls.__name__}.{k} is a table of {nested.__name__} fields ({', '.join(nested.field_names())}), "
                    f"got {v!r}; set one field with one more dot (e.g. --set SECTION.{k}."
                    f"{nested.field_names()[0]}=VALUE)")
            kwargs[k] = _coerce(hints.get(k, Any), v, f"{cls.__name__}.{k}")
        return cls(**kwargs)

    def to_dict(self) -> dict[str, Any]:
        """Plain, JSON-serializable data (nested configs become dicts, tuples lists)."""

        def plain(v: Any) -> Any:
            if isinstance(v, Config):
                return v.to_dict()
            if isinstance(v, (tuple, list)):
                return [plain(x) for x in v]
            if isinstance(v, np.generic):  # a numpy scalar (np.int64(2), np.float32(1e-3)): JSON needs Python's
                return v.item()
            return v

        return {f.name: plain(getattr(self, f.name)) for f in dataclasses.fields(self) if f.init}

    def replace(self, **changes: Any) -> "Config":
        """A copy with ``changes`` applied (validated again); unknown keys rejected."""
        merged = {**{f: getattr(self, f) for f in self.field_names()}, **changes}
        unknown = sorted(set(changes) - set(self.field_names()))
        if unknown:
            raise ConfigError(
                f"{type(self).__name__}: unknown option(s) {', '.join(map(repr, unknown))}; "
                f"allowed: {', '.join(self.field_names())}"
            )
        return type(self)(**merged)
