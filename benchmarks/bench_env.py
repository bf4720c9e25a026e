"""Time ``uturn-v0``'s ``env.step`` with and without ``render()`` (2 HVs, 20 posts).

Usage: ``python benchmarks/bench_env.py [--episodes 20] [--seed 0]``. Prints the mean and
median wall time and the mean process CPU time per step in milliseconds. The EV is driven by random bounded controls,
the HVs by the paper's modes drawn per episode (and once more with ``random`` HVs).
"""

from __future__ import annotations

import argparse
import time

import gymnasium
import numpy as np

import highway_uturn  # noqa: F401  (registers uturn-v0)
from highway_uturn.constants import EPISODE_STEPS


def time_steps(
    env: gymnasium.Env, episodes: int, seed: int, render: bool, options: dict | None = None
) -> tuple[np.ndarray, float]:
    """Wall times (s) of every ``step`` (plus ``render`` when asked) over ``episodes`` episodes,
    and the mean CPU time (s) per step of this process (less disturbed by other processes)."""
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    times = []
    cpu = 0.0
    for episode in range(episodes):
        env.reset(seed=seed + episode, options=options)
        for action in rng.uniform(low, high, size=(EPISODE_STEPS, 2)):
            started, cpu_started = time.perf_counter(), time.process_time()
            _, _, terminated, truncated, _ = env.step(action)
            if render:
                env.render()
            times.append(time.perf_counter() - started)
            cpu += time.process_time() - cpu_started
            if terminated or truncated:
                break
    return np.array(times), cpu / max(len(times), 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    env = gymnasium.make("uturn-v0", render_mode="rgb_array").unwrapped
    time_steps(env, 2, args.seed, render=True)  # warm-up (imports, first surfaces)
    cases = [
        ("step", False, None),
        ("step, random HVs", False, {"hv_modes": ["random", "random"]}),
        ("step + render", True, None),
    ]
    for name, render, options in cases:
        times, cpu = time_steps(env, args.episodes, args.seed, render, options)
        times = times * 1e3
        print(
            f"{name:18s} wall {times.mean():6.3f} ms mean {np.median(times):6.3f} ms median, "
            f"CPU {cpu * 1e3:6.3f} ms mean  ({times.size} steps)"
        )
    env.close()


if __name__ == "__main__":
    main()
