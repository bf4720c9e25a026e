"""The EV–post values of a fixed set of posts as one function of the EV's world state.

The posts of the U-turn do not move, so ``min_p V_post(post_relative_state(x, p))`` — the
least HJ value against any post, for an EV in world state ``x = [px, py, θ, v]`` — is a fixed
function of ``x``. :func:`build_post_field` tabulates it once on a world-frame lattice and returns
it as a 4D :class:`~shield.values.value_function.ValueFunction`, so a query is one 16-corner lookup
of the state itself instead of a rotation and an 8-corner lookup per post. The DualShield
planner's guidance queries it for every candidate state, faster than four posts one by one
(benchmarks/bench_planner.py). The
shield keeps the exact per-post values: the field is for the soft guidance cost only.

Accuracy (docs/value_functions.md, "Post field"): exact at the lattice nodes, the multilinear
interpolant between them. At the planner's 0.2 m × 2π/32 lattice on the ``default`` preset
the error against the exact minimum over all posts was 0.007 on average and 0.06 at the
99th percentile, over the paper's batch of random rollouts inside the field. Outside the
field's position bounds a query is clamped onto them, as every :class:`ValueFunction` does.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from shield.values.grids import GameGrid
from shield.values.relative import post_relative_state
from shield.values.value_function import ValueFunction


def build_post_field(
    post_vf: ValueFunction,
    posts: np.ndarray,
    lo: tuple[float, float],
    hi: tuple[float, float],
    spacing: float = 0.2,
    n_headings: int = 32,
) -> ValueFunction:
    """Tabulate ``min_p V_post`` of ``posts`` over world EV states.

    Args:
        post_vf: the 3D EV–post value function ``[px_r, py_r, v]``.
        posts: ``(P, 2)`` post positions (m), ``P ≥ 1``.
        lo, hi: the ``(px, py)`` corners (m) of the world rectangle the lattice covers.
        spacing: position spacing (m) of the lattice (rounded so that nodes hit both ends).
        n_headings: heading nodes over ``[0, 2π)`` (periodic).

    Returns:
        A 4D :class:`ValueFunction` over ``[px, py, θ, v]`` (m, m, rad, m/s) whose speed axis is
        ``post_vf``'s. Memory: ``16 × 4`` bytes per lattice node (the packed table).
    """
    posts = np.asarray(posts, dtype=np.float32)
    if posts.ndim != 2 or posts.shape[1] != 2 or posts.shape[0] == 0:
        raise ValueError(f"posts must have shape (P, 2) with P >= 1, got {posts.shape}")
    if not np.all(np.isfinite(posts)):
        raise ValueError("posts contain non-finite coordinates")
    if post_vf.ndim != 3:
        raise ValueError(f"post_vf must be the 3D EV-post value function, got {post_vf.ndim} axes")
    if not (len(lo) == len(hi) == 2 and lo[0] < hi[0] and lo[1] < hi[1]):
        raise ValueError(f"need lo < hi on both position axes, got lo={lo}, hi={hi}")
    if not spacing > 0 or n_headings < 4:
        raise ValueError(f"need spacing > 0 and n_headings >= 4, got {spacing}, {n_headings}")
    n_x, n_y = (int(math.ceil((h - l) / spacing - 1e-9)) + 1 for l, h in zip(lo, hi))
    n_v = post_vf.shape[2]
    v_lo = post_vf.lo[2]
    v_hi = v_lo + post_vf.spacing[2] * (n_v - 1)
    grid = GameGrid(
        shape=(n_x, n_y, n_headings, n_v),
        lo=(float(lo[0]), float(lo[1]), 0.0, v_lo),
        hi=(float(hi[0]), float(hi[1]), 2 * math.pi, v_hi),
        periodic=(False, False, True, False),
        accuracy=post_vf.metadata.get("accuracy", "low"),
    )
    coordinates = [jnp.asarray(c, jnp.float32) for c in grid.coordinates()]
    lattice = np.asarray(_tabulate(post_vf, jnp.asarray(posts), *coordinates))
    metadata = {
        "kind": "post_field",
        "posts": posts.tolist(),
        "spacing": [float(s) for s in grid.spacings[:2]],
        "n_headings": int(n_headings),
        "post_value_function": post_vf.metadata,
    }
    return ValueFunction.from_lattice(lattice, grid, metadata=metadata)


@jax.jit
def _tabulate(post_vf: ValueFunction, posts: Array, xs: Array, ys: Array, headings: Array, speeds: Array) -> Array:
    """``(n_x, n_y, n_θ, n_v)`` lattice of ``min_p V_post``, one ``x`` slice at a time (bounded memory)."""

    def x_slice(x: Array) -> Array:
        y, theta, v = jnp.meshgrid(ys, headings, speeds, indexing="ij")
        ego = jnp.stack([jnp.full_like(y, x), y, theta, v], axis=-1)  # (n_y, n_θ, n_v, 4)
        return jnp.min(post_vf.value(post_relative_state(ego[..., None, :], posts)), axis=-1)

    return jax.lax.map(x_slice, xs)
