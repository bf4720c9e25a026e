"""The shield's value margin δ, checked in closed loop (dualshield.margin).

Usage: ``python benchmarks/check_margin.py [--game lane] [--grid default] [--delta 0.3]
[--rollouts 14000] [--workers 2] [--seed 0] [--horizon 5]``.

Each worker runs its share of the rollouts with its own seed (``seed + worker``), so the
samples are independent; the script prints each worker's result, the total, and the bound on
the violation rate that zero collisions give at confidence ``1 − 1e-6``.
"""

from __future__ import annotations

import argparse
import multiprocessing
import time

import numpy as np


def _share(args: tuple[str, str, float, int, int, float]) -> tuple[int, int, int, int, float]:
    game, grid, delta, n, seed, horizon = args
    from dualshield.margin import check_margin
    from shield import load_value_functions

    result = check_margin(load_value_functions(grid, game=game, progress=False), delta, n, seed=seed,
                          horizon_s=horizon)
    return result.rollouts, result.collisions, result.unsafe, result.drawn, result.min_clearance


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--game", default="lane", choices=("paper", "lane"))
    parser.add_argument("--grid", default="default")
    parser.add_argument("--delta", type=float, default=0.3, help="value margin δ (m)")
    parser.add_argument("--rollouts", type=int, default=14_000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--horizon", type=float, default=5.0, help="seconds per rollout")
    args = parser.parse_args()

    from dualshield.margin import violation_bound
    from shield import load_value_functions

    load_value_functions(args.grid, game=args.game)  # build once, before the workers
    shares = np.array_split(np.arange(args.rollouts), args.workers)
    jobs = [(args.game, args.grid, args.delta, len(s), args.seed + i, args.horizon) for i, s in enumerate(shares)]
    started = time.perf_counter()
    with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
        results = pool.map(_share, jobs)
    for i, (n, collisions, unsafe, drawn, clearance) in enumerate(results):
        print(f"worker {i} (seed {args.seed + i}): {n} rollouts, {collisions} collisions, {unsafe} unsafe "
              f"(dual-circle clearance < 0), {drawn} states drawn, min clearance {clearance:.3f} m")
    n = sum(r[0] for r in results)
    collisions = sum(r[1] for r in results)
    unsafe = sum(r[2] for r in results)
    bound = violation_bound(unsafe, n)
    print(f"game {args.game}, grid {args.grid}, delta {args.delta}: {collisions} collisions and {unsafe} unsafe rollouts "
          f"in {n} of {args.horizon:g} s ({time.perf_counter() - started:.0f} s); violation rate <= {bound:.2e} at 1 - 1e-6")


if __name__ == "__main__":
    main()
