"""Tune a planner's parameters on trials disjoint from Table I's and print P_s / P_c / T_m per setting.

``dualshield tune --planner mbd --param gamma=5,10,20 --param temperature=0.05,0.1 --configs 5
--trials 4 --seed 1`` runs every setting (the Cartesian product of the ``--param`` lists; the
planner's defaults for everything else) on the same ``configs × trials`` trials of master
seed ``--seed``, appends one row per (setting, trial) to ``OUT/trials.csv`` with the setting's
values in ``param.<name>`` columns (rerunning resumes, after a kill too), and writes the table
to ``OUT/table.md``. The tunable parameters are read off the planner's config dataclasses
(:func:`planners.registry.tunable_parameters`; ``--list`` prints them). Table I's trials are
drawn from master seed 0 (:data:`dualshield.trials.TABLE_I_SEED`): tuning refuses that seed,
and any seed whose trials share a seed with Table I's, unless ``--force``. The lock, the
sidecar, resumption and the workers are the benchmark's (:func:`dualshield.jobs.run_jobs`).
Protocol: docs/tuning.md.
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path
from typing import Any, Mapping, Sequence

from dualshield.cli import check_writable_directory, positive_int, positive_number, seed_int
from dualshield.figures import draw_sweep
from dualshield.jobs import TABLE_FILE, Job, add_worker_arguments, run_jobs
from dualshield.metrics import format_table, table_row
from dualshield.results import Setting, setting_label, sweep_groups
from dualshield.trials import (
    PAPER_SUITE,
    SUITES,
    TABLE_I_CONFIGS,
    TABLE_I_SEED,
    TABLE_I_TRIALS,
    parse_suite,
    plan_seeds,
    trial_plan,
)

TUNING_SEED = 1  # the default master seed of tuning trials: not Table I's
DEFAULT_OUT = Path("tune_results")  # a sweep of planner P goes to DEFAULT_OUT / P by default



def parse_param_flag(text: str) -> tuple[str, list[str]]:
    """``"gamma=5,10"`` -> ``("gamma", ["5", "10"])`` (the values still text: their types are the
    planner's, checked by :func:`sweep_settings`)."""
    key, equals, values = text.partition("=")
    texts = [value.strip() for value in values.split(",")]
    if not equals or not key.strip() or (len(texts) > 1 and not all(texts)):  # "KEY=": one empty value
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE[,VALUE...], got {text!r}")
    return key.strip(), texts


def sweep_settings(planner: str, flags: Sequence[tuple[str, list[str]]], game: str | None = None) -> tuple[list[str], list[Setting]]:
    """The parameter names and the settings (their Cartesian product, in flag order) of a sweep.

    Each value is parsed by its field's type and kept as canonical text (``10`` of a float is
    ``10.0``; repeats dropped); every setting is built into the planner's dataclasses once, so
    a value they refuse is reported before any trial runs.

    Raises:
        ValueError: one line: an unknown parameter or a value of the wrong type (listing the
            planner's tunable parameters), a parameter given twice, or a refused value.
    """
    from planners.registry import describe_tunables, parse_parameters, planner_arguments, tunables

    known = tunables(planner, game)
    names: list[str] = []
    columns: list[list[str]] = []
    for given, texts in flags:
        values = [parse_parameters(planner, {given: text}, game) for text in texts]
        name = next(iter(values[0]))
        if name in names:
            raise ValueError(f"parameter {name!r} given twice; {describe_tunables(planner, game)}")
        names.append(name)
        columns.append(list(dict.fromkeys(known[name].format(value[name]) for value in values)))
    settings = [tuple(zip(names, combination)) for combination in itertools.product(*columns)]
    for setting in settings:
        try:
            planner_arguments(planner, parse_parameters(planner, dict(setting), game), game)
        except ValueError as refused:
            raise ValueError(f"setting {setting_label(setting)} of {planner}: {refused}") from None
    return names, settings


def check_tuning_seed(master_seed: int, configs: int, trials: int, force: bool = False) -> None:
    """Refuse Table I's master seed, and any seed whose configurations or trials share a seed with
    Table I's (``TABLE_I_CONFIGS × TABLE_I_TRIALS`` from ``TABLE_I_SEED``), unless ``force``.

    Raises:
        ValueError: the seed would tune on the reported trials.
    """
    if force:
        return
    if master_seed == TABLE_I_SEED:
        raise ValueError(
            f"--seed {TABLE_I_SEED} is refused: Table I's trials are drawn from master seed {TABLE_I_SEED}, and "
            f"tuning on them would leak into the reported results; use another seed (default {TUNING_SEED}) "
            "or --force"
        )
    reported = _seeds(TABLE_I_SEED, TABLE_I_CONFIGS, TABLE_I_TRIALS)
    shared = reported & _seeds(master_seed, configs, trials)
    if shared:
        raise ValueError(
            f"--seed {master_seed} draws {len(shared)} seed(s) that Table I's trials (master seed "
            f"{TABLE_I_SEED}) also use; tuning on them would leak into the reported results; use another seed or --force"
        )


def _seeds(master_seed: int, configs: int, trials: int) -> set[int]:
    return {seed for config, trial_seeds in plan_seeds(master_seed, configs, trials) for seed in (config, *trial_seeds)}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from planners.registry import planner_names
    from shield.values.games import DEFAULT_GAME, GAME_NAMES
    from shield.values.grids import PRESET_NAMES

    parser.add_argument("--planner", choices=planner_names(), default="dualshield", help="planner to tune")
    parser.add_argument("--param", type=parse_param_flag, action="append", default=[], metavar="KEY=V1,V2,...",
                        help="a tunable parameter and its values (repeat for a grid; --list names them)")
    parser.add_argument("--configs", type=positive_int, default=5, help="scenario configurations (HV speeds, positions)")
    parser.add_argument("--trials", type=positive_int, default=4, help="trials per configuration (behaviours, seeds)")
    parser.add_argument("--seed", type=seed_int, default=TUNING_SEED,
                        help=f"master seed of the tuning trials (default {TUNING_SEED}; Table I's {TABLE_I_SEED} is refused)")
    parser.add_argument("--force", action="store_true", help="tune on Table I's trials all the same")
    add_worker_arguments(parser)
    parser.add_argument("--out", type=Path, default=None, help=f"results directory (default {DEFAULT_OUT}/<planner>)")
    parser.add_argument("--hv-modes", default=PAPER_SUITE, choices=SUITES, help="HV behaviour suite")
    parser.add_argument("--grid", choices=PRESET_NAMES, default="default", help="HJ grid preset")
    parser.add_argument("--game", choices=GAME_NAMES, default=DEFAULT_GAME, help="HJ games of the planner's value functions (default %(default)s)")
    parser.add_argument("--t-hj", type=positive_number, default=None, help="horizon in s of the paper game (default 1 s)")
    parser.add_argument("--list", action="store_true", help="list the planner's tunable parameters and exit")
    parser.add_argument("--table-only", action="store_true", help="redraw the table from --out and exit")
    parser.add_argument("--figures", action="store_true", help="also draw P_s and P_c per setting into --out")
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    out = args.out if args.out is not None else DEFAULT_OUT / args.planner
    if args.list:
        print(list_tunables(args.planner, args.game))
        return 0
    if args.table_only:
        print(tuning_table(out))
        return _draw(out) if args.figures else 0
    names, settings = sweep_settings(args.planner, args.param, args.game)
    check_tuning_seed(args.seed, args.configs, args.trials, args.force)
    check_writable_directory(out, "--out")
    from shield.values.cache import check_setting

    check_setting(args.game, args.t_hj)
    if args.force and args.seed == TABLE_I_SEED:
        print(f"dualshield tune: warning: tuning on Table I's trials (master seed {TABLE_I_SEED}), --force", file=sys.stderr)
    planner_options: dict[str, Any] = {"grid": args.grid, "game": args.game}
    if args.t_hj is not None:
        planner_options["t_hj"] = args.t_hj
    run_sweep(
        args.planner, names, settings, args.configs, args.trials, args.workers, out,
        suite=parse_suite(args.hv_modes), master_seed=args.seed, planner_options=planner_options,
        fast_noise=True,  # the command line opts in (dualshield.cli)
        backend=args.backend, address=args.address,
    )
    print((out / TABLE_FILE).read_text(), end="")
    return _draw(out) if args.figures else 0


def _draw(out: Path) -> int:
    for path in draw_sweep(out):
        print(f"wrote {path}")
    return 0


def run_sweep(
    planner: str,
    names: Sequence[str],
    settings: Sequence[Setting],
    configs: int,
    trials: int,
    workers: int,
    out: Path,
    suite: str = PAPER_SUITE,
    master_seed: int = TUNING_SEED,
    planner_options: Mapping[str, Any] | None = None,
    progress: bool = True,
    fast_noise: bool = False,
    backend: str = "process",
    address: str | None = None,
) -> Path:
    """Run (or resume) every setting of ``planner`` on the same ``configs × trials`` trials into
    ``out`` (trial-major: an early stop leaves the settings comparable); return the results
    file's path. ``names`` and ``settings`` are :func:`sweep_settings`'s; ``backend``,
    ``address``: where the trials run (:func:`dualshield.jobs.run_jobs`). The seed is not
    checked here (:func:`check_tuning_seed` is the command line's)."""
    planner_options = dict(planner_options or {})
    record = {
        "command": "tune",
        "planner": planner,
        "parameters": {name: list(dict.fromkeys(dict(s)[name] for s in settings)) for name in names},
        "configs": configs,
        "trials": trials,
        "suite": suite,
        "master_seed": master_seed,
        "planner_options": planner_options,
    }
    plan = trial_plan([planner], configs, trials, master_seed, suite)
    jobs = [Job(trial, setting) for trial in plan for setting in settings]
    return run_jobs(jobs, Path(out), record, planner_options, workers=workers, progress=progress,
                    fast_noise=fast_noise, table=tuning_table, backend=backend, address=address)


def tuning_table(out: Path, clearance: str = "paper") -> str:
    """The sweep's table (one row per setting: P_s, P_c, T_m, ... and the trials finished) from
    the results file and sidecar in ``out`` alone."""
    settings, groups = sweep_groups(out)
    table = format_table([table_row(label, rows, clearance) for label, rows in groups], label="setting")
    header = (
        f"Tuning {settings['planner']} — suite {settings['suite']!r}, master seed {settings['master_seed']}, "
        f"{settings['configs']} configuration(s) × {settings['trials']} trial(s) per setting, "
        f"clearance by the {clearance} definition, T_m over successful trials"
    )
    return f"{header}\n\n{table}"


def list_tunables(planner: str, game: str | None = None) -> str:
    """The tunable parameters of ``planner`` (for HJ ``game``), one a line: name, type, default,
    where it lives."""
    from planners.registry import tunables

    known = tunables(planner, game)
    lines = [f"tunable parameters of {planner} (--param NAME=V1,V2,...):"]
    width = max((len(name) for name in known), default=0)
    for name, tunable in known.items():
        lines.append(f"  {name:<{width}}  {tunable.describe():<22} default {tunable.format(tunable.default):<22} ({tunable.dotted})")
    return "\n".join(lines)
