"""The CBVF constraints of an EV state: one value, Lie derivatives and drift per HV and post.

For each HV (EV–HV game) and each considered post (EV–post game) the constraint of the
safety filter (paper eq. ``safety_filter_qp``) at an EV state is

    L_GA V · u  ≥  −(L_f0 V + min_{u_h ∈ U_h} L_GB V · u_h) − α(V) − ε

:func:`constraint_terms` returns its parts, batched over EV states, for the shield
(:mod:`shield.filters.cbvf`, one state) and DualGuard-MPPI's guard (every rollout state);
:func:`critical_constraint` picks the constraint with the lowest value, whose HJ-optimal
control (:func:`shield.values.control.box_maximiser` of its ``L_GA V``) is the safe fallback.

Units: states ``[px, py, θ, v]`` (m, m, rad, m/s), post positions (m), values in the value
function's units (m for the footprint failure set), Lie derivatives in value units per s per
control unit.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax.numpy as jnp
from jax import Array

from highway_uturn.constants import HV_CONTROL_BOX, ControlBox
from highway_uturn.geometry import nearest_posts
from shield.values.control import box_minimum
from shield.values.games import hv_game
from shield.values.relative import post_control_jacobian, post_drift, post_relative_state


class ConstraintTerms(NamedTuple):
    """The constraints at EV states ``(...)``: the ``M`` HVs first, then ``P'`` posts.

    Attributes:
        values: ``(..., M + P')`` ``V`` at the relative states.
        lga: ``(..., M + P', 2)`` ``L_GA V``, the sensitivity to ``[w, a]``.
        drift: ``(..., M + P')`` ``L_f0 V + min_{u_h} L_GB V · u_h`` (posts: ``L_f0 V``).
        post_index: ``(..., P')`` int, the row in ``posts`` of each post constraint.
    """

    values: Array
    lga: Array
    drift: Array
    post_index: Array


def _lie(grad: Array, jacobian: Array) -> Array:
    # products and a sum rather than einsum: XLA fuses them into one loop on a CPU
    return jnp.sum(grad[..., :, None] * jacobian, axis=-2)


def constraint_terms(
    hv_vf: Any,
    post_vf: Any,
    ego: Array,
    hvs: Array,
    posts: Array,
    n_posts: int | None = None,
    hv_box: ControlBox = HV_CONTROL_BOX,
) -> ConstraintTerms:
    """The constraint terms at EV states ``ego (..., 4)`` (pure JAX, jittable).

    Args:
        hv_vf: the EV–HV value function (with ``value_and_grad``; its game, :mod:`shield.values.games`,
            gives the coordinates and dynamics).
        post_vf: the EV–post value function (3D relative state).
        ego: ``(..., 4)`` EV states.
        hvs: ``(M, 4)`` HV states, the same for every EV state.
        posts: ``(P, 2)`` post positions.
        n_posts: how many posts, nearest to each EV state, get a constraint (static; ``None``:
            all of them).
        hv_box: the HVs' control bounds (the game maps them to its disturbance's box).
    """
    ego = jnp.asarray(ego)
    batch = ego.shape[:-1]
    values, lga, drift = [], [], []
    if hvs.shape[0]:
        game = hv_game(hv_vf)
        d_box = game.disturbance_box(hv_box)
        x_h = game.state(ego[..., None, :], hvs)  # (..., M, 5)
        v_h, dv_h = hv_vf.value_and_grad(x_h)
        disturbance = box_minimum(_lie(dv_h, game.disturbance_jacobian(x_h)), d_box.low, d_box.high, xp=jnp)
        values.append(v_h)
        lga.append(_lie(dv_h, game.control_jacobian(x_h)))
        drift.append(jnp.sum(dv_h * game.drift(x_h), axis=-1) + disturbance)
    count = posts.shape[0] if n_posts is None else min(int(n_posts), posts.shape[0])
    if count:
        index = nearest_posts(ego[..., :2], posts, count, xp=jnp)  # (..., P')
        x_p = post_relative_state(ego[..., None, :], posts[index])  # (..., P', 3)
        v_p, dv_p = post_vf.value_and_grad(x_p)
        values.append(v_p)
        lga.append(_lie(dv_p, post_control_jacobian(x_p)))
        drift.append(jnp.sum(dv_p * post_drift(x_p), axis=-1))
    else:
        index = jnp.zeros(batch + (0,), jnp.int32)
    if not values:
        empty = jnp.zeros(batch + (0,), ego.dtype)
        return ConstraintTerms(empty, jnp.zeros(batch + (0, 2), ego.dtype), empty, index)
    return ConstraintTerms(
        jnp.concatenate([jnp.broadcast_to(v, batch + v.shape[-1:]) for v in values], axis=-1),
        jnp.concatenate([jnp.broadcast_to(g, batch + g.shape[-2:]) for g in lga], axis=-2),
        jnp.concatenate([jnp.broadcast_to(f, batch + f.shape[-1:]) for f in drift], axis=-1),
        index,
    )


def critical_constraint(values: Any, lga: Any, xp: Any = jnp) -> tuple[Any, Any, Any]:
    """The lowest-valued usable constraint of ``values (..., K)`` and ``lga (..., K, 2)``.

    A constraint is usable when its value and ``L_GA V`` are finite. Returns ``(V_min (...),
    L_GA V (..., 2), index (...))``; with no usable constraint ``(+inf, 0, −1)``. ``xp``:
    ``jax.numpy`` (the planners' batches) or ``numpy`` (the shield's fallback).
    """
    batch = values.shape[:-1]
    if values.shape[-1] == 0:
        return xp.full(batch, xp.inf), xp.zeros(batch + (2,)), xp.full(batch, -1)
    usable = xp.isfinite(values) & xp.all(xp.isfinite(lga), axis=-1)
    ranked = xp.where(usable, values, xp.inf)
    index = xp.argmin(ranked, axis=-1)
    v_min = xp.take_along_axis(ranked, index[..., None], axis=-1)[..., 0]
    g = xp.take_along_axis(lga, index[..., None, None], axis=-2)[..., 0, :]
    found = xp.isfinite(v_min)
    return v_min, xp.where(found[..., None], g, 0.0), xp.where(found, index, -1)
