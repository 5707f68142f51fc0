"""The improved warm start ``hbrl_plus``: the never-evicted demo buffer and its share of each
minibatch, the warm-up order (BC, seeding, offline updates), resume with the demo buffer, the
critics' options, the entropy coefficient, the planner in the loop, Dict observations and the
config's checks, on the small preset."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv
from typer.testing import CliRunner

from conftest import BACKEND, Stop
from hbrl.config import Config, ConfigError
from hbrl.envs.env import MultiUAVEnv
from hbrl.resolve import resolve
from hbrl.storage import buffer as buffer_io
from hbrl.storage.io import METRIC_COLUMNS, read_metrics, write_metrics
from hbrl.training.explore import explore
from hbrl.training.policies import (
    LayerNormCritic,
    LayerNormMultiInputPolicy,
    LayerNormSACPolicy,
    map_extractor,
    policy_class,
    policy_spec,
)
from hbrl.training.replay import (
    DemoStore,
    ThinnedDictReplayBuffer,
    demo_share,
    next_planner_actions,
    seed_replay_buffer,
)
from hbrl.training.run import TrainEnv, TrainInterrupted, load_policy, make_model, train
from hbrl.training.schedules import demo_ratio_schedule, roll_in_schedule

K_W, K = 2, 3  # 2 warm-start episodes, 1 SAC episode of T = 50 steps
OWN = 1234.0  #: reward marking SAC's own transitions in the sampling tests


def plus(**train: Any) -> Config:
    return Config.preset("small").override(
        {"env": {"backend": BACKEND}, "explore": {"K_w": K_W},
         "train": {"K": K, "method": "hbrl_plus", "offline_updates": 30, "torch_threads": 1,
                   **train}})


@pytest.fixture(scope="module")
def warm(tmp_path_factory: pytest.TempPathFactory) -> Path:
    cfg = plus().override({"env": {"scenario_seed": 3}})
    res = explore(cfg, seed=3)
    path = tmp_path_factory.mktemp("warm") / "buf.npz"
    buffer_io.save(path, res.buffer)
    write_metrics(path.with_name("buf.metrics.csv"), res.metrics)
    return path


def same_rows(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> bool:
    def strip(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
        return [{k: v for k, v in r.items() if k in METRIC_COLUMNS and k != "wall_s"} for r in rows]
    return json.dumps(strip(a)) == json.dumps(strip(b))


def model_for(cfg: Config, seed: int = 0) -> Any:
    vec = DummyVecEnv([lambda: TrainEnv(MultiUAVEnv(cfg.env), reward_scale=cfg.train.reward_scale)])
    return make_model(cfg, vec, seed=seed)


# -- RLPD replay: the demo buffer ----------------------------------------------------------------

@pytest.mark.parametrize("ratio", [0.25, 0.5, 1.0])
def test_demo_buffer_is_never_evicted_and_each_batch_holds_its_share(warm: Path,
                                                                      ratio: float) -> None:
    cfg = plus(buffer_size=64, batch_size=64, demo_ratio=ratio)
    buf = buffer_io.load(warm, cfg)
    rb = model_for(cfg).replay_buffer
    seed_replay_buffer(rb, buf, cfg.train.reward_scale, demo_buffer=True)
    rb.demo_ratio = ratio
    M, S, A = len(buf), cfg.env.obs_dim, 2 * cfg.env.N
    assert M > 64 and rb.size() == 0 and len(rb.demo) == M  # more demos than the ring holds
    for i in range(500):  # many times the ring's capacity of SAC's own transitions
        rb.add(np.full((1, S), i, np.float32), np.zeros((1, S)), np.zeros((1, A)),
               np.array([OWN]), np.zeros(1), [{}])
    assert rb.full and rb.size() == 64
    np.testing.assert_array_equal(rb.demo.observations, buf.obs)  # untouched by the FIFO
    np.testing.assert_array_equal(rb.demo.actions, buf.actions)
    np.testing.assert_array_equal(rb.demo.rewards, (buf.rewards * 0.01).astype(np.float32))
    want = demo_share(64, ratio)
    assert want == round(64 * ratio)
    demo_rows = {row.tobytes() for row in buf.obs}
    for _ in range(300):
        b = rb.sample(64)
        own = (b.rewards[:, 0] == OWN).numpy()
        assert b.rewards.shape == (64, 1) and (~own).sum() == want
        assert all(o.tobytes() in demo_rows for o in b.observations[~own].numpy())
        assert (b.observations[own].numpy() >= 500 - 64).all()  # the ring's newest 64 only


def test_demo_ratio_schedule_and_empty_ring(warm: Path) -> None:
    t = plus(demo_ratio=0.5, demo_decay_episodes=4).train
    assert [demo_ratio_schedule(t)(k) for k in range(6)] == [0.5, 0.375, 0.25, 0.125, 0.0, 0.0]
    assert demo_ratio_schedule(plus(demo_ratio=0.3).train)(100) == 0.3  # 0: no decay
    cfg = plus(demo_ratio=0.25)
    rb = model_for(cfg).replay_buffer
    seed_replay_buffer(rb, buffer_io.load(warm, cfg), 0.01, demo_buffer=True)
    rb.demo_ratio = 0.25
    assert rb.sample(64).rewards.shape == (64, 1)  # all demonstrations while the ring is empty


@pytest.mark.slow
def test_demo_ratio_zero_seeds_the_ring_as_hbrl(warm: Path, tmp_path: Path) -> None:
    res = train(plus(demo_ratio=0.0, offline_updates=0, bc_pretrain=False,
                     planner_in_loop="off"), tmp_path / "r", warm_start=warm, seed=3)
    assert [s["stage"] for s in res.stats["warmup"]] == ["seed"]
    assert res.stats["warmup"][0]["ring"] == K_W * 50 and res.model.replay_buffer.demo is None


# -- the warm-up order ----------------------------------------------------------------------------

@pytest.mark.slow
def test_bc_then_seeding_then_offline_updates_then_online(warm: Path, tmp_path: Path) -> None:
    seen: list[int] = []
    res = train(plus(planner_in_loop="off", bc_pretrain=True), tmp_path / "r", warm_start=warm,
                seed=3, on_episode=lambda r: seen.append(r["episode"]))
    M = K_W * 50
    assert res.stats["warmup"] == [
        {"stage": "bc", "n_updates": 0, "ring": 0, "demo": 0, "env_steps": 0},
        {"stage": "seed", "n_updates": 0, "ring": 0, "demo": M, "env_steps": 0},
        {"stage": "offline", "n_updates": 30, "ring": 0, "demo": M, "env_steps": 0},
    ]
    assert len(res.bc_nll) == 5 and res.bc_nll[-1] < res.bc_nll[0]
    n_online = (K - K_W) * 50  # one update per env step after the offline ones
    assert res.stats["n_updates"] == 30 + n_online and seen == list(range(K_W + 1, K + 1))
    rows = read_metrics(tmp_path / "r" / "metrics.csv")
    assert [r["phase"] for r in rows] == ["explore"] * K_W + ["train"] * (K - K_W)
    assert all(math.isfinite(r["reward"]) for r in rows)


@pytest.mark.slow
def test_no_bc_and_no_offline_updates(warm: Path, tmp_path: Path) -> None:
    res = train(plus(bc_pretrain=False, offline_updates=0, planner_in_loop="off"),
                tmp_path / "r", warm_start=warm, seed=3)
    assert [s["stage"] for s in res.stats["warmup"]] == ["seed"] and res.bc_nll == []
    assert res.stats["n_updates"] == (K - K_W) * 50


# -- resume keeps the demo buffer -----------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("loop", ["q_select", "roll_in"])
def test_resume_keeps_the_demo_buffer_and_continues_exactly(warm: Path, tmp_path: Path,
                                                             loop: str) -> None:
    cfg = plus(K=K_W + 2, checkpoint_every=1, planner_in_loop=loop, roll_in_steps=10,
               roll_in_decay_episodes=2, demo_decay_episodes=2)
    ref = train(cfg, tmp_path / "ref", warm_start=warm, seed=3)
    out = tmp_path / "run"
    with pytest.raises(TrainInterrupted):
        train(cfg, out, warm_start=warm, seed=3, on_episode=Stop(K_W + 1))
    (npz,) = sorted((out / "checkpoints").glob("*.replay.npz"))[-1:]
    buf = buffer_io.load(warm, cfg)
    with np.load(npz, allow_pickle=False) as z:
        np.testing.assert_array_equal(z["demo_observations"], buf.obs)
        np.testing.assert_array_equal(z["demo_actions"], buf.actions)
    res = train(cfg, out, resume=True)
    demo = res.model.replay_buffer.demo
    np.testing.assert_array_equal(demo.observations, buf.obs)
    np.testing.assert_array_equal(demo.next_observations, buf.next_obs)
    assert res.stats["warmup"] == []  # no second BC, seeding or offline updates
    assert same_rows(read_metrics(out / "metrics.csv"), ref.metrics)  # bit-identical resume


# -- critics, temperature, observation spaces -----------------------------------------------------

def test_policy_spec_by_observation_space_and_options() -> None:
    t = plus(critic_layer_norm=False, n_critics=2).train
    box = spaces.Box(-1, 1, (10,), np.float32)
    dct = spaces.Dict({"state": box, "maps": spaces.Box(0, 1, (2, 8, 8), np.float32)})
    assert policy_spec(t, box) == ("MlpPolicy", {"net_arch": [64, 64]})
    assert policy_spec(t, dct) == ("MultiInputPolicy", {"net_arch": [64, 64]})
    t2 = plus(critic_layer_norm=True, n_critics=3).train
    assert policy_spec(t2, box) == (LayerNormSACPolicy, {"net_arch": [64, 64], "n_critics": 3})
    assert policy_spec(t2, dct)[0] is LayerNormMultiInputPolicy
    # "auto" (the default): hbrl_plus's LayerNorm critics, the paper's plain ones for hbrl
    assert plus().train.critic_layer_norm == "auto"
    assert plus().train.n_critics == "auto"
    assert policy_spec(plus().train, box) == (LayerNormSACPolicy,
                                              {"net_arch": [64, 64], "n_critics": 10})
    hbrl = plus().override({"train": {"method": "hbrl"}}).train
    assert policy_spec(hbrl, box) == ("MlpPolicy", {"net_arch": [64, 64]})


def test_map_extractor_cnn_where_the_maps_fit() -> None:
    """"auto" runs SB3's NatureCNN on maps of at least 36 x 36 and flattens smaller ones; the CNN
    feeds every Q head of the critic (one extractor), the flattened map gives each its own layer."""
    t = plus(critic_layer_norm=False, n_critics=3).train
    state = spaces.Box(-1, 1, (10,), np.float32)
    big = spaces.Dict({"state": state, "maps": spaces.Box(0, 1, (3, 50, 50), np.float32)})
    small = spaces.Dict({"state": state, "maps": spaces.Box(0, 1, (3, 20, 20), np.float32)})
    assert map_extractor(t, big) == "cnn" and map_extractor(t, small) == "flatten"
    assert policy_spec(t, big)[1] == {"net_arch": [64, 64], "n_critics": 3,
                                      "normalize_images": False}
    assert "normalize_images" not in policy_spec(t, small)[1]
    flat = dataclasses.replace(t, map_extractor="flatten")
    assert map_extractor(flat, big) == "flatten" and "normalize_images" not in policy_spec(flat, big)[1]
    for extractor, conv in (("cnn", True), ("flatten", False)):
        tt = dataclasses.replace(t, map_extractor=extractor)
        policy, kwargs = policy_spec(tt, big)
        net = policy_class(policy)(big, spaces.Box(-1, 1, (4,), np.float32), lambda _: 1e-3,
                                   **kwargs)
        convs = [m for m in net.critic.modules() if isinstance(m, th.nn.Conv2d)]
        assert bool(convs) == conv
        first = [q[0].in_features for q in net.critic.q_networks]
        assert first == [(256 if conv else 3 * 50 * 50) + 10 + 4] * 3  # CombinedExtractor: 256


@pytest.mark.slow
def test_hbrl_plus_trains_and_reloads_with_the_cnn_over_maps(tmp_path: Path) -> None:
    """An 800 m map (40 x 40 cells, NatureCNN's minimum is 36): "auto" reads the maps with the CNN,
    the run trains end to end and its saved policy reloads and acts."""
    from stable_baselines3.common.torch_layers import NatureCNN

    cfg = plus(offline_updates=5, K=K_W + 1).override(
        {"env": {"Lx": 800.0, "Ly": 800.0, "T": 20, "observation": "map"}})
    res = train(cfg, tmp_path / "r", seed=0)
    extractor = res.model.policy.critic.features_extractor
    assert isinstance(extractor.extractors["maps"], NatureCNN)
    assert res.stats["n_updates"] == 5 + 20
    _, policy = load_policy(tmp_path / "r")
    env = MultiUAVEnv(cfg.env)
    obs, _ = env.reset(seed=0)
    assert obs["maps"].shape == (3, 40, 40)
    action = policy(env, obs)
    assert action.shape == (2 * cfg.env.N,) and np.isfinite(action).all()


def test_map_extractor_cnn_on_too_small_maps_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"train\.map_extractor: .*20 x 20"):
        plus(map_extractor="cnn").override({"env": {"observation": "map"}})
    plus(map_extractor="cnn")  # a "state" run does not read maps: no check
    from hbrl.cli import app

    cfg_file = tmp_path / "bad.toml"
    cfg_file.write_text('preset = "small"\n[env]\nobservation = "map"\n'
                        '[train]\nmap_extractor = "cnn"\n')
    r = CliRunner().invoke(app, ["train", "--method", "hbrl_plus", "--config", str(cfg_file),
                                 "--out", str(tmp_path / "run")])
    assert r.exit_code == 2 and "train.map_extractor" in r.output, r.output
    assert "Traceback" not in r.output and not (tmp_path / "run").exists()


@pytest.mark.slow
def test_layer_norm_critics_train_and_reload(warm: Path, tmp_path: Path) -> None:
    cfg = plus(critic_layer_norm=True, n_critics=3, ent_coef_init="auto_0.1",
               planner_in_loop="off", offline_updates=5)
    model = model_for(cfg)
    critic = model.critic
    assert isinstance(critic, LayerNormCritic) and len(critic.q_networks) == 3
    norms = [m for m in critic.q_networks[0] if isinstance(m, th.nn.LayerNorm)]
    assert [n.normalized_shape for n in norms] == [(64,), (64,)]
    assert model.ent_coef_value() == pytest.approx(0.1)
    res = train(cfg, tmp_path / "r", warm_start=warm, seed=3)
    assert len(res.model.critic_target.q_networks) == 3
    _, policy = load_policy(tmp_path / "r")  # rebuilt with the same critics
    env = MultiUAVEnv(cfg.env)
    obs, _ = env.reset(seed=0)
    assert policy(env, obs).shape == (2 * cfg.env.N,)


@pytest.mark.slow
def test_fixed_entropy_coefficient_trains_and_resumes(warm: Path, tmp_path: Path) -> None:
    cfg = plus(ent_coef_init="0.05", planner_in_loop="off", K=K_W + 2, checkpoint_every=1)
    with pytest.raises(TrainInterrupted):
        train(cfg, tmp_path / "r", warm_start=warm, seed=3, on_episode=Stop(K_W + 1))
    res = train(cfg, tmp_path / "r", resume=True)
    assert res.model.log_ent_coef is None and res.model.ent_coef_value() == pytest.approx(0.05)
    rows = read_metrics(tmp_path / "r" / "metrics.csv")
    assert [r["episode"] for r in rows] == [1, 2, 3, 4]


def test_dict_replay_buffer_mixes_dict_demonstrations() -> None:
    obs_space = spaces.Dict({"state": spaces.Box(-1, 1, (4,), np.float32),
                             "maps": spaces.Box(0, 1, (2, 3, 3), np.float32)})
    act_space = spaces.Box(-1, 1, (2,), np.float32)
    rb = ThinnedDictReplayBuffer(16, obs_space, act_space, device="cpu", p_loss=0.0, seed=0)
    M = 40
    demo_obs = {"state": np.full((M, 4), 0.5, np.float32), "maps": np.ones((M, 2, 3, 3), np.float32)}
    rb.demo = DemoStore(demo_obs, np.zeros((M, 2), np.float32), np.ones(M, np.float32),
                        demo_obs, np.zeros(M, np.float32))
    rb.demo_ratio = 0.5
    for _ in range(20):
        o = {"state": np.zeros((1, 4), np.float32), "maps": np.zeros((1, 2, 3, 3), np.float32)}
        rb.add(o, o, np.zeros((1, 2)), np.array([OWN]), np.zeros(1), [{}])
    b = rb.sample(8)
    own = b.rewards[:, 0] == OWN
    assert b.observations["maps"].shape == (8, 2, 3, 3) and int((~own).sum()) == 4
    assert (b.observations["state"][~own] == 0.5).all() and (b.observations["state"][own] == 0).all()
    arrays = rb.to_arrays()
    assert "demo_observations.maps" in arrays and "observations.state" in arrays
    rb2 = ThinnedDictReplayBuffer(16, obs_space, act_space, device="cpu")
    rb2.load_arrays(arrays, "test")
    np.testing.assert_array_equal(rb2.demo.observations["maps"], demo_obs["maps"])


@pytest.mark.slow
@pytest.mark.parametrize("observation", ["patch", "map"])
def test_hbrl_plus_with_belief_observations(observation: str, tmp_path: Path) -> None:
    cfg = plus(offline_updates=5).override({"env": {"observation": observation}})
    res = train(cfg, tmp_path / "r", seed=4)  # Phase 1 inline in the same observation mode
    rb = res.model.replay_buffer
    assert isinstance(rb, ThinnedDictReplayBuffer) == (observation == "map")
    assert len(rb.demo) == K_W * 50 and res.stats["n_updates"] == 5 + (K - K_W) * 50
    if observation == "map":
        assert set(rb.demo.observations) == {"maps", "state"}
    _, policy = load_policy(tmp_path / "r")
    env = MultiUAVEnv(cfg.env)
    obs, _ = env.reset(seed=0)
    assert policy(env, obs).shape == (2 * cfg.env.N,)


# -- the planner in the loop ----------------------------------------------------------------------

def test_q_select_executes_the_proposal_with_the_larger_value(warm: Path) -> None:
    cfg = plus()
    model = model_for(cfg, seed=1)
    env = MultiUAVEnv(cfg.env)
    obs, _ = env.reset(seed=0)
    rng = np.random.default_rng(0)
    picks = []
    for _ in range(50):
        a = rng.uniform(-1, 1, (1, 4)).astype(np.float32)
        p = rng.uniform(-1, 1, 4).astype(np.float32)
        sel = model.select(model.policy.obs_to_tensor(obs[None])[0], a, p, deterministic=True)
        chosen, took = sel.action, sel.planner
        with th.no_grad():
            q = [min(float(v) for v in model.critic(th.as_tensor(obs[None]), th.as_tensor(x)))
                 for x in (a, p[None])]
        assert took == (q[1] > q[0])
        np.testing.assert_array_equal(chosen, p[None] if took else a)
        picks.append(took)
    assert 0 < sum(picks) < 50  # both proposals win sometimes with random critics


def test_next_planner_actions_of_demonstrations() -> None:
    actions = np.arange(12, dtype=np.float32).reshape(6, 2)
    dones = np.array([0, 0, 1, 0, 0, 1], bool)
    npa = next_planner_actions(actions, dones)
    np.testing.assert_array_equal(npa[[0, 1, 3, 4]], actions[[1, 2, 4, 5]])
    assert not npa[[2, 5]].any()


@pytest.mark.slow
def test_q_select_run_stores_the_planner_proposals(warm: Path, tmp_path: Path) -> None:
    res = train(plus(), tmp_path / "r", warm_start=warm, seed=3)
    rb = res.model.replay_buffer
    buf = buffer_io.load(warm, plus())
    np.testing.assert_array_equal(rb.demo.next_planner_actions,
                                  next_planner_actions(buf.actions, buf.dones))
    n = rb.size()
    stored = rb.next_planner_actions[:n, 0]
    assert n == (K - K_W) * 50 and np.abs(stored).max() <= 1 and np.abs(stored).sum() > 0
    assert not stored[rb.dones[:n, 0] == 1].any()  # zeros after terminal steps
    assert 0 <= res.stats["planner_steps"] <= n
    train_rows = [r for r in res.metrics if r["phase"] == "train"]
    shares = [r["planner_share"] for r in train_rows]  # the per-episode record of the same count
    assert all(0 <= x <= 1 for x in shares)
    assert sum(shares) * 50 == pytest.approx(res.stats["planner_steps"])
    assert all(math.isnan(r["planner_share"]) for r in res.metrics if r["phase"] == "explore")


@pytest.mark.slow
def test_roll_in_flies_the_planner_for_the_first_h_steps(warm: Path, tmp_path: Path) -> None:
    t = plus(roll_in_steps=10, roll_in_decay_episodes=4).train
    assert [roll_in_schedule(t)(k) for k in range(6)] == [10, 8, 5, 2, 0, 0]
    cfg = plus(K=K_W + 2, planner_in_loop="roll_in", roll_in_steps=10, roll_in_decay_episodes=1)
    res = train(cfg, tmp_path / "r", warm_start=warm, seed=3)
    assert res.stats["planner_steps"] == 10 + 0
    shares = [r["planner_share"] for r in read_metrics(tmp_path / "r" / "metrics.csv")
              if r["phase"] == "train"]
    assert shares == [10 / 50, 0.0]  # h = 10 of T = 50 steps, then 0


# -- bad values: a clear line naming the field ------------------------------------------------------

@pytest.mark.parametrize(("field", "value", "match"), [
    ("demo_ratio", 1.5, r"train\.demo_ratio: must be in \[0, 1\]"),
    ("demo_ratio", -0.1, r"train\.demo_ratio"),
    ("demo_decay_episodes", -1, r"train\.demo_decay_episodes: must be >= 0"),
    ("offline_updates", -5, r"train\.offline_updates: must be >= 0"),
    ("offline_updates", 2.5, r"train\.offline_updates: expected an integer"),
    ("ent_coef_init", "auto_", r"train\.ent_coef_init"),
    ("ent_coef_init", "auto_-0.1", r"train\.ent_coef_init"),
    ("ent_coef_init", "0", r"train\.ent_coef_init"),
    ("ent_coef_init", "warm", r"train\.ent_coef_init"),
    ("ent_coef_init", 0.1, r"train\.ent_coef_init: expected a string"),
    ("critic_layer_norm", "yes", r"train\.critic_layer_norm: expected true, false or \"auto\""),
    ("n_critics", 0, r"train\.n_critics: must be >= 1"),
    ("n_critics", "many", r"train\.n_critics: expected an integer or \"auto\""),
    ("planner_in_loop", "always", r"train\.planner_in_loop: must be one of"),
    ("roll_in_steps", -1, r"train\.roll_in_steps: must be >= 0"),
    ("roll_in_decay_episodes", -2, r"train\.roll_in_decay_episodes: must be >= 0"),
    ("bc_pretrain", 1, r"train\.bc_pretrain: expected true or false"),
    ("map_extractor", "conv", r"train\.map_extractor: must be one of"),
])
def test_bad_values_name_the_field(field: str, value: Any, match: str, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=match):
        plus(**{field: value})
    from hbrl.cli import app

    text = repr(value).replace("'", '"') if not isinstance(value, bool) else str(value).lower()
    cfg_file = tmp_path / "bad.toml"
    cfg_file.write_text(f'preset = "small"\n[train]\n{field} = {text}\n')
    r = CliRunner().invoke(app, ["train", "--method", "hbrl_plus", "--config", str(cfg_file),
                                 "--out", str(tmp_path / "run")])
    assert r.exit_code == 2, r.output
    assert f"train.{field}" in r.output and "Traceback" not in r.output
    assert not (tmp_path / "run").exists()


def test_cli_train_hbrl_plus_small_end_to_end(tmp_path: Path) -> None:
    from hbrl.cli import app

    out = tmp_path / "run"
    cfg_file = tmp_path / "one-thread.toml"  # the CLI's torch default is every core
    cfg_file.write_text('preset = "small"\n[train]\ntorch_threads = 1\n')
    r = CliRunner().invoke(app, ["train", "--method", "hbrl_plus", "--config", str(cfg_file),
                                 "--episodes", "4", "--seed", "2", "--out", str(out)])
    assert r.exit_code == 0, r.output
    cfg = Config.load(out / "config.toml")
    assert cfg.train.method == "hbrl_plus" and cfg.train.offline_updates == 100  # small preset
    # the run writes the method's values of the "auto" fields: what ran
    assert cfg.explore.planner == "pathmi_service" and cfg.train.critic_layer_norm is True
    assert cfg.train.n_critics == 10
    rows = read_metrics(out / "metrics.csv")
    K_total, K_w = cfg.train.K, cfg.explore.K_w
    assert [r["phase"] for r in rows] == ["explore"] * K_w + ["train"] * (K_total - K_w)
    assert json.loads((out / "run.json").read_text())["status"] == "complete"
    assert (out / "model.pt").is_file()


def test_auto_planner_is_the_methods_demonstrator() -> None:
    paper = Config.preset("small")
    assert paper.explore.planner == "auto"
    assert paper.planner == "pathmi"  # the paper's method, pure SAC and lgcp keep PathMI
    for method, want in (("hbrl", "pathmi"), ("sac", "pathmi"), ("lgcp", "pathmi"),
                         ("hbrl_plus", "pathmi_service")):
        assert paper.override({"train": {"method": method}}).planner == want
    chosen = paper.override({"train": {"method": "hbrl_plus"}, "explore": {"planner": "ucb"}})
    assert chosen.planner == "ucb"  # an explicit planner wins
    assert resolve(chosen).planner == "ucb" and resolve(paper).planner == "pathmi"
    with pytest.raises(ConfigError, match=r"explore\.planner"):
        resolve(paper.override({"explore": {"planner": "automatic"}}))


def test_auto_explore_equals_an_explicit_pathmi_run() -> None:
    """``auto`` is a name for PathMI under the paper's method: the same buffer arrays, and the
    buffer records the resolved config."""
    cfg = Config.preset("small").override({"explore": {"K_w": 1}})
    a = explore(cfg, seed=4)
    b = explore(cfg.override({"explore": {"planner": "pathmi"}}), seed=4)
    assert a.buffer.config == b.buffer.config and a.buffer.config.explore.planner == "pathmi"
    assert a.buffer.config.train.critic_layer_norm is False
    assert np.array_equal(a.buffer.obs, b.buffer.obs)
    assert np.array_equal(a.buffer.actions, b.buffer.actions)
    assert np.array_equal(a.buffer.rewards, b.buffer.rewards)
