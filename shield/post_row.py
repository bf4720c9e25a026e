"""The post row as one obstacle: the EV's value against the union of the posts, in discrete time.

The post game (:mod:`shield.relative`, one EV against *one* post) read post by post is no
certificate for a row of posts: each post's value may say "pass beside me" while the two
escapes point in opposite directions, and between two posts 1 m apart a straight crossing
clears both inflated posts only at more than 53° to the row (docs/value_functions.md, "The posts
are not certified"). Here the failure set is the union itself::

    l(x) = min over the posts of the dual-circle clearance from the EV's pose to the post,

and the value the fixed point of the one-hold programme of :mod:`shield.discrete` (the
simulator's held-control motion, ``l`` checked exactly inside each hold), solved by that
module's solver unchanged: the posts do not move, so the lane game's "HV" is held at rest at
the origin (disturbance ``c = 0``, a two-node HV-speed axis that never changes), ``s`` is the
EV's world ``x`` and ``y`` its world ``y``; ``x⁺ − x`` and ``y⁺ − y`` do not depend on the
position, so the solver's slab shifts apply as they are.

The lattice covers the row's x range and :data:`X_MARGIN` beyond, ``y ∈`` :data:`Y_RANGE`
(the road and a margin; at least :data:`Y_MARGIN` across the row); a query beyond it reads the
edge (clamped), a state nearer the row with the same heading and speed. Coordinates: world states ``(..., 4)`` ``[px, py, θ, v]``;
units m, rad, m/s. The value is only valid for the posts it was solved for
(:meth:`PostRow.matches`).
"""

from __future__ import annotations

import math
import warnings
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from highway_uturn.constants import DT, EV_CONTROL_BOX, POSTS_XY, SPEED_MAX, SPEED_MIN
from highway_uturn.geometry import post_clearance_footprint
from highway_uturn.kinematics import held_control_flow
from shield.grids import GameGrid

GAME = "post_row"
X_MARGIN = 3.0  # m beyond the row's ends: farther out no post is within a hold's reach
Y_RANGE = (-2.0, 2.0)  # m: the road (±1.5) and a margin
Y_MARGIN = 2.0  # m: at least this far across the row on both sides, wherever the posts stand
REST = np.array([[0.0, 0.0]])  # the solver's disturbance set: the "HV" (the origin) never moves
# Lattice per grid preset: (position spacing (m), heading nodes, speed nodes). The default
# resolves the 0.2 m corridor between two inflated posts; measured in docs/value_functions.md.
LATTICES = {"tiny": (0.25, 12, 5), "default": (0.1, 36, 9), "paper": (0.1, 36, 9)}


def row_grid(posts: np.ndarray, spacing: float, n_headings: int, n_speeds: int) -> GameGrid:
    """The lattice ``x × y × θ × v × v_rest`` of the row ``posts (P, 2)``."""
    posts = np.asarray(posts, dtype=float).reshape(-1, 2)
    if len(posts) == 0:
        raise ValueError("a post row needs at least one post")
    if not (spacing > 0 and n_headings >= 4 and n_speeds >= 2):
        raise ValueError(f"need spacing > 0, n_headings >= 4, n_speeds >= 2; got {spacing}, {n_headings}, {n_speeds}")
    x_lo, x_hi = float(posts[:, 0].min()) - X_MARGIN, float(posts[:, 0].max()) + X_MARGIN
    y_lo = min(Y_RANGE[0], float(posts[:, 1].min()) - Y_MARGIN)
    y_hi = max(Y_RANGE[1], float(posts[:, 1].max()) + Y_MARGIN)
    n_x = int(math.ceil((x_hi - x_lo) / spacing - 1e-9)) + 1
    n_y = int(math.ceil((y_hi - y_lo) / spacing - 1e-9)) + 1
    return GameGrid(shape=(n_x, n_y, n_headings, n_speeds, 2),
                    lo=(x_lo, y_lo, 0.0, SPEED_MIN, SPEED_MIN),
                    hi=(x_lo + (n_x - 1) * spacing, y_lo + (n_y - 1) * spacing, 2 * math.pi, SPEED_MAX, SPEED_MAX),
                    periodic=(False, False, True, False, False), accuracy="low")


def row_failure(posts: np.ndarray) -> Callable[[jax.Array], jax.Array]:
    """``l`` on lattice states ``(..., 5)``: the dual-circle clearance (m) to the nearest post."""
    posts = jnp.asarray(np.asarray(posts, dtype=np.float32).reshape(-1, 2))

    def failure(x: jax.Array) -> jax.Array:
        # One post at a time: the (..., P) stack of a 7 M-node lattice would not fit.
        clearance = post_clearance_footprint(x[..., :3], posts[0], jnp)
        for p in range(1, posts.shape[0]):
            clearance = jnp.minimum(clearance, post_clearance_footprint(x[..., :3], posts[p], jnp))
        return clearance

    return failure


def row_state(ego: jax.Array) -> jax.Array:
    """World states ``(..., 4)`` → lattice states ``(..., 5)`` (heading wrapped, rest speed 0)."""
    return jnp.concatenate([ego[..., :2], jnp.mod(ego[..., 2:3], 2 * jnp.pi), ego[..., 3:4], jnp.zeros_like(ego[..., :1])],
                           axis=-1)


class PostRow:
    """The row's value function ``vf`` and its ``posts (P, 2)``; queried at world states."""

    def __init__(self, vf: Any, posts: np.ndarray) -> None:
        self.vf = vf
        self.posts = np.asarray(posts, dtype=np.float32).reshape(-1, 2)
        self.posts.setflags(write=False)
        self._failure = row_failure(self.posts)
        self._value = jax.jit(lambda ego: self.vf.value(row_state(ego)))
        self._next = jax.jit(self._next_values)

    def matches(self, posts: Any) -> bool:
        """Whether ``posts (P, 2)`` are the posts the row was solved for (to 1 mm)."""
        posts = np.asarray(posts, dtype=np.float32).reshape(-1, 2)
        if posts.shape != self.posts.shape:
            return False
        order = np.lexsort(posts.T[::-1])
        mine = np.lexsort(self.posts.T[::-1])
        return bool(np.allclose(posts[order], self.posts[mine], atol=1e-3))

    def usable_for(self, posts: Any, warn: bool = True) -> bool:
        """:meth:`matches`, with a warning (``warn``) when it does not: the caller then falls
        back on the posts one by one, which certify no row. Callers pass ``warn`` to say it once."""
        if self.matches(posts):
            return True
        if warn:
            warnings.warn("the observed posts are not the post row's; checking the nearest posts one by one "
                          "(no certificate for a row)", RuntimeWarning, stacklevel=3)
        return False

    def value(self, ego: Any) -> jax.Array:
        """``V (...)`` (m) at world states ``ego (..., 4)``."""
        return self._value(jnp.asarray(ego, jnp.float32))

    def next_values(self, ego: Any, controls: Any) -> jax.Array:
        """``(U,)``: ``min(l(x(dt/2)), V(x(dt)))`` for each control of ``controls (U, 2)`` held
        for one period from ``ego (4,)``, the quantity the one-hold programme maximises."""
        return self._next(jnp.asarray(ego, jnp.float32), jnp.asarray(controls, jnp.float32))

    def _next_values(self, ego: jax.Array, controls: jax.Array) -> jax.Array:
        times = jnp.asarray([DT / 2, DT], jnp.float32)
        ego_t = held_control_flow(ego[None, None, :], controls[:, None, :], times[None, :], DT, EV_CONTROL_BOX, jnp)
        return jnp.minimum(self._failure(row_state(ego_t[:, 0])), self.vf.value(row_state(ego_t[:, 1])))


def world_value_and_grad(vf: Any, ego: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The row's ``(V (...), ∂V/∂[px, py, θ, v] (..., 4))`` at world states ``ego (..., 4)``
    (pure JAX: ``vf`` is :attr:`PostRow.vf`, passed to a jitted caller as an argument)."""
    value, grad = vf.value_and_grad(row_state(ego))
    return value, grad[..., :4]


def cache_key(grid: GameGrid, posts: np.ndarray) -> dict[str, Any]:
    """What must match for a cached row to be used: the lattice, the posts and the solver's sets."""
    from shield import discrete

    return {
        "game": GAME,
        "failure": "footprint",
        "grid": grid.to_dict(),
        "posts": [[round(float(c), 6) for c in p] for p in np.asarray(posts, dtype=float).reshape(-1, 2)],
        "solver": discrete.key_fields(disturbances=REST),
    }


def load_post_row(preset: str = "default", posts: Any = POSTS_XY, cache_dir: Any = None, progress: bool = True,
                  force: bool = False) -> PostRow:
    """The row value function of ``posts`` on ``preset``'s lattice (:data:`LATTICES`), from the
    cache or solved and cached first (a corrupt or mismatched file is reported with a warning and
    solved again, never used; nothing is written unless the solve converged)."""
    from shield import discrete
    from shield.cache import cache_path, discrete_info, load_or_solve
    from shield.value_function import ValueFunction

    if preset not in LATTICES:
        raise ValueError(f"unknown grid preset {preset!r} for the post row; choose one of {tuple(LATTICES)}")
    posts = np.asarray(posts, dtype=float).reshape(-1, 2)
    grid = row_grid(posts, *LATTICES[preset])
    key = cache_key(grid, posts)

    def compute() -> tuple[np.ndarray, dict[str, Any]]:
        result = discrete.solve(grid, disturbances=REST, failure=row_failure(posts), progress=progress)
        return result.values, discrete_info(result, preset)

    values, metadata = load_or_solve(cache_path(key, preset, cache_dir), key, compute, force)
    return PostRow(ValueFunction.from_lattice(values, grid, metadata, packed_axes=0), posts)
