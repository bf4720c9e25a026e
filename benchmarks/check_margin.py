"""The shield's value margin δ, checked in closed loop (dualshield.margin).

Usage: ``python benchmarks/check_margin.py [--game lane] [--grid default] [--delta 0.3]
[--rollouts 14000] [--workers 2] [--seed 0] [--horizon 5] [--chunk 250] [--journal PATH]``.

The rollouts run in chunks, each with its own seed, so the samples are independent; finished
chunks are journaled and a rerun of a killed check resumes (:mod:`dualshield.montecarlo`).
The script prints each chunk, the total, and the bound on the violation rate that zero
unsafe rollouts give at confidence ``1 − 1e-6``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _share(spec: dict, n: int, seed: tuple[int, int]) -> dict:
    from dualshield.margin import check_margin
    from shield import load_value_functions

    result = check_margin(load_value_functions(spec["grid"], game=spec["game"], progress=False), spec["delta"], n,
                          seed=seed, horizon_s=spec["horizon"])
    return dict(rollouts=result.rollouts, collisions=result.collisions, unsafe=result.unsafe, drawn=result.drawn,
                min_clearance=result.min_clearance, worst=[np.round(w, 3).tolist() for w in result.worst])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--game", default="lane", choices=("paper", "lane"))
    parser.add_argument("--grid", default="default")
    parser.add_argument("--delta", type=float, default=0.3, help="value margin δ (m)")
    parser.add_argument("--rollouts", type=int, default=14_000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--chunk", type=int, default=250, help="rollouts per journaled chunk")
    parser.add_argument("--journal", default=None, help="JSON-lines file the finished chunks go to; a rerun "
                        "resumes from it (default: check_results/margin_<game>_delta<delta>_seed<seed>.jsonl)")
    parser.add_argument("--horizon", type=float, default=5.0, help="seconds per rollout")
    args = parser.parse_args()

    from dualshield.margin import violation_bound
    from dualshield.montecarlo import run_chunked, summarise
    from shield import load_value_functions

    load_value_functions(args.grid, game=args.game)  # build once, before the workers
    spec = dict(check="margin", game=args.game, grid=args.grid, delta=args.delta, horizon=args.horizon)
    journal = args.journal or f"check_results/margin_{args.game}_delta{args.delta:g}_seed{args.seed}.jsonl"
    started = time.perf_counter()
    try:
        results = run_chunked(_share, spec, args.rollouts, seed=args.seed, workers=args.workers, chunk=args.chunk,
                              journal=journal)
    except ValueError as error:
        parser.exit(2, f"check_margin.py: error: {error}\n")
    total = summarise(results)
    bound = violation_bound(total["unsafe"], total["rollouts"])
    print(f"game {args.game}, grid {args.grid}, delta {args.delta}: {total['collisions']} collisions and "
          f"{total['unsafe']} unsafe rollouts in {total['rollouts']} of {args.horizon:g} s, min clearance "
          f"{total['min_clearance']:.3f} m from {total['worst']} ({time.perf_counter() - started:.0f} s); "
          f"violation rate <= {bound:.2e} at 1 - 1e-6 (journal {journal})")


if __name__ == "__main__":
    main()
