"""The shield on its own behind a reckless nominal controller, in ``uturn-v0``.

Usage: ``python benchmarks/reckless_shield.py [--game lane] [--delta D] [--post-delta D]
[--filter qp|sampled|none] [--decay 0.2] [--post-decay 1] [--post-row] [--backup] [--configs 5] [--trials 5]
[--suites paper,worst_case_lane] [--grid default]``.

The nominal turns left at once at the full yaw rate and, once it points east, drives at full
throttle along the target lane: left alone it runs into HVs and posts. A safety layer that only
works behind a careful planner is not one, so this counts the collisions that remain with the
CBVF-QP shield (``value_margin = δ``) between that nominal and the environment, over the
benchmark's own scenario configurations and HV behaviours (``dualshield.trials``).
"""

from __future__ import annotations

import argparse
import math
import time

import gymnasium
import numpy as np

import highway_uturn  # noqa: F401  (registers uturn-v0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--game", default="lane", choices=("paper", "lane"))
    parser.add_argument("--grid", default="default")
    parser.add_argument("--delta", type=float, default=None, help="the shield's value margin (m; default: the game's)")
    parser.add_argument("--post-delta", type=float, default=None, help="the posts' margin (m; default: --delta)")
    parser.add_argument("--filter", default="qp", choices=("qp", "sampled", "none"),
                        help="the CBVF-QP shield, the sampled-data shield on the lane game, or none (with --backup: "
                             "the backup shield alone, as the lane DualShield runs it)")
    parser.add_argument("--decay", type=float, default=None, help="the sampled shield's decay (default: the QP's alpha)")
    parser.add_argument("--post-decay", type=float, default=None, help="the sampled shield's decay for posts (default: --decay)")
    parser.add_argument("--post-row", action="store_true",
                        help="the sampled shield checks the posts by the post row's value (shield.post_row)")
    parser.add_argument("--backup", action="store_true",
                        help="the shield's control goes through the backup-verified shield (shield.backup)")
    parser.add_argument("--configs", type=int, default=5)
    parser.add_argument("--trials", type=int, default=5)
    parser.add_argument("--suites", default="paper,worst_case_lane")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    from dualshield.margin import reckless_nominal
    from dualshield.trials import trial_plan
    from shield import load_value_functions
    from shield.filter import SafetyFilter

    shield = SafetyFilter.from_value_functions(load_value_functions(args.grid, game=args.game), value_margin=args.delta,
                                               post_value_margin=args.post_delta)
    if args.filter == "sampled":
        from shield.post_row import load_post_row
        from shield.sampled import SampledDataFilter

        row = load_post_row(args.grid) if args.post_row else None
        shield = SampledDataFilter(shield, decay=args.decay, post_decay=args.post_decay, post_row=row)
    elif args.post_row:
        parser.error("--post-row needs --filter sampled")
    if args.filter == "none" and not args.backup:
        parser.error("--filter none needs --backup")
    if args.backup:
        from shield.backup import BackupShield

        shield = BackupShield(None if args.filter == "none" else shield)
    env = gymnasium.make("uturn-v0").unwrapped
    started = time.perf_counter()
    total = crashes = 0
    try:
        for suite in args.suites.split(","):
            counts = {"episodes": 0, "collisions": 0, "unshielded": 0}
            worst = math.inf
            for trial in trial_plan(["reckless"], args.configs, args.trials, args.seed, suite):
                options = trial.reset_options(args.grid)
                for shielded in (False, True):
                    obs, info = env.reset(seed=trial.seed, options=options)
                    if hasattr(shield, "reset"):
                        shield.reset()
                    for _ in range(100):
                        control = reckless_nominal(obs)
                        if shielded:
                            control = shield(obs["ego"], obs["hvs"], obs["posts"], control).control
                        obs, _, terminated, truncated, info = env.step(control)
                        if shielded:
                            worst = min(worst, float(np.min(info["clearance_hv_footprint"])),
                                        float(np.min(info["clearance_post_footprint"])))
                        if terminated or truncated:
                            break
                    if shielded:
                        counts["episodes"] += 1
                        counts["collisions"] += bool(info["collision"])
                        if info["collision"]:
                            print(f"  collision: {suite} config {trial.config} trial {trial.trial} "
                                  f"({', '.join(info['hv_modes'])}) with {info['collided_with']}")
                    else:
                        counts["unshielded"] += bool(info["collision"])
            total += counts["episodes"]
            crashes += counts["collisions"]
            print(f"{suite}: {counts['episodes']} episodes, the nominal alone collides in {counts['unshielded']}, "
                  f"behind the shield in {counts['collisions']}; min footprint clearance {worst:.3f} m")
    finally:
        env.close()
    print(f"game {args.game}, filter {args.filter}, decay {args.decay}, backup {args.backup}, "
          f"delta {shield_margins(shield)}: {crashes} collisions "
          f"in {total} shielded episodes "
          f"({time.perf_counter() - started:.0f} s)")


def shield_margins(shield) -> str:
    base = getattr(shield, "inner", shield)
    base = getattr(base, "base", base)
    if base is None:
        return f"none (the backup shield's margin {shield.margin:g} m)"
    return f"{base.value_margin:g} (posts {base.post_value_margin:g})"


if __name__ == "__main__":
    main()
