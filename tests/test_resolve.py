"""hbrl.resolve: a config checked against the method and planner registries, its "auto" fields
resolved once, and the method's record passed down."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from hbrl.config import Config, ConfigError, TrainConfig
from hbrl.methods import METHODS, method_names
from hbrl.resolve import Resolved, check, planner, resolve, resolved
from hbrl.sweeps.experiment import run_name


def test_resolve_gives_the_methods_record_and_its_auto_values() -> None:
    small = Config.preset("small")
    run = resolve(small)
    assert isinstance(run, Resolved) and run.method is METHODS["hbrl"]
    assert run.planner == "pathmi" and run.config.explore.planner == "pathmi"
    assert run.config.train.n_critics == 2 and run.config.train.critic_layer_norm is False
    plus = resolve(small, "hbrl_plus")
    assert plus.method is METHODS["hbrl_plus"] and plus.config.train.method == "hbrl_plus"
    assert plus.planner == "pathmi_service" and plus.config.train.n_critics == 10
    assert resolve(plus.config).config == plus.config  # resolving a resolved config changes nothing
    assert resolved(small) == run.config == small.resolved()  # Config.resolved delegates here
    assert planner(small) == small.planner == "pathmi"


def test_the_registry_checks_and_their_messages() -> None:
    names = ", ".join(map(repr, method_names()))
    bad = Config(train=TrainConfig(method="magic"))  # the config itself takes any name
    with pytest.raises(ConfigError, match=rf"^train\.method: must be one of {names}, got 'magic'$"):
        check(bad)
    with pytest.raises(ConfigError, match=r"^explore\.planner: must be one of 'auto', 'pathmi'"):
        resolve(Config.preset("small").override({"explore": {"planner": "astar"}}))
    check(Config.preset("small").override({"explore": {"planner": "ucb"}}))


def test_a_bad_method_in_a_file_is_refused_where_it_enters(tmp_path: Path) -> None:
    from hbrl.cli import app

    f = tmp_path / "bad.toml"
    f.write_text('preset = "small"\n[train]\nmethod = "magic"\n')
    for args in (["config", "show", "--config", str(f)],
                 ["explore", "--config", str(f), "--out", str(tmp_path / "b.npz")],
                 ["train", "--config", str(f), "--method", "sac", "--out", str(tmp_path / "r")]):
        r = CliRunner().invoke(app, args)
        assert r.exit_code == 2 and "train.method: must be one of" in r.output, (args, r.output)
        assert "Traceback" not in r.output
    assert not (tmp_path / "b.npz").exists() and not (tmp_path / "r").exists()


def test_run_names_digest_the_resolved_config() -> None:
    small = Config.preset("small")
    # "auto" and the method's own value are one run; another value is another run
    assert run_name(small, "hbrl_plus", 0) == run_name(
        small.override({"explore": {"planner": "pathmi_service"}}), "hbrl_plus", 0)
    assert run_name(small, "hbrl", 0) == run_name(
        small.override({"explore": {"planner": "pathmi"}}), "hbrl", 0)
    assert run_name(small, "hbrl", 0) != run_name(
        small.override({"explore": {"planner": "ucb"}}), "hbrl", 0)
