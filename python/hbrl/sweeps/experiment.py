"""An experiment file and the runs it expands into (methods x override grid x seeds).

See `hbrl.sweeps.sweep` for the file's format and docs/sweep.md for every field. A run's name is
``<method>-<hash>`` (`run_name`), the hash a stable digest of its config, method and seed.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hbrl.config import Config
from hbrl.errors import ConfigError
from hbrl.methods import AUTO_FIELDS, METHODS
from hbrl.resolve import check, resolve

__all__ = ["Experiment", "RunSpec", "check_baseline", "load_experiment", "parse_override",
           "run_name"]


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: a resolved config, a method and a seed."""

    name: str
    method: str
    seed: int
    overrides: dict[str, Any]  #: the grid point, e.g. {"env.L": 5}
    config_toml: str

    @property
    def config(self) -> Config:
        return Config.from_toml(self.config_toml)


@dataclass
class Experiment:
    """A parsed experiment file."""

    name: str
    base: Config
    methods: list[str]
    seeds: list[int]
    grid: dict[str, list[Any]] = field(default_factory=dict)
    episodes: int | None = None
    eval_episodes: int = 5
    path: Path | None = None
    #: per method, fields set for its runs only (the file's ``[method.<name>]`` tables), after
    #: the base and before the grid point: e.g. the planner alone flying the warm start's
    #: demonstrator while the paper's HBRL keeps PathMI
    per_method: dict[str, dict[str, dict[str, Any]]] = field(default_factory=dict)

    def runs(self) -> list[RunSpec]:
        """Every (grid point, method, seed), in a stable order."""
        keys = list(self.grid)
        points = [dict(zip(keys, vals, strict=True))
                  for vals in itertools.product(*(self.grid[k] for k in keys))] or [{}]
        specs = []
        for point in points:
            nested: dict[str, dict[str, Any]] = {}
            for dotted, value in point.items():
                section, fname = dotted.split(".", 1)
                nested.setdefault(section, {})[fname] = value
            for method in self.methods:
                own = self.per_method.get(method, {})
                base = (self.base.override(own, f" in {self.path or 'experiment'} [method.{method}]")
                        if own else self.base)
                for seed in self.seeds:
                    values = {k: dict(v) for k, v in nested.items()}
                    values.setdefault("train", {})["method"] = method
                    if self.episodes is not None:
                        values["train"]["K"] = self.episodes
                    cfg = base.override(values, f" in {self.path or 'experiment'} grid")
                    if cfg.env.scenario_seed < 0:  # paired seeds: one scenario per seed
                        cfg = cfg.override({"env": {"scenario_seed": seed}})
                    text = cfg.to_toml()
                    specs.append(RunSpec(run_name(cfg, method, seed), method, seed, point, text))
        return specs


def run_name(config: Config, method: str, seed: int) -> str:
    """``<method>-<hash>``: the hash a digest of what the run runs, the method and the seed.

    What it runs is the config with the method's values of the ``"auto"`` fields
    (`hbrl.resolve.resolve`), as the fields that differ from the declared defaults, an
    ``"auto"`` field's default taken as the paper's value (`hbrl.methods.AUTO_FIELDS`). So a run
    keeps its name when hbrl gains a field whose default keeps today's behaviour, and gets a new
    one when what it runs changes, also by a change of its method's defaults."""
    resolved = resolve(config, method).config
    reference: dict[str, dict[str, Any]] = {name: type(getattr(resolved, name))().to_dict()
                                            for name in ("env", "explore", "train")}
    for key, value in AUTO_FIELDS.items():
        section, field_name = key.split(".")
        reference[section][field_name] = value
    identity = json.dumps(resolved.changed_fields(reference), sort_keys=True)
    digest = hashlib.sha256(f"{identity}\nmethod={method}\nseed={seed}".encode())
    return f"{method}-{digest.hexdigest()[:10]}"


def parse_override(text: str, option: str = "--set") -> tuple[str, str, Any]:
    """``"env.T=100"`` -> ``("env", "T", 100)``; the value is read as TOML (strings may be bare)."""
    if "=" not in text or "." not in text.split("=", 1)[0]:
        raise ConfigError(f"{option} {text}: expected section.field=value, e.g. env.T=100")
    key, raw = text.split("=", 1)
    section, name = key.strip().split(".", 1)
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return section, name, value


def load_experiment(path: str | Path, *, seeds: int | None = None, episodes: int | None = None,
                    overrides: list[str] | None = None, grid: list[str] | None = None,
                    methods: list[str] | None = None) -> Experiment:
    """Read and check an experiment TOML file (errors name the file and field). ``seeds``,
    ``episodes`` and ``overrides`` (``section.field=value``) replace the file's for a run at
    another scale; the runs' hashes change with them, so scales never mix. ``grid``
    (``section.field=[v1, v2]``) replaces or adds one axis of the grid and ``methods`` replaces
    the file's methods: a subset of a grid gives the same run names as the full grid, so its
    runs are reused when the full grid runs later into the same folder."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{p}: experiment file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML ({exc})") from None
    known = {"name", "preset", "config", "methods", "seeds", "episodes", "base", "grid",
             "evaluate", "description", "method"}
    for key in data:
        if key not in known:
            raise ConfigError(f"{p}: {key}: unknown experiment field (fields: {sorted(known)})")
    base_file = data.get("config")
    base = Config.load(p.parent / base_file if base_file else None, data.get("preset"))
    base = base.override(data.get("base", {}), f" in {p} [base]")
    extra: dict[str, dict[str, Any]] = {}
    for text in overrides or []:
        section, name, value = parse_override(text)
        extra.setdefault(section, {})[name] = value
    base = base.override(extra, " (--set)")
    check(base)
    for text in grid or []:
        section, name, value = parse_override(text, "--grid")
        data.setdefault("grid", {})[f"{section}.{name}"] = value if isinstance(value, list) \
            else [value]
    if methods:
        data["methods"] = list(methods)
    if seeds is not None:
        data["seeds"] = seeds
    if episodes is not None:
        data["episodes"] = episodes
    methods = data.get("methods", ["hbrl"])
    if not isinstance(methods, list) or not methods:
        raise ConfigError(f"{p}: methods: expected a non-empty list")
    for m in methods:
        if m not in METHODS:
            raise ConfigError(f"{p}: methods: unknown method {m!r} (choose from "
                              f"{', '.join(METHODS)})")
    seed_list: Any = data.get("seeds", [0])
    if isinstance(seed_list, int) and not isinstance(seed_list, bool):
        seed_list = list(range(seed_list))
    if not isinstance(seed_list, list) or not seed_list or not all(
            isinstance(s, int) and s >= 0 for s in seed_list):
        raise ConfigError(f"{p}: seeds: expected a count or a list of integers >= 0")
    axes: Any = data.get("grid", {})
    if not isinstance(axes, dict):
        raise ConfigError(f"{p}: grid: expected a table of 'section.field' = [values]")
    for key, values in axes.items():
        if "." not in key or key.split(".", 1)[0] not in Config.SECTIONS:
            raise ConfigError(f"{p}: grid.{key}: expected 'section.field' (env, explore, train)")
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{p}: grid.{key}: expected a non-empty list of values")
    k_total = data.get("episodes")
    if k_total is not None and (not isinstance(k_total, int) or k_total < 1):
        raise ConfigError(f"{p}: episodes: expected an integer >= 1")
    ev = data.get("evaluate", {})
    if not isinstance(ev, dict):
        raise ConfigError(f"{p}: evaluate: expected a table such as [evaluate] episodes = 5")
    n_eval = ev.get("episodes", 5)
    if isinstance(n_eval, bool) or not isinstance(n_eval, int) or n_eval < 0:
        raise ConfigError(f"{p}: evaluate.episodes: expected an integer >= 0, got {n_eval!r}")
    per_method: Any = data.get("method", {})
    if not isinstance(per_method, dict) or not all(
            isinstance(v, dict) and all(isinstance(t, dict) for t in v.values())
            for v in per_method.values()):
        raise ConfigError(f"{p}: method: expected tables such as [method.lgcp] with sections, "
                          'e.g. explore = { planner = "pathmi_service" }')
    for m in per_method:
        if m not in METHODS:
            raise ConfigError(f"{p}: method.{m}: unknown method (choose from "
                              f"{', '.join(METHODS)})")
    exp = Experiment(data.get("name", p.stem), base, list(methods), list(seed_list), dict(axes),
                     k_total, n_eval, p, dict(per_method))
    exp.runs()  # validate every grid point now, before anything runs
    return exp


def check_baseline(exp: Experiment, baseline: str) -> tuple[str | None, Any]:
    """Check a ``paired`` baseline: a method of ``exp`` -> ``(None, None)``; a grid value
    ``section.field=value`` -> ``("section.field", value)``. Errors name the option."""
    if "=" in baseline:
        section, fname, value = parse_override(baseline, "--baseline")
        axis = f"{section}.{fname}"
        if axis not in exp.grid:
            raise ConfigError(f"--baseline {baseline}: {axis} is not a grid axis of {exp.name} "
                              f"(axes: {sorted(exp.grid)})")
        if value not in exp.grid[axis]:
            raise ConfigError(f"--baseline {baseline}: {value!r} is not a value of {axis} "
                              f"(values: {exp.grid[axis]})")
        return axis, value
    if baseline not in exp.methods:
        raise ConfigError(f"--baseline {baseline}: not a method of {exp.name} "
                          f"(methods: {exp.methods}) nor section.field=value")
    return None, None
