"""A config resolved against the registries: its method's record, its planner, its "auto" fields.

`hbrl.config` declares, coerces and range-checks the fields and imports nothing above it; what
needs the registries is here, beside them (`hbrl.methods.METHODS`,
`hbrl.planners.planner_names`): the names of ``train.method`` and ``explore.planner``, the
check of ``train.learning_starts`` against the method's warm start, and the ``"auto"`` fields
(`hbrl.methods.AUTO_FIELDS`) replaced by the method's values. A command resolves its config once
where it starts (`resolve`) and passes the `Resolved` record down; its errors are
`hbrl.errors.ConfigError` naming the field, as the config's own.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from hbrl.config import Config, _check, _choice
from hbrl.methods import AUTO_FIELDS, METHODS, Method, method_default, method_names
from hbrl.planners import planner_names

__all__ = ["Resolved", "check", "planner", "resolve", "resolved"]


@dataclass(frozen=True)
class Resolved:
    """A run's config with every ``"auto"`` field replaced by its method's value (what a run
    writes as its ``config.toml`` and runs with), and the method's record."""

    config: Config
    method: Method

    @property
    def planner(self) -> str:
        """The Phase-1 planner (the method's demonstrator with ``explore.planner = "auto"``)."""
        return self.config.explore.planner


def check(config: Config) -> None:
    """`ConfigError` naming the field unless ``explore.planner`` is a planner of the registry
    (or ``"auto"``), ``train.method`` a method, and ``train.learning_starts`` within the run's
    ``K * T`` steps for a method that learns and waits for it (a method that seeds the replay
    buffer learns from the first step)."""
    _choice("explore", "planner", config.explore.planner, ("auto", *planner_names()))
    _choice("train", "method", config.train.method, method_names())
    method = METHODS[config.train.method]
    steps = config.train.K * config.env.T
    waits = method.learns and not method.seeds_replay
    _check("train", "learning_starts", not waits or config.train.learning_starts < steps,
           f"{config.train.learning_starts} is not within the run's K * T = {steps} steps "
           f"of method {config.train.method!r} (no update would happen)")


def planner(config: Config) -> str:
    """The Phase-1 planner that runs: ``explore.planner``, or with ``"auto"`` the method's
    (`hbrl.methods.method_default`: PathMI; pathmi_service for hbrl_plus)."""
    return str(method_default(config.train.method, "explore.planner", config.explore.planner))


def resolved(config: Config) -> Config:
    """``config`` with every ``"auto"`` field (`hbrl.methods.AUTO_FIELDS`) replaced by the
    method's value; ``config`` itself when it has none."""
    values: dict[str, dict[str, Any]] = {}
    for key in AUTO_FIELDS:
        section, name = key.split(".")
        current = getattr(getattr(config, section), name)
        if isinstance(current, str) and current == "auto":
            values.setdefault(section, {})[name] = method_default(config.train.method, key,
                                                                 current)
    return config.override(values) if values else config


def resolve(config: Config, method: str | None = None) -> Resolved:
    """Check ``config`` against the registries (`check`) and resolve it: the `Resolved` record
    of its method (``method``, when given, replaces ``train.method`` first)."""
    if method is not None and method != config.train.method:
        config = config.override({"train": {"method": method}})
    check(config)
    return Resolved(resolved(config), METHODS[config.train.method])
