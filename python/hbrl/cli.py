"""The ``hbrl`` command line: ``explore``, ``train``, ``evaluate``, ``export``, ``rollout``,
``sweep``, ``config show``.

Each command resolves a `Config` (``--preset``, then ``--config FILE.toml`` field by field), calls
one library function (`hbrl.training.explore.explore`, `hbrl.training.run.train`,
`hbrl.results.report.evaluate`) and shows progress with rich. Exit codes: 0 success, 2 bad input
(usage, config, file: one line on stderr naming the field or file), 1 internal error (``--debug``
shows the traceback), 130 after Ctrl-C, 143 after SIGTERM (both save what is finished first:
`hbrl.runtime.interrupts`). Outputs are written atomically: a failed command leaves no partial file.

Typer declares every option in the command's signature; the commands themselves only resolve the
config and call the library. What they share (the consoles, the error handling, the common
options, the command's config, progress and summaries) is `hbrl.cli_common`.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.markup import escape

from hbrl.cli_common import (
    SEED_MAX,
    AlignOpt,
    ConfigOpt,
    PresetOpt,
    ReferenceEpisodesOpt,
    SeedOpt,
    SetOpt,
    _errors,
    _explore_summary,
    _progress,
    _resolve,
    _rollout_table,
    _sidecar,
    _state,
    _sweep_progress,
    err,
    out,
)
from hbrl.config import Config
from hbrl.errors import ConfigError, Interrupted
from hbrl.methods import METHODS
from hbrl.runtime import interrupts

app = typer.Typer(
    name="hbrl",
    help="Hybrid Belief-Reinforcement Learning: LGCP belief + PathMI exploration warm-starting SAC.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
config_app = typer.Typer(help="Inspect configurations.", no_args_is_help=True)
app.add_typer(config_app, name="config")


def _version(value: bool) -> None:
    if value:
        from hbrl import __version__

        out.print(f"hbrl {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    debug: Annotated[bool, typer.Option("--debug", help="Show tracebacks of errors.")] = False,
    threads: Annotated[int | None, typer.Option(
        "--threads", min=1, help="Threads of the Rust core's pool (default: HBRL_NUM_THREADS, "
        "else all cores).")] = None,
    version: Annotated[bool, typer.Option("--version", callback=_version, is_eager=True,
                                          help="Print the version and exit.")] = False,
) -> None:
    _state["debug"] = debug
    if threads is not None:
        from hbrl.runtime.threads import set_rust_threads

        set_rust_threads(threads)


@app.command()
def info() -> None:
    """Print the version, the CPU, the Rust core's and torch's instruction sets and the thread counts."""
    with _errors():
        from hbrl import __version__
        from hbrl.runtime.machine import machine_info
        from hbrl.runtime.threads import cpu_count, rust_threads, torch_threads_for

        m = machine_info()
        core = ("no Rust core (NumPy reference backend)" if m["core_isa"] == "numpy"
                else f"Rust core, instruction set {m['core_isa']}")
        out.print(f"hbrl {__version__}", highlight=False)
        out.print(f"cpu: {m['cpu']}", highlight=False)
        out.print(f"core: {core} (Phase 1 gives the same bits on every instruction set)",
                  highlight=False)
        out.print(f"torch: {m['torch']}, CPU kernels {m['torch_cpu']} (SAC's floating point "
                  f"follows them: bit-reproducible on this machine, not across CPU models)",
                  highlight=False)
        out.print(f"threads: {rust_threads()} in the core's pool, torch "
                  f"{torch_threads_for(0)} by default (train.torch_threads = 0), "
                  f"{cpu_count()} cores available", highlight=False)


@app.command()
def explore(
    episodes: Annotated[int | None, typer.Option(
        "--episodes", min=1, help="Episodes K_w (default: the config's explore.K_w).")] = None,
    preset: PresetOpt = None,
    config: ConfigOpt = None,
    planner: Annotated[str | None, typer.Option(
        "--planner", help="auto (default: the method's demonstrator, PathMI for hbrl), pathmi, "
        "pathmi_service, ucb, lawnmower, random or oracle "
        "(the registry hbrl.planners.PLANNERS).")] = None,
    seed: SeedOpt = 0,
    out_path: Annotated[Path, typer.Option("--out", help="Buffer file to write (.npz).")] = Path(
        "buffer.npz"),
    sets: SetOpt = None,
) -> None:
    """Phase 1: run K_w planner episodes; write the warm-start buffer, its metrics and config."""
    with _errors():
        cfg = _resolve(preset, config, seed, sets)
        if planner is not None:
            cfg = cfg.override({"explore": {"planner": planner}})
        if episodes is not None:
            cfg = cfg.override({"explore": {"K_w": episodes}})
        from hbrl.resolve import resolve

        run = resolve(cfg)  # the one resolution of the command: its planner, its "auto" fields
        from hbrl.runtime.resources import check_resources

        check_resources(cfg, "explore")  # before any large allocation
        if out_path.exists() and out_path.is_dir():
            raise IsADirectoryError(f"{out_path}: --out must be a file path, not a folder")
        from hbrl.storage.buffer import save
        from hbrl.storage.io import write_metrics
        from hbrl.training.explore import explore as run_explore

        K = cfg.explore.K_w
        rows: list[dict[str, Any]] = []
        t0 = time.perf_counter()
        with _progress("explore") as bar:
            task = bar.add_task(f"explore ({run.planner})", total=K, reward="-", rate="")

            def tick(row: dict[str, Any]) -> None:
                rows.append(row)
                rate = row["episode"] * cfg.env.T / (time.perf_counter() - t0)
                bar.update(task, advance=1, reward=f"{row['reward']:.1f}",
                           rate=f"{rate:.0f} steps/s")

            result = run_explore(run, seed=seed, on_episode=tick)
        save(out_path, result.buffer)
        write_metrics(_sidecar(out_path, ".metrics.csv"), result.metrics)
        from hbrl.storage.io import atomic_write

        atomic_write(_sidecar(out_path, ".config.toml"), cfg.to_toml())
        _explore_summary(result.metrics, result.steps_per_s, out_path)
        if result.interrupted:
            raise Interrupted(f"interrupted after {len(result.metrics)} of {K} episodes; the files "
                              f"hold the finished ones. Run the same command again for all {K}.")


@app.command()
def train(
    warm_start: Annotated[Path | None, typer.Option(
        "--warm-start", help="Phase-1 buffer (.npz) from `hbrl explore`.")] = None,
    episodes: Annotated[int | None, typer.Option(
        "--episodes", min=1, help="Total episodes K including the K_w warm-start ones.")] = None,
    method: Annotated[str | None, typer.Option(
        "--method", help=f"{', '.join(METHODS)} (default: from the flags: sac without "
        "--warm-start, hbrl with it).")] = None,
    no_belief_transfer: Annotated[bool, typer.Option(
        "--no-belief-transfer", help="Channel 2 only (buffer seeding).")] = False,
    no_buffer_seeding: Annotated[bool, typer.Option(
        "--no-buffer-seeding", help="Channel 1 only (belief transfer).")] = False,
    bc: Annotated[bool, typer.Option(
        "--bc", help="Behaviour cloning on the buffer, then SAC on an empty buffer.")] = False,
    p_loss: Annotated[float | None, typer.Option(
        "--p-loss", help="Probability that one of SAC's own transitions is dropped.")] = None,
    resume: Annotated[bool, typer.Option(
        "--resume", help="Continue the run in --out from its last checkpoint.")] = False,
    preset: PresetOpt = None,
    config: ConfigOpt = None,
    seed: SeedOpt = 0,
    out_dir: Annotated[Path, typer.Option("--out", help="Run directory.")] = Path("runs/train"),
    sets: SetOpt = None,
) -> None:
    """Phase 2: SAC warm-started through the belief and buffer channels, or a baseline."""
    with _errors():
        from hbrl.storage.rundir import RunDir
        from hbrl.training import run as training

        if resume and sets:
            raise ConfigError("--set: a resumed run keeps its own config.toml (no overrides)")
        if resume:
            cfg_file = RunDir(out_dir).config_path
            if not cfg_file.is_file():
                raise FileNotFoundError(f"{cfg_file}: no run to resume (config.toml missing)")
            cfg = Config.load(cfg_file)
        else:
            cfg = _resolve(preset, config, None, sets)
            if out_dir.exists() and any(out_dir.iterdir()):
                raise ConfigError(f"{out_dir}: run directory exists and is not empty "
                                  "(use --resume to continue it, or another --out)")
        name = training.resolve_method(
            warm_start=warm_start is not None, belief_transfer=not no_belief_transfer,
            buffer_seeding=not no_buffer_seeding, bc=bc, method=method,
        )
        if not resume:  # the options go into the config: the one route to the library
            knobs: dict[str, Any] = {"method": name}
            if episodes is not None:
                knobs["K"] = episodes
            if p_loss is not None:
                knobs["p_loss"] = p_loss
            cfg = cfg.override({"train": knobs}, " (train options)")
        from hbrl.resolve import check

        check(cfg)
        from hbrl.runtime.resources import check_resources

        check_resources(cfg, "train", method=name)  # before any large allocation
        K = cfg.train.K
        t0 = time.perf_counter()
        with _progress("train") as bar:
            task = bar.add_task(f"train ({name})", total=K, reward="-", rate="")

            def tick(row: dict[str, Any]) -> None:
                done = int(row["episode"])
                rate = cfg.env.T / max(float(row.get("wall_s") or 0.0), 1e-9)
                bar.update(task, completed=done, reward=f"{row['reward']:.1f}",
                           rate=f"{rate:.0f} steps/s")

            result = training.train(cfg, out_dir, warm_start=warm_start, seed=seed,
                                    resume=resume, on_episode=tick)
        wall = time.perf_counter() - t0
        learned = [r for r in result.metrics if r["phase"] == "train"] or result.metrics
        final = sum(r["reward"] for r in learned[-20:]) / max(len(learned[-20:]), 1)
        out.print(f"{result.method}: {len(result.metrics)} episodes in {wall:.1f} s; final reward (mean of "
                  f"the last {len(learned[-20:])} episodes) {final:.1f}; run directory {out_dir}")


@app.command()
def evaluate(
    runs: Annotated[list[Path], typer.Argument(
        help="Run directories from `hbrl train`, or exported results folders (one metrics CSV "
        "per run, training metrics only).")],
    report: Annotated[bool, typer.Option("--report", help="Write the Markdown/HTML report.")] = False,
    out_dir: Annotated[Path | None, typer.Option(
        "--out", help="Folder for summary.json and the report (default with --report: report).")
    ] = None,
    episodes: Annotated[int, typer.Option(
        "--episodes", min=0, help="Evaluation episodes per run (0: training metrics only).")] = 5,
    seed: Annotated[int, typer.Option("--seed", min=0, max=SEED_MAX,
                                      help="First evaluation seed.")] = 10_000,
    align: AlignOpt = "total",
    reference_episodes: ReferenceEpisodesOpt = 20,
    sets: Annotated[list[str] | None, typer.Option(
        "--set", help="Change an env or explore field of every run for its evaluation, e.g. "
        "--set env.T=400 (repeatable, TOML values; fields that change what the policies "
        "observe or do, such as env.N, are refused).")] = None,
) -> None:
    """Evaluate trained runs and the pure LGCP planner on the same seeds; optionally report."""
    with _errors():
        from hbrl.results.report import evaluate as run_evaluate
        from hbrl.runtime.resources import check_run_dirs

        overrides = _eval_overrides(sets or [])
        check_run_dirs(runs)  # before any large allocation
        folder = out_dir if out_dir is not None else (Path("report") if report else None)
        run_evaluate(list(runs), out=folder, episodes=episodes, seed=seed, report=report,
                     console=out, align=align, reference_episodes=reference_episodes,
                     overrides=overrides)


def _eval_overrides(sets: list[str]) -> dict[str, dict[str, Any]]:
    """``hbrl evaluate --set``: ``{"env": {...}, "explore": {...}}``; a train field is refused (the
    policies are trained already)."""
    from hbrl.sweeps.experiment import parse_override

    values: dict[str, dict[str, Any]] = {}
    for text in sets:
        section, name, value = parse_override(text)
        if section not in ("env", "explore"):
            raise ConfigError(f"--set {text}: hbrl evaluate changes env and explore fields only "
                              "(the policies are trained)")
        values.setdefault(section, {})[name] = value
    return values


@app.command("export")
def export_policy(
    run: Annotated[Path, typer.Argument(help="Finished run directory of a method that learns "
                                        "(from `hbrl train`).")],
    fmt: Annotated[str, typer.Option(
        "--format", help="onnx (onnxruntime, from any language; needs the deploy extra) or "
        "torchscript (libtorch).")] = "onnx",
    out_path: Annotated[Path | None, typer.Option(
        "--out", help="File to write (default: policy.onnx or policy.pt).")] = None,
) -> None:
    """Export a run's deterministic actor (observation in, action in [-1, 1] out) to ONNX or TorchScript."""
    with _errors():
        from hbrl.deploy import FORMATS
        from hbrl.deploy import export as run_export

        if fmt not in FORMATS:
            raise ConfigError(f"--format {fmt}: expected one of {', '.join(FORMATS)}")
        target = out_path or Path("policy.onnx" if fmt == "onnx" else "policy.pt")
        meta = run_export(run, target, fmt)
        out.print(f"wrote {escape(str(target))} ({fmt}): method {meta['method']}, observation "
                  f"{meta['observation']} {escape(meta['inputs'])} -> action ({meta['action_dim']} "
                  f"values in [-1, 1]; x d_max = {float(meta['d_max']):g} m per step and axis)",
                  highlight=False)


@app.command("rollout")
def rollout_cmd(
    run: Annotated[Path | None, typer.Argument(
        help="Run directory from `hbrl train` (or give --planner).")] = None,
    planner: Annotated[str | None, typer.Option(
        "--planner", help="Fly this planner instead of a run: pathmi, pathmi_service, ucb, "
        "lawnmower, random, oracle (hbrl.planners.PLANNERS), on --preset/--config/--set.")] = None,
    seeds: Annotated[str | None, typer.Option(
        "--seeds", help="Episode seeds, e.g. 0,1,2 or 0-4 (default: the first --episodes "
        "evaluation scenarios of the run's map, the episodes of its eval.csv).")] = None,
    episodes: Annotated[int | None, typer.Option(
        "--episodes", min=1, help="Evaluation scenarios to fly (default: train.eval_episodes, "
        "else 5).")] = None,
    actor_only: Annotated[bool, typer.Option(
        "--actor-only", help="A run with its planner in the loop (q_select): fly the actor "
        "alone.")] = False,
    gif: Annotated[Path | None, typer.Option("--gif", help="Write an animated GIF of the "
                                             "episodes.")] = None,
    csv_path: Annotated[Path | None, typer.Option(
        "--csv", help="Write the per-episode metrics (full precision) to this CSV file.")] = None,
    render: Annotated[str | None, typer.Option(
        "--render", help="human: show the episodes in a matplotlib window (under MPLBACKEND=Agg "
        "it draws without showing).")] = None,
    preset: PresetOpt = None,
    config: ConfigOpt = None,
    sets: SetOpt = None,
) -> None:
    """Fly a trained policy or a planner on chosen episodes: each episode's metrics, a GIF, a window."""
    with _errors():
        from hbrl import rollout as ro

        if (run is None) == (planner is None):
            raise ConfigError("rollout: give a run directory or --planner NAME (one of the two)")
        if run is not None and (preset is not None or config is not None or sets):
            raise ConfigError("--preset, --config and --set: only with --planner (a run flies "
                              "its own config)")
        if actor_only and run is None:
            raise ConfigError("--actor-only: only with a run directory")
        if render not in (None, "human"):
            raise ConfigError(f"--render {render}: expected human")
        if seeds is not None and episodes is not None:
            raise ConfigError("--seeds and --episodes: give one of the two")
        for path, option in ((gif, "--gif"), (csv_path, "--csv")):
            if path is not None and path.is_dir():
                raise IsADirectoryError(f"{path}: {option} must be a file path, not a folder")
        seed_list = ro.parse_seeds(seeds) if seeds is not None else None
        if run is not None:
            pilot = ro.run_pilot(run, actor_only=actor_only)
        else:
            assert planner is not None
            pilot = ro.planner_pilot(_resolve(preset, config, None, sets), planner)
        from hbrl.runtime.resources import check_resources

        check_resources(pilot.config, "explore")  # before any large allocation
        if seed_list is None:
            seed_list = ro.default_seeds(pilot.config, episodes or pilot.config.train.eval_episodes
                                         or 5)
        result = ro.rollout(pilot, seed_list, gif=gif is not None, render=render)
        _rollout_table(result, str(run) if run is not None else f"--planner {planner}")
        if gif is not None:
            ro.write_gif(gif, result.frames)
            out.print(f"wrote {escape(str(gif))} ({len(result.frames)} frames)", highlight=False)
        if csv_path is not None:
            ro.write_csv(csv_path, result)
            out.print(f"wrote {escape(str(csv_path))}", highlight=False)


@app.command()
def sweep(
    experiment: Annotated[Path, typer.Argument(help="Experiment file (TOML), see experiments/.")],
    out_dir: Annotated[Path | None, typer.Option(
        "--out", help="Output folder (default: sweeps/<experiment name>).")] = None,
    workers: Annotated[int, typer.Option("--workers", min=1,
                                         help="Runs at once (local pool or Ray CPUs).")] = 1,
    ray: Annotated[bool, typer.Option("--ray", help="Run on a local Ray instance.")] = False,
    ray_address: Annotated[str | None, typer.Option(
        "--ray-address", help="Join an existing Ray cluster at this address.")] = None,
    retry_failed: Annotated[bool, typer.Option("--retry-failed",
                                               help="Run failed runs again.")] = False,
    report: Annotated[bool, typer.Option(
        "--report/--no-report", help="Run `hbrl evaluate --report` over the runs at the end.")] = True,
    seeds: Annotated[int | None, typer.Option(
        "--seeds", min=1, help="Use seeds 0..N-1 instead of the file's.")] = None,
    episodes: Annotated[int | None, typer.Option(
        "--episodes", min=1, help="Total episodes K of every run instead of the file's.")] = None,
    overrides: Annotated[list[str] | None, typer.Option(
        "--set", help="Override a base field for every run, e.g. --set env.T=100 (TOML value).")
    ] = None,
    grid: Annotated[list[str] | None, typer.Option(
        "--grid", help=r"Replace or add one grid axis, e.g. --grid 'env.L=\[1, 5]' (TOML list).")
    ] = None,
    methods: Annotated[str | None, typer.Option(
        "--methods", help="Comma-separated methods instead of the file's, e.g. hbrl,sac.")
    ] = None,
    baselines: Annotated[list[str] | None, typer.Option(
        "--baseline", help="Paired comparison against a method (sac) or a grid value "
        "(env.overlap_penalty=none); writes paired.csv.")] = None,
    metrics: Annotated[list[str] | None, typer.Option(
        "--metric", help="Metric of the paired comparisons (repeatable; default final_reward).")
    ] = None,
    eval_episodes: Annotated[int | None, typer.Option(
        "--eval-episodes", min=0, help="Evaluation episodes per run in the report (0: training "
        "metrics only) instead of the file's.")] = None,
    no_run: Annotated[bool, typer.Option(
        "--no-run", help="Run nothing: aggregate, compare, report and export the finished runs.")
    ] = False,
    dry_run: Annotated[bool, typer.Option(
        "--dry-run", help="List the runs with their status and exit without running any.")
    ] = False,
    export_dir: Annotated[Path | None, typer.Option(
        "--export", help="Copy each finished run's metrics CSV (readable names), summary.csv, "
        "paired.csv and the report's figures to this folder.")] = None,
    export_checkpoints: Annotated[bool, typer.Option(
        "--export-checkpoints", help="With --export: also carry each unfinished run's last "
        "complete checkpoint (weights, optimizers, replay), so that --import on another machine "
        "resumes it instead of starting it again (a few MB per run at paper scale).")] = False,
    import_dir: Annotated[Path | None, typer.Option(
        "--import", help="First recreate the runs that this export folder (from --export) holds "
        "as finished runs, matched by config, method and seed, so they are not run again (to "
        "continue a sweep on another machine).")] = None,
    deadline: Annotated[str | None, typer.Option(
        "--deadline", help="Stop by this time: HH:MM (today), an ISO date and time, or +90m / "
        "+1h30m from now. Runs expected to end later are not started (a shorter one is, where "
        "one fits); runs still going then are checkpointed; then aggregate and export as usual.")
    ] = None,
    align: AlignOpt = "total",
    reference_episodes: ReferenceEpisodesOpt = 20,
) -> None:
    """Run an experiment grid (methods x overrides x seeds), skip finished runs, aggregate."""
    with _errors():
        from hbrl.sweeps.pipeline import SweepOptions, run

        counts = run(SweepOptions(
            experiment, out=out_dir, workers=workers, ray=ray, ray_address=ray_address,
            retry_failed=retry_failed, report=report, seeds=seeds, episodes=episodes,
            overrides=tuple(overrides or ()), grid=tuple(grid or ()),
            methods=tuple(m.strip() for m in methods.split(",") if m.strip()) if methods else None,
            baselines=tuple(baselines or ()), metrics=tuple(metrics or ("final_reward",)),
            eval_episodes=eval_episodes, no_run=no_run, dry_run=dry_run, export=export_dir,
            export_checkpoints=export_checkpoints, import_from=import_dir, deadline=deadline,
            align=align, reference_episodes=reference_episodes), out, _sweep_progress)
        if counts.get("failed"):
            raise typer.Exit(1)


@config_app.command("show")
def config_show(preset: PresetOpt = None, config: ConfigOpt = None) -> None:
    """Print the resolved configuration as TOML."""
    with _errors():
        cfg = Config.load(config, preset)
        from hbrl.resolve import check

        check(cfg)
        sys.stdout.write(cfg.to_toml())


def main(argv: list[str] | None = None) -> None:
    """Entry point of the ``hbrl`` script: usage errors become one line on stderr, exit 2."""
    # typer >= 0.29 vendors click; `typer.TyperException` is the public base of its errors:
    # usage errors (exit code 2) carry the context of the command they concern
    interrupts.take_sigterm()  # SIGTERM stops a command as Ctrl-C does (exit 143)
    try:
        code = app(args=argv, prog_name="hbrl", standalone_mode=False)
    except typer.TyperException as exc:
        if getattr(exc, "exit_code", 1) != 2:
            err.print(f"[bold red]error:[/] {escape(exc.format_message())}", highlight=False,
                      soft_wrap=True)
            sys.exit(getattr(exc, "exit_code", 1))
        ctx = getattr(exc, "ctx", None)
        where = ctx.command_path if ctx is not None else "hbrl"
        if not exc.format_message():  # no arguments: the help was shown
            sys.exit(2)
        err.print(f"[bold red]error:[/] {escape(exc.format_message())} (see '{where} --help')",
                  highlight=False, soft_wrap=True)
        sys.exit(2)
    except typer.Abort:
        err.print("[yellow]interrupted[/]")
        sys.exit(interrupts.exit_code())
    sys.exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":  # pragma: no cover
    main()
