"""The backup shield, checked in closed loop (``dualshield.margin.check_backup``).

Usage: ``python benchmarks/check_backup.py [--rollouts 14000] [--workers 2] [--seed 0]
[--horizon 5] [--grid default] [--chunk 250] [--journal PATH]``.

States are drawn where the backup certificate holds (some manoeuvre of the library verified,
:mod:`shield.filters.backup`): one in-lane HV and the scenario's posts. From each, the shield runs for
``--horizon`` s behind a random nominal against the lane game's HJ-optimal in-lane HV, at the simulator's 10 Hz. The
rollouts run in chunks, each with its own seed, journaled so that a rerun of a killed check
resumes (:mod:`dualshield.montecarlo`); the script prints each chunk, the total and the
violation-rate bound that zero unsafe rollouts give at confidence ``1 − 1e-6``.
"""

from __future__ import annotations

import argparse

import numpy as np

from dualshield.montecarlo import add_check_arguments, journal_path, run_check


def _share(spec: dict, n: int, seed: tuple[int, int]) -> dict:
    from dualshield.margin import check_backup
    from highway_uturn.constants import POSTS_XY
    from shield import load_value_functions
    from shield.values.adversary import WorstCaseHVPolicy
    from shield.filters.backup import BackupShield

    vfs = load_value_functions(spec["grid"], game="lane", progress=False)
    result = check_backup(BackupShield(), WorstCaseHVPolicy(vfs.hv), POSTS_XY, n, seed=seed,
                          horizon_s=spec["horizon"])
    return dict(rollouts=result.rollouts, collisions=result.collisions, unsafe=result.unsafe, drawn=result.drawn,
                min_clearance=result.min_clearance, worst=[np.round(w, 3).tolist() for w in result.worst])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grid", default="default")
    add_check_arguments(parser, "check_results/backup_seed{seed}.jsonl")
    args = parser.parse_args()

    from shield import load_value_functions

    load_value_functions(args.grid, game="lane")  # build once, before the workers
    # inner and decay: the journal keys of the recorded runs (docs/results), which had those options
    spec = dict(check="backup", grid=args.grid, inner="none", decay=1.0, horizon=args.horizon)
    total, bound, seconds = run_check(parser, _share, spec, args)
    print(f"backup shield: {total['collisions']} collisions and {total['unsafe']} unsafe rollouts "
          f"(dual-circle clearance < 0) in {total['rollouts']}, {total['drawn']} states drawn, min clearance "
          f"{total['min_clearance']:.3f} m from {total['worst']}, violation rate <= "
          f"{bound:.2e} at 1 - 1e-6 ({seconds:.0f} s; "
          f"journal {journal_path(args)})")


if __name__ == "__main__":
    main()
