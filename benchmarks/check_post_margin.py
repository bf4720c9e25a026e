"""The post margin, checked in closed loop (``dualshield.margin.check_post_margin``).

Usage: ``python benchmarks/check_post_margin.py [--certificate row|posts] [--delta 0.1]
[--decay 0.2] [--filter sampled|qp] [--rollouts 14000] [--workers 2] [--seed 0] [--horizon 5]
[--grid default] [--chunk 250] [--journal PATH]``.

The EV is drawn near the scenario's posts where the certificate's post value is ``≥ δ`` (the
post row's, :mod:`shield.post_row`, or every single post's) with no HV, and driven for
``--horizon`` s by a random nominal behind the shield DualShield uses on the lane game (the
sampled-data filter with its post decay and, for ``row``, the row as its post constraint;
``qp``: the CBVF-QP shield, per post), at the simulator's
10 Hz with the exact held-control motion. The rollouts run in journaled chunks, each with its
own seed, and a rerun of a killed check resumes (:mod:`dualshield.montecarlo`); the script
prints each chunk, the total, and the bound on the violation rate that zero unsafe rollouts
give at confidence ``1 − 1e-6``.
"""

from __future__ import annotations

import argparse

import numpy as np

from dualshield.montecarlo import add_check_arguments, journal_path, run_check


def _share(spec: dict, n: int, seed: tuple[int, int]) -> dict:
    from dualshield.margin import check_post_margin, per_post_value
    from highway_uturn.constants import POSTS_XY
    from shield import load_value_functions
    from shield.filter import SafetyFilter
    from shield.post_row import load_post_row

    vfs = load_value_functions(spec["grid"], game="lane", progress=False)
    shield = SafetyFilter.from_value_functions(vfs, post_value_margin=spec["delta"])
    row = load_post_row(spec["grid"], progress=False) if spec["certificate"] == "row" else None
    if spec["filter"] == "sampled":
        from shield.sampled import SampledDataFilter

        shield = SampledDataFilter(shield, post_decay=spec["decay"], post_row=row)
    value = row.value if row is not None else per_post_value(vfs.post, POSTS_XY)
    result = check_post_margin(shield, value, POSTS_XY, spec["delta"], n, seed=seed, horizon_s=spec["horizon"])
    return dict(rollouts=result.rollouts, unsafe=result.unsafe, drawn=result.drawn,
                min_clearance=result.min_clearance, worst=np.round(result.worst, 3).tolist())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", default="default")
    parser.add_argument("--certificate", default="row", choices=("row", "posts"),
                        help="the post row's value (shield.post_row) or every post's own")
    parser.add_argument("--filter", default="sampled", choices=("sampled", "qp"))
    parser.add_argument("--delta", type=float, default=0.1, help="the posts' value margin (m)")
    parser.add_argument("--decay", type=float, default=0.2, help="the sampled filter's post decay")
    add_check_arguments(parser, "check_results/post_{certificate}_{filter}_delta{delta:g}_decay{decay:g}_seed{seed}.jsonl")
    args = parser.parse_args()

    from shield import load_value_functions
    from shield.post_row import load_post_row

    if args.certificate == "row" and args.filter == "qp":
        parser.error("the CBVF-QP shield checks the posts one by one: use --certificate posts with --filter qp")
    load_value_functions(args.grid, game="lane")  # build once, before the workers
    if args.certificate == "row":
        load_post_row(args.grid)
    spec = dict(check="post_margin", grid=args.grid, certificate=args.certificate, filter=args.filter,
                delta=args.delta, decay=args.decay, horizon=args.horizon)
    total, bound, seconds = run_check(parser, _share, spec, args)
    print(f"posts by {args.certificate}, {args.filter} filter (post decay {args.decay}), delta {args.delta}: "
          f"{total['unsafe']} unsafe rollouts (dual-circle clearance to a post < 0) in {total['rollouts']} of "
          f"{args.horizon:g} s, min clearance {total['min_clearance']:.3f} m from {total['worst']} "
          f"({seconds:.0f} s); violation rate <= {bound:.2e} at 1 - 1e-6 (journal {journal_path(args)})")

if __name__ == "__main__":
    main()
