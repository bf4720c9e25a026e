"""Benchmark planners over many trials and print the paper's Table I.

``dualshield bench --planners dualshield,mbd --configs 10 --trials 10 --workers 2 --out DIR``
runs every planner on the same configurations and trials, appends one row per finished trial
to ``DIR/trials.csv`` (rerunning resumes and skips finished trials), and writes the table to
``DIR/table.md``. ``dualshield bench --table-only --out DIR`` redraws it from the results alone.
One benchmark at a time writes a directory: a second one on the same ``--out`` is refused
(:func:`dualshield.results.locked`); a killed run leaves no stale lock.

The trials run through :func:`dualshield.jobs.run_jobs`, the machinery ``dualshield tune``
shares.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Mapping

from dualshield.cli import check_writable_directory, integer_at_least, positive_int, positive_number, seed_int
from dualshield.figures import draw_figures
from dualshield.metrics import format_table, table_row
from dualshield.jobs import TABLE_FILE, Job, add_worker_arguments, run_jobs
from dualshield.results import (
    SIDECAR_FILE,
    ResultsFile,
    count_classes,
    explanation_summary,
    read_explanations,
    read_sidecar,
)
from dualshield.trials import (
    PAPER_SUITE,
    PAPER_TRAFFIC,
    SUITES,
    TRAFFIC,
    TABLE_I_CONFIGS,
    TABLE_I_SEED,
    TABLE_I_TRIALS,
    parse_suite,
    trial_plan,
)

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
    from shield.values.games import DEFAULT_GAME, GAME_NAMES
    from shield.values.grids import PRESET_NAMES

    parser.add_argument("--planners", type=parse_planners, default="dualshield,mbd", help="comma-separated planner names")
    parser.add_argument("--configs", type=positive_int, default=TABLE_I_CONFIGS,
                        help="scenario configurations (HV speeds, positions)")
    parser.add_argument("--trials", type=positive_int, default=TABLE_I_TRIALS,
                        help="trials per configuration (behaviours, seeds)")
    add_worker_arguments(parser)
    parser.add_argument("--out", type=Path, default=Path("results"), help="results directory")
    parser.add_argument("--hv-modes", default=PAPER_SUITE, choices=SUITES, help="HV behaviour suite")
    parser.add_argument("--traffic", choices=tuple(TRAFFIC), default=PAPER_TRAFFIC,
                        help="HVs per trial: the paper's 2 in the target lane (default), "
                        + ", ".join(f"{name}: {n} + {k} oncoming" for name, (n, k) in TRAFFIC.items()
                                    if name != PAPER_TRAFFIC))
    parser.add_argument("--seed", type=seed_int, default=TABLE_I_SEED, help="master seed of configurations and trials")
    parser.add_argument("--grid", choices=PRESET_NAMES, default="default", help="HJ grid preset")
    parser.add_argument("--divider", choices=("solid", "posts"), default=None,
                        help="the world's divider: solid walls between the posts, or the posts alone (default: the env's)")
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
    from shield.values.cache import check_setting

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
        traffic=args.traffic,
        master_seed=args.seed,
        planner_options=planner_options,
        fast_noise=True,  # the command line opts in (dualshield.cli)
        divider=args.divider,
        backend=args.backend,
        address=args.address,
    )
    print((args.out / TABLE_FILE).read_text(), end="")
    if args.figures:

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
    divider: str | None = None,
    backend: str = "process",
    address: str | None = None,
    traffic: str = PAPER_TRAFFIC,
) -> Path:
    """Run (or resume) the benchmark into ``out`` and return the results file's path;
    ``traffic``: the HVs of every trial (:data:`dualshield.trials.TRAFFIC`); ``divider``: the world's (``uturn-v0``'s ``config["divider"]``; ``None``: its default);
    ``backend``, ``address``: where the trials run (:func:`dualshield.jobs.run_jobs`).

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
    from highway_uturn.constants import DIVIDER_MODES
    from highway_uturn.env import UTurnEnv

    divider = UTurnEnv.default_config()["divider"] if divider is None else divider
    if divider not in DIVIDER_MODES:
        raise ValueError(f"divider must be one of {DIVIDER_MODES}, got {divider!r}")
    settings["divider"] = divider  # recorded, so that explain replays the same world
    if traffic != PAPER_TRAFFIC:  # recorded only off the paper's scene: earlier results resume as they are
        settings["traffic"] = traffic
    world: tuple[tuple[str, Any], ...] = (("divider", divider),)
    plan = trial_plan(planners, configs, trials, master_seed, suite, traffic)
    return run_jobs(
        [Job(trial, world=world) for trial in plan], out, settings, planner_options, workers=workers,
        progress=progress, fast_noise=fast_noise, table=redraw_table, backend=backend, address=address,
    )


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
    traffic = "" if settings.get("traffic", PAPER_TRAFFIC) == PAPER_TRAFFIC else f", traffic {settings['traffic']!r}"
    header = f"Table I — suite {settings['suite']!r}{traffic}, clearance by the {clearance} definition"
    explained = read_explanations(out)
    footer = f"\n\n{explanation_summary(count_classes(explained))}" if explained else ""
    return f"{header}\n\n{table}{footer}"


def _rows_by_planner(rows: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    grouped: dict[str, list[dict[str, Any]]] = {}
    for row in rows:
        grouped.setdefault(row["planner"], []).append(row)
    return grouped
