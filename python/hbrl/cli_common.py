"""What the ``hbrl`` commands share: the consoles, the one place where an exception becomes a
one-line message and an exit code (`_errors`), the options every command declares alike, the
command's config (`_resolve`), the progress bars and the summary tables.

`hbrl.cli` holds the commands; every name here is importable from there too.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table

from hbrl.config import PRESETS, Config
from hbrl.errors import INPUT_ERRORS, Interrupted, TrainDiverged, TrainInterrupted
from hbrl.runtime import interrupts

err = Console(stderr=True)
out = Console()
_state: dict[str, Any] = {"debug": False}


#: What the commands report as bad input (exit 2): the package's and the file system's errors.
_BAD_INPUT: tuple[type[Exception], ...] = (
    *INPUT_ERRORS, FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError,
    PermissionError,
)


@contextlib.contextmanager
def _errors() -> Iterator[None]:
    """Map failures to one stderr line and an exit code (2 bad input, 1 internal, 130 Ctrl-C,
    143 SIGTERM): the one place where the commands' exceptions (`hbrl.errors`) become messages."""
    try:
        with warnings.catch_warnings():  # a warning is one line "warning: ..." on stderr
            warnings.showwarning = _warning_line
            yield
    except typer.Exit:
        raise
    except _BAD_INPUT as exc:
        if _state["debug"]:
            raise
        err.print(f"[bold red]error:[/] {escape(_one_line(exc))}", highlight=False, soft_wrap=True)
        raise typer.Exit(2) from None
    except TrainDiverged as exc:  # a run that stopped on a non-finite value: exit 1
        if _state["debug"]:
            raise
        err.print(f"[bold red]error:[/] {escape(_one_line(exc))}", highlight=False, soft_wrap=True)
        raise typer.Exit(1) from None
    except (KeyboardInterrupt, Interrupted, TrainInterrupted) as exc:
        msg = str(exc) or "interrupted"
        err.print(f"[yellow]{escape(msg)}[/]", highlight=False, soft_wrap=True)
        raise typer.Exit(interrupts.exit_code()) from None
    except Exception as exc:
        if _state["debug"]:
            raise
        err.print(f"[bold red]internal error:[/] {type(exc).__name__}: {escape(_one_line(exc))} "
                  "(run with --debug for the traceback)", highlight=False, soft_wrap=True)
        raise typer.Exit(1) from None


def _one_line(exc: BaseException) -> str:
    """An error's message on one line (a library's message may span several: torch's)."""
    return " ".join(str(exc).split())


def _warning_line(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                  file: Any = None, line: str | None = None) -> None:
    """`warnings.showwarning` of the commands: the message alone, one line (``--debug``: where)."""
    where = f" ({filename}:{lineno})" if _state["debug"] else ""
    err.print(f"[yellow]warning:[/] {escape(_one_line(Exception(message)))}{escape(where)}",
              highlight=False, soft_wrap=True)


PresetOpt = Annotated[str | None, typer.Option(
    "--preset", help=f"Base preset: {', '.join(PRESETS)} (default: the config file's, else paper).")]
AlignOpt = Annotated[str, typer.Option(
    "--align", help="Paired comparisons at equal total episodes (total) or equal SAC episodes "
    "(sac).")]
ReferenceEpisodesOpt = Annotated[int, typer.Option(
    "--reference-episodes", min=0, help="Episodes of the random and oracle planners per seed for "
    "the normalised score (0: none); a sweep caches them in its folder.")]
ConfigOpt = Annotated[Path | None, typer.Option(
    "--config", help=r"TOML file overriding preset fields, sections \[env] \[explore] \[train].")]
SetOpt = Annotated[list[str] | None, typer.Option(
    "--set", help="Override one config field, e.g. --set env.T=100 --set explore.planner=ucb "
    "(repeatable; the value is read as TOML; applied after --preset and --config, before the "
    "other options).")]
SEED_MAX = 2**32 - 1  #: SB3 and NumPy seeds are 32-bit
SeedOpt = Annotated[int, typer.Option("--seed", min=0, max=SEED_MAX,
                                      help="Random seed (scenario and run).")]


def _resolve(preset: str | None, config: Path | None, seed: int | None = None,
             sets: list[str] | None = None) -> Config:
    """The command's config: the preset, the ``--config`` file's fields, then the ``--set``
    overrides (each ``section.field=value``, the value read as TOML), checked against the
    method and planner registries (`hbrl.resolve.check`)."""
    cfg = Config.load(config, preset)
    if sets:
        from hbrl.sweeps.experiment import parse_override

        values: dict[str, dict[str, Any]] = {}
        for text in sets:
            section, name, value = parse_override(text)
            values.setdefault(section, {})[name] = value
        cfg = cfg.override(values, " (--set)")
    if seed is not None and cfg.env.scenario_seed < 0:
        cfg = cfg.override({"env": {"scenario_seed": seed}})
    from hbrl.resolve import check

    check(cfg)
    return cfg


def _progress(description: str) -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
        TextColumn("reward {task.fields[reward]}"), TextColumn("{task.fields[rate]}"),
        TimeElapsedColumn(), TimeRemainingColumn(), console=err, transient=False,
        disable=not err.is_terminal,  # logs and pipes get the summary only
    )


def _sidecar(path: Path, suffix: str) -> Path:
    from hbrl.storage.rundir import sidecar

    return sidecar(path, suffix)


def _explore_summary(rows: list[dict[str, Any]], steps_per_s: float, path: Path) -> None:
    import numpy as np

    t = Table(title="Phase 1 summary", show_header=True)
    for col in ("episodes", "mean reward", "reward / step", "mean var", "belief corr",
                "coverage", "steps/s"):
        t.add_column(col, justify="right")
    r = np.array([x["reward"] for x in rows])
    t.add_row(str(len(rows)), f"{r.mean():.1f}", f"{np.mean([x['reward_mean'] for x in rows]):.2f}",
              f"{np.mean([x['mean_var'] for x in rows]):.4f}",
              f"{np.mean([x['belief_corr'] for x in rows]):.3f}",
              f"{np.mean([x['coverage'] for x in rows]):.3f}", f"{steps_per_s:.0f}")
    out.print(t)
    out.print(f"wrote {path}, {_sidecar(path, '.metrics.csv')}, {_sidecar(path, '.config.toml')}")


def _rollout_table(result: Any, source: str) -> None:
    from hbrl.results.tables import fit_table
    from hbrl.rollout import table_cells

    n = len(result.rows)
    out.print(fit_table(f"{source}: {result.label}, {n} episode{'s' if n != 1 else ''}",
                        lambda fmt: table_cells(result, fmt), out.width, keep=3,
                        rest="--csv FILE"))


@contextlib.contextmanager
def _sweep_progress(description: str, total: int, finished: int
                    ) -> Iterator[Callable[[dict[str, Any]], None]]:
    """The sweep's progress bar (on stderr, when it is a terminal); a failed run is one line."""
    with _progress("sweep") as bar:
        task = bar.add_task(description, total=total, reward="-", rate="")
        bar.update(task, completed=finished)

        def tick(result: dict[str, Any]) -> None:
            bar.update(task, advance=1, reward=result["status"], rate="")
            if result["status"] == "failed":
                err.print(f"[red]run {result['name']} failed:[/] {escape(result['error'])}",
                          highlight=False, soft_wrap=True)

        yield tick
