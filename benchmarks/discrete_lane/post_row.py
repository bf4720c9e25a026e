"""Experiment: one value function for the whole post row, solved by the one-hold programme, and
the post margin check behind it.

Usage: ``python benchmarks/discrete_lane/post_row.py [--rollouts 2000] [--seed 10] [--delta 0.1]
[--decay 1] [--spacing 0.1] [--headings 36] [--speeds 9]``.

The per-post values are no certificate for the row (docs/value_functions.md, "The posts are not
certified"). Here the failure set is the union of the scenario's posts, ``l`` = the EV's
dual-circle clearance to the nearest post, and the state the EV's world pose and speed. The
discrete lane solver (:mod:`shield.discrete`) solves it unchanged with the "HV" at rest at the
origin (``s = x``, the disturbance ``c = 0``, a two-node HV-speed axis that never moves), since
``x⁺ − x`` and ``y⁺ − y`` do not depend on the position. The check then draws EV states with the
row's ``V ≥ δ`` (the same ranges as ``dualshield.margin.sample_post_states``) and runs a
sampled-data filter over this one constraint (the held candidate nearest the random nominal
whose ``min(l(x_mid), V(x⁺)) − δ ≥ (1 − decay) h``) for 5 s, counting rollouts whose clearance
to a post went below 0. Nothing here is wired into the shield yet.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from highway_uturn.constants import DT, EV_CONTROL_BOX, POSTS_XY, SPEED_MAX, SPEED_MIN, Y_MAX, Y_MIN
from highway_uturn.geometry import post_clearance_footprint
from highway_uturn.kinematics import held_control_flow

X_MARGIN = 3.0  # m beyond the row's ends, as the post check draws
Y_RANGE = (-2.0, 2.0)  # m: the road and a margin beyond it (clamped edges read nearer the row)


def row_failure(posts: np.ndarray):
    posts = jnp.asarray(posts, jnp.float32)

    def failure(x: jax.Array) -> jax.Array:
        ego = x[..., :3]
        clearance = None
        for p in range(posts.shape[0]):
            c = post_clearance_footprint(ego, posts[p], jnp)
            clearance = c if clearance is None else jnp.minimum(clearance, c)
        return clearance

    return failure


def row_grid(posts: np.ndarray, spacing: float, n_headings: int, n_speeds: int):
    from shield.grids import GameGrid

    x_lo, x_hi = float(posts[:, 0].min()) - X_MARGIN, float(posts[:, 0].max()) + X_MARGIN
    n_x = int(round((x_hi - x_lo) / spacing)) + 1
    n_y = int(round((Y_RANGE[1] - Y_RANGE[0]) / spacing)) + 1
    return GameGrid(shape=(n_x, n_y, n_headings, n_speeds, 2), lo=(x_lo, Y_RANGE[0], 0.0, SPEED_MIN, SPEED_MIN),
                    hi=(x_hi, Y_RANGE[1], 2 * math.pi, SPEED_MAX, SPEED_MAX), periodic=(False, False, True, False, False),
                    accuracy="low")


def lattice_state(ego: jax.Array) -> jax.Array:
    """World states ``(..., 4)`` → the row lattice's ``(..., 5)`` (the HV-speed axis at 0)."""
    return jnp.concatenate([ego[..., :2], jnp.mod(ego[..., 2:3], 2 * jnp.pi), ego[..., 3:4],
                            jnp.zeros_like(ego[..., :1])], axis=-1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rollouts", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=10)
    parser.add_argument("--delta", type=float, default=0.1)
    parser.add_argument("--decay", type=float, default=1.0)
    parser.add_argument("--spacing", type=float, default=0.1)
    parser.add_argument("--headings", type=int, default=36)
    parser.add_argument("--speeds", type=int, default=9)
    parser.add_argument("--cache", default="/tmp/post_row")
    args = parser.parse_args()

    from dualshield.margin import NOMINAL_HOLD_STEPS
    from shield import discrete
    from shield.value_function import ValueFunction

    posts = np.asarray(POSTS_XY, dtype=float)
    grid = row_grid(posts, args.spacing, args.headings, args.speeds)
    failure = row_failure(posts)
    path = Path(args.cache) / f"row-{'x'.join(map(str, grid.shape))}.npz"
    if path.exists():
        values = np.load(path)["values"]
        print(f"loaded {path}")
    else:
        result = discrete.solve(grid, disturbances=np.array([[0.0, 0.0]]), failure=failure, progress=False)
        values = result.values
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, values=values)
        print(f"post row {grid.shape} ({grid.size / 1e6:.1f} M nodes): {result.iterations} holds, residual "
              f"{result.residual:.2g}, {result.seconds:.0f} s")
    vf = ValueFunction.from_lattice(values, grid, packed_axes=0)
    controls = jnp.asarray(discrete.control_set(EV_CONTROL_BOX, 9, 5), jnp.float32)
    times = jnp.asarray([DT / 2, DT], jnp.float32)

    @jax.jit
    def value(ego):
        return vf.value(lattice_state(ego))

    @jax.jit
    def next_values(ego, candidates):
        ego_t = held_control_flow(ego[None, None, :], candidates[:, None, :], times[None, :], DT, EV_CONTROL_BOX, jnp)
        return jnp.minimum(failure(lattice_state(ego_t[:, 0])), vf.value(lattice_state(ego_t[:, 1])))

    class RowFilter:
        def __call__(self, ego, hvs, posts_, u_nom):
            clipped = np.clip(u_nom, EV_CONTROL_BOX.low, EV_CONTROL_BOX.high).astype(np.float32)
            cand = jnp.concatenate([jnp.asarray(clipped)[None], controls])
            ego32 = jnp.asarray(ego, jnp.float32)
            h = float(value(ego32)) - args.delta
            h_plus = np.asarray(next_values(ego32, cand)) - args.delta
            need = max(0.0, (1 - args.decay) * h) if h >= 0 else h
            ok = h_plus >= need
            cand = np.asarray(cand)
            i = int(np.argmin(np.where(ok, np.sum((cand - clipped) ** 2, axis=1), np.inf))) if ok.any() else int(np.argmax(h_plus))
            return type("R", (), {"control": cand[i].astype(float)})()

    rng = np.random.default_rng(args.seed)
    x_lo, x_hi = posts[:, 0].min() - X_MARGIN, posts[:, 0].max() + X_MARGIN
    egos = []
    while sum(len(e) for e in egos) < args.rollouts:
        e = np.column_stack([rng.uniform(x_lo, x_hi, 4096), rng.uniform(Y_MIN, Y_MAX, 4096),
                             rng.uniform(-math.pi, math.pi, 4096), rng.uniform(SPEED_MIN, SPEED_MAX, 4096)])
        egos.append(e[np.asarray(jax.vmap(value)(jnp.asarray(e, jnp.float32))) >= args.delta])
    egos = np.concatenate(egos)[: args.rollouts]
    shield = RowFilter()
    started, unsafe, worst = time.perf_counter(), 0, math.inf
    for i, ego in enumerate(egos):
        clearance = float(post_clearance_footprint(ego[None], posts).min())
        nominal = rng.uniform(EV_CONTROL_BOX.low, EV_CONTROL_BOX.high)
        for k in range(50):
            if k % NOMINAL_HOLD_STEPS == 0:
                nominal = rng.uniform(EV_CONTROL_BOX.low, EV_CONTROL_BOX.high)
            u = shield(ego, None, posts, nominal).control
            for j in range(1, 5):
                ego_t = held_control_flow(ego, u, DT * j / 4, box=EV_CONTROL_BOX)
                clearance = min(clearance, float(post_clearance_footprint(ego_t[None], posts).min()))
            ego = ego_t
        unsafe += clearance < 0
        worst = min(worst, clearance)
        if clearance < 0:
            print("  unsafe", i, round(clearance, 3), np.round(egos[i], 2).tolist(), flush=True)
    print(f"post row, delta {args.delta}, decay {args.decay}: {unsafe} unsafe in {len(egos)} rollouts, min clearance "
          f"{worst:.3f} m ({time.perf_counter() - started:.0f} s)")


if __name__ == "__main__":
    main()
