"""The post margin, checked in closed loop (``dualshield.margin.check_post_margin``).

Usage: ``python benchmarks/check_post_margin.py [--certificate row|posts] [--delta 0.1]
[--decay 0.2] [--filter sampled|qp] [--rollouts 14000] [--workers 2] [--seed 0] [--horizon 5]
[--grid default]``.

The EV is drawn near the scenario's posts where the certificate's post value is ``≥ δ`` (the
post row's, :mod:`shield.post_row`, or every single post's) with no HV, and driven for
``--horizon`` s by a random nominal behind the shield DualShield uses on the lane game (the
sampled-data filter with its post decay and, for ``row``, the row as its post constraint;
``qp``: the CBVF-QP shield, per post), at the simulator's
10 Hz with the exact held-control motion. Each worker runs its share with its own seed
(``seed + worker``); the script prints each share, the total, and the bound on the violation
rate that zero unsafe rollouts give at confidence ``1 − 1e-6``.
"""

from __future__ import annotations

import argparse
import multiprocessing
import time

import numpy as np


def _share(args: tuple[str, str, str, float, float, int, int, float]) -> tuple[int, int, int, float, list]:
    grid, certificate, kind, delta, decay, n, seed, horizon = args
    from dualshield.margin import check_post_margin, per_post_value
    from highway_uturn.constants import POSTS_XY
    from shield import load_value_functions
    from shield.filter import SafetyFilter
    from shield.post_row import load_post_row

    vfs = load_value_functions(grid, game="lane", progress=False)
    shield = SafetyFilter.from_value_functions(vfs, post_value_margin=delta)
    row = load_post_row(grid, progress=False) if certificate == "row" else None
    if kind == "sampled":
        from shield.sampled import SampledDataFilter

        shield = SampledDataFilter(shield, post_decay=decay, post_row=row)
    value = row.value if row is not None else per_post_value(vfs.post, POSTS_XY)
    result = check_post_margin(shield, value, POSTS_XY, delta, n, seed=seed, horizon_s=horizon)
    return result.rollouts, result.unsafe, result.drawn, result.min_clearance, np.round(result.worst, 3).tolist()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", default="default")
    parser.add_argument("--certificate", default="row", choices=("row", "posts"),
                        help="the post row's value (shield.post_row) or every post's own")
    parser.add_argument("--filter", default="sampled", choices=("sampled", "qp"))
    parser.add_argument("--delta", type=float, default=0.1, help="the posts' value margin (m)")
    parser.add_argument("--decay", type=float, default=0.2, help="the sampled filter's post decay")
    parser.add_argument("--rollouts", type=int, default=14_000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--horizon", type=float, default=5.0, help="seconds per rollout")
    args = parser.parse_args()

    from dualshield.margin import violation_bound
    from shield import load_value_functions
    from shield.post_row import load_post_row

    if args.certificate == "row" and args.filter == "qp":
        parser.error("the CBVF-QP shield checks the posts one by one: use --certificate posts with --filter qp")
    load_value_functions(args.grid, game="lane")  # build once, before the workers
    if args.certificate == "row":
        load_post_row(args.grid)
    shares = np.array_split(np.arange(args.rollouts), args.workers)
    jobs = [(args.grid, args.certificate, args.filter, args.delta, args.decay, len(s), args.seed + i, args.horizon)
            for i, s in enumerate(shares)]
    started = time.perf_counter()
    with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
        results = pool.map(_share, jobs)
    for i, (n, unsafe, drawn, clearance, worst) in enumerate(results):
        print(f"worker {i} (seed {args.seed + i}): {n} rollouts, {unsafe} unsafe (dual-circle clearance to a post "
              f"< 0), {drawn} states drawn, min clearance {clearance:.3f} m from {worst}")
    n, unsafe = sum(r[0] for r in results), sum(r[1] for r in results)
    bound = violation_bound(unsafe, n)
    print(f"posts by {args.certificate}, {args.filter} filter (post decay {args.decay}), delta {args.delta}: {unsafe} unsafe rollouts in {n} "
          f"of {args.horizon:g} s ({time.perf_counter() - started:.0f} s); violation rate <= {bound:.2e} at 1 - 1e-6")


if __name__ == "__main__":
    main()
