"""The shield on its own behind a reckless nominal controller, in ``uturn-v0``.

Usage: ``python benchmarks/reckless_shield.py [--shield backup|cbvf] [--policy reckless|random]
[--hvs modes|lane_leaving] [--traffic paper|dense|full] [--game lane] [--delta D] [--post-delta D] [--configs 5] [--trials 5] [--suites paper,worst_case_lane]
[--grid default]``.

The nominal turns left at once at the full yaw rate and, once it points east, drives at full
throttle along the target lane: left alone it runs into HVs and posts. A safety layer that only
works behind a careful planner is not one, so this counts the collisions that remain with the
shield (the backup-verified one, or the CBVF-QP over ``--game``'s values with ``value_margin = δ``)
between that nominal and the environment, over the
benchmark's own scenario configurations and HV behaviours (``dualshield.trials``). The shield
sits in front of the policy as ``shield.ShieldWrapper`` does for any policy; ``--policy random``
draws each control uniformly from the EV box instead (seeded by the trial, the same draws with
and without the shield). ``--hvs lane_leaving`` replaces every HV by
``dualshield.margin.lane_leaving_hv``, which leaves its lane band (the backup shield's model):
each collision behind the backup shield is then printed with whether the HV it hit was flagged
out of its band (``info["shield_hvs_out_of_lane"]``), for how many steps, and the EV's speed.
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
    parser.add_argument("--shield", default="backup", choices=("backup", "cbvf"),
                        help="the backup-verified shield (the lane DualShield's) or the CBVF-QP (the paper's)")
    parser.add_argument("--game", default="lane", choices=("paper", "lane"), help="the CBVF-QP's game")
    parser.add_argument("--grid", default="default")
    parser.add_argument("--delta", type=float, default=None, help="the CBVF-QP's value margin (m; default: the game's)")
    parser.add_argument("--post-delta", type=float, default=None, help="the CBVF-QP's post margin (m; default: --delta)")
    parser.add_argument("--policy", default="reckless", choices=("reckless", "random"), help="the nominal controller")
    parser.add_argument("--hvs", default="modes", choices=("modes", "lane_leaving"),
                        help="the suites' HV behaviours, or every HV leaving its lane band")
    parser.add_argument("--traffic", default="paper", choices=("paper", "dense", "full"),
                        help="the HVs of every trial (dualshield.trials.TRAFFIC): the paper's 2, 6 + 2 or 8 + 4")
    parser.add_argument("--configs", type=int, default=5)
    parser.add_argument("--trials", type=int, default=5)
    parser.add_argument("--suites", default="paper,worst_case_lane")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    from dualshield.margin import lane_leaving_hv, reckless_nominal
    from dualshield.trials import trial_plan
    from shield import load_value_functions
    from shield.filters.backup import BackupShield
    from highway_uturn.constants import EV_CONTROL_BOX
    from shield import ShieldWrapper
    from shield.filters.cbvf import SafetyFilter

    if args.shield == "backup":
        if args.delta is not None or args.post_delta is not None:
            parser.error("--delta and --post-delta are the CBVF-QP's (--shield cbvf)")
        shield = BackupShield()
        described = f"backup shield (margin {shield.margin:g} m)"
    else:
        shield = SafetyFilter.from_value_functions(load_value_functions(args.grid, game=args.game),
                                                   value_margin=args.delta, post_value_margin=args.post_delta)
        described = f"CBVF-QP on the {args.game} game (delta {shield.value_margin:g}, posts {shield.post_value_margin:g})"
    plain = gymnasium.make("uturn-v0")
    envs = {False: plain, True: ShieldWrapper(plain, shield=shield)}
    started = time.perf_counter()
    total = crashes = 0
    try:
        for suite in args.suites.split(","):
            counts = {"episodes": 0, "collisions": 0, "unshielded": 0, "in_model": 0}
            worst = math.inf
            for trial in trial_plan(["reckless"], args.configs, args.trials, args.seed, suite, args.traffic):
                options = trial.reset_options(args.grid)
                if args.hvs == "lane_leaving":
                    options["hv_policies"] = [lane_leaving_hv] * len(options["hv_speeds"])
                for shielded, env in envs.items():
                    draws = np.random.default_rng(trial.seed)
                    obs, info = env.reset(seed=trial.seed, options=options)
                    flagged_steps: dict[int, int] = {}  # HV index: consecutive steps out of its band
                    for _ in range(100):
                        if args.policy == "reckless":
                            control = reckless_nominal(obs)
                        else:
                            control = draws.uniform(EV_CONTROL_BOX.low, EV_CONTROL_BOX.high)
                        obs, _, terminated, truncated, info = env.step(control)
                        if shielded:
                            out = info.get("shield_hvs_out_of_lane", ())
                            flagged_steps = {i: flagged_steps.get(i, 0) + 1 for i in out}
                            worst = min(worst, float(np.min(info["clearance_hv_footprint"])),
                                        float(np.min(info["clearance_post_footprint"])))
                        if terminated or truncated:
                            break
                    if shielded:
                        counts["episodes"] += 1
                        counts["collisions"] += bool(info["collision"])
                        if info["collision"]:
                            hit = info["collided_with"]
                            index = int(hit[2:]) if hit.startswith("hv") else None
                            steps = flagged_steps.get(index, 0)
                            counts["in_model"] += steps == 0
                            reason = (f"{hit} out of its band for {steps} steps" if steps else
                                      f"{hit}, inside the shield's model")
                            print(f"  collision: {suite} config {trial.config} trial {trial.trial} "
                                  f"({', '.join(info['hv_modes'])}) with {reason}, EV at {obs['ego'][3]:.2f} m/s")
                    else:
                        counts["unshielded"] += bool(info["collision"])
            total += counts["episodes"]
            crashes += counts["collisions"]
            print(f"{suite}: {counts['episodes']} episodes, the {args.policy} nominal alone collides in "
                  f"{counts['unshielded']}, behind the shield in {counts['collisions']} "
                  f"({counts['in_model']} with an obstacle inside the shield's model); "
                  f"min footprint clearance {worst:.3f} m")
    finally:
        plain.close()
    print(f"{described}, {args.traffic} traffic: {crashes} collisions in {total} shielded episodes ({time.perf_counter() - started:.0f} s)")


if __name__ == "__main__":
    main()
