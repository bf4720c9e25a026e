"""Precompute and cache the HJ value functions of a grid preset.

``dualshield precompute --grid {tiny,default,paper} [--game paper|lane]`` solves (or validates,
when already cached) both value functions of the game — EV–HV (relative or lane-aware) and
EV–post — and prints where the
files are.
"""

from __future__ import annotations

import argparse

from dualshield.cli import check_writable_directory, positive_number


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from shield.values.failure import FAILURE_SETS
    from shield.values.games import DEFAULT_GAME, GAME_NAMES
    from shield.values.grids import PRESET_NAMES

    parser.add_argument("--grid", choices=PRESET_NAMES, default="default", help="grid preset (default: default)")
    parser.add_argument("--failure", choices=FAILURE_SETS, default="footprint", help="failure set (default: footprint)")
    parser.add_argument("--cache-dir", default=None, help="cache directory (default: $DUALSHIELD_CACHE_DIR or ~/.cache/dualshield)")
    parser.add_argument("--game", choices=GAME_NAMES, default=DEFAULT_GAME,
                        help="paper (relative EV-HV and post games over --t-hj) or lane (lane-aware, converged); default %(default)s")
    parser.add_argument("--t-hj", type=positive_number, default=None, help="paper game horizon in s (default: the paper's 1 s)")
    parser.add_argument("--force", action="store_true", help="recompute even if a valid file is cached")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from shield.values.cache import check_setting, load_or_compute
    from shield.values.games import GAMES
    from shield.values.paths import cache_directory

    check_setting(args.game, args.t_hj)
    check_writable_directory(cache_directory(args.cache_dir), "--cache-dir")
    game = GAMES[args.game]
    for problem, solver in ((game.hv, game.solver), ("post", "hj")):
        vf = load_or_compute(
            problem, args.grid, args.failure, cache_dir=args.cache_dir, progress=not args.no_progress,
            force=args.force, t_hj=args.t_hj, converged=game.converged, solver=solver,
        )
        meta = vf.metadata
        horizon = (f"converged after {meta['converged_after_s']:g} s (max |dV| {meta['residual']:.2g})"
                   if meta["t_hj"] is None else f"T_hj {meta['t_hj']:g} s")
        print(f"{problem}: {meta['path']}  (grid {tuple(vf.shape)}, {meta['accuracy']}, {horizon}, "
              f"computed in {meta['compute_seconds']} s)")
    return 0
