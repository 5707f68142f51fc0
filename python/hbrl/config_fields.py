"""The config's fields: coercion of TOML and keyword values to the declared types, the checks
whose messages start with the field's name, the accepted ranges, and `_Section`, the behaviour
the config sections share (presets, ``from_dict``, ``replace``, ``to_dict``).

Below `hbrl.env_config` and `hbrl.config`; imports nothing from hbrl but `hbrl.errors`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import fields
from typing import Any, ClassVar, TypeVar

import numpy as np

from hbrl.errors import ConfigError

__all__ = ["MAX_LENGTH", "MAX_PARAM", "MAX_SCALED_REWARD", "MIN_LENGTH", "MIN_PARAM"]


#: Accepted ranges (docs/model.md, "Accepted ranges"): lengths in metres, other real parameters.
MIN_LENGTH, MAX_LENGTH = 1e-6, 1e12
MIN_PARAM, MAX_PARAM = 1e-12, 1e12
MAX_SCALED_REWARD = 1e38  #: bound on a learner's scaled reward (float32 replay buffer: 3.4e38)

T = TypeVar("T", bound="_Section")


class _Section:
    """Shared behaviour of the config dataclasses: typed coercion, presets, overrides."""

    _presets: ClassVar[dict[str, dict[str, Any]]] = {}
    _section: ClassVar[str] = ""

    def __post_init__(self) -> None:
        for f in fields(self):  # type: ignore[arg-type]  # mixin: self is a dataclass instance at run time, unknown to the mixin's type
            object.__setattr__(self, f.name, self._coerce_field(f, getattr(self, f.name)))
        self.validate()

    def _coerce_field(self, f: dataclasses.Field[Any], value: Any) -> Any:
        """``value`` coerced to the field's declared type (`_coerce`), or ConfigError."""
        return _coerce(self._section, f, value)

    def validate(self) -> None:  # pragma: no cover - overridden
        pass

    @classmethod
    def preset(cls: type[T], name: str = "paper", **overrides: Any) -> T:
        """The named preset (``"paper"`` or ``"small"``) with keyword overrides."""
        if name not in cls._presets:
            raise ConfigError(f"preset: unknown preset {name!r} (choose from {sorted(cls._presets)})")
        return cls.from_dict({**cls._presets[name], **overrides})

    @classmethod
    def from_dict(cls: type[T], values: dict[str, Any], where: str = "") -> T:
        names = {f.name for f in fields(cls)}  # type: ignore[arg-type]  # mixin: cls is a dataclass at run time, unknown to the mixin's type
        for key in values:
            if key not in names:
                hint = _closest(key, names)
                raise ConfigError(
                    f"{_dotted(cls._section, key)}: unknown field{where}"
                    + (f" (did you mean {hint!r}?)" if hint else "")
                )
        return cls(**values)

    def replace(self: T, **changes: Any) -> T:
        return type(self).from_dict({**self.to_dict(), **changes})

    def to_dict(self) -> dict[str, Any]:
        out = {}
        for f in fields(self):  # type: ignore[arg-type]  # mixin: self is a dataclass instance at run time, unknown to the mixin's type
            v = getattr(self, f.name)
            out[f.name] = list(map(list, v)) if f.name == "subregions" else (
                list(v) if isinstance(v, tuple) else v
            )
        return out


# -- helpers ------------------------------------------------------------------------------------

def _dotted(section: str, name: str) -> str:
    return f"{section}.{name}" if section else name


def _check(section: str, name: str, ok: bool, msg: str) -> None:
    if not ok:
        raise ConfigError(f"{_dotted(section, name)}: {msg}")


def _choice(section: str, name: str, value: str, allowed: tuple[str, ...]) -> None:
    _check(section, name, value in allowed,
           f"must be one of {', '.join(map(repr, allowed))}, got {value!r}")


def _closest(key: str, names: set[str]) -> str | None:
    import difflib

    m = difflib.get_close_matches(key, sorted(names), n=1, cutoff=0.6)
    return m[0] if m else None


def _ent_coef_ok(value: str) -> bool:
    """SB3's ``ent_coef`` forms: "auto", "auto_<init>" or a fixed number (init, number > 0)."""
    number = value[len("auto_"):] if value.startswith("auto_") else value
    if value == "auto":
        return True
    try:
        x = float(number)
    except ValueError:
        return False
    return math.isfinite(x) and x > 0


def _as_int(name: str, value: Any, alternative: str = "") -> int:
    """``value`` as a 64-bit integer (a whole float is accepted), or ConfigError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise ConfigError(f"{name}: expected an integer{alternative}, got {value!r}")
    if not _is_int64(value):
        raise ConfigError(f"{name}: {_short(value)} is beyond the 64-bit integer range")
    return int(value)


def _coerce(section: str, f: dataclasses.Field[Any], value: Any) -> Any:
    """Coerce TOML/keyword values to the field's declared type, or raise ConfigError."""
    name = _dotted(section, f.name)
    kind = str(f.type)
    if kind == "float":
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{name}: expected a number, got {value!r}")
        if isinstance(value, int) and not _is_int64(value):
            raise ConfigError(f"{name}: must be finite, got {_short(value)}")
        if not math.isfinite(value):
            raise ConfigError(f"{name}: must be finite, got {value!r}")
        return float(value)
    if kind == "int":
        return _as_int(name, value)
    if kind == "str":
        if not isinstance(value, str):
            raise ConfigError(f"{name}: expected a string, got {value!r}")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise ConfigError(f"{name}: expected true or false, got {value!r}")
        return value
    if kind == "int | str":  # a method-dependent count: an integer or "auto"
        return value if value == "auto" else _as_int(name, value, ' or "auto"')
    if kind == "float | str":  # a method-dependent number: a number or "auto"
        if value == "auto":
            return value
        if isinstance(value, bool) or not isinstance(value, (int, float)) or (
                isinstance(value, float) and not math.isfinite(value)):
            raise ConfigError(f'{name}: expected a finite number or "auto", got {_short(value)}')
        return float(value)
    if kind == "bool | str":  # a method-dependent switch: true, false or "auto"
        if not (isinstance(value, bool) or value == "auto"):
            raise ConfigError(f'{name}: expected true, false or "auto", got {value!r}')
        return value
    if kind in ("Likelihood", "Solver", "Backend"):  # choices, checked by BeliefParams
        if not isinstance(value, str):
            raise ConfigError(f"{name}: expected a string, got {value!r}")
        return value
    if f.name == "subregions":
        def number(x: Any) -> bool:
            return isinstance(x, (int, float)) and not isinstance(x, bool) and (
                _is_int64(x) if isinstance(x, int) else math.isfinite(x))

        if not isinstance(value, (list, tuple)) or not all(
            isinstance(r, (list, tuple)) and all(map(number, r)) for r in value
        ):
            raise ConfigError(f"{name}: expected a list of [xmin, xmax, ymin, ymax] (finite numbers)")
        return tuple(tuple(float(x) for x in r) for r in value)
    if f.name == "hidden":
        if not isinstance(value, (list, tuple)) or not all(
            isinstance(h, int) and not isinstance(h, bool) and _is_int64(h) for h in value
        ):
            raise ConfigError(f"{name}: expected a list of integers, got {_short(value)}")
        return tuple(value)
    return value


def _is_int64(value: int) -> bool:
    return -(2**63) <= value < 2**63


def _short(value: Any) -> str:
    """``repr`` of a value cut to 60 characters (a huge integer or list stays one short line)."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _positive(name: str, v: float) -> None:
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not np.isfinite(v) or v <= 0:
        raise ValueError(f"{name}: must be a finite number > 0, got {v!r}")


def _nonnegative(name: str, v: float) -> None:
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not np.isfinite(v) or v < 0:
        raise ValueError(f"{name}: must be a finite number >= 0, got {v!r}")


def _positive_int(name: str, v: int) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
        raise ValueError(f"{name}: must be an integer >= 1, got {v!r}")


def _one_of(name: str, v: str, allowed: tuple[str, ...]) -> None:
    if v not in allowed:
        raise ValueError(f"{name}: expected one of {', '.join(map(repr, allowed))}, got {v!r}")
