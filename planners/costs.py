"""Trajectory costs of the U-turn planners (paper §IV-B eq. (cost_full), §III-C; spec §4).

All functions are pure ``jax.numpy`` and batched over leading axes: controls
``(..., N, 2)`` ``[w, a]`` (rad/s, m/s²) and states ``(..., N + 1, 4)`` ``[px, py, θ, v]``
(m, m, rad, m/s), ``states[..., 0, :]`` the current state. Step ``k`` pairs the control
``u_k`` with the state it leads to, ``x_{k+1}`` (ours: the paper writes ``x_k``; the current
state ``x_0`` is the same for every candidate and would only shift all costs alike, while
the last control would go unpenalised).

- ``J_perf = Σ_k w_goal ‖x − x_g‖²_Q + w_reg (J_rule + J_boundary + J_spin + J_wait)``,
  ``Q = diag(0, 20, 5, 1)``, heading error wrapped to ``[−π, π)``; ``J_wait`` (how to wait for
  a gap) is ours and off in the paper's setting (:class:`CostWeights`).
- DualShield's HJ guidance ``λ_s Σ_k γ max(s_0 − V_min,k, 0)`` with ``V_min,k`` the minimum HJ
  value over all HVs (predicted at constant velocity) and the guidance posts, and ``s_0`` the
  threshold (the paper's 0; the shield's margin ``δ`` for the lane game).
- MBD's distance penalty: the same form with the dual-circle clearance ``l_min,k`` (ours:
  the same failure function as the value functions' default, so the two planners differ
  only in *what* is penalised — the instantaneous clearance versus the 1 s reachability value).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax import Array

from highway_uturn.constants import DT, GOAL_STATE, OPENING_X_MIN, Y_MAX, Y_MIN
from highway_uturn.geometry import hv_clearance_footprint, post_clearance_footprint
from highway_uturn.kinematics import constant_velocity, wrap_angle
from planners.diffusion import CostOutput


@dataclass(frozen=True)
class CostWeights:
    """Weights of ``J`` (paper's numbers; ``w_goal``, ``w_reg`` are ours, see docs/decisions.md).

    Attributes:
        q_diag: ``Q`` of the goal term, for ``[px, py, θ, v]``.
        goal: target driving state ``x_g``.
        w_goal, w_reg: weights of the goal and regularisation terms.
        gamma_turn, gamma_b, gamma_spin, c_v: ``J_rule``, ``J_boundary``, ``J_spin`` weights.
        y_min, y_max: lateral road boundaries (m).
        gamma_opening, opening_x, gamma_edge: ``J_wait = max(0, p_y) (γ_open max(0, x_open − p_x)
            + γ_edge max(0, sin θ))``, ours: in the westbound lane, rolling west past ``x_open``
            (m), from where the U-turn no longer fits through the opening, and pointing toward
            the lane's outer edge. The paper's cost needs neither: its myopic shield lets the EV
            turn at once. Behind a sound certificate the EV must wait for its gap, and the
            paper's cost would let it wait rolling past the opening, or turned north, where the
            heading error is half that of facing west but the U-turn is a half turn farther.
        gamma, lambda_s, safety_threshold: safety penalty ``λ_s Σ γ max(s_0 − s, 0)`` (HJ value
            or clearance ``s``, threshold ``s_0``).
    """

    q_diag: tuple[float, float, float, float] = (0.0, 20.0, 5.0, 1.0)
    goal: tuple[float, float, float, float] = tuple(float(g) for g in GOAL_STATE)  # type: ignore[assignment]
    w_goal: float = 0.1
    w_reg: float = 1.0
    gamma_turn: float = 50.0
    gamma_b: float = 20.0
    gamma_spin: float = 1.0
    c_v: float = 5.0
    y_min: float = Y_MIN
    y_max: float = Y_MAX
    gamma_opening: float = 0.0
    opening_x: float = OPENING_X_MIN + 1.0
    gamma_edge: float = 0.0
    gamma: float = 10.0
    lambda_s: float = 1.0
    safety_threshold: float = 0.0

    def __post_init__(self) -> None:
        if len(self.q_diag) != 4 or len(self.goal) != 4:
            raise ValueError("q_diag and goal must have 4 entries ([px, py, θ, v])")
        if min(self.q_diag) < 0 or min(self.w_goal, self.w_reg, self.gamma, self.lambda_s, self.gamma_opening,
                                       self.gamma_edge) < 0:
            raise ValueError("cost weights must be non-negative")
        if not self.y_min < self.y_max:
            raise ValueError(f"need y_min < y_max, got {self.y_min}, {self.y_max}")


def goal_cost(states: Array, weights: CostWeights) -> Array:
    """``‖x − x_g‖²_Q`` per state ``(...)`` with the heading error wrapped."""
    error = states - jnp.asarray(weights.goal)
    error = error.at[..., 2].set(wrap_angle(error[..., 2], jnp))
    return jnp.sum(jnp.asarray(weights.q_diag) * error**2, axis=-1)


def rule_cost(states: Array, weights: CostWeights) -> Array:
    """``J_rule = γ_turn max(0, p_y) max(0, cos θ)``: driving east in the westbound lane."""
    return weights.gamma_turn * jnp.maximum(0.0, states[..., 1]) * jnp.maximum(0.0, jnp.cos(states[..., 2]))


def boundary_cost(states: Array, weights: CostWeights) -> Array:
    """``J_boundary = γ_b (max(0, p_y − y_max)² + max(0, y_min − p_y)²)``."""
    py = states[..., 1]
    return weights.gamma_b * (jnp.maximum(0.0, py - weights.y_max) ** 2 + jnp.maximum(0.0, weights.y_min - py) ** 2)


def spin_cost(states: Array, controls: Array, weights: CostWeights) -> Array:
    """``J_spin = γ_spin ω² exp(−c_v v²)``: steering while (nearly) standing."""
    return weights.gamma_spin * controls[..., 0] ** 2 * jnp.exp(-weights.c_v * states[..., 3] ** 2)


def performance_cost(controls: Array, states: Array, weights: CostWeights) -> Array:
    """``J_perf`` ``(...)`` of sequences: controls ``(..., N, 2)``, states ``(..., N+1, 4)``."""
    # One transpose to components-first: XLA on CPU vectorises contiguous (..., N) rows far
    # better than strided [..., i] slices of (..., N, 4) (benchmarks/bench_planner.py's breakdown).
    reached = jnp.moveaxis(states[..., 1:, :], -1, 0)  # (4, ..., N)
    omega = jnp.moveaxis(controls, -1, 0)[0]
    px, py, theta, v = reached[0], reached[1], reached[2], reached[3]
    q, g = weights.q_diag, weights.goal
    goal = (
        q[0] * (px - g[0]) ** 2
        + q[1] * (py - g[1]) ** 2
        + q[2] * wrap_angle(theta - g[2], jnp) ** 2
        + q[3] * (v - g[3]) ** 2
    )
    rule = weights.gamma_turn * jnp.maximum(0.0, py) * jnp.maximum(0.0, jnp.cos(theta))
    boundary = weights.gamma_b * (jnp.maximum(0.0, py - weights.y_max) ** 2 + jnp.maximum(0.0, weights.y_min - py) ** 2)
    spin = weights.gamma_spin * omega**2 * jnp.exp(-weights.c_v * v**2)
    wait = jnp.maximum(0.0, py) * (
        weights.gamma_opening * jnp.maximum(0.0, weights.opening_x - px)
        + weights.gamma_edge * jnp.maximum(0.0, jnp.sin(theta))
    )
    return jnp.sum(weights.w_goal * goal + weights.w_reg * (rule + boundary + spin + wait), axis=-1)


def safety_penalty(margins: Array, weights: CostWeights) -> Array:
    """``λ_s Σ_k γ max(s_0 − s_k, 0)`` over the last axis of ``margins`` ``(..., N)``."""
    # ``where`` rather than ``maximum``: XLA's CPU reduction fusion (YNNPACK) takes a
    # ``maximum`` into the sum and with it the tail of every interpolation feeding the
    # margins, which splits the value queries into ~40 small fusions; a ``select`` stops it
    # there (DualShield's value queries, benchmarks/bench_planner.py).
    deficit = weights.safety_threshold - margins
    hinge = jnp.where(deficit > 0.0, deficit, 0.0)
    return weights.lambda_s * jnp.sum(weights.gamma * hinge, axis=-1)


@functools.partial(jax.jit, static_argnames=("n_steps", "dt"))
def predict_constant_velocity(hvs: Array, n_steps: int, dt: float = DT) -> Array:
    """HV states ``(n_steps, M, 4)`` at ``t = dt, 2 dt, …`` (s) from ``hvs (M, 4)``: the shared
    :func:`highway_uturn.kinematics.constant_velocity`, jitted (eager, it costs a planner step
    several milliseconds)."""
    return constant_velocity(hvs, dt * jnp.arange(1, n_steps + 1), xp=jnp)


class Scene(NamedTuple):
    """What the safety terms read, a pytree passed to the jitted planner as an argument.

    Attributes:
        hv_predictions: ``(N, M, 4)`` HV states predicted at the steps ``1..N``.
        posts: ``(P, 2)`` post positions the planner considers.
        value_functions: the HJ value functions (``None`` for costs that do not use them).
    """

    hv_predictions: Array
    posts: Array
    value_functions: Any = None


def clearance_margins(states: Array, scene: Scene) -> Array:
    """Minimum dual-circle clearance ``(..., N)`` (m) to every predicted HV and post."""
    ego = states[..., 1:, :]  # (..., N, 4)
    hv = hv_clearance_footprint(ego[..., None, :], scene.hv_predictions, xp=jnp)  # (..., N, M)
    post = post_clearance_footprint(ego[..., None, :], scene.posts, xp=jnp)  # (..., N, P)
    return jnp.minimum(jnp.min(hv, axis=-1, initial=jnp.inf), jnp.min(post, axis=-1, initial=jnp.inf))


# values(vfs, ego (..., 4), hvs (..., M, 4), posts (P, 2)) -> object with .min (...)
WorldValuesFn = Callable[[Any, Array, Array, Array], Any]


def _default_world_values() -> WorldValuesFn:
    from shield.values.value_function import world_values  # lazy: the value-function module is heavy

    return world_values


def hj_margins(states: Array, scene: Scene, values_fn: WorldValuesFn | None = None) -> Array:
    """``V_min,k`` ``(..., N)``: the minimum HJ value over all HVs and posts, one batched query."""
    values_fn = values_fn or _default_world_values()
    ego = states[..., 1:, :]
    return values_fn(scene.value_functions, ego, scene.hv_predictions, scene.posts).min


SAFETY_TERMS = ("hj", "distance", "none")


@functools.lru_cache(maxsize=32)
def make_cost(
    weights: CostWeights, safety: str, values_fn: WorldValuesFn | None = None
) -> Callable[[Array, Array, Scene], CostOutput]:
    """The batched cost ``(controls (K,N,2), states (K,N+1,4), scene) -> CostOutput``.

    Args:
        weights: cost weights.
        safety: ``"hj"`` (DualShield's HJ guidance; needs ``scene.value_functions``),
            ``"distance"`` (MBD's clearance penalty) or ``"none"`` (performance only).
        values_fn: the batched world-value query (default
            ``shield.values.value_function.world_values``); tests pass stand-ins.

    Cached on its arguments, so planners built alike share one compiled denoiser.
    """
    if safety not in SAFETY_TERMS:
        raise ValueError(f"safety must be one of {SAFETY_TERMS}, got {safety!r}")

    def cost(controls: Array, states: Array, scene: Scene) -> CostOutput:
        total = performance_cost(controls, states, weights)
        if safety == "none":
            return CostOutput(total, jnp.full(total.shape, jnp.inf, total.dtype))
        margins = hj_margins(states, scene, values_fn) if safety == "hj" else clearance_margins(states, scene)
        return CostOutput(total + safety_penalty(margins, weights), jnp.min(margins, axis=-1))

    return cost
