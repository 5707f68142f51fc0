"""Fly one trained policy or one planner on chosen episodes and watch it: ``hbrl rollout``.

What flies (a `Pilot`):

* a training run's deterministic actor, ``tanh`` of its mean (what `hbrl.training.run.load_policy`
  computes), for every method that learns;
* for a run with its planner in the loop (``hbrl_plus`` with ``train.planner_in_loop =
  "q_select"``) the actor **with** its planner by default: at each step the actor's and the
  planner's proposals are compared by the learner's own rule, `hbrl.training.sac.HbrlSAC.select` with
  ``deterministic=True`` (what the run deploys; ``actor_only`` flies the actor alone);
* a planner-only run's (``lgcp``) planner, or any planner of `hbrl.planners.planner_names` on a
  config of its own (`planner_pilot`).

These are the pilots of the evaluation during training (`hbrl.training.train_eval`): on the run's
evaluation scenarios (`default_seeds`, the reset seeds ``eval_seed(scenario seed, j)``) a
rollout gives the returns of the last rows of the run's ``eval.csv``. A planner is built afresh
for each episode, seeded with the episode's seed, as there.

`rollout` runs the episodes (``render="human"``: the env's matplotlib window; frames for an
animated GIF with ``gif``) and returns their metrics rows; `write_gif` and `write_csv` write them.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hbrl.config import Config
from hbrl.envs.env import MultiUAVEnv
from hbrl.errors import ConfigError
from hbrl.resolve import Resolved, planner, resolve
from hbrl.storage.rundir import RunDir

__all__ = ["COLUMNS", "Pilot", "RolloutResult", "default_seeds", "parse_seeds", "planner_pilot",
           "rollout", "run_pilot", "table_cells", "write_csv", "write_gif"]

#: The per-episode metrics a rollout shows, in order (``reward`` is the episode's return).
COLUMNS = ("reward", "service", "explore", "overlap", "travel", "mean_var", "belief_corr",
           "coverage")
FRAMES_PER_EPISODE = 25  #: about this many GIF frames per episode (plus its last state)
GIF_DPI = 72
SEED_MAX = 2**32 - 1

Act = Callable[[MultiUAVEnv, Any], NDArray[np.float32]]
#: ``start(seed) -> (act, on_reset)``: the pilot of one episode.
Start = Callable[[int], tuple[Act, Callable[[MultiUAVEnv], None] | None]]


@dataclass
class Pilot:
    """What flies: a label (``actor``, ``actor+planner`` or ``planner <name>``), the config of
    the episodes, and ``start(seed)`` building the policy of one episode."""

    label: str
    config: Config
    start: Start
    #: steps on which the planner's proposal was executed, per episode (``actor+planner`` only)
    planner_steps: list[int] = field(default_factory=list)


@dataclass
class RolloutResult:
    """The episodes of one rollout: metrics rows (with ``seed``; ``planner_share`` for
    ``actor+planner``) and, when asked for, the GIF's frames."""

    label: str
    rows: list[dict[str, Any]]
    frames: list[NDArray[np.uint8]] = field(default_factory=list)


# -- what flies ---------------------------------------------------------------------------------

def run_pilot(run_dir: str | Path, *, actor_only: bool = False) -> Pilot:
    """The pilot of a training run (its folder checked: `FileNotFoundError` or `ConfigError`
    naming the file): its actor, its actor with the planner in the loop, or its planner."""
    rd = RunDir(run_dir)
    if not rd.path.is_dir():
        raise FileNotFoundError(f"{rd.path}: run directory not found")
    if not rd.config_path.is_file():
        raise FileNotFoundError(f"{rd.config_path}: not an hbrl run directory (config missing)")
    run = resolve(rd.read_config())  # the run's own config: its "auto" fields already resolved
    config, m = run.config, run.method
    if config.env.scenario_seed < 0:  # a run's config records its scenario; an old one may not
        info = rd.read_info() if rd.info_path.is_file() else {}
        config = config.override({"env": {"scenario_seed": int(info.get("seed", 0))}})
    if not m.learns:
        return planner_pilot(config, run.planner)
    if m.plus and config.train.planner_in_loop == "q_select" and not actor_only:
        return _actor_planner_pilot(rd, Resolved(config, m))
    from hbrl.deploy import load_actor

    module = load_actor(rd.path).module
    is_map = config.env.observation == "map"

    def act(_env: MultiUAVEnv, obs: Any) -> NDArray[np.float32]:
        import torch as th

        with th.no_grad():
            if is_map:
                a = module(th.as_tensor(obs["maps"])[None], th.as_tensor(obs["state"])[None])
            else:
                a = module(th.as_tensor(obs, dtype=th.float32)[None])
        return np.asarray(a.numpy(), dtype=np.float32).reshape(-1)

    return Pilot("actor", config, lambda _seed: (act, None))


def _actor_planner_pilot(rd: RunDir, run: Resolved) -> Pilot:
    """The actor and its planner, the one the critics prefer executed (`HbrlSAC.select`)."""
    import torch as th
    from stable_baselines3.common.vec_env import DummyVecEnv

    from hbrl.planners import make_planner
    from hbrl.storage.checkpoint import load_model_blob
    from hbrl.training.sac import make_model

    if not rd.model_path.is_file():
        raise FileNotFoundError(f"{rd.model_path}: no final model, the run is unfinished (finish it "
                                f"with `hbrl train --resume --out {rd.path}`)")
    try:
        blob = load_model_blob(rd.model_path)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    config = run.config
    env = MultiUAVEnv(config.env)
    model = make_model(run, DummyVecEnv([lambda: env]), seed=0)
    try:
        model.policy.load_state_dict(blob["policy"])
    except (RuntimeError, KeyError) as exc:
        raise ConfigError(f"{rd.model_path}: weights do not fit the run's config ({exc})") from None
    model.policy.set_training_mode(False)
    planner_steps: list[int] = []

    def start(seed: int) -> tuple[Act, Callable[[MultiUAVEnv], None] | None]:
        plan = make_planner(run.planner, config=config.explore, seed=seed)
        planner_steps.append(0)

        def act(env: MultiUAVEnv, obs: Any) -> NDArray[np.float32]:
            with th.no_grad():
                obs_t, _ = model.policy.obs_to_tensor(obs)
                mean, _log_std, _ = model.actor.get_action_dist_params(obs_t)
                action = th.tanh(mean).numpy().reshape(1, -1)
                chosen = model.select(obs_t, action, plan.act(env), deterministic=True)
            planner_steps[-1] += int(chosen.planner)
            return np.asarray(chosen.action, dtype=np.float32).reshape(-1)

        return act, plan.reset

    return Pilot("actor+planner", config, start, planner_steps)


def planner_pilot(config: Config, name: str) -> Pilot:
    """The planner ``name`` (``"auto"``: the config's, `hbrl.resolve.planner`) on ``config``, its
    ``explore`` section giving its settings; scenario seed -1 becomes 0."""
    from hbrl.planners import make_planner, planner_names

    name = planner(config) if name == "auto" else name
    if name not in planner_names():
        raise ConfigError(f"--planner {name}: unknown planner (choose from "
                          f"{', '.join(planner_names())})")
    if config.env.scenario_seed < 0:
        config = config.override({"env": {"scenario_seed": 0}})

    def start(seed: int) -> tuple[Act, Callable[[MultiUAVEnv], None] | None]:
        plan = make_planner(name, config=config.explore, seed=seed)
        return (lambda env, _obs: plan.act(env)), plan.reset

    return Pilot(f"planner {name}", config, start)


# -- which episodes -----------------------------------------------------------------------------

def default_seeds(config: Config, episodes: int) -> list[int]:
    """The reset seeds of the first ``episodes`` evaluation scenarios of ``config``'s scenario
    (`hbrl.training.train_eval.eval_seed`): the episodes of the run's ``eval.csv``."""
    from hbrl.training.train_eval import eval_seed

    return [eval_seed(config.env.scenario_seed, j) for j in range(episodes)]


def parse_seeds(text: str) -> list[int]:
    """``"0,1,2"``, ``"0-4"`` (inclusive) or a mix (``"0-2,7"``) -> the seeds, in order."""
    seeds: list[int] = []
    for part in (p.strip() for p in text.split(",")):
        lo, sep, hi = part.partition("-")
        try:
            a = int(lo)
            b = int(hi) if sep else a
        except ValueError:
            raise ConfigError(f"--seeds {text}: expected integers or ranges, e.g. 0,1,2 or "
                              f"0-4") from None
        if not 0 <= a <= b <= SEED_MAX:
            raise ConfigError(f"--seeds {text}: {part} is not a range of seeds in 0..{SEED_MAX}")
        seeds.extend(range(a, b + 1))
    return seeds


# -- flying ---------------------------------------------------------------------------------------

def rollout(pilot: Pilot, seeds: Sequence[int], *, gif: bool = False,
            render: str | None = None) -> RolloutResult:
    """One episode of ``pilot`` per seed (``render``: None, or ``"human"`` for the env's
    matplotlib window); with ``gif``, frames of every episode about every ``T / 25`` steps
    and at its end (their drawing time is not part of ``wall_s``)."""
    from hbrl.envs.render import render_frame
    from hbrl.training.explore import run_episode

    env = MultiUAVEnv(pilot.config.env, render_mode=render)
    out = RolloutResult(pilot.label, [])
    every = max(1, pilot.config.env.T // FRAMES_PER_EPISODE)
    try:
        for i, seed in enumerate(seeds):
            act, on_reset = pilot.start(seed)
            drawing = [0.0]
            if gif:
                act = _filming(act, every, out.frames, drawing)
            res = run_episode(env, act, episode=i + 1, phase="rollout", seed=seed, record=gif,
                              on_reset=on_reset)
            row = {**res.metrics, "seed": seed, "wall_s": res.metrics["wall_s"] - drawing[0]}
            if pilot.planner_steps:
                row["planner_share"] = pilot.planner_steps[-1] / pilot.config.env.T
            out.rows.append(row)
            if gif:
                assert res.positions is not None  # record=True keeps them
                out.frames.append(render_frame(env, _trails(res.positions), dpi=GIF_DPI))
    finally:
        env.close()
    return out


def _filming(act: Act, every: int, frames: list[NDArray[np.uint8]], drawing: list[float]) -> Act:
    """``act`` that first draws a frame of the state every ``every`` steps (with the trails so
    far)."""
    import time

    from hbrl.envs.render import render_frame

    trail: list[NDArray[np.float64]] = []

    def filmed(env: MultiUAVEnv, obs: Any) -> NDArray[np.float32]:
        trail.append(np.array(env.positions))
        if env.t % every == 0:
            t0 = time.perf_counter()
            frames.append(render_frame(env, _trails(np.asarray(trail)), dpi=GIF_DPI))
            drawing[0] += time.perf_counter() - t0
        return act(env, obs)

    return filmed


def _trails(history: NDArray[np.float64]) -> list[NDArray[np.float64]]:
    h = np.asarray(history)  # (steps, N, 2)
    return [h[:, j, :] for j in range(h.shape[1])]


# -- outputs ---

def table_cells(result: RolloutResult, reward_fmt: Callable[[float], str] | None = None
                ) -> tuple[list[str], list[list[str]]]:
    """The heading and rows of the console table: one row per episode (``episode``, ``seed``,
    the `COLUMNS`, ``planner`` share where flown) and their mean. ``reward_fmt`` formats the
    return and the service (default `hbrl.results.metrics.fmt_num`), the others have three decimals."""
    from hbrl.results.metrics import fmt_num

    big = reward_fmt or fmt_num
    fmts: dict[str, Callable[[float], str]] = {"reward": big, "service": big, "explore": fmt_num,
                                               "overlap": fmt_num, "travel": fmt_num}
    keys = list(COLUMNS)
    names = {"reward": "return", "mean_var": "mean σ²", "belief_corr": "corr"}
    heads = [names.get(k, k) for k in keys]
    if any("planner_share" in r for r in result.rows):
        keys.append("planner_share")
        heads.append("planner")
        fmts["planner_share"] = lambda x: f"{x:.0%}"

    def cells(r: dict[str, Any]) -> list[str]:
        return [fmts.get(k, lambda x: f"{x:.3f}")(float(r[k])) for k in keys]

    rows = [[str(r["episode"]), str(r["seed"]), *cells(r)] for r in result.rows]
    if len(result.rows) > 1:
        rows.append(["mean", "", *cells({k: np.mean([r[k] for r in result.rows]) for k in keys})])
    return ["ep", "seed", *heads], rows


def write_gif(path: str | Path, frames: Sequence[NDArray[np.uint8]], frame_ms: int = 200) -> Path:
    """An animated GIF of ``frames`` (``(H, W, 3)`` uint8), written atomically; the last frame
    stays 1.5 s."""
    from PIL import Image

    from hbrl.storage.io import atomic_write

    if not frames:
        raise ValueError("write_gif: no frames")
    imgs = [Image.fromarray(f).quantize(colors=96, method=Image.Quantize.MEDIANCUT,
                                        dither=Image.Dither.NONE) for f in frames]
    buf = io.BytesIO()
    imgs[0].save(buf, format="GIF", save_all=True, append_images=imgs[1:],
                 duration=[frame_ms] * (len(imgs) - 1) + [1500], loop=0, optimize=True)
    return atomic_write(path, buf.getvalue())


def write_csv(path: str | Path, result: RolloutResult) -> Path:
    """The rollout's rows as CSV (``episode``, ``seed``, ``policy``, `COLUMNS`, ``reward_mean``,
    ``planner_share`` where flown, ``wall_s``), written atomically."""
    from hbrl.storage.io import atomic_write

    cols = ["episode", "seed", "policy", *COLUMNS, "reward_mean"]
    if any("planner_share" in r for r in result.rows):
        cols.append("planner_share")
    cols.append("wall_s")
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in result.rows:
        w.writerow({**{k: repr(v) if isinstance(v, float) else v for k, v in r.items()},
                    "policy": result.label})
    return atomic_write(path, buf.getvalue())
