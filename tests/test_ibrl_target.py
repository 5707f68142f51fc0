"""The learner's arithmetic against hand computations on tiny batches.

* The critic target of ``hbrl_plus`` with the planner in the loop (IBRL's bootstrap, in
  `hbrl.training.sac.HbrlSAC.plus_update`): ``r + gamma (1 - d) max(min_i Q'_i(s', a') - alpha log pi(a' |
  s'), min_i Q'_i(s', mu(s')))``, with every target critic evaluated here layer by layer in NumPy
  from its weights, on a batch of 6 transitions where each branch wins at least once and one
  transition is terminal.
* The planner's proposals kept beside the replay ring and the demo buffer (`hbrl.training.replay`): every
  sampled row carries the proposal stored with its own transition, through a wrap-around of the
  ring and the RLPD mix with the demonstrations, whose next proposal is the planner's next action
  within its episode (zeros after a terminal step), written out by hand.

Everything here is seeded (the seeds are printed with a failure)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv

import hbrl.training.sac
from conftest import BACKEND
from hbrl.config import Config
from hbrl.envs.env import MultiUAVEnv
from hbrl.methods import get_method
from hbrl.training.replay import (
    DemoStore,
    PlannerReplaySamples,
    ThinnedReplayBuffer,
    next_planner_actions,
)
from hbrl.training.run import TrainEnv, make_model, planner_loop

MODEL_SEED = 7  #: the seed of the model (its networks' initial weights)
BATCH_SEED = 11  #: the seed of the hand-made batch
GAMMA = 0.9


def _model() -> Any:
    cfg = Config.preset("small").override(
        {"env": {"backend": BACKEND}, "explore": {"K_w": 1},
         "train": {"K": 2, "method": "hbrl_plus", "planner_in_loop": "q_select",
                   "n_critics": 3, "critic_layer_norm": False, "hidden": [16, 16],
                   "gamma": GAMMA, "torch_threads": 1, "ent_coef_init": "auto_0.001"}})
    vec = DummyVecEnv([lambda: TrainEnv(MultiUAVEnv(cfg.env), reward_scale=cfg.train.reward_scale)])
    model = make_model(cfg, vec, seed=MODEL_SEED,
                       loop=planner_loop(cfg, get_method("hbrl_plus"), MODEL_SEED))
    assert model.loop.bootstrap and model.opts.bootstrap_entropy and not model.opts.target_critics
    return model


def _q_by_hand(q_net: th.nn.Sequential, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
    """One critic's values, layer by layer in float64 NumPy: Linear, ReLU, ..., Linear."""
    x = np.concatenate([obs.reshape(len(obs), -1), act], axis=1).astype(np.float64)
    for layer in q_net:
        if isinstance(layer, th.nn.Linear):
            x = x @ layer.weight.detach().numpy().astype(np.float64).T \
                + layer.bias.detach().numpy().astype(np.float64)
        elif isinstance(layer, th.nn.ReLU):
            x = np.maximum(x, 0.0)
        else:
            raise AssertionError(f"a layer the hand computation does not know: {layer}")
    return x[:, 0]


def test_the_ibrl_bootstrap_target_is_the_hand_computed_one(monkeypatch: pytest.MonkeyPatch
                                                            ) -> None:
    model = _model()
    n, obs_dim = 6, model.observation_space.shape[0]
    act_dim = model.action_space.shape[0]
    rng = np.random.default_rng(BATCH_SEED)
    obs = rng.uniform(0, 1, (n, obs_dim)).astype(np.float32)
    next_obs = rng.uniform(0, 1, (n, obs_dim)).astype(np.float32)
    actions = rng.uniform(-1, 1, (n, act_dim)).astype(np.float32)
    rewards = np.array([1.0, -0.5, 2.0, 0.25, 0.0, 3.0], np.float32)
    dones = np.array([0, 0, 1, 0, 0, 0], np.float32)
    # the planner's next proposals: random ones in rows 0-2, and in rows 3-5 the best by the
    # target critics of the corners of the action box and 256 random actions (so that the
    # planner's branch wins there, with the small temperature here)
    mu = rng.uniform(-1, 1, (n, act_dim)).astype(np.float32)
    corners = np.array(np.meshgrid(*[[-1.0, 1.0]] * act_dim)).reshape(act_dim, -1).T
    candidates = np.concatenate([corners, rng.uniform(-1, 1, (256, act_dim))]).astype(np.float32)
    for i in (3, 4, 5):
        here = np.repeat(next_obs[i:i + 1], len(candidates), 0)
        q = np.min([_q_by_hand(net, here, candidates) for net in model.critic_target.q_networks],
                   axis=0)
        mu[i] = candidates[int(np.argmax(q))]
    batch = PlannerReplaySamples(th.as_tensor(obs), th.as_tensor(actions), th.as_tensor(next_obs),
                                 th.as_tensor(dones[:, None]), th.as_tensor(rewards[:, None]),
                                 None, th.as_tensor(mu), None)
    monkeypatch.setattr(model.replay_buffer, "sample", lambda *a, **k: batch)

    # what the actor draws in the update: recorded as the update draws it
    drawn: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    real = model.actor.action_log_prob

    def recording(o: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        a, lp = real(o)
        drawn.append((o.detach().numpy().copy(), a.detach().numpy().copy(),
                      lp.detach().numpy().copy()))
        return a, lp

    monkeypatch.setattr(model.actor, "action_log_prob", recording)
    # the target the critics are fitted to: the second argument of every mse_loss
    targets: list[np.ndarray] = []
    real_mse = hbrl.training.sac.F.mse_loss

    class F:
        @staticmethod
        def mse_loss(q: th.Tensor, target: th.Tensor) -> th.Tensor:
            targets.append(target.detach().numpy().copy())
            return real_mse(q, target)

    monkeypatch.setattr(hbrl.training.sac, "F", F)
    alpha = float(np.exp(model.log_ent_coef.detach().numpy()[0]))  # before the update moves it
    q_nets = list(model.critic_target.q_networks)
    weights = [{k: v.clone() for k, v in net.state_dict().items()} for net in q_nets]
    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(None, []))  # the update records its losses; nowhere to write here
    model.plus_update(1, n)

    # the target critics as they were when the target was computed (the update moves them after)
    for net, w in zip(q_nets, weights, strict=True):
        net.load_state_dict(w)
    (_, a_next, lp_next) = next(d for d in drawn if np.array_equal(d[0], next_obs))
    soft = np.min([_q_by_hand(q, next_obs, a_next) for q in q_nets], axis=0) - alpha * lp_next
    hard = np.min([_q_by_hand(q, next_obs, mu) for q in q_nets], axis=0)
    want = rewards + GAMMA * (1 - dones) * np.maximum(soft, hard)
    assert len(targets) == 3  # one per critic, the same target
    seeds = f"model seed {MODEL_SEED}, batch seed {BATCH_SEED}"
    for t in targets:
        np.testing.assert_allclose(t[:, 0], want, rtol=1e-5, atol=1e-5, err_msg=seeds)
    live = dones == 0
    assert (soft[live] > hard[live]).any() and (hard[live] > soft[live]).any(), (soft, hard, seeds)
    assert targets[0][2, 0] == pytest.approx(rewards[2])  # terminal: no bootstrap at all


def _ring(size: int, obs_dim: int = 3, act_dim: int = 2) -> ThinnedReplayBuffer:
    return ThinnedReplayBuffer(size, spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32),
                               spaces.Box(-1, 1, (act_dim,), np.float32), device="cpu",
                               planner_actions=True, proposals=True)


def test_sampled_rows_carry_their_own_planner_proposals() -> None:
    """Transition k has reward k, observation (k, k, k), next observation k + 0.5, action
    (k, -k) / 100, proposal at its state (k, 10 k) / 1000 and at its next state (k, -10 k) / 1000.
    12 of them into a ring of 8 (the first 4 overwritten), then demonstrations of two episodes
    in the demo buffer, half of each minibatch from it."""
    rb = _ring(8)
    for k in range(12):
        rb.add(np.full((1, 3), k, np.float32), np.full((1, 3), k + 0.5, np.float32),
               np.array([[k, -k]], np.float32) / 100, np.array([k], np.float32),
               np.array([k == 6], np.float32),
               [{"planner_action": np.array([k, -10 * k], np.float32) / 1000,
                 "proposal": np.array([k, 10 * k], np.float32) / 1000}])
    # demonstrations j = 0..4: reward -(j + 1), episodes {0, 1, 2} and {3, 4}; each one's next
    # proposal is the next demonstration's action in its episode, zeros at each episode's end
    demo_actions = np.array([[0.1, 0.2], [0.3, 0.4], [0.5, 0.6], [0.7, 0.8], [0.9, 1.0]],
                            np.float32)
    demo_next = np.array([[0.3, 0.4], [0.5, 0.6], [0.0, 0.0], [0.9, 1.0], [0.0, 0.0]],
                         np.float32)
    dones = np.array([0, 0, 1, 0, 1], np.float32)
    np.testing.assert_array_equal(next_planner_actions(demo_actions, dones), demo_next)
    j = np.arange(5, dtype=np.float32)
    rb.demo = DemoStore(np.repeat(-j[:, None] - 1, 3, 1), demo_actions, -(j + 1),
                        np.repeat(-j[:, None] - 1.5, 3, 1), dones, demo_next, demo_actions)
    rb.demo_ratio = 0.5
    np.random.seed(BATCH_SEED)  # noqa: NPY002 - SB3 samples from NumPy's global generator
    seen_ring, seen_demo = set(), set()
    for _ in range(20):
        s = rb.sample(8)
        assert isinstance(s, PlannerReplaySamples)
        for row in range(8):
            r = float(s.rewards[row, 0])
            obs, nxt = s.observations[row].numpy(), s.next_observations[row].numpy()
            npa, pa = s.next_planner_actions[row].numpy(), s.planner_actions[row].numpy()
            if r >= 0:  # the ring's transition k: only the 8 newest survive
                k = int(r)
                assert 4 <= k < 12, (k, BATCH_SEED)
                seen_ring.add(k)
                np.testing.assert_array_equal(obs, [k] * 3)
                np.testing.assert_array_equal(nxt, [k + 0.5] * 3)
                np.testing.assert_allclose(s.actions[row].numpy(), np.array([k, -k]) / 100)
                np.testing.assert_allclose(npa, np.array([k, -10 * k]) / 1000, err_msg=str(k))
                np.testing.assert_allclose(pa, np.array([k, 10 * k]) / 1000, err_msg=str(k))
                assert float(s.dones[row, 0]) == (k == 6)
            else:  # demonstration d
                d = int(-r) - 1
                seen_demo.add(d)
                np.testing.assert_array_equal(obs, [-d - 1] * 3)
                np.testing.assert_array_equal(nxt, [-d - 1.5] * 3)
                np.testing.assert_array_equal(npa, demo_next[d], err_msg=str(d))
                np.testing.assert_array_equal(pa, demo_actions[d], err_msg=str(d))
        assert int((s.rewards[:, 0] < 0).sum()) == 4  # half of each batch: demonstrations
    assert seen_ring == set(range(4, 12)) and seen_demo == set(range(5)), BATCH_SEED
