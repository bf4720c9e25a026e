"""World-to-relative transforms and the relative dynamics of the EV–HV and EV–post games.

Relative HV state (spec §3, paper §IV-B), in the EV body frame::

    x_r = [px_r, py_r, φ_r, v, v_h],   [px_r, py_r] = R(θ)ᵀ [px_h − px, py_h − py],
    φ_r = θ_h − θ (wrapped to [0, 2π), the grid's periodic range)

    ẋ_r = f0(x_r) + G_A(x_r) u + G_B u_h
    f0  = [−v + v_h cos φ_r, v_h sin φ_r, 0, 0, 0]
    G_A = [[py_r, 0], [−px_r, 0], [−1, 0], [0, 1], [0, 0]]
    G_B = [[0, 0], [0, 0], [1, 0], [0, 0], [0, 1]]

Relative post state: ``x_p = [px_r, py_r, v]`` with ``f0 = [−v, 0, 0]``,
``G_A = [[py_r, 0], [−px_r, 0], [0, 1]]`` and no disturbance (a post does not move).

All functions are pure ``jax.numpy``, elementwise over leading batch axes and vmappable.
States are ``(..., 4)`` ``[px, py, θ, v]`` (m, m, rad, m/s); post positions ``(..., 2)``.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import Array

HV_STATE_DIM = 5
POST_STATE_DIM = 3


def _in_body_frame(ego: Array, xy: Array) -> tuple[Array, Array]:
    """``R(θ)ᵀ (xy − p)``: positions ``xy (..., 2)`` in the body frame of ``ego (..., 4)``."""
    theta = ego[..., 2]
    c, s = jnp.cos(theta), jnp.sin(theta)
    dx = xy[..., 0] - ego[..., 0]
    dy = xy[..., 1] - ego[..., 1]
    return c * dx + s * dy, -s * dx + c * dy


def relative_state(ego: Array, other: Array) -> Array:
    """Relative state ``(..., 5)`` of a vehicle ``other (..., 4)`` seen from ``ego (..., 4)``."""
    ego, other = jnp.asarray(ego), jnp.asarray(other)
    px_r, py_r = _in_body_frame(ego, other)
    phi_r = jnp.mod(other[..., 2] - ego[..., 2], 2 * jnp.pi)
    v = jnp.broadcast_to(ego[..., 3], px_r.shape)
    v_h = jnp.broadcast_to(other[..., 3], px_r.shape)
    return jnp.stack([px_r, py_r, phi_r, v, v_h], axis=-1)


def post_relative_state(ego: Array, post_xy: Array) -> Array:
    """Relative state ``(..., 3)`` of a post at ``post_xy (..., 2)`` seen from ``ego (..., 4)``."""
    ego, post_xy = jnp.asarray(ego), jnp.asarray(post_xy)
    px_r, py_r = _in_body_frame(ego, post_xy)
    v = jnp.broadcast_to(ego[..., 3], px_r.shape)
    return jnp.stack([px_r, py_r, v], axis=-1)


def hv_drift(x_r: Array) -> Array:
    """``f0(x_r)`` of the EV–HV game, ``(..., 5)``."""
    phi, v, v_h = x_r[..., 2], x_r[..., 3], x_r[..., 4]
    zero = jnp.zeros_like(v)
    return jnp.stack([-v + v_h * jnp.cos(phi), v_h * jnp.sin(phi), zero, zero, zero], axis=-1)


def hv_control_jacobian(x_r: Array) -> Array:
    """``G_A(x_r)`` of the EV–HV game, ``(..., 5, 2)`` (columns: ``w``, ``a``)."""
    px, py = x_r[..., 0], x_r[..., 1]
    zero, one = jnp.zeros_like(px), jnp.ones_like(px)
    w_column = jnp.stack([py, -px, -one, zero, zero], axis=-1)
    a_column = jnp.stack([zero, zero, zero, one, zero], axis=-1)
    return jnp.stack([w_column, a_column], axis=-1)


def hv_disturbance_jacobian(x_r: Array) -> Array:
    """``G_B`` of the EV–HV game, ``(..., 5, 2)`` (columns: ``w_h``, ``a_h``); constant."""
    g_b = jnp.zeros((HV_STATE_DIM, 2), dtype=jnp.result_type(x_r)).at[2, 0].set(1.0).at[4, 1].set(1.0)
    return jnp.broadcast_to(g_b, x_r.shape[:-1] + (HV_STATE_DIM, 2))


def post_drift(x_p: Array) -> Array:
    """``f0(x_p)`` of the EV–post game, ``(..., 3)``."""
    v = x_p[..., 2]
    zero = jnp.zeros_like(v)
    return jnp.stack([-v, zero, zero], axis=-1)


def post_control_jacobian(x_p: Array) -> Array:
    """``G_A(x_p)`` of the EV–post game, ``(..., 3, 2)`` (columns: ``w``, ``a``)."""
    px, py = x_p[..., 0], x_p[..., 1]
    zero, one = jnp.zeros_like(px), jnp.ones_like(px)
    w_column = jnp.stack([py, -px, zero], axis=-1)
    a_column = jnp.stack([zero, zero, one], axis=-1)
    return jnp.stack([w_column, a_column], axis=-1)
