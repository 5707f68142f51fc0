"""Phase-2 benchmark and the reward-scale experiment (not a test; see docs/training.md).

Default: one HBRL run on the paper preset (N = 2, T = 200; K = 200, K_w = 30 unless overridden)
and its wall time split into Phase 1, env + belief steps of Phase 2, SAC updates and the rest::

    PYTHONPATH=python nice -n 10 python benchmarks/bench_train.py [--episodes 40 --warm 10]

``--sweep``: the reward-scale experiment of docs/training.md, methods x scales x seeds on the small
preset (numpy or rust backend), printing the last-10-episode mean reward and the entropy
coefficient per run and a summary table::

    PYTHONPATH=python nice -n 10 python benchmarks/bench_train.py --sweep --episodes 40

``--sampling``: the extra cost per SAC update of hbrl_plus's mixed sampling (RLPD: ``demo_ratio``
of each minibatch from the demo buffer) against SB3's plain sampling, on the paper's network and
batch (256-256, batch 256), a full 10^4 ring and 6,000 demonstrations; blocks of updates of the two
kinds alternate and the median ratio of paired blocks is printed::

    PYTHONPATH=python python benchmarks/bench_train.py --sampling [--blocks 15 --updates 40]

``--weight-grads``: the cost of one SAC update with and without the skip of the critics' weight
gradients in the actor's loss (`hbrl.training.sac.skip_critic_weight_grads`), hbrl_plus and SAC::

    PYTHONPATH=python python benchmarks/bench_train.py --weight-grads [--blocks 5 --updates 20]

``--budget``: the compute budget of the warm-start study: a paper-scale run's wall time per
learner (sac, hbrl_plus with 10 or 2 LayerNorm critics, sac_plus), estimated from short runs of
the paper preset in alternating rounds (``--updates`` SAC episodes each, ``--warm`` Phase-1
episodes), against sac's::

    PYTHONPATH=python python benchmarks/bench_train.py --budget --blocks 3 --updates 6 --warm 3

``--observations``: the cost of one SAC update per observation mode (``state``, ``patch``, ``map``
read by the CNN and flattened), hbrl_plus's networks (10 LayerNorm critics) and SAC's (2 plain
critics), at reduced scale (paper grid, T = 100) on a filled replay ring; the modes take turns in
rounds, and the median per mode and its ratio to ``state`` are printed::

    PYTHONPATH=python python benchmarks/bench_train.py --observations [--blocks 5 --updates 10]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from hbrl.config import Config
from hbrl.training.run import train


def backend() -> str:
    try:
        import hbrl._core  # noqa: F401

        return "rust"
    except ImportError:
        return "numpy"


def bench(args: argparse.Namespace) -> None:
    cfg = Config.preset("paper").override({
        "env": {"backend": args.backend or backend(), "N": 2},
        "explore": {"K_w": args.warm}, "train": {"K": args.episodes},
    })
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        res = train(cfg.override({"train": {"method": "hbrl"}}), Path(tmp) / "run", seed=args.seed,
                    on_episode=lambda r: print(f"  episode {r['episode']:4d} {r['phase']:7s} "
                                               f"reward {r['reward']:10.1f} "
                                               f"wall {r['wall_s']:6.2f} s", flush=True))
        wall = time.perf_counter() - t0
    s = res.stats
    steps = (args.episodes - args.warm) * cfg.env.T
    other = s["total_s"] - s["phase1_s"] - s["env_s"] - s["update_s"]
    print(f"\npaper preset, backend {cfg.env.backend}, N = 2, T = {cfg.env.T}, "
          f"K = {args.episodes}, K_w = {args.warm}, torch threads {cfg.train.torch_threads}")
    print(f"  total wall           {wall:9.1f} s")
    print(f"  Phase 1 (PathMI)     {s['phase1_s']:9.1f} s  ({args.warm * cfg.env.T} steps)")
    print(f"  Phase 2 env + belief {s['env_s']:9.1f} s  ({steps} steps, "
          f"{1e3 * s['env_s'] / steps:.2f} ms/step)")
    print(f"  Phase 2 SAC updates  {s['update_s']:9.1f} s  ({s['n_updates']} updates, "
          f"{s['n_updates'] / s['update_s']:.1f} updates/s)")
    print(f"  other (SB3 acting, buffer, metrics, checkpoints) {other:6.1f} s")


#: The plus learner's levels that the takeover tuning adopted, in its order (stages 1, 3 and 5).
TUNED: dict[str, Any] = {"n_critics": 2, "critic_layer_norm": True, "ent_reset": True,
                         "actor_q": "mean"}

#: The learners of the compute budget (``--budget``): a name and its method and train fields.
BUDGET_LEARNERS: dict[str, tuple[str, dict[str, Any]]] = {
    "sac": ("sac", {}),
    "hbrl_plus, 10 LayerNorm critics (second release)": (
        "hbrl_plus", {"n_critics": 10, "critic_layer_norm": True}),
    "hbrl_plus, 2 LayerNorm critics": ("hbrl_plus", {"n_critics": 2, "critic_layer_norm": True}),
    "hbrl_plus, 2 LayerNorm critics, dropout 0.01": (
        "hbrl_plus", {"n_critics": 2, "critic_layer_norm": True, "critic_dropout": 0.01}),
    "sac_plus, 2 LayerNorm critics": ("sac_plus", {"n_critics": 2, "critic_layer_norm": True}),
    # the levels the takeover tuning adopted (docs/results/raw/takeover-tuning/decisions.json)
    "hbrl_plus, the tuning's choice": ("hbrl_plus", TUNED),
    "sac_plus, the tuning's choice": ("sac_plus", TUNED),
}


def bench_budget(args: argparse.Namespace) -> None:
    """The compute budget: a paper-scale run's wall time per learner against sac's, on this
    machine, each estimated from a short run of the paper preset: its fixed cost (Phase 1, and
    the first SAC episode's excess over the others: the offline updates) plus (K - K_w) times
    the median wall time of its SAC episodes after the first. The learners take turns in
    ``--blocks`` rounds (so that they share the machine's load), one torch thread each; the
    median estimate over the rounds and its ratio to sac's are printed. Evaluation off."""
    names = [n for n in BUDGET_LEARNERS if args.learners is None or n.split(",")[0] in args.learners
             or n in args.learners]
    estimates: dict[str, list[float]] = {n: [] for n in names}
    per_episode: dict[str, list[float]] = {n: [] for n in names}
    base = Config.preset("paper").override({
        "env": {"backend": args.backend or backend()},
        "explore": {"K_w": args.warm}, "train": {"eval_every": 0, "torch_threads": 1}})
    K_full, K_w_full = 200, 30
    for rnd in range(args.blocks):
        order = names if rnd % 2 == 0 else list(reversed(names))
        for name in order:
            method, fields = BUDGET_LEARNERS[name]
            needs = method in ("hbrl_plus", "hbrl")
            K = (args.warm if needs else 0) + args.updates
            cfg = base.override({"train": {"method": method, "K": K, **fields}})
            with tempfile.TemporaryDirectory() as tmp:
                res = train(cfg, Path(tmp) / "run", seed=args.seed + rnd)
            walls = [r["wall_s"] for r in res.metrics if r["phase"] == "train"]
            steady = statistics.median(walls[1:])
            fixed = res.stats.get("phase1_s", 0.0) * (K_w_full / args.warm if needs else 0.0) \
                + max(0.0, walls[0] - steady)
            n_sac = K_full - (K_w_full if needs else 0)
            estimates[name].append(fixed + n_sac * steady)
            per_episode[name].append(steady)
            print(f"  round {rnd + 1} {name}: {steady:.2f} s per SAC episode, fixed {fixed:.1f} s, "
                  f"run ~{(fixed + n_sac * steady) / 60:.1f} min", flush=True)
    ref = statistics.median(estimates["sac"]) if "sac" in estimates else None
    print("\n| learner | s per SAC episode (median) | paper-scale run, min (median) | vs sac |")
    print("| --- | ---: | ---: | ---: |")
    for name in names:
        est = statistics.median(estimates[name])
        ratio = f"{est / ref:.2f}x" if ref else "–"
        print(f"| {name} | {statistics.median(per_episode[name]):.2f} | {est / 60:.1f} | {ratio} |")


def _filled_model(args: argparse.Namespace, method: str = "hbrl_plus") -> tuple[Any, Config]:
    """A paper-preset SAC of ``method`` whose replay ring is full of random transitions, with
    6,000 random demonstrations in hbrl_plus's demo buffer."""
    import numpy as np
    import torch as th
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.vec_env import DummyVecEnv

    from hbrl.envs.env import MultiUAVEnv
    from hbrl.storage.buffer import WarmStartBuffer
    from hbrl.training.run import TrainEnv, make_model, seed_replay_buffer

    th.set_num_threads(args.threads)
    cfg = Config.preset("paper").override({"env": {"backend": args.backend or backend()},
                                           "train": {"method": method, "demo_ratio": 0.5}})
    vec = DummyVecEnv([lambda: TrainEnv(MultiUAVEnv(cfg.env))])
    model = make_model(cfg, vec, seed=0)
    model.set_logger(configure(None, []))
    rb = model.replay_buffer
    rng = np.random.default_rng(0)
    S, A, M = cfg.env.obs_dim, 2 * cfg.env.N, 6000
    for _ in range(cfg.train.buffer_size):  # a full ring of SAC's own transitions
        rb.add(rng.random((1, S)), rng.random((1, S)), rng.uniform(-1, 1, (1, A)),
               rng.random(1), np.zeros(1), [{}])
    demos = WarmStartBuffer(
        obs=rng.random((M, S), dtype=np.float32), actions=rng.uniform(-1, 1, (M, A)).astype(np.float32),
        rewards=rng.random(M), next_obs=rng.random((M, S), dtype=np.float32),
        dones=np.arange(M) % cfg.env.T == cfg.env.T - 1, belief={}, episode_rewards=np.zeros(1),
        config=cfg)
    if method == "hbrl_plus":
        seed_replay_buffer(rb, demos, 0.01, demo_buffer=True)
    return model, cfg


def bench_sampling(args: argparse.Namespace) -> None:
    model, cfg = _filled_model(args)
    rb = model.replay_buffer

    def block(ratio: float) -> float:
        rb.demo_ratio = ratio
        t0 = time.perf_counter()
        for _ in range(args.updates):
            model.train(1, cfg.train.batch_size)
        return (time.perf_counter() - t0) / args.updates

    block(0.0), block(0.5)  # warm-up
    plain, mixed = [], []
    for _ in range(args.blocks):
        plain.append(block(0.0))
        mixed.append(block(0.5))
    ratios = [m / p for m, p in zip(mixed, plain, strict=True)]
    sample_plain = _time_sample(rb, 0.0, cfg.train.batch_size)
    sample_mixed = _time_sample(rb, 0.5, cfg.train.batch_size)
    print(f"paper network 256-256, batch {cfg.train.batch_size}, torch threads {args.threads}, "
          f"{args.blocks} x {args.updates} updates per kind")
    print(f"  plain sampling: median {1e3 * statistics.median(plain):.2f} ms/update")
    print(f"  mixed (0.5):    median {1e3 * statistics.median(mixed):.2f} ms/update")
    print(f"  median ratio mixed / plain per block pair: {statistics.median(ratios):.4f} "
          f"(min {min(ratios):.4f}, max {max(ratios):.4f})")
    print(f"  sample() alone: plain {1e6 * sample_plain:.0f} us, mixed {1e6 * sample_mixed:.0f} us")


def bench_weight_grads(args: argparse.Namespace) -> None:
    """Cost per update with and without `hbrl.training.sac.skip_critic_weight_grads` (the actor's loss
    builds no gradient for the critics' weights), for hbrl_plus (10 LayerNorm critics, IBRL) and
    SAC (2 critics); blocks of the two kinds alternate, medians and the median ratio of pairs."""
    from hbrl.training.sac import skip_critic_weight_grads

    for method in ("hbrl_plus", "sac"):
        model, cfg = _filled_model(args, method)

        def block(skip: bool, model: Any = model, cfg: Config = cfg) -> float:
            for h in model.critic_hooks:
                h.remove()
            model.critic_hooks = skip_critic_weight_grads(model.critic) if skip else []
            t0 = time.perf_counter()
            for _ in range(args.updates):
                model.train(1, cfg.train.batch_size)
            return (time.perf_counter() - t0) / args.updates

        block(True), block(False)  # warm-up
        on, off = [], []
        for _ in range(args.blocks):
            off.append(block(False))
            on.append(block(True))
        ratios = [a / b for a, b in zip(on, off, strict=True)]
        print(f"{method}: torch threads {args.threads}, {args.blocks} x {args.updates} updates "
              f"per kind; weight gradients built {1e3 * statistics.median(off):.2f} ms/update, "
              f"skipped {1e3 * statistics.median(on):.2f} ms/update; median ratio "
              f"{statistics.median(ratios):.3f} (min {min(ratios):.3f}, max {max(ratios):.3f})")


OBSERVATION_CASES = (("state", "auto"), ("patch", "auto"), ("map", "cnn"), ("map", "flatten"))


def bench_observations(args: argparse.Namespace) -> None:
    import torch as th
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.vec_env import DummyVecEnv

    from hbrl.envs.env import MultiUAVEnv
    from hbrl.training.run import TrainEnv, make_model

    th.set_num_threads(args.threads)
    models = {}
    for method, critics in (("hbrl_plus", "10 LayerNorm critics"), ("sac", "2 critics")):
        for obs, extractor in OBSERVATION_CASES:
            cfg = Config.preset("paper").override({
                "env": {"backend": args.backend or backend(), "T": 100, "observation": obs},
                "train": {"method": method, "map_extractor": extractor}})
            vec = DummyVecEnv([lambda c=cfg: TrainEnv(MultiUAVEnv(c.env))])
            model = make_model(cfg, vec, seed=0)
            model.set_logger(configure(None, []))
            model.learning_starts = 0
            model.learn(cfg.train.batch_size + 10, log_interval=None)  # a ring to sample from
            models[(method, critics, obs, extractor)] = (model, cfg.train.batch_size)
    times: dict[tuple[str, str, str, str], list[float]] = {k: [] for k in models}
    for _ in range(args.blocks + 1):  # the first round is the warm-up
        for key, (model, batch) in models.items():
            t0 = time.perf_counter()
            model.train(args.updates, batch)
            times[key].append((time.perf_counter() - t0) / args.updates)
    print(f"cost per SAC update, paper grid (maps pooled to 50 x 50), T = 100, batch 256, "
          f"torch threads {args.threads}, {args.blocks} rounds x {args.updates} updates")
    print("| method | observation | map read by | median per update | vs state |")
    print("| --- | --- | --- | ---: | ---: |")
    for method, critics in (("hbrl_plus", "10 LayerNorm critics"), ("sac", "2 critics")):
        base = statistics.median(times[(method, critics, "state", "auto")][1:])
        for obs, extractor in OBSERVATION_CASES:
            med = statistics.median(times[(method, critics, obs, extractor)][1:])
            read = extractor if obs == "map" else "-"
            print(f"| {method} ({critics}) | {obs} | {read} | {1e3 * med:.1f} ms | "
                  f"{med / base:.2f}x |")


def _time_sample(rb, ratio: float, batch: int, n: int = 2000) -> float:  # type: ignore[no-untyped-def]
    rb.demo_ratio = ratio
    t0 = time.perf_counter()
    for _ in range(n):
        rb.sample(batch)
    return (time.perf_counter() - t0) / n


def sweep(args: argparse.Namespace) -> None:
    scales = [float(x) for x in args.scales.split(",")]
    methods = args.methods.split(",")
    seeds = range(args.seeds)
    results: dict[tuple[str, float], list[tuple[float, float, float]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for method in methods:
            for scale in scales:
                for seed in seeds:
                    cfg = Config.preset("small").override({
                        "env": {"backend": args.backend or backend()},
                        "train": {"K": args.episodes, "reward_scale": scale, "method": method},
                    })
                    out = Path(tmp) / f"{method}-{scale}-{seed}"
                    t0 = time.perf_counter()
                    res = train(cfg, out, seed=seed)
                    rows = [r for r in res.metrics if r["phase"] == "train"]
                    last = statistics.fmean(r["reward"] for r in rows[-10:])
                    ent = [r["ent_coef"] for r in rows]
                    results.setdefault((method, scale), []).append((last, ent[-1], max(ent)))
                    print(f"{method:12s} scale {scale:<6g} seed {seed}: last-10 reward "
                          f"{last:9.1f}  ent_coef final {ent[-1]:8.4f} max {max(ent):8.4f}  "
                          f"({time.perf_counter() - t0:.0f} s)", flush=True)
    print("\n| method | reward scale | last-10 reward (mean ± sd over seeds) | final ent_coef "
          "| max ent_coef |")
    print("|---|---|---|---|---|")
    for (method, scale), v in results.items():
        r = [x[0] for x in v]
        sd = statistics.stdev(r) if len(r) > 1 else 0.0
        print(f"| {method} | {scale:g} | {statistics.fmean(r):.0f} ± {sd:.0f} | "
              f"{statistics.fmean(x[1] for x in v):.3g} | {max(x[2] for x in v):.3g} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sweep", action="store_true", help="run the reward-scale experiment")
    ap.add_argument("--sampling", action="store_true",
                    help="extra cost per SAC update of the mixed (demo buffer) sampling")
    ap.add_argument("--observations", action="store_true",
                    help="cost per SAC update of each observation mode")
    ap.add_argument("--weight-grads", action="store_true",
                    help="cost per SAC update with and without the critic weight-gradient skip")
    ap.add_argument("--budget", action="store_true",
                    help="a paper-scale run's wall time per learner against sac's")
    ap.add_argument("--learners", nargs="*", default=None,
                    help="budget: the learners to time (names of BUDGET_LEARNERS or their method)")
    ap.add_argument("--blocks", type=int, default=15, help="sampling: block pairs")
    ap.add_argument("--updates", type=int, default=40, help="sampling: updates per block")
    ap.add_argument("--threads", type=int, default=1, help="sampling: torch threads")
    ap.add_argument("--episodes", type=int, default=200, help="K, total episodes (with K_w)")
    ap.add_argument("--warm", type=int, default=30, help="K_w, warm-start episodes (benchmark)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--backend", choices=("rust", "numpy"), default=None)
    ap.add_argument("--scales", default="1,0.1,0.01", help="sweep: reward scales")
    ap.add_argument("--methods", default="hbrl,sac", help="sweep: methods")
    ap.add_argument("--seeds", type=int, default=3, help="sweep: seeds 0..n-1")
    args = ap.parse_args()
    if args.sampling:
        bench_sampling(args)
    elif args.observations:
        bench_observations(args)
    elif args.weight_grads:
        bench_weight_grads(args)
    elif args.budget:
        bench_budget(args)
    else:
        sweep(args) if args.sweep else bench(args)


if __name__ == "__main__":
    main()
