"""DualShield's warm closed-loop step with the paper's 2 HVs against a dense 8 + 4 scene.

Issue 34's target: the step with 8 target-lane and 4 oncoming HVs at most twice the 2-HV one.
Both scenes run as ``uturn-v0`` episodes of the default DualShield (the lane preset, the
backup-verified shield, fast noise as the command line runs it), one planner per scene,
their steps interleaved one by one so that a shared CPU's load falls on both alike. The first
``--skip`` steps of every episode (compiles, the cold plan) are left out; the medians of
the planners' own step timings (``record.timings["total"]``) and their ratio are printed,
with the share of steps at which the shield replaced the plan (a refused step checks the
whole library: the dense scene's cost is partly that it is refused more often).

Usage: ``python benchmarks/hv_count_step.py [--episodes 3] [--steps 40] [--skip 5] [--grid default]``.
"""

from __future__ import annotations

import argparse

import gymnasium
import numpy as np

import highway_uturn  # noqa: F401  (registers uturn-v0)
from planners import enable_fast_noise
from planners.registry import make_planner

SCENES = {"2 HVs": (2, 0), "8 + 4 HVs": (8, 4)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--steps", type=int, default=40, help="steps per episode (of the 100)")
    parser.add_argument("--skip", type=int, default=5, help="first steps of each episode left out")
    parser.add_argument("--grid", default="default")
    args = parser.parse_args()
    if not 0 <= args.skip < args.steps:
        parser.error(f"need 0 <= --skip < --steps, got {args.skip} and {args.steps}")
    enable_fast_noise()
    envs = {name: gymnasium.make("uturn-v0", config={"hv_count": n, "oncoming_count": k})
            for name, (n, k) in SCENES.items()}
    planners = {name: make_planner("dualshield", grid=args.grid) for name in SCENES}
    times: dict[str, list[float]] = {name: [] for name in SCENES}
    parts: dict[str, dict[str, list[float]]] = {name: {} for name in SCENES}
    replaced: dict[str, list[bool]] = {name: [] for name in SCENES}
    for episode in range(args.episodes):
        observations, done = {}, {name: False for name in SCENES}
        for name, env in envs.items():
            observations[name], _ = env.reset(seed=episode)
            planners[name].reset(observations[name], episode)
        for step in range(args.steps):
            for name, env in envs.items():  # interleaved: the same load on both
                if done[name]:
                    continue
                action, record = planners[name].act(observations[name])
                if step >= args.skip:
                    times[name].append(record.timings["total"])
                    for part, seconds in record.timings.items():
                        parts[name].setdefault(part, []).append(seconds)
                    replaced[name].append(getattr(record.shield, "source", "proposed") != "proposed")
                observations[name], _, terminated, truncated, _ = env.step(action)
                done[name] = terminated or truncated
    medians = {name: float(np.median(values)) for name, values in times.items()}
    for name in SCENES:
        print(f"{name:>10}: warm step median {medians[name] * 1e3:7.1f} ms, mean {np.mean(times[name]) * 1e3:7.1f} ms "
              f"over {len(times[name])} steps; shield replaced the plan at {np.mean(replaced[name]):.0%}")
        print("            medians by part: " + ", ".join(f"{part} {np.median(values) * 1e3:.1f} ms"
                                                       for part, values in parts[name].items() if part != "total"))
    ratio = medians["8 + 4 HVs"] / medians["2 HVs"]
    print(f"ratio 8 + 4 / 2 (median warm step): {ratio:.2f} (target <= 2)")


if __name__ == "__main__":
    main()
