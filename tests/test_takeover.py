"""The learner that takes over: evaluation during training, the cold twin ``sac_plus``, the plus
learner's update and its options (the remedies of the warm-start study), on the small preset."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv

from conftest import BACKEND, tuned
from hbrl.config import Config, ConfigError
from hbrl.envs.env import MultiUAVEnv
from hbrl.storage.io import METRIC_COLUMNS, read_eval, read_metrics
from hbrl.sweeps.experiment import run_name
from hbrl.training.planner_loop import choose
from hbrl.training.run import train
from hbrl.training.sac import aggregate, make_model
from hbrl.training.train_eval import EVAL_STREAM, eval_points, eval_seed, final_eval_return
from hbrl.training.wrappers import TrainEnv

K_W, K = 2, 4


def small(**train: Any) -> Config:
    return Config.preset("small").override(
        {"env": {"backend": BACKEND}, "explore": {"K_w": K_W},
         "train": {"K": K, "torch_threads": 1, "offline_updates": 20, **train}})


def rows_of(path: Path) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in read_metrics(path)]


def same(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> bool:
    def key(v: Any) -> Any:
        return "nan" if isinstance(v, float) and math.isnan(v) else v
    return [{k: key(v) for k, v in r.items()} for r in a] == [
        {k: key(v) for k, v in r.items()} for r in b]


# -- evaluation during training -------------------------------------------------------------------

def test_eval_points_and_seeds() -> None:
    assert eval_points(10, 4) == [4, 8, 10] and eval_points(8, 4) == [4, 8]
    assert eval_points(10, 0) == [] and eval_points(3, 5) == [3]
    seeds = [eval_seed(7, j) for j in range(5)]
    assert len(set(seeds)) == 5 and seeds == [eval_seed(7, j) for j in range(5)]
    assert eval_seed(8, 0) != eval_seed(7, 0)
    expected = int(np.random.SeedSequence([7, EVAL_STREAM, 3]).generate_state(1)[0])
    assert eval_seed(7, 3) == expected


def test_final_eval_return_prefers_the_deployed_policy() -> None:
    rows = [{"episode": 4, "policy": "actor", "reward": 10.0},
            {"episode": 8, "policy": "actor", "reward": 1.0},
            {"episode": 8, "policy": "actor", "reward": 3.0},
            {"episode": 8, "policy": "actor+planner", "reward": 7.0},
            {"episode": 8, "policy": "actor+planner", "reward": 9.0}]
    assert final_eval_return(rows) == 8.0  # the last point, actor+planner: (7 + 9) / 2
    assert final_eval_return(rows[:3]) == 2.0  # no actor+planner: the actor's (1 + 3) / 2
    assert final_eval_return([{"episode": 2, "policy": "planner", "reward": 5.0}]) == 5.0
    assert final_eval_return([]) is None


@pytest.mark.slow
@pytest.mark.parametrize("method", ["sac", "hbrl_plus"])
def test_evaluation_leaves_training_bit_identical(method: str, tmp_path: Path) -> None:
    """Evaluating after every episode draws from no stream of training: the metrics and the
    final weights are the same bits as without evaluation."""
    on = train(small(method=method, eval_every=1), tmp_path / "on", seed=5)
    off = train(small(method=method, eval_every=0), tmp_path / "off", seed=5)
    assert same(rows_of(tmp_path / "on" / "metrics.csv"), rows_of(tmp_path / "off" / "metrics.csv"))
    a, b = on.model.policy.state_dict(), off.model.policy.state_dict()  # type: ignore[union-attr]
    assert a.keys() == b.keys() and all(th.equal(a[k], b[k]) for k in a)
    assert not (tmp_path / "off" / "eval.csv").exists()
    evals = read_eval(tmp_path / "on" / "eval.csv")
    points = sorted({r["episode"] for r in evals})
    assert points == [1, 2, 3, 4]
    if method == "hbrl_plus":  # the planner flies Phase 1; then the actor, alone and with it
        assert {r["policy"] for r in evals if r["episode"] <= K_W} == {"planner"}
        assert {r["policy"] for r in evals if r["episode"] > K_W} == {"actor", "actor+planner"}
        shares = [r["planner_share"] for r in evals if r["policy"] == "actor+planner"]
        assert all(0 <= s <= 1 for s in shares)
    else:
        assert {r["policy"] for r in evals} == {"actor"}
    # every evaluation is deterministic: the same scenario twice gives the same return
    assert on.stats["eval_s"] > 0


@pytest.mark.slow
def test_evaluation_scenarios_are_shared_by_the_methods_of_a_seed(tmp_path: Path) -> None:
    """Common random numbers: the planner alone (lgcp) and the Phase-1 rows of a warm start on
    the same seed fly the same evaluation episodes, so their rows are equal; the planner's rows
    repeat at each point (it does not learn)."""
    planner = {"explore": {"planner": "pathmi_service"}}
    lgcp = train(small(method="lgcp", eval_every=1).override(planner), tmp_path / "l", seed=2)
    plus = train(small(method="hbrl_plus", eval_every=1, K=K_W + 1).override(planner),
                 tmp_path / "p", seed=2)
    assert lgcp.status == plus.status == "complete"
    a = [r for r in read_eval(tmp_path / "l" / "eval.csv") if r["episode"] <= K_W]
    b = [r for r in read_eval(tmp_path / "p" / "eval.csv") if r["episode"] <= K_W]
    strip = [{k: v for k, v in r.items() if k != "wall_s"} for r in a]
    assert same(strip, [{k: v for k, v in r.items() if k != "wall_s"} for r in b])
    by_point = {}
    for r in a:
        by_point.setdefault(r["scenario"], set()).add(r["reward"])
    assert all(len(v) == 1 for v in by_point.values())  # the same return at every point
    # and the evaluation episodes are not the training ones
    train_rewards = {r["reward"] for r in read_metrics(tmp_path / "l" / "metrics.csv")}
    assert not train_rewards & {r["reward"] for r in a}


@pytest.mark.slow
def test_planner_only_run_is_evaluated_with_its_own_planner(tmp_path: Path) -> None:
    """`hbrl evaluate` flies a planner-only run with the planner it ran, not PathMI."""
    from hbrl.planners import make_planner
    from hbrl.results.evaluation import evaluate_policies, load_run, rollouts

    cfg = small(method="lgcp", eval_every=0).override({"explore": {"planner": "ucb"}})
    train(cfg, tmp_path / "r", seed=1)
    run = load_run(tmp_path / "r")
    ev = evaluate_policies({"lgcp": [run]}, [11, 12], snap_at=[], gif_label=None, notes=[])
    got = [r["reward"] for r in ev.runs[run.path].rows]
    env_cfg = run.config.env.replace(scenario_seed=1)  # type: ignore[union-attr]
    for name, equal in (("ucb", True), ("pathmi", False)):
        plan = make_planner(name, config=run.config.explore, seed=1)  # type: ignore[union-attr]
        ref = rollouts(env_cfg, lambda e, _o, p=plan: p.act(e), plan.reset, [11, 12], [], False)
        assert (got == [r["reward"] for r in ref.rows]) is equal


# -- the cold twin and the plus learner's update ---------------------------------------------------

@pytest.mark.slow
def test_sac_plus_is_hbrl_plus_learner_cold(tmp_path: Path) -> None:
    res = train(small(method="sac_plus"), tmp_path / "r", seed=3)
    cfg = Config.load(tmp_path / "r" / "config.toml")
    assert cfg.train.n_critics == 10 and cfg.train.critic_layer_norm is True
    assert len(res.model.critic.q_networks) == 10  # type: ignore[union-attr]
    rows = read_metrics(tmp_path / "r" / "metrics.csv")
    assert [r["phase"] for r in rows] == ["train"] * K  # K SAC episodes, no Phase 1
    assert not (tmp_path / "r" / "buffer.npz").exists()
    assert all(math.isnan(r["planner_share"]) for r in rows)
    assert res.stats["planner_steps"] == 0 and res.stats["seeded"] == 0


@pytest.mark.slow
def test_plus_update_with_base_options_is_sb3s_update(tmp_path: Path) -> None:
    """The plus learner's update, written out, is SB3's SAC.train to the bit: sac_plus with
    SB3's two plain critics and the paper's temperature trains exactly as sac."""
    learner = {"n_critics": 2, "critic_layer_norm": False, "target_entropy_scale": 1.0}
    a = train(small(method="sac_plus", **learner), tmp_path / "a", seed=4)
    b = train(small(method="sac"), tmp_path / "b", seed=4)
    ra = [{k: v for k, v in r.items() if k not in ("entropy", "entropy_tanh", "saturation")}
          for r in rows_of(tmp_path / "a" / "metrics.csv")]
    rb = [{k: v for k, v in r.items() if k not in ("entropy", "entropy_tanh", "saturation")}
          for r in rows_of(tmp_path / "b" / "metrics.csv")]
    assert same(ra, rb)
    sa, sb = a.model.policy.state_dict(), b.model.policy.state_dict()  # type: ignore[union-attr]
    assert all(th.equal(sa[k], sb[k]) for k in sa)


@pytest.mark.slow
def test_ibrl_bootstrap_matches_a_hand_computation(tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """On a tiny batch, the target the critics regress on in one update is
    r + gamma (1 - d) max(min_j Q'_j(s', a') - alpha log pi(a'|s'), min_j Q'_j(s', mu(s'))),
    with mu(s') the planner's proposal stored with the same row: computed here by hand, row by
    row, from the networks before the update, and captured from the update itself."""
    import hbrl.training.sac as sac

    res = train(small(method="hbrl_plus", n_critics=3), tmp_path / "r", seed=6)
    model = res.model
    assert model is not None
    rb: Any = model.replay_buffer
    rb.demo_ratio = 0.0  # the ring only, so that the rows are found by their index
    n = rb.size()
    np.random.seed(123)  # noqa: NPY002 - SB3 samples with NumPy's global generator
    idx = np.random.randint(0, n, size=5)  # noqa: NPY002 - the rows the update will draw
    obs = th.as_tensor(rb.observations[idx, 0])
    nxt = th.as_tensor(rb.next_observations[idx, 0])
    mu = rb.next_planner_actions[idx, 0]
    assert np.abs(mu).sum() > 0  # real proposals, aligned with the rows below
    alpha = float(th.exp(model.log_ent_coef.detach()))  # type: ignore[union-attr]
    th.manual_seed(77)
    with th.no_grad():
        model.actor.action_log_prob(obs)  # the update's first draw: the actor at s
        a_next, lp_next = model.actor.action_log_prob(nxt)
        hand = []
        for i in range(5):
            q_pi = min(float(q[i]) for q in model.critic_target(nxt, a_next)) - alpha * float(lp_next[i])
            q_mu = min(float(q[i]) for q in model.critic_target(nxt, th.as_tensor(mu)))
            r, d = float(rb.rewards[idx[i], 0]), float(rb.dones[idx[i], 0])
            hand.append(r + model.gamma * (1 - d) * max(q_pi, q_mu))
    captured: list[th.Tensor] = []
    real = sac.F.mse_loss

    def spy(q: th.Tensor, target: th.Tensor) -> th.Tensor:
        captured.append(target.detach().clone())
        return real(q, target)

    monkeypatch.setattr(sac.F, "mse_loss", spy)
    np.random.seed(123)  # noqa: NPY002
    th.manual_seed(77)
    model.plus_update(1, 5)
    np.testing.assert_allclose(captured[0].numpy()[:, 0], hand, rtol=1e-5)


def test_aggregation_and_selection_rules() -> None:
    q = th.tensor([[1.0, 3.0], [2.0, 2.0], [5.0, -1.0]])
    assert aggregate(q, "min")[:, 0].tolist() == [1.0, 2.0, -1.0]
    assert aggregate(q, "mean")[:, 0].tolist() == [2.0, 2.0, 2.0]
    # for two critics and kappa 1 the lower confidence bound is their minimum
    assert aggregate(q, "lcb", 1.0)[:, 0].tolist() == [1.0, 2.0, -1.0]
    q3 = th.tensor([[0.0, 3.0, 6.0]])  # mean 3, population sd sqrt(6)
    assert aggregate(q3, "lcb", 2.0).item() == pytest.approx(3 - 2 * math.sqrt(6))
    assert choose(1.0, 2.0, "max", 1.0, None) and not choose(2.0, 2.0, "max", 1.0, None)
    rng = np.random.default_rng(0)
    picks = [choose(0.0, 1.0, "soft", 1.0, rng) for _ in range(4000)]
    assert abs(np.mean(picks) - 1 / (1 + math.exp(-1))) < 0.03  # sigmoid(1) = 0.731
    assert choose(0.0, 1.0, "soft", 1.0, None)  # deterministic: greedy


@pytest.mark.slow
@pytest.mark.parametrize("level", [
    {"target_critics": 2, "actor_q": "mean", "bootstrap_entropy": False},
    {"select_critics": "target", "select_rule": "lcb", "select_kappa": 1.0},
    {"select_rule": "soft", "select_beta": 0.5},
    {"target_entropy_scale": 0.5, "ent_reset": True},
    {"qfilter_bc": 1.0},
    {"critic_dropout": 0.05},
])
def test_each_remedy_level_trains_and_resumes_exactly(level: dict[str, Any], tmp_path: Path) -> None:
    from conftest import Stop
    from hbrl.training.run import TrainInterrupted

    cfg = small(method="hbrl_plus", K=K_W + 3, checkpoint_every=1, n_critics=3, **level)
    ref = train(cfg, tmp_path / "ref", seed=8)
    rows = rows_of(tmp_path / "ref" / "metrics.csv")
    assert all(math.isfinite(r["reward"]) and math.isfinite(r["critic_loss"]) for r in rows
               if r["phase"] == "train")
    with pytest.raises(TrainInterrupted):
        train(cfg, tmp_path / "run", seed=8, on_episode=Stop(K_W + 1))
    train(cfg, tmp_path / "run", resume=True)
    assert same(rows_of(tmp_path / "run" / "metrics.csv"), rows)
    if "target_entropy_scale" in level:
        assert ref.model.target_entropy == -0.5 * 4  # type: ignore[union-attr]
        assert ref.stats["warmup"][-1]["stage"] == "ent_reset"


@pytest.mark.slow
def test_critic_first_warmup_freezes_the_actor_while_the_planner_flies(tmp_path: Path) -> None:
    cfg = small(method="hbrl_plus", K=K_W + 3, actor_freeze_episodes=2, actor_warmup_updates=30,
                offline_updates=10)
    captured: list[dict[str, Any]] = []
    res = train(cfg, tmp_path / "r", seed=9, on_episode=lambda r: captured.append(dict(r)))
    rows = [r for r in read_metrics(tmp_path / "r" / "metrics.csv") if r["phase"] == "train"]
    assert [r["planner_share"] for r in rows[:2]] == [1.0, 1.0]  # the planner flew
    assert all(math.isnan(r["actor_loss"]) for r in rows[:2])  # and the actor did not learn
    assert math.isfinite(rows[2]["actor_loss"]) and math.isfinite(rows[0]["critic_loss"])
    assert res.model.actor_updates == 50  # type: ignore[union-attr]  # its one episode after the release


def test_config_checks_of_the_new_fields() -> None:
    with pytest.raises(ConfigError, match=r"train\.eval_episodes"):
        small(eval_episodes=0)
    with pytest.raises(ConfigError, match=r"train\.select_rule"):
        small(select_rule="best")
    with pytest.raises(ConfigError, match=r"train\.target_critics"):
        small(n_critics=2, target_critics=3)
    with pytest.raises(ConfigError, match=r"train\.target_entropy_scale"):
        small(target_entropy_scale="half")
    with pytest.raises(ConfigError, match=r"train\.critic_dropout.*LayerNorm"):
        small(critic_dropout=0.01, critic_layer_norm=False)
    with pytest.raises(ConfigError, match=r"train\.critic_dropout"):
        small(critic_dropout=1.0)
    assert small(target_entropy_scale=0.5).train.target_entropy_scale == 0.5


def test_run_names_follow_what_runs() -> None:
    """A run's name digests what it runs: setting a field to its default keeps the name (so a
    field added later with a default renames nothing); the method's own value of an "auto" field
    is part of it, so a change of a method's defaults renames its runs and no other's."""
    import hbrl.methods as methods

    base = Config.preset("small")
    same_default = base.override({"train": {"qfilter_bc": 0.0, "bootstrap_entropy": True}})
    assert run_name(base, "sac", 0) == run_name(same_default, "sac", 0)
    changed = base.override({"train": {"bootstrap_entropy": False}})
    assert run_name(base, "sac", 0) != run_name(changed, "sac", 0)
    assert run_name(base, "sac", 0) != run_name(base, "sac", 1)
    # "auto" resolved: sac's n_critics is the paper's 2, written out or not
    assert run_name(base, "sac", 0) == run_name(
        base.override({"train": {"n_critics": 2, "critic_layer_norm": False}}), "sac", 0)
    plus, sac = run_name(base, "hbrl_plus", 0), run_name(base, "sac", 0)
    patched = dict(methods.METHODS)
    rec = patched["hbrl_plus"]
    patched["hbrl_plus"] = type(rec)(**{**rec.__dict__, "defaults": {**rec.defaults,
                                                                     "train.n_critics": 4}})
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(methods, "METHODS", patched)
        assert run_name(base, "hbrl_plus", 0) != plus and run_name(base, "sac", 0) == sac


def test_train_env_stack_records_unscaled_rewards() -> None:
    cfg = small()
    env = TrainEnv(MultiUAVEnv(cfg.env), reward_scale=0.5)
    env.reset(seed=0)
    total, scaled = 0.0, 0.0
    done = False
    while not done:
        _, r, done, _, info = env.step(env.action_space.sample())
        total += info["reward_unscaled"]
        scaled += r
    assert info["episode_stats"]["reward"] == pytest.approx(total)
    assert scaled == pytest.approx(0.5 * total)
    model = make_model(tuned(cfg, method="sac"), DummyVecEnv([lambda: env]), seed=0)
    assert model.target_entropy == -4.0 and not model.plus
    assert set(METRIC_COLUMNS) >= {"entropy", "entropy_tanh", "saturation", "q_gap"}


def test_experiment_files_set_fields_per_method(tmp_path: Path) -> None:
    """A ``[method.<name>]`` table sets fields of that method's runs only; unknown methods and
    fields are errors naming the file."""
    from hbrl.sweeps.experiment import load_experiment

    f = tmp_path / "e.toml"
    f.write_text('name = "e"\npreset = "small"\nmethods = ["hbrl", "lgcp"]\nseeds = 2\n'
                 '[method.lgcp]\nexplore = { planner = "pathmi_service" }\n')
    runs = load_experiment(f).runs()
    planners = {(r.method, r.seed): r.config.explore.planner for r in runs}
    assert planners == {("hbrl", 0): "auto", ("hbrl", 1): "auto",
                        ("lgcp", 0): "pathmi_service", ("lgcp", 1): "pathmi_service"}
    plain = tmp_path / "p.toml"
    plain.write_text('name = "e"\npreset = "small"\nmethods = ["hbrl", "lgcp"]\nseeds = 2\n')
    names = {(r.method, r.seed): r.name for r in load_experiment(plain).runs()}
    assert all(names[(r.method, r.seed)] == r.name for r in runs if r.method == "hbrl")
    assert all(names[(r.method, r.seed)] != r.name for r in runs if r.method == "lgcp")
    f.write_text(f.read_text().replace("[method.lgcp]", "[method.nope]"))
    with pytest.raises(ConfigError, match=r"method\.nope"):
        load_experiment(f)
    f.write_text(f.read_text().replace("[method.nope]", "[method.lgcp]")
                 .replace("planner =", "plannr ="))
    with pytest.raises(ConfigError, match=r"explore\.plannr"):
        load_experiment(f)


def test_belief_parameters_are_one_object_of_the_env_config() -> None:
    """The belief's parameters live once, in BeliefParams, nested in EnvConfig; keywords, TOML
    and attributes keep the paper's flat symbols; the PCG tolerance and cap are settable and reach
    the belief."""
    from hbrl.config import BeliefParams, EnvConfig

    cfg = EnvConfig.preset("small", tau=2.0, solver="pcg_tol", pcg_tol=1e-6, pcg_max_iter=40)
    assert cfg.belief == BeliefParams(tau=2.0, solver="pcg_tol", pcg_tol=1e-6, pcg_max_iter=40)
    assert (cfg.tau, cfg.pcg_tol, cfg.pcg_max_iter) == (2.0, 1e-6, 40)
    flat = EnvConfig.preset("small").to_dict()
    table = {"tau": 2.0, "solver": "pcg_tol", "pcg_tol": 1e-6, "pcg_max_iter": 40}
    others = {k: v for k, v in flat.items() if k not in BeliefParams.__dataclass_fields__}
    assert EnvConfig.from_dict({**others, "belief": table}) == cfg
    with pytest.raises(ConfigError, match=r"^env\.tau: given both"):
        EnvConfig.from_dict({**flat, "belief": table})
    text = Config.preset("small").override({"env": {"pcg_tol": 1e-6}}).to_toml()
    assert "pcg_tol = 1e-06" in text and "[env.belief]" not in text  # flat in [env]
    assert Config.from_toml(text).env.pcg_tol == 1e-6
    env = MultiUAVEnv(cfg)
    assert env.belief.params.pcg_max_iter == 40
    with pytest.raises(ConfigError, match=r"^env\.pcg_max_iter"):
        EnvConfig.preset("small", pcg_max_iter=0)
    with pytest.raises(ConfigError, match=r"^env\.taux.*'tau'"):
        EnvConfig.preset("small", taux=1.0)


def test_dropout_critics_train_with_dropout_and_act_without(tmp_path: Path) -> None:
    """DroQ's critics: Dropout before each LayerNorm, active in the critics' updates (two passes
    on the same batch differ), off when they act and in the target critics (equal passes); a
    reloaded policy has the same modules."""
    from hbrl.training.run import load_policy

    res = train(small(method="sac_plus", n_critics=2, critic_dropout=0.3, eval_every=0),
                tmp_path / "r", seed=2)
    model = res.model
    assert model is not None
    kinds = [type(m).__name__ for m in model.critic.q_networks[0]]
    assert kinds[:4] == ["Linear", "Dropout", "LayerNorm", "ReLU"]
    obs = th.zeros((8, *model.observation_space.shape))  # type: ignore[misc]
    act = th.zeros((8, *model.action_space.shape))  # type: ignore[misc]
    with th.no_grad():
        model.critic.train()
        a, b = model.critic(obs, act)[0], model.critic(obs, act)[0]
        assert not th.equal(a, b)
        model.critic.eval()
        assert th.equal(model.critic(obs, act)[0], model.critic(obs, act)[0])
        assert th.equal(model.critic_target(obs, act)[0], model.critic_target(obs, act)[0])
    cfg, policy = load_policy(tmp_path / "r")
    assert cfg.train.critic_dropout == 0.3 and policy is not None
