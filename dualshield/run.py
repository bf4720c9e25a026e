"""Drive one closed-loop episode of uturn-v0 with a planner and write a rendered GIF or MP4.

The default is the main job: DualShield (HJ-guided diffusion + CBVF-QP shield) on seed 0 with
the ``default`` HJ grid, which is built and cached on first use (a few minutes, with a
progress bar). The video (``--out``: ``.gif``, or ``.mp4`` with imageio-ffmpeg or PyAV
installed; another suffix or an unwritable path is refused before the episode runs) shows the
scene with the planned trajectory (white) and a subsample of the candidates (cyan) drawn over
it; the episode's metrics are printed.

``--trial C,T`` replays trial ``T`` of configuration ``C`` of ``dualshield bench`` (master seed
``--bench-seed``, the paper's HV behaviours): the same HV speeds, positions, behaviours and
planner seed as that row of the results file.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from dualshield.cli import integer_at_least, positive_number, seed_int
from dualshield.trials import HV_MODE_CHOICES, PAPER_TRAFFIC, TRAFFIC


def parse_hv_modes(text: str | None) -> list[str] | None:
    """``"cooperative,adversarial"`` -> one mode per HV; a single mode applies to every HV
    (:func:`modes_for`)."""
    if text is None or text == "":
        return None
    modes = [mode.strip() for mode in text.split(",")]
    for mode in modes:
        if mode not in HV_MODE_CHOICES:
            raise argparse.ArgumentTypeError(f"unknown HV mode {mode!r}; choose from {', '.join(HV_MODE_CHOICES)}")
    return modes


def modes_for(modes: list[str] | None, traffic: str) -> list[str] | None:
    """``--hv-modes`` for the HVs of ``traffic``: one mode for all, or one per HV."""
    count = sum(TRAFFIC[traffic])
    if modes is None or len(modes) == count:
        return modes
    if len(modes) == 1:
        return modes * count
    raise ValueError(f"--hv-modes needs 1 or {count} modes for --traffic {traffic}, got {len(modes)}")


def parse_trial(text: str) -> tuple[int, int]:
    """``"5,4"`` -> configuration 5, trial 4 of the benchmark's plan."""
    try:
        config, trial = (int(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--trial wants CONFIG,TRIAL (two integers), got {text!r}") from None
    if config < 0 or trial < 0:
        raise argparse.ArgumentTypeError(f"--trial wants non-negative indices, got {text!r}")
    return config, trial


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from planners.registry import planner_names
    from shield.values.games import DEFAULT_GAME, GAME_NAMES
    from shield.values.grids import PRESET_NAMES

    parser.add_argument("--planner", default="dualshield", choices=planner_names(), help="planner (default dualshield)")
    parser.add_argument("--seed", type=seed_int, default=None, help="scenario and trial seed (default 0)")
    parser.add_argument(
        "--hv-modes",
        type=parse_hv_modes,
        default=None,
        help=f"comma list of one HV mode per HV (or one for all) from {', '.join(HV_MODE_CHOICES)}; "
        "default: drawn from the paper's three",
    )
    parser.add_argument("--traffic", choices=tuple(TRAFFIC), default=PAPER_TRAFFIC,
                        help="HVs: the paper's 2 (default) or a dense scene (as dualshield bench --traffic)")
    parser.add_argument("--trial", type=parse_trial, default=None,
                        help="replay benchmark trial CONFIG,TRIAL (its seed and scenario; not with --seed/--hv-modes)")
    parser.add_argument("--bench-seed", type=seed_int, default=0,
                        help="master seed of the benchmark for --trial (default 0)")
    parser.add_argument("--grid", choices=PRESET_NAMES, default="default", help="HJ grid preset (default default)")
    parser.add_argument("--divider", choices=("solid", "posts"), default=None,
                        help="the world's divider: solid walls between the posts, or the posts alone (default: the env's)")
    parser.add_argument("--game", choices=GAME_NAMES, default=DEFAULT_GAME,
                        help="HJ games of the planner's value functions: paper (relative, 1 s) or lane (converged); default %(default)s")
    parser.add_argument("--t-hj", type=positive_number, default=None,
                        help="horizon in s of the paper game (default: the paper's 1 s)")
    parser.add_argument("--samples", type=integer_at_least(2), default=None, help="override the sample count N_m (>= 2)")
    parser.add_argument("--out", default="uturn_run.gif",
                        help="video to write, .gif or .mp4 (needs imageio-ffmpeg or av); default uturn_run.gif")
    parser.add_argument("--fps", type=positive_number, default=10.0, help="video frame rate (default 10, real time)")
    parser.add_argument("--contours", action="store_true",
                        help="draw the --game's value against the most threatening HV over the EV's position")
    parser.add_argument("--until-success", action="store_true",
                        help="end the episode at success (the benchmark runs the paper's 10 s)")
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    if args.trial is not None and (args.hv_modes is not None or args.seed is not None):
        raise ValueError("--trial fixes the seed and the HV behaviours; drop --seed/--hv-modes")
    from dualshield.video import check_video_path

    out = check_video_path(Path(args.out), "--out")  # before any episode work; writes nothing
    from shield.values.cache import check_setting

    check_setting(args.game, args.t_hj)
    import gymnasium

    import highway_uturn  # noqa: F401  (registers uturn-v0)
    from dualshield.episode import run_episode
    from dualshield.trials import scenario_options, traffic_options, with_env_config
    from dualshield.video import FrameRecorder, write_video
    from planners.registry import make_planner

    if args.trial is not None:
        seed, options = _trial_scenario(*args.trial, args.bench_seed, args.grid, args.traffic)
    else:
        seed = 0 if args.seed is None else args.seed
        options = {**traffic_options(args.traffic), **scenario_options(modes_for(args.hv_modes, args.traffic), args.grid)}
    if args.divider is not None:
        options = with_env_config(options, divider=args.divider)
    planner = make_planner(args.planner, grid=args.grid, game=args.game, t_hj=args.t_hj, n_samples=args.samples)
    env = gymnasium.make("uturn-v0", render_mode="rgb_array")
    recorder = FrameRecorder(_contours(env, args) if args.contours else None)
    try:
        log = run_episode(planner, seed=seed, options=options, env=env, on_step=recorder,
                          until_success=args.until_success)
    finally:
        env.close()
    path = write_video(recorder.frames, out, fps=args.fps)
    metrics = log.metrics()
    steps = len(log.actions)
    outcome = f"collision with {log.collided_with}" if log.collision else ("success" if metrics.success else "no success")
    which = f"trial {args.trial[0]},{args.trial[1]} (seed {seed})" if args.trial is not None else f"seed {seed}"
    # Without --until-success a successful episode runs its full length (success is judged over
    # the episode): the step count says how long it ran, the completion time when it succeeded.
    print(f"{args.planner}, {which}, HVs {', '.join(log.hv_modes)}: {outcome}; the episode ran {steps} steps")
    completion = metrics.completion_time
    print(f"completion time {completion:.1f} s" if not math.isnan(completion) else "completion time -")
    print(f"min clearance paper {metrics.min_clearance_paper:.3f} m, footprint {metrics.min_clearance_footprint:.3f} m")
    print(f"jerk {metrics.jerk:.2f} m/s^3, mean planning time {metrics.planning_time_mean * 1e3:.1f} ms per step")
    print(f"the shield stepped in at {recorder.interventions} of {steps} steps (red rings)")
    print(f"wrote {len(recorder.frames)} frames to {path}")
    return 0


def _contours(env, args: argparse.Namespace):
    """The frame recorder's value field of ``--game`` on ``--grid``, over the rendered view."""
    from dualshield.video import value_field
    from highway_uturn.rendering import Camera
    from shield import load_value_functions

    x_min, x_max, y_min, y_max = Camera.from_config(env.unwrapped.config).extent
    vfs = load_value_functions(args.grid, game=args.game, t_hj=args.t_hj)
    return value_field(vfs, (x_min, x_max), (y_min, y_max))


def _trial_scenario(config: int, trial: int, master_seed: int, grid: str, traffic: str) -> tuple[int, dict]:
    """Seed and ``env.reset`` options of one trial of the benchmark's plan."""
    from dualshield.trials import trial_plan

    plan = trial_plan(["replay"], config + 1, trial + 1, master_seed, traffic=traffic)
    chosen = next(t for t in plan if (t.config, t.trial) == (config, trial))
    return chosen.seed, chosen.reset_options(grid)
