"""Draw the paper's figures: closed loops, value snapshots, behaviour mixes, denoising, shield activity.

``dualshield figures --out DIR`` runs the episodes it needs (each ends at success; all start
from one scenario: ``--seed``'s HV speeds and positions, or with ``--results`` a trial of
that benchmark, replayed exactly, the first whose HVs were both adversarial) and writes each
figure as PNG and PDF into ``DIR``:

- ``closed_loop_comparison``: DualShield, MBD, NMPC and DualGuard-MPPI against adversarial HVs;
- ``snapshots``: frames of DualShield's episode over the game's value against the most
  threatening HV, with the plan and some candidates;
- ``behaviour_mixes``: DualShield against each mix of cooperative and adversarial HVs;
- ``denoising``: the candidates of DualShield's first plan from noise to plan, coloured by cost;
- ``shield_activity``: nominal and executed control, the certificate's slack and the shield's
  steps over DualShield's episode;
- with ``--results``: that benchmark's outcome figures (``outcomes``, ``clearance``,
  ``planning_time``; :func:`dualshield.figures.draw_figures`).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any, Callable

from dualshield.cli import check_writable_directory, integer_at_least, seed_int

COMPARED = ("dualshield", "mbd", "nmpc", "dualguard_mppi")
ADVERSARIAL = ("adversarial", "adversarial")
MIXES = (("cooperative", "cooperative"), ("cooperative", "adversarial"), ("adversarial", "cooperative"), ADVERSARIAL)
TRACED_CANDIDATES = 64  # candidates per level in the denoising figure


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from shield.values.games import GAME_NAMES
    from shield.values.grids import PRESET_NAMES

    parser.add_argument("--out", type=Path, required=True, help="directory for the PNG and PDF files")
    parser.add_argument("--grid", choices=PRESET_NAMES, default=None,
                        help="HJ grid preset (default: --results' grid, else default)")
    parser.add_argument("--game", choices=GAME_NAMES, default=None,
                        help="HJ game of the value functions (default: --results' game, else the default game)")
    parser.add_argument("--seed", type=seed_int, default=0, help="scenario and planner seed without --results (default 0)")
    parser.add_argument("--samples", type=integer_at_least(2), default=None, help="override the sample count N_m (>= 2)")
    parser.add_argument("--results", type=Path, default=None,
                        help="a bench results directory: its outcome figures, and its trial as the start")
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from dualshield.figures import results_rows
    from dualshield.results import read_sidecar
    from shield.values.games import DEFAULT_GAME

    check_writable_directory(args.out, "--out")
    options: dict[str, Any] = {}
    if args.results is not None:
        results_rows(args.results)  # refused before any episode runs
        options = read_sidecar(args.results)["settings"].get("planner_options", {})
    grid = args.grid or options.get("grid") or "default"
    game = args.game or options.get("game") or DEFAULT_GAME
    started = time.perf_counter()
    written = make_figures(args.out, grid, game, args.seed, args.samples, args.results)
    for path in written:
        print(f"wrote {path}")
    print(f"{len(written)} files in {time.perf_counter() - started:.0f} s")
    return 0


def make_figures(out: Path, grid: str, game: str, seed: int = 0, samples: int | None = None,
                 results: Path | None = None, report: Callable[[str], None] = print) -> list[Path]:
    """Run the episodes and write every figure (module docstring) into ``out``; returns the paths."""
    import gymnasium
    import matplotlib

    from dualshield import figure_panels as panels
    from dualshield.episode import run_episode
    from dualshield.figures import PAPER_RC, _save, draw_figures
    from dualshield.scene_plot import outcome
    from dualshield.trials import scenario_options
    from highway_uturn.constants import POSTS_XY
    from planners.registry import make_planner
    from shield.filters.backup import BackupShield

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    seed, start, where = scenario(seed, results)
    setting = f"{game} game, {grid} grid, {where}"
    env = gymnasium.make("uturn-v0")
    try:
        def episode(planner: Any, modes: tuple[str, str], keep_records: bool = False) -> Any:
            began = time.perf_counter()
            log = run_episode(planner, seed, {**start, **scenario_options(list(modes), grid)}, env=env,
                              keep_records=keep_records, until_success=True)
            report(f"{planner.name}, HVs {'/'.join(modes)}: {outcome(log)} ({time.perf_counter() - began:.1f} s)")
            return log

        dualshield = make_planner("dualshield", grid=grid, game=game, n_samples=samples)
        main_log = episode(dualshield, ADVERSARIAL, keep_records=True)
        compared = [("dualshield", main_log)]
        for name in COMPARED[1:]:
            compared.append((name, episode(make_planner(name, grid=grid, game=game, n_samples=samples), ADVERSARIAL)))
        mixes = [("/".join(modes), main_log if modes == ADVERSARIAL else episode(dualshield, modes)) for modes in MIXES]
    finally:
        env.close()
    first = {"ego": main_log.ev_states[0], "hvs": main_log.hv_states[0], "posts": POSTS_XY}
    dualshield.reset(first, seed)
    plan, trace = dualshield.denoising_trace(first, TRACED_CANDIDATES)
    rows = panels.denoising_levels(int((trace.level >= 0).sum()))
    unit = "m" if isinstance(dualshield.shield, BackupShield) else "V/s"
    written: list[Path] = []
    with matplotlib.rc_context(PAPER_RC):
        for name, figure in (
            ("closed_loop_comparison", panels.episode_panels(compared, f"four planners against adversarial HVs\n({setting})")),
            ("snapshots", panels.snapshots(main_log, dualshield.value_functions,
                                           panels.snapshot_steps(len(main_log.records), include=first_step_in(main_log)),
                                           f"DualShield, adversarial HVs\n({setting})")),
            ("behaviour_mixes", panels.episode_panels(mixes, f"DualShield, HV behaviours front/rear\n({setting})")),
            ("denoising", panels.denoising(trace, plan.states, rows, f"DualShield's first plan\n({setting})")),
            ("shield_activity", panels.shield_activity(main_log, unit, f"DualShield, adversarial HVs ({where})")),
        ):
            written += _save(figure, out, name)
    if results is not None:
        written += draw_figures(results, into=out)
    return written


def first_step_in(log: Any) -> int | None:
    """The first step of ``log`` (kept records) where the planner's shield stepped in, or ``None``."""
    return next((k for k, r in enumerate(log.records) if r.shield is not None and r.shield.intervened), None)


def scenario(seed: int, results: Path | None) -> tuple[int, dict[str, Any], str]:
    """The seed, the ``env.reset`` options fixing the HVs' speeds and positions (modes are each
    figure's), and a description: ``seed``'s scenario, or the first trial of ``results`` whose
    HVs were both adversarial (else its first trial), as ``dualshield run --trial`` replays it."""
    from dualshield.figures import results_rows
    from dualshield.results import read_sidecar
    from dualshield.trials import configuration, trial_plan

    if results is None:
        speeds, xs = configuration(seed)
        return seed, {"hv_speeds": list(speeds), "hv_x": list(xs)}, f"seed {seed}"
    rows, _ = results_rows(results)
    chosen = next((r for r in rows if set(r["hv_modes"].split("|")) == {"adversarial"}), rows[0])
    settings = read_sidecar(results)["settings"]
    config, index = int(chosen["config"]), int(chosen["trial"])
    plan = trial_plan(["replay"], config + 1, index + 1, settings["master_seed"], settings["suite"])
    trial = next(t for t in plan if (t.config, t.trial) == (config, index))
    return trial.seed, {"hv_speeds": list(trial.hv_speeds), "hv_x": list(trial.hv_x)}, f"trial {config},{index}"
