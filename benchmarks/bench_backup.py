"""Time per call of the backup-verified shield against the sampled-data filter, in closed loop.

Usage: ``python benchmarks/bench_backup.py [--episodes 6] [--grid default]``.

The reckless nominal (``dualshield.margin.reckless_nominal``) drives ``uturn-v0`` over the
benchmark's first configurations, once behind each shield, the two episodes of a trial back to
back (so that a ratio from one sitting holds on a noisy machine): the backup shield alone
(``shield.backup.BackupShield()``, as the lane DualShield runs it) and the sampled-data filter
over the lane game with the post row (``shield.sampled.SampledDataFilter``, the lane
DualShield's shield before it). Prints the median and 95th percentile per call (ms) of each,
their ratio, and how often the backup shield's proposal passed on its first try, on the whole
library, or was refused.
"""

from __future__ import annotations

import argparse
import collections
import time

import gymnasium
import numpy as np

import highway_uturn  # noqa: F401  (registers uturn-v0)


def episode(env, trial, grid, shield) -> tuple[list[float], collections.Counter]:
    from dualshield.margin import reckless_nominal

    obs, _ = env.reset(seed=trial.seed, options=trial.reset_options(grid))
    if hasattr(shield, "reset"):
        shield.reset()
    times, sources = [], collections.Counter()
    for _ in range(100):
        started = time.perf_counter()
        result = shield(obs["ego"], obs["hvs"], obs["posts"], reckless_nominal(obs))
        times.append(time.perf_counter() - started)
        sources[getattr(result, "source", "-")] += 1
        obs, _, terminated, truncated, _ = env.step(result.control)
        if terminated or truncated:
            break
    return times, sources


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--grid", default="default")
    args = parser.parse_args()

    from dualshield.trials import trial_plan
    from shield import load_value_functions
    from shield.backup import BackupShield
    from shield.filter import SafetyFilter
    from shield.post_row import load_post_row
    from shield.sampled import SampledDataFilter

    vfs = load_value_functions(args.grid, game="lane")
    sampled = SampledDataFilter(SafetyFilter.from_value_functions(vfs, post_value_margin=0.1), decay=0.2,
                                post_row=load_post_row(args.grid))
    backup = BackupShield()
    env = gymnasium.make("uturn-v0").unwrapped
    trials = trial_plan(["reckless"], args.episodes, 1, 0)
    warm = trials[0]
    episode(env, warm, args.grid, backup), episode(env, warm, args.grid, sampled)  # compile both
    times = {"backup": [], "sampled": []}
    sources = collections.Counter()
    for trial in trials:
        t, s = episode(env, trial, args.grid, backup)
        times["backup"] += t
        sources += s
        times["sampled"] += episode(env, trial, args.grid, sampled)[0]
    env.close()
    for name, values in times.items():
        ms = 1e3 * np.asarray(values)
        print(f"{name:8s}: {len(ms)} calls, median {np.median(ms):.2f} ms, p95 {np.percentile(ms, 95):.2f} ms")
    ratio = np.median(times["backup"]) / np.median(times["sampled"])
    print(f"backup / sampled (medians): {ratio:.2f}; backup shield's sources: {dict(sources)}")


if __name__ == "__main__":
    main()
