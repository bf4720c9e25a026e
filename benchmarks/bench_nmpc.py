"""Planning time per step of the NMPC baseline in closed loop on ``uturn-v0`` (paper: 0.38 s).

    python benchmarks/bench_nmpc.py                       # 5 episodes, seeds 0..4, 100 steps
    python benchmarks/bench_nmpc.py --episodes 2 --steps 30 --hv-margin 0 --post-margin 0

Each episode resets the environment and the planner with the same seed (HV speeds,
positions and behaviours drawn by the environment) and runs until it terminates or is
truncated. Printed per episode and over all steps: the wall time of ``act`` (the record's
``timings["total"]``: parameter set-up, IPOPT solve(s), rollout), mean / median / 90th
percentile / max, the first (cold-start) step apart from the warm-started ones, IPOPT
iterations, and how each step ended (solved, feasible_unconverged, shifted, brake). The
time of building the NLP (once per planner) is printed apart. Timings on a shared CPU are
noisy: rerun and compare medians.
"""

from __future__ import annotations

import argparse
import platform
import time

import gymnasium
import numpy as np

import highway_uturn  # noqa: F401  (registers uturn-v0)
from planners.nmpc import OUTCOMES, NMPCPlanner
from planners.nmpc_problem import DEFAULT_HV_MARGIN, DEFAULT_POST_MARGIN


def run_episode(env: gymnasium.Env, planner: NMPCPlanner, seed: int, steps: int) -> dict:
    """One closed-loop episode; per-step times (s), iterations and the episode's outcome."""
    obs, _ = env.reset(seed=seed)
    planner.reset(obs, seed=seed)
    times, iterations = [], []
    info: dict = {}
    record = None
    for _ in range(steps):
        action, record = planner.act(obs)
        times.append(record.timings["total"])
        iterations.append(record.info["iterations"])
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    counts = dict(record.info["counts"]) if record is not None else {}
    return {
        "times": np.array(times),
        "iterations": np.array(iterations),
        "counts": counts,
        "success": bool(info.get("success", False)),
        "collided_with": info.get("collided_with"),
        "hv_modes": info.get("hv_modes"),
        "completion_time": info.get("completion_time"),
    }


def summarise(times: np.ndarray) -> str:
    return (
        f"mean {times.mean():.3f} s  median {np.median(times):.3f} s  "
        f"p90 {np.percentile(times, 90):.3f} s  max {times.max():.3f} s  ({len(times)} steps)"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0, help="first episode seed")
    parser.add_argument("--steps", type=int, default=100, help="steps per episode at most")
    parser.add_argument("--hv-margin", type=float, default=DEFAULT_HV_MARGIN, help="HV collision margin (m)")
    parser.add_argument("--post-margin", type=float, default=DEFAULT_POST_MARGIN, help="post collision margin (m)")
    parser.add_argument("--collision-model", default="footprint", choices=("footprint", "point"))
    args = parser.parse_args()

    print(f"machine: {platform.processor() or platform.machine()}, python {platform.python_version()}")
    start = time.perf_counter()
    planner = NMPCPlanner(hv_margin=args.hv_margin, post_margin=args.post_margin, collision_model=args.collision_model)
    print(f"build NLP + IPOPT solvers: {time.perf_counter() - start:.2f} s")
    env = gymnasium.make("uturn-v0", config={"episode_steps": args.steps})
    all_times, firsts, rest, iters = [], [], [], []
    totals = {outcome: 0 for outcome in OUTCOMES}
    successes = 0
    try:
        for episode in range(args.episodes):
            seed = args.seed + episode
            result = run_episode(env, planner, seed, args.steps)
            times = result["times"]
            all_times.append(times)
            firsts.append(times[0])
            rest.append(times[1:])
            iters.append(result["iterations"])
            for outcome in OUTCOMES:
                totals[outcome] += result["counts"].get(outcome, 0)
            successes += result["success"]
            print(
                f"seed {seed} {result['hv_modes']}: success={result['success']} "
                f"T_m={result['completion_time']} collided={result['collided_with']} | {summarise(times)} | "
                f"first {times[0]:.3f} s | {result['counts']}"
            )
    finally:
        env.close()
    times = np.concatenate(all_times)
    warm = np.concatenate(rest) if rest else np.zeros(0)
    iterations = np.concatenate(iters)
    print(f"\nall steps:  {summarise(times)}")
    if len(warm):
        print(f"warm steps: {summarise(warm)}")
    print(f"first (cold) steps: mean {np.mean(firsts):.3f} s over {len(firsts)} episodes")
    print(f"IPOPT iterations per step: mean {iterations.mean():.1f}, median {np.median(iterations):.0f}, max {iterations.max()}")
    print(f"outcomes: {totals}; successes {successes}/{args.episodes}")
    print("paper (Table I): NMPC T_c = 0.38 s")


if __name__ == "__main__":
    main()
