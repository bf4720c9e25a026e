"""Benchmark planners over many trials and print the paper's Table I.

``dualshield bench --planners dualshield,mbd --configs 10 --trials 10 --workers 2 --out DIR``
runs every planner on the same configurations and trials, appends one row per finished trial
to ``DIR/trials.csv`` (rerunning resumes and skips finished trials), and writes the table to
``DIR/table.md``. ``dualshield bench --table-only --out DIR`` redraws it from the results alone.
One benchmark at a time writes a directory: a second one on the same ``--out`` is refused
(:func:`dualshield.results.locked`); a killed run leaves no stale lock.

:func:`run_jobs` is the machinery (lock, sidecar, resume, worker pool, one row per episode)
that ``dualshield tune`` shares: a :class:`Job` is a trial of the plan and the planner's tuned
parameters (none here).
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Mapping

from dualshield.cli import check_writable_directory, integer_at_least, positive_int, positive_number, seed_int
from dualshield.metrics import format_table, table_row
from dualshield.results import SIDECAR_FILE, ResultsFile, locked, parameter_column, read_sidecar, trial_row, write_sidecar
from dualshield.trials import (
    ADVERSARIES,
    PAPER_SUITE,
    SUITES,
    TABLE_I_CONFIGS,
    TABLE_I_SEED,
    TABLE_I_TRIALS,
    Trial,
    parse_suite,
    trial_plan,
)

TABLE_FILE = "table.md"


def parse_planners(text: str) -> list[str]:
    """``"dualshield,mbd"`` -> the registered planners named, in order, each once."""
    from planners.registry import planner_names

    names = list(dict.fromkeys(name.strip() for name in text.split(",") if name.strip()))
    if not names:
        raise argparse.ArgumentTypeError(f"no planners given; choose from {', '.join(planner_names())}")
    unknown = [name for name in names if name not in planner_names()]
    if unknown:
        raise argparse.ArgumentTypeError(
            f"unknown planner(s) {', '.join(map(repr, unknown))}; choose from {', '.join(planner_names())}"
        )
    return names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from shield.games import DEFAULT_GAME, GAME_NAMES
    from shield.grids import PRESET_NAMES

    parser.add_argument("--planners", type=parse_planners, default="dualshield,mbd", help="comma-separated planner names")
    parser.add_argument("--configs", type=positive_int, default=TABLE_I_CONFIGS,
                        help="scenario configurations (HV speeds, positions)")
    parser.add_argument("--trials", type=positive_int, default=TABLE_I_TRIALS,
                        help="trials per configuration (behaviours, seeds)")
    parser.add_argument("--workers", type=positive_int, default=2, help="parallel worker processes")
    parser.add_argument("--out", type=Path, default=Path("results"), help="results directory")
    parser.add_argument("--hv-modes", default=PAPER_SUITE, choices=SUITES, help="HV behaviour suite")
    parser.add_argument("--seed", type=seed_int, default=TABLE_I_SEED, help="master seed of configurations and trials")
    parser.add_argument("--grid", choices=PRESET_NAMES, default="default", help="HJ grid preset")
    parser.add_argument("--game", choices=GAME_NAMES, default=DEFAULT_GAME,
                        help="HJ games of the planners' value functions: the paper's relative 1 s game, or the "
                        "lane-aware game solved to convergence (default %(default)s)")
    parser.add_argument("--t-hj", type=positive_number, default=None,
                        help="horizon in s of the paper game (default: the paper's 1 s; the worst-case adversary "
                        "keeps 1 s, so every horizon meets the same HVs)")
    parser.add_argument("--samples", type=integer_at_least(2), default=None,
                        help="override the sample count N_m (>= 2; smoke tests)")
    parser.add_argument("--table-only", action="store_true", help="redraw the table from --out and exit")
    parser.add_argument("--figures", action="store_true", help="also draw the figures into --out")
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    if args.table_only:
        print(redraw_table(args.out))
        return 0
    check_writable_directory(args.out, "--out")
    from shield.cache import check_setting

    check_setting(args.game, args.t_hj)
    planner_options: dict[str, Any] = {"grid": args.grid, "game": args.game}
    if args.samples is not None:
        planner_options["n_samples"] = args.samples
    if args.t_hj is not None:
        planner_options["t_hj"] = args.t_hj
    run_benchmark(
        planners=args.planners,
        configs=args.configs,
        trials=args.trials,
        workers=args.workers,
        out=args.out,
        suite=parse_suite(args.hv_modes),
        master_seed=args.seed,
        planner_options=planner_options,
        fast_noise=True,  # the command line opts in (dualshield.cli)
    )
    print((args.out / TABLE_FILE).read_text(), end="")
    if args.figures:
        from dualshield.figures import draw_figures

        for path in draw_figures(args.out):
            print(f"wrote {path}")
    return 0


def run_benchmark(
    planners: list[str],
    configs: int,
    trials: int,
    workers: int,
    out: Path,
    suite: str = PAPER_SUITE,
    master_seed: int = TABLE_I_SEED,
    planner_options: Mapping[str, Any] | None = None,
    progress: bool = True,
    fast_noise: bool = False,
) -> Path:
    """Run (or resume) the benchmark into ``out`` and return the results file's path.

    Every argument is checked before anything is written. ``out`` is locked for the run
    (:func:`dualshield.results.locked`): a second benchmark on it raises
    :class:`~dualshield.results.ResultsLockedError`. ``fast_noise`` opts the processes that
    run trials into :func:`planners.enable_fast_noise` (the same draws, faster); spawned
    workers start from a fresh interpreter, so the caller's own opt-in does not reach them.
    """
    from planners.registry import check_planner_names

    planners = list(dict.fromkeys(planners))
    check_planner_names(planners)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    planner_options = dict(planner_options or {})
    out = Path(out)
    settings = {
        "planners": planners,
        "configs": configs,
        "trials": trials,
        "suite": suite,
        "master_seed": master_seed,
        "planner_options": planner_options,
    }
    plan = trial_plan(planners, configs, trials, master_seed, suite)
    return run_jobs(
        [Job(trial) for trial in plan], out, settings, planner_options, workers=workers, progress=progress,
        fast_noise=fast_noise, table=redraw_table,
    )


@dataclass(frozen=True)
class Job:
    """One episode: a trial of the plan, run by its planner with ``params`` set.

    Attributes:
        trial: the trial (planner name, configuration, seed, suite).
        params: ``(parameter, canonical text)`` pairs of a tuning setting
            (:meth:`planners.tunables.Tunable.format`); empty for the benchmark.
    """

    trial: Trial
    params: tuple[tuple[str, str], ...] = ()

    @property
    def key(self) -> tuple[Any, ...]:
        """The results file's key of this episode (:meth:`ResultsFile.finished_keys`)."""
        return (*self.trial.key, *(text for _, text in self.params))


def run_jobs(
    jobs: Sequence[Job],
    out: Path,
    settings: Mapping[str, Any],
    planner_options: Mapping[str, Any],
    *,
    workers: int,
    progress: bool,
    fast_noise: bool,
    table: Callable[[Path], str],
) -> Path:
    """Run (or resume) ``jobs`` into ``out``: the lock, the sidecar (``settings``), the jobs not
    yet in the results file on ``workers`` processes, one row each as it finishes, then
    ``out/table.md`` from ``table(out)``. Every job has the same parameter names (the results
    file's columns). Returns the results file's path."""
    if not jobs:
        raise ValueError("no trials to run")
    parameters = [name for name, _ in jobs[0].params]
    suite = jobs[0].trial.suite
    planners = list(dict.fromkeys(job.trial.planner for job in jobs))
    with locked(out):
        grid_metadata = _prepare_value_functions(planners, suite, planner_options)
        write_sidecar(out, settings, {"grid": grid_metadata})
        results = ResultsFile(out, parameters)
        done = results.finished_keys()
        todo = [job for job in jobs if job.key not in done]
        from tqdm.auto import tqdm

        bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc="trials", disable=not progress)
        if workers == 1 or len(todo) <= 1:
            _init_worker(planner_options, fast_noise)
            for job in todo:
                results.append(_run_trial(job))
                bar.update()
        else:
            # Spawned, not forked: JAX's threads do not survive a fork.
            pool = ProcessPoolExecutor(
                max_workers=workers,
                mp_context=get_context("spawn"),
                initializer=_init_worker,
                initargs=(planner_options, fast_noise, os.getpid()),
            )
            try:
                futures = [pool.submit(_run_trial, job) for job in todo]
                for future in as_completed(futures):
                    results.append(future.result())
                    bar.update()
            finally:
                # On an error, the trials not yet started are dropped rather than run for nothing.
                pool.shutdown(wait=True, cancel_futures=True)
        bar.close()
        (out / TABLE_FILE).write_text(table(out) + "\n")
    return results.path


def redraw_table(out: Path, clearance: str = "paper") -> str:
    """Table I from the results file in ``out`` alone."""
    out = Path(out)
    if (out / SIDECAR_FILE).exists() and read_sidecar(out)["settings"].get("command") == "tune":
        raise ValueError(f"{out} holds a tuning sweep, not a benchmark (dualshield tune --table-only)")
    rows = ResultsFile(out).read()
    if not rows:
        raise ValueError(f"no finished trials in {out}")
    settings = read_sidecar(out)["settings"]
    order = [name for name in settings["planners"] if any(row["planner"] == name for row in rows)]
    by_planner = _rows_by_planner(rows)
    table = format_table([table_row(name, by_planner[name], clearance) for name in order])
    header = f"Table I — suite {settings['suite']!r}, clearance by the {clearance} definition"
    return f"{header}\n\n{table}"


def _rows_by_planner(rows: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    grouped: dict[str, list[dict[str, Any]]] = {}
    for row in rows:
        grouped.setdefault(row["planner"], []).append(row)
    return grouped


def _prepare_value_functions(planners: list[str], suite: str, planner_options: Mapping[str, Any]) -> dict[str, Any] | None:
    """Build (or load) the value functions once, before workers race to compute them."""
    from planners.registry import uses_value_functions

    if suite not in ADVERSARIES and not any(uses_value_functions(name) for name in planners):
        return None
    from shield import load_value_functions
    from shield.games import DEFAULT_GAME

    grid, game, t_hj = planner_options.get("grid", "default"), planner_options.get("game", DEFAULT_GAME), planner_options.get("t_hj")
    if suite in ADVERSARIES:
        load_value_functions(preset=grid, game=ADVERSARIES[suite])  # the adversary's game
    vfs = load_value_functions(preset=grid, game=game, t_hj=t_hj)
    return {"hv": vfs.hv.metadata, "post": vfs.post.metadata}


# --- worker side: one planner object per name and process, reused across trials ------------
_WORKER: dict[str, Any] = {}


PARENT_POLL_S = 0.5  # how often a worker checks that the benchmark that spawned it still runs


def _exit_with_parent(parent: int) -> None:
    """End this worker process soon after ``parent`` is gone, however it ended (SIGKILL
    included): an orphaned worker would finish its trial for no one and then wait forever,
    holding a core and a gigabyte while the resumed benchmark runs."""
    import threading

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _init_worker(planner_options: Mapping[str, Any], fast_noise: bool, parent: int | None = None) -> None:
    if parent is not None:
        _exit_with_parent(parent)
    if fast_noise:
        from planners import enable_fast_noise

        enable_fast_noise()
    _WORKER.clear()
    _WORKER["options"] = dict(planner_options)
    _WORKER["planners"] = {}


def _run_trial(job: Job) -> dict[str, Any]:
    from dualshield.episode import run_episode
    from planners.registry import make_planner, parse_parameters

    trial, planners = job.trial, _WORKER["planners"]
    name = (trial.planner, job.params)
    if name not in planners:
        params = parse_parameters(trial.planner, dict(job.params), _WORKER["options"].get("game"))
        planners[name] = make_planner(trial.planner, params=params, **_WORKER["options"])
    options = trial.reset_options(_WORKER["options"].get("grid") or "default")
    started = time.perf_counter()
    log = run_episode(planners[name], trial.seed, options)
    row = trial_row(trial, log.hv_modes, log.metrics(), time.perf_counter() - started)
    return {**row, **{parameter_column(key): text for key, text in job.params}}
