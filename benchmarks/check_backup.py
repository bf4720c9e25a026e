"""The backup shield, checked in closed loop (``dualshield.margin.check_backup``).

Usage: ``python benchmarks/check_backup.py [--rollouts 14000] [--workers 2] [--seed 0]
[--horizon 5] [--inner none|sampled] [--decay 1] [--grid default]``.

States are drawn where the backup certificate holds (some manoeuvre of the library verified,
:mod:`shield.backup`): one in-lane HV and the scenario's posts. From each, the shield runs for
``--horizon`` s behind a random nominal (``--inner sampled``: behind the lane game's
sampled-data HJ filter with ``--decay``, the post row as its post constraint, as DualShield
would run it) against the lane game's HJ-optimal in-lane HV, at the simulator's 10 Hz. Each
worker runs its share with its own seed (``seed + worker``); the script prints each share, the
total and the violation-rate bound that zero unsafe rollouts give at confidence ``1 − 1e-6``.
"""

from __future__ import annotations

import argparse
import multiprocessing
import time

import numpy as np


def _share(args: tuple[str, str, float, int, int, float]) -> tuple[int, int, int, int, float, list]:
    grid, inner_kind, decay, n, seed, horizon = args
    from dualshield.margin import check_backup
    from highway_uturn.constants import POSTS_XY
    from shield import load_value_functions
    from shield.adversary import WorstCaseHVPolicy
    from shield.backup import BackupShield

    vfs = load_value_functions(grid, game="lane", progress=False)
    inner = None
    if inner_kind == "sampled":
        from shield.filter import SafetyFilter
        from shield.post_row import load_post_row
        from shield.sampled import SampledDataFilter

        base = SafetyFilter.from_value_functions(vfs, post_value_margin=0.1)
        inner = SampledDataFilter(base, decay=decay, post_row=load_post_row(grid, progress=False))
    result = check_backup(BackupShield(inner), WorstCaseHVPolicy(vfs.hv), POSTS_XY, n, seed=seed, horizon_s=horizon)
    worst = [np.round(w, 3).tolist() for w in result.worst]
    return result.rollouts, result.collisions, result.unsafe, result.drawn, result.min_clearance, worst


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", default="default")
    parser.add_argument("--inner", default="none", choices=("none", "sampled"),
                        help="what proposes the control: the random nominal itself, or the sampled HJ filter")
    parser.add_argument("--decay", type=float, default=1.0, help="the inner sampled filter's decay")
    parser.add_argument("--rollouts", type=int, default=14_000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--horizon", type=float, default=5.0, help="seconds per rollout")
    args = parser.parse_args()

    from dualshield.margin import violation_bound
    from shield import load_value_functions

    load_value_functions(args.grid, game="lane")  # build once, before the workers
    shares = np.array_split(np.arange(args.rollouts), args.workers)
    jobs = [(args.grid, args.inner, args.decay, len(s), args.seed + i, args.horizon) for i, s in enumerate(shares)]
    started = time.perf_counter()
    if args.workers == 1:
        results = [_share(jobs[0])]
    else:
        with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
            results = pool.map(_share, jobs)
    for i, (n, collisions, unsafe, drawn, clearance, worst) in enumerate(results):
        print(f"worker {i} (seed {args.seed + i}): {n} rollouts, {collisions} collisions, {unsafe} unsafe "
              f"(dual-circle clearance < 0), {drawn} states drawn, min clearance {clearance:.3f} m from {worst}")
    n, unsafe = sum(r[0] for r in results), sum(r[2] for r in results)
    print(f"backup shield, inner {args.inner}: {unsafe} unsafe rollouts in {n}, min clearance "
          f"{min(r[4] for r in results):.3f} m, violation rate <= {violation_bound(unsafe, n):.2e} at 1 - 1e-6 "
          f"({time.perf_counter() - started:.0f} s)")


if __name__ == "__main__":
    main()
