"""Drive one closed-loop episode of uturn-v0 and write a rendered GIF.

For now the EV is driven by the scripted feedback U-turn controller
(:mod:`dualshield.scripted`); the planners plug in here through the same episode runner.
"""

from __future__ import annotations

import argparse
import math

from highway_uturn.constants import HV_COUNT, HV_MODES


def parse_hv_modes(text: str | None) -> list[str] | None:
    """``"cooperative,adversarial"`` -> one mode per HV; a single mode applies to every HV."""
    if text is None or text == "":
        return None
    modes = [mode.strip() for mode in text.split(",")]
    if len(modes) == 1:
        modes = modes * HV_COUNT
    if len(modes) != HV_COUNT:
        raise argparse.ArgumentTypeError(f"--hv-modes needs 1 or {HV_COUNT} modes, got {len(modes)}")
    for mode in modes:
        if mode not in HV_MODES:
            raise argparse.ArgumentTypeError(f"unknown HV mode {mode!r}; choose from {', '.join(HV_MODES)}")
    return modes


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seed", type=int, default=0, help="scenario and trial seed (default 0)")
    parser.add_argument(
        "--hv-modes",
        type=parse_hv_modes,
        default=None,
        help=f"comma list of {HV_COUNT} HV modes (or one for all) from {', '.join(HV_MODES)}; default drawn",
    )
    parser.add_argument("--out", default="uturn_run.gif", help="GIF to write (default uturn_run.gif)")
    parser.add_argument("--fps", type=float, default=10.0, help="GIF frame rate (default 10, real time)")
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    import gymnasium

    import highway_uturn  # noqa: F401  (registers uturn-v0)
    from dualshield.episode import run_episode
    from dualshield.scripted import UTurnFeedbackController
    from dualshield.video import FrameRecorder, write_gif

    options = {"hv_modes": args.hv_modes} if args.hv_modes else {}
    env = gymnasium.make("uturn-v0", render_mode="rgb_array")
    recorder = FrameRecorder()
    try:
        log = run_episode(UTurnFeedbackController(), seed=args.seed, options=options, env=env, on_step=recorder)
    finally:
        env.close()
    path = write_gif(recorder.frames, args.out, fps=args.fps)
    metrics = log.metrics()
    steps = len(log.actions)
    outcome = f"collision with {log.collided_with}" if log.collision else ("success" if metrics.success else "no success")
    print(f"seed {args.seed}, HVs {', '.join(log.hv_modes)}: {outcome} after {steps} steps")
    completion = metrics.completion_time
    print(f"completion time {completion:.1f} s" if not math.isnan(completion) else "completion time -")
    print(f"min clearance paper {metrics.min_clearance_paper:.3f} m, footprint {metrics.min_clearance_footprint:.3f} m")
    print(f"wrote {len(recorder.frames)} frames to {path}")
    return 0
