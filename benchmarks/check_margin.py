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

import numpy as np

from dualshield.montecarlo import add_check_arguments, journal_path, run_check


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
    add_check_arguments(parser, "check_results/margin_{game}_delta{delta:g}_seed{seed}.jsonl")
    args = parser.parse_args()

    from shield import load_value_functions

    load_value_functions(args.grid, game=args.game)  # build once, before the workers
    spec = dict(check="margin", game=args.game, grid=args.grid, delta=args.delta, horizon=args.horizon)
    total, bound, seconds = run_check(parser, _share, spec, args)
    print(f"game {args.game}, grid {args.grid}, delta {args.delta}: {total['collisions']} collisions and "
          f"{total['unsafe']} unsafe rollouts in {total['rollouts']} of {args.horizon:g} s, min clearance "
          f"{total['min_clearance']:.3f} m from {total['worst']} ({seconds:.0f} s); "
          f"violation rate <= {bound:.2e} at 1 - 1e-6 (journal {journal_path(args)})")


if __name__ == "__main__":
    main()
