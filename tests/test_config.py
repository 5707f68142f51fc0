"""Configuration: presets, overrides, TOML round trip, validation messages naming the field."""

from __future__ import annotations

from pathlib import Path

import pytest

from hbrl.config import Config, ConfigError, EnvConfig, TrainConfig
from hbrl.resolve import check


def test_paper_preset_is_the_papers_table() -> None:
    c = EnvConfig.preset("paper")
    assert (c.Lx, c.Ly, c.delta, c.Gx, c.Gy) == (2000, 2000, 20, 100, 100)
    assert (c.N, c.T, c.r_c, c.d_max, c.r_b, c.sigma_h) == (2, 200, 100, 15, 75, 1)
    assert (c.tau, c.beta, c.n_newton, c.n_pcg, c.gamma_v) == (1.0, 0.2, 3, 8, 0.002)
    assert (c.sigma2_max, c.sigma2_min, c.L, c.omega_s, c.staleness_max) == (1, 0.01, 5, 0.1, 200)
    assert (c.w1, c.w2, c.w3, c.n_s, c.pi_req) == (5.0, 0.5, 1.0, 100, 0.05)
    t = TrainConfig.preset("paper")
    assert (t.K, t.learning_rate, t.buffer_size, t.batch_size, t.gamma, t.tau_soft) == (
        200, 3e-4, 10_000, 256, 0.99, 0.005)
    assert t.hidden == (256, 256) and t.learning_starts == 100


def test_overrides_and_small_preset() -> None:
    c = EnvConfig.preset("paper", N=3)
    assert c.N == 3 and c.obs_dim == 13
    s = EnvConfig.preset("small")
    assert (s.Gx, s.Gy, s.T) == (20, 20, 50)


@pytest.mark.parametrize(("overrides", "field"), [
    ({"N": 0}, "N"), ({"r_c": 5.0}, "r_c"), ({"pi_req": 1.5}, "pi_req"), ({"tau": 0.0}, "tau"),
    ({"w2": -1.0}, "w2"), ({"overlap": "lots"}, "overlap"), ({"T": 2.5}, "T"),
    ({"layout": "rects", "subregions": [[0, 5000, 0, 10], [0, 10, 0, 10]]}, "subregions"),
    ({"layout": "rects"}, "subregions"), ({"demand": "raster"}, "demand_file"),
    ({"Lx": "wide"}, "Lx"), ({"NN": 2}, "NN"),
    ({"N": 50}, "N"), ({"gamma_v": 1e308}, "gamma_v"), ({"n_s": 10**15}, "n_s"),
    ({"scenario_seed": -2}, "scenario_seed"), ({"delta": 1e-9, "r_c": 1.0}, "delta"),
    ({"layout": "rects", "N": 1, "subregions": "0400"}, "subregions"), ({"T": 2**63}, "T"),
    ({"w1": 10**400}, "w1"), ({"kde_bandwidth": 1e13}, "kde_bandwidth"),
])
def test_bad_values_name_the_field(overrides: dict, field: str) -> None:
    with pytest.raises(ConfigError, match=rf"^env\.{field}"):
        EnvConfig.preset("small", **overrides)


def test_unknown_preset() -> None:
    with pytest.raises(ConfigError, match="preset"):
        Config.preset("huge")


def test_toml_round_trip_and_file_overrides(tmp_path: Path) -> None:
    cfg = Config.preset("small").override({"env": {"N": 3, "layout": "rects", "subregions": [
        [0, 200, 0, 400], [100, 300, 0, 400], [200, 400, 0, 400]]}})
    text = cfg.to_toml()
    back = Config.from_toml(text)
    assert back == cfg
    f = tmp_path / "c.toml"
    f.write_text('preset = "small"\n[env]\nN = 4\n[train]\nK = 12\n')
    loaded = Config.load(f)
    assert loaded.env.N == 4 and loaded.train.K == 12 and loaded.env.T == 50
    f.write_text("[env]\nN = 3\nbogus = 1\n")
    with pytest.raises(ConfigError, match=r"env\.bogus: unknown field in .*c\.toml"):
        Config.load(f)
    f.write_text("[envv]\nN = 3\n")
    with pytest.raises(ConfigError, match="envv: unknown section"):
        Config.load(f)
    f.write_text("this is = not toml [")
    with pytest.raises(ConfigError, match="not valid TOML"):
        Config.load(f)
    with pytest.raises(ConfigError, match="not found"):
        Config.load(tmp_path / "missing.toml")


def test_train_cross_field_checks() -> None:
    with pytest.raises(ConfigError, match=r"^train\.batch_size: 257 exceeds train\.buffer_size = 256"):
        TrainConfig.preset("paper", batch_size=257, buffer_size=256)
    assert TrainConfig.preset("paper", batch_size=256, buffer_size=256).batch_size == 256
    # learning_starts against the method's warm start: a check against the method registry
    cold = Config.preset("small").override({"train": {"method": "sac", "K": 1, "learning_starts": 50}})
    with pytest.raises(ConfigError, match=r"^train\.learning_starts: .* K \* T = 50 steps"):
        check(cold)
