"""How the backup-verified shield's warm call grows with the number of HVs: 2 against 12.

Times ``BackupShield()(ego, hvs, posts, control, divider=walls)`` (the default library, after
the calls that compile) in one process, the two counts interleaved repeat by repeat so that a
shared CPU's load falls on both alike, on two paths:

- ``proposed``: a control that is accepted, so a warm step checks the stored manoeuvre alone
  (the hint, one sequence), the usual closed-loop step;
- ``fallback``: a control that is refused, so the whole library is checked after it and then
  from now (the fallback manoeuvre).

The 12 HVs: 8 in the lower, eastbound lane (heading 0 at y = -0.75 m) and 4 in the upper,
westbound one (heading π at y = +0.75 m), spread along x in [-24, 18] m, none overlapping;
the 2 are one of each lane, taken from them. Run as ``python benchmarks/shield_hv_count.py``.
"""

from __future__ import annotations

import argparse
import math
import time

import gymnasium
import numpy as np

import highway_uturn  # noqa: F401  (registers uturn-v0)
from highway_uturn.constants import EV_CONTROL_BOX, LOWER_LANE_Y, POSTS_XY
from shield.filters.backup import BackupShield

# Rows (x, y, heading, speed) in m, rad, m/s.
LOWER = np.array([[x, LOWER_LANE_Y, 0.0, v] for x, v in
                  zip(np.linspace(-24.0, 18.0, 8), (2.0, 1.5, 3.0, 1.0, 2.5, 0.5, 3.5, 1.2))])
UPPER = np.array([[x, -LOWER_LANE_Y, math.pi, v] for x, v in zip((-24.0, -17.0, -10.0, -3.0), (1.0, 2.0, 3.0, 1.5))])
HVS = {2: np.stack([LOWER[3], UPPER[3]]), 12: np.concatenate([LOWER, UPPER])}
# Per path the EV's state and its proposed control: coasting west in its start lane, east of
# the upper HVs (which drive away from it); rolling south at the posts, where full throttle
# leaves no stop short of them but braking now does.
CASES = {"proposed": (np.array([6.0, -LOWER_LANE_Y, math.pi, 1.0]), np.array([0.0, 0.0])),
         "fallback": (np.array([7.5, 1.1, -math.pi / 2, 1.0]), np.array([0.0, EV_CONTROL_BOX.a_max]))}


def divider() -> np.ndarray:
    """The solid divider's walls ``(W, 2, 2)`` (m), as the environment builds them."""
    env = gymnasium.make("uturn-v0")
    env.reset(seed=0)
    walls = np.asarray(env.unwrapped.divider)
    env.close()
    return walls


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15, help="timed fallback calls per count")
    parser.add_argument("--step-repeats", type=int, default=300, help="timed proposed (hint) calls per count")
    args = parser.parse_args()
    walls = divider()
    shields = {(path, n): BackupShield() for path in CASES for n in HVS}
    for (path, n), shield in shields.items():  # compile, and settle the stored manoeuvre
        ego, control = CASES[path]
        for _ in range(3):
            result = shield(ego, HVS[n], POSTS_XY, control, divider=walls)
        print(f"{path:8s} {n:2d} HVs: source {result.source!r}, slack {result.slack:+.3f} m")
    samples = {key: [] for key in shields}
    for path, repeats in (("proposed", args.step_repeats), ("fallback", args.repeats)):
        ego, control = CASES[path]
        for _ in range(repeats):
            for n in HVS:
                start = time.perf_counter()
                shields[(path, n)](ego, HVS[n], POSTS_XY, control, divider=walls)
                samples[(path, n)].append(time.perf_counter() - start)
    for path in CASES:
        two, twelve = (float(np.median(samples[(path, n)])) for n in (2, 12))
        print(f"{path:8s} median  2 HVs {1e3 * two:8.2f} ms   12 HVs {1e3 * twelve:8.2f} ms   "
              f"ratio 12/2 {twelve / two:.2f}")


if __name__ == "__main__":
    main()
