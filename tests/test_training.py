"""Phase 2 (`hbrl.training.run`): every method end to end on the small preset, the two transfer
channels, experience loss, behaviour cloning, reproducibility, checkpoints and resume."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.vec_env import DummyVecEnv

from conftest import BACKEND, Stop, tuned
from hbrl.config import Config, ConfigError
from hbrl.envs.env import MultiUAVEnv
from hbrl.methods import method_names
from hbrl.storage import buffer as buffer_io
from hbrl.storage.io import METRIC_COLUMNS, read_eval, read_metrics, write_metrics
from hbrl.training.explore import explore
from hbrl.training.run import (
    ThinnedReplayBuffer,
    TrainEnv,
    TrainInterrupted,
    actor_nll,
    bc_pretrain,
    load_policy,
    make_model,
    resolve_method,
    seed_replay_buffer,
    train,
)

K_W, K = 2, 4  # small runs: 2 warm-start episodes, 2 SAC episodes of T = 50 steps


def small(**train: Any) -> Config:
    return Config.preset("small").override(
        {"env": {"backend": BACKEND}, "explore": {"K_w": K_W}, "train": {"K": K, **train}})


@pytest.fixture(scope="module")
def warm(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A Phase-1 buffer (seed 3) with its metrics CSV next to it, as `hbrl explore` writes."""
    cfg = small().override({"env": {"scenario_seed": 3}})
    res = explore(cfg, K_W, seed=3)
    path = tmp_path_factory.mktemp("warm") / "buf.npz"
    buffer_io.save(path, res.buffer)
    write_metrics(path.with_name("buf.metrics.csv"), res.metrics)
    return path


def without_wall(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if k in METRIC_COLUMNS and k != "wall_s"} for r in rows]


def same_rows(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> bool:
    return json.dumps(without_wall(a)) == json.dumps(without_wall(b))  # NaN == NaN here


# -- method resolution ----------------------------------------------------------------------------

def test_resolve_method() -> None:
    assert resolve_method(warm_start=True) == "hbrl"
    assert resolve_method(warm_start=True, belief_transfer=False) == "buffer_only"
    assert resolve_method(warm_start=True, buffer_seeding=False) == "belief_only"
    assert resolve_method(warm_start=False) == "sac"
    assert resolve_method(warm_start=False, belief_transfer=False) == "sac"
    assert resolve_method(warm_start=False, method="hbrl") == "hbrl"  # Phase 1 inline
    assert resolve_method(warm_start=True, bc=True) == "bc"
    assert resolve_method(warm_start=True, bc=True, method="lgcp") == "lgcp"
    with pytest.raises(ConfigError, match="both channels"):
        resolve_method(warm_start=True, belief_transfer=False, buffer_seeding=False)
    with pytest.raises(ConfigError, match=r"train\.method"):
        resolve_method(warm_start=True, method="ppo")


# -- every method end to end ----------------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("method", method_names())
def test_method_end_to_end(method: str, tmp_path: Path) -> None:
    out = tmp_path / "run"
    seen: list[int] = []
    res = train(tuned(small(), method=method), out, seed=1, on_episode=lambda r: seen.append(r["episode"]))
    rows = read_metrics(out / "metrics.csv")
    assert [r["episode"] for r in rows] == list(range(1, K + 1)) == seen
    phases = [r["phase"] for r in rows]
    if method in ("sac", "sac_plus", "lgcp"):
        assert phases == ["explore" if method == "lgcp" else "train"] * K
    else:  # Phase 1 inline, saved into the run
        assert phases == ["explore"] * K_W + ["train"] * (K - K_W)
        assert len(buffer_io.load(out / "buffer.npz")) == K_W * 50
    learner = ("ent_coef", "actor_loss", "critic_loss")  # SAC's: NaN in planner episodes
    diagnostics = ("entropy", "entropy_tanh", "saturation")  # the plus learner's only
    plus = method in ("hbrl_plus", "sac_plus")
    for r in rows:
        in_loop = method == "hbrl_plus" and r["phase"] == "train"  # q_select by default
        assert 0 <= r["planner_share"] <= 1 if in_loop else math.isnan(r["planner_share"])
        assert math.isfinite(r["q_gap"]) if in_loop else math.isnan(r["q_gap"])
        assert all(math.isfinite(r[c]) for c in METRIC_COLUMNS
                   if c not in ("phase", "planner_share", "q_gap", *learner, *diagnostics))
        if r["phase"] == "train":
            assert all(math.isfinite(r[c]) for c in learner) and r["ent_coef"] > 0
        else:
            assert all(math.isnan(r[c]) for c in learner)
        if r["phase"] == "train" and plus:
            assert 0 <= r["saturation"] <= 1 and r["entropy_tanh"] <= 0
            assert math.isfinite(r["entropy"])
        else:
            assert all(math.isnan(r[c]) for c in diagnostics)
        assert r["reward_mean"] == pytest.approx(r["reward"] / 50)
    # the evaluation at the run's end (small preset: every 4 episodes and the last, 2 scenarios)
    evals = read_eval(out / "eval.csv")
    want = {"lgcp": ["planner"], "hbrl_plus": ["actor", "actor+planner"]}.get(method, ["actor"])
    assert [(r["episode"], r["policy"], r["scenario"]) for r in evals] == [
        (K, p, j) for p in want for j in range(2)]
    assert all(math.isfinite(r["reward"]) and r["reward"] >= 0 for r in evals)
    cfg = Config.load(out / "config.toml")
    assert cfg.train.method == method and cfg.env.scenario_seed == 1  # resolved from the seed
    info = json.loads((out / "run.json").read_text())
    assert info["status"] == "complete" and info["method"] == method and info["K"] == K
    cfg2, policy = load_policy(out)
    assert cfg2 == cfg
    if method == "lgcp":
        assert policy is None and res.model is None
        return
    assert (out / "model.pt").is_file() and any((out / "tb").iterdir())
    pts = sorted((out / "checkpoints").glob("step*.pt"))
    assert pts and all(p.with_suffix(".replay.npz").is_file() for p in pts)
    env = MultiUAVEnv(cfg.env)
    obs, _ = env.reset(seed=0)
    a1, a2 = policy(env, obs), policy(env, obs)  # deterministic actor
    assert a1.shape == (2 * cfg.env.N,) and np.array_equal(a1, a2) and np.abs(a1).max() <= 1
    assert res.stats["n_updates"] > 0 and res.stats["update_s"] > 0 and res.stats["env_s"] > 0


# -- channel 2: the seeded replay buffer ----------------------------------------------------------

def test_seeded_replay_buffer_holds_exactly_the_demonstrations(warm: Path) -> None:
    cfg = small(reward_scale=0.01)
    buf = buffer_io.load(warm, cfg)
    vec = DummyVecEnv([lambda: TrainEnv(MultiUAVEnv(cfg.env), reward_scale=0.01)])
    model = make_model(cfg, vec, method="hbrl", seed=0)
    rb = model.replay_buffer
    assert isinstance(rb, ThinnedReplayBuffer) and rb.size() == 0
    n = seed_replay_buffer(rb, buf, cfg.train.reward_scale)
    M = len(buf)
    assert n == M == rb.size() and rb.pos == M and not rb.full and model._n_updates == 0
    np.testing.assert_array_equal(rb.observations[:M, 0], buf.obs)
    np.testing.assert_array_equal(rb.next_observations[:M, 0], buf.next_obs)
    np.testing.assert_array_equal(rb.actions[:M, 0], buf.actions)
    np.testing.assert_array_equal(rb.rewards[:M, 0], (buf.rewards * 0.01).astype(np.float32))
    np.testing.assert_array_equal(rb.dones[:M, 0], buf.dones.astype(np.float32))
    assert rb.dones[:M, 0].sum() == K_W and not rb.timeouts.any()  # terminal, never truncated
    assert model.learning_starts == 0 and not model.random_warmup  # trains from the first step


def test_seeding_beyond_capacity_keeps_the_newest(warm: Path) -> None:
    cfg = small(buffer_size=64)
    buf = buffer_io.load(warm, cfg)
    vec = DummyVecEnv([lambda: TrainEnv(MultiUAVEnv(cfg.env))])
    rb = make_model(cfg, vec, method="hbrl", seed=0).replay_buffer
    seed_replay_buffer(rb, buf, 1.0)
    M = len(buf)
    assert rb.full and rb.pos == M % 64
    order = (np.arange(M - 64, M) % 64)
    np.testing.assert_array_equal(rb.observations[order, 0], buf.obs[M - 64:])


@pytest.mark.slow
def test_train_seeds_only_for_buffer_methods(warm: Path, tmp_path: Path) -> None:
    got = {m: train(tuned(small(), method=m), tmp_path / m, warm_start=warm, seed=3).stats["seeded"]
           for m in ("buffer_only", "belief_only")}
    assert got == {"buffer_only": K_W * 50, "belief_only": 0}
    rows = read_metrics(tmp_path / "buffer_only" / "metrics.csv")
    ref = read_metrics(warm.with_name("buf.metrics.csv"))  # Phase-1 rows copied from the CSV
    assert same_rows(rows[:K_W], ref)


# -- channel 1: B* for the first SAC episode only -------------------------------------------------

def test_belief_transfer_first_episode_only(warm: Path) -> None:
    cfg = small()
    buf = buffer_io.load(warm, cfg)
    env = TrainEnv(MultiUAVEnv(cfg.env), belief=buf.belief)
    env.reset(seed=0)
    state = env.unwrapped.belief.get_state()
    for k in ("u", "var", "counts", "exposure"):
        np.testing.assert_array_equal(state[k], buf.belief[k])
    assert not state["visits"].any()  # Algorithm 2 restarts visits and staleness
    done = False
    while not done:
        _, _, done, _, _ = env.step(np.zeros(2 * cfg.env.N, np.float32))
    env.reset()
    prior = env.unwrapped.belief.get_state()
    assert not prior["u"].any() and (prior["var"][env.unwrapped.grid.mask] == 1.0).all()
    assert not prior["counts"].any() and not prior["exposure"].any()


@pytest.mark.slow
def test_train_transfers_belief_per_method(warm: Path, tmp_path: Path) -> None:
    buf = buffer_io.load(warm, small())
    lam_star = float(np.exp(buf.belief["u"][MultiUAVEnv(small().env).grid.mask]).mean())
    for method, transfers in (("hbrl", True), ("buffer_only", False)):
        res = train(tuned(small(), method=method), tmp_path / method, warm_start=warm, seed=3)
        phis = res.model.get_env().envs[0].reset_phis
        assert (phis[0][0] == pytest.approx(lam_star)) is transfers
        assert phis[1] == (1.0, 1.0, 0.0)  # the prior B0 for every later episode


# -- experience loss ------------------------------------------------------------------------------

def test_p_loss_thinning_within_binomial_bound(warm: Path) -> None:
    p, n = 0.3, 4000
    cfg = small(p_loss=p)
    buf = buffer_io.load(warm, cfg)
    vec = DummyVecEnv([lambda: TrainEnv(MultiUAVEnv(cfg.env))])
    rb = make_model(cfg.override({"train": {"buffer_size": 10_000}}), vec, method="hbrl",
                    seed=5).replay_buffer
    seed_replay_buffer(rb, buf, 1.0)  # demonstrations are never thinned
    assert rb.size() == len(buf)
    S, A = cfg.env.obs_dim, 2 * cfg.env.N
    for _ in range(n):
        rb.add(np.zeros((1, S)), np.zeros((1, S)), np.zeros((1, A)), np.zeros(1), np.zeros(1),
               [{}])
    kept = rb.size() - len(buf)
    assert kept == rb.kept and rb.offered == n
    sd = math.sqrt(n * p * (1 - p))
    assert abs(kept - n * (1 - p)) < 5 * sd


@pytest.mark.slow
def test_p_loss_argument_overrides_config(warm: Path, tmp_path: Path) -> None:
    res = train(tuned(small(), method="hbrl", p_loss=0.5), tmp_path / "r", warm_start=warm, seed=3)
    assert Config.load(tmp_path / "r" / "config.toml").train.p_loss == 0.5
    n = res.stats["offered"]
    assert n == (K - K_W) * 50 and abs(res.stats["kept"] - n / 2) < 5 * math.sqrt(n / 4)


# -- behaviour cloning ----------------------------------------------------------------------------

def test_bc_lowers_the_nll(warm: Path) -> None:
    cfg = small(bc_epochs=20)
    buf = buffer_io.load(warm, cfg)
    vec = DummyVecEnv([lambda: TrainEnv(MultiUAVEnv(cfg.env))])
    model = make_model(cfg, vec, method="bc", seed=0)
    obs = th.as_tensor(buf.obs)
    act = th.as_tensor(np.clip(buf.actions, -1 + 1e-6, 1 - 1e-6))
    with th.no_grad():
        before = actor_nll(model, obs, act).item()
    history = bc_pretrain(model, buf, cfg, seed=0)
    with th.no_grad():
        after = actor_nll(model, obs, act).item()
    assert len(history) == 20 and history[-1] < history[0] and after < before - 1.0
    assert model.learning_starts == cfg.train.learning_starts and not model.random_warmup


# -- reproducibility, resume, errors -------------------------------------------------------------

@pytest.mark.slow
def test_same_seed_same_metrics(tmp_path: Path) -> None:
    a = train(tuned(small(), method="hbrl"), tmp_path / "a", seed=4)
    b = train(tuned(small(), method="hbrl"), tmp_path / "b", seed=4)
    c = train(tuned(small(), method="hbrl"), tmp_path / "c", seed=5)
    assert same_rows(a.metrics, b.metrics) and not same_rows(a.metrics, c.metrics)
    assert (tmp_path / "a" / "buffer.npz").read_bytes() == (tmp_path / "b" / "buffer.npz").read_bytes()


def test_actor_loss_builds_no_critic_weight_gradient() -> None:
    """The critic's weights get no gradient from a pass on actions that require one (the actor's
    loss) and keep requiring gradients; a pass on replayed actions (the critic's loss) does."""
    from hbrl.training.sac import make_model

    cfg = small().override({"train": {"method": "hbrl_plus"}})
    model = make_model(cfg, DummyVecEnv([lambda: TrainEnv(MultiUAVEnv(cfg.env))]), seed=0)
    obs = th.zeros((4, *model.observation_space.shape))  # type: ignore[misc]  # a Box space
    acts = th.zeros((4, *model.action_space.shape), requires_grad=True)  # type: ignore[misc]  # a Box space
    th.cat(model.critic(obs, acts), dim=1).sum().backward()
    params = list(model.critic.parameters())
    assert acts.grad is not None and float(acts.grad.abs().sum()) > 0
    assert all(p.grad is None and p.requires_grad for p in params)
    th.cat(model.critic(obs, acts.detach()), dim=1).sum().backward()
    assert all(p.grad is not None for p in params)


@pytest.mark.slow
@pytest.mark.parametrize("method", ["sac", "hbrl_plus"])
def test_skipping_critic_weight_gradients_keeps_every_bit(method: str, tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """Training with and without the skip gives the same metrics and the same saved model."""
    import hbrl.training.sac as learner

    cfg = small().override({"train": {"K": 5, "torch_threads": 1}, "explore": {"K_w": 2}})
    a = train(tuned(cfg, method=method), tmp_path / "a", seed=3)
    monkeypatch.setattr(learner, "skip_critic_weight_grads", lambda critic: [])
    b = train(tuned(cfg, method=method), tmp_path / "b", seed=3)
    assert same_rows(a.metrics, b.metrics)
    sa = th.load(tmp_path / "a" / "model.pt", weights_only=False)
    sb = th.load(tmp_path / "b" / "model.pt", weights_only=False)

    def flat(x: Any, pre: str = "") -> dict[str, Any]:
        if isinstance(x, dict):
            return {k: v for key, val in x.items() for k, v in flat(val, f"{pre}/{key}").items()}
        if isinstance(x, list | tuple):
            return {k: v for i, val in enumerate(x) for k, v in flat(val, f"{pre}[{i}]").items()}
        return {pre: x}

    fa, fb = flat(sa), flat(sb)
    tensors = [k for k, v in fa.items() if isinstance(v, th.Tensor)]
    assert fa.keys() == fb.keys() and len(tensors) > 10
    assert all(th.equal(fa[k], fb[k]) for k in tensors)


@pytest.mark.slow
def test_resume_after_interrupt_continues_exactly(warm: Path, tmp_path: Path) -> None:
    cfg = small(K=K_W + 3, checkpoint_every=2)
    ref = train(tuned(cfg, method="hbrl"), tmp_path / "ref", warm_start=warm, seed=3)
    out = tmp_path / "run"
    with pytest.raises(TrainInterrupted, match="--resume"):  # Ctrl-C after SAC episode 1
        train(tuned(cfg, method="hbrl"), out, warm_start=warm, seed=3, on_episode=Stop(K_W + 1))
    assert json.loads((out / "run.json").read_text())["status"] == "interrupted"
    assert not (out / "model.pt").exists()
    with pytest.raises(FileExistsError, match="resume"):
        train(tuned(cfg, method="hbrl"), out, warm_start=warm, seed=3)
    seen: list[int] = []
    res = train(tuned(Config.preset("small"), method="sac"), out, resume=True,
                on_episode=lambda r: seen.append(r["episode"]))
    assert seen == [K_W + 2, K_W + 3] and res.method == "hbrl"
    rows = read_metrics(out / "metrics.csv")
    assert [r["episode"] for r in rows] == list(range(1, K_W + 4))
    assert same_rows(rows, ref.metrics)  # the checkpoint restored every RNG and the buffer
    assert json.loads((out / "run.json").read_text())["status"] == "complete"
    assert train(tuned(cfg, method="hbrl"), out, resume=True).status == "complete"  # nothing left


@pytest.mark.slow
def test_resume_mid_episode_has_no_duplicate_or_missing_episode(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = small(K=4, checkpoint_every=1)
    out = tmp_path / "run"
    step = TrainEnv.step
    calls = {"n": 0}

    def flaky(self: TrainEnv, action: Any) -> Any:
        calls["n"] += 1
        if calls["n"] == 50 + 20:  # mid-way through the second SAC episode
            raise KeyboardInterrupt
        return step(self, action)

    monkeypatch.setattr(TrainEnv, "step", flaky)
    with pytest.raises(TrainInterrupted, match="after 1 of 4 SAC episodes"):
        train(tuned(cfg, method="sac"), out, seed=2)
    monkeypatch.setattr(TrainEnv, "step", step)
    assert [r["episode"] for r in read_metrics(out / "metrics.csv")] == [1]
    train(tuned(cfg, method="sac"), out, resume=True)
    assert [r["episode"] for r in read_metrics(out / "metrics.csv")] == [1, 2, 3, 4]


@pytest.mark.slow
def test_lgcp_resume(tmp_path: Path) -> None:
    cfg = small(checkpoint_every=1)
    ref = train(tuned(cfg, method="lgcp"), tmp_path / "ref", seed=2)
    with pytest.raises(TrainInterrupted):
        train(tuned(cfg, method="lgcp"), tmp_path / "run", seed=2, on_episode=Stop(2))
    train(tuned(cfg, method="lgcp"), tmp_path / "run", resume=True)
    assert same_rows(read_metrics(tmp_path / "run" / "metrics.csv"), ref.metrics)


@pytest.mark.slow
def test_incompatible_buffer_is_rejected_before_writing(warm: Path, tmp_path: Path) -> None:
    cfg = small().override({"env": {"N": 3}})
    with pytest.raises(buffer_io.BufferFileError, match=r"N \(fleet size\) 2 does not match"):
        train(tuned(cfg, method="hbrl"), tmp_path / "run", warm_start=warm)
    assert not (tmp_path / "run").exists()
    with pytest.raises(ConfigError, match=r"train\.K"):
        train(tuned(small(), method="hbrl", K=K_W), tmp_path / "run", warm_start=warm)


@pytest.mark.slow
def test_model_file_is_weights_only(warm: Path, tmp_path: Path) -> None:
    train(tuned(small(K=K_W + 1), method="buffer_only"), tmp_path / "r", warm_start=warm, seed=3)
    blob = th.load(tmp_path / "r" / "model.pt", weights_only=True)
    assert blob["method"] == "buffer_only" and "policy" in blob
    (tmp_path / "r" / "model.pt").write_bytes(b"not a model")
    with pytest.raises(ValueError, match=r"model\.pt"):
        load_policy(tmp_path / "r")


@pytest.mark.slow
def test_interrupt_after_the_last_episode_resumes_to_complete(warm: Path, tmp_path: Path) -> None:
    cfg = small(K=K_W + 1)
    with pytest.raises(TrainInterrupted):
        train(tuned(cfg, method="hbrl"), tmp_path / "r", warm_start=warm, seed=3, on_episode=Stop(K_W + 1))
    res = train(tuned(cfg, method="hbrl"), tmp_path / "r", resume=True)
    assert res.status == "complete" and (tmp_path / "r" / "model.pt").is_file()
    assert [r["episode"] for r in read_metrics(tmp_path / "r" / "metrics.csv")] == [1, 2, 3]
