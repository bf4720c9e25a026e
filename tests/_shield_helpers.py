"""Test helpers for the shield filter: analytic value-function stand-ins and exact oracles.

The stand-ins satisfy the ``shield.values.value_function.ValueFunction`` protocol (a JAX pytree
with ``value(x)`` and ``value_and_grad(x)``) with closed-form values and gradients, so the
filter can be tested independently of the HJ grids. They live here, not in ``shield``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from scipy.optimize import linprog


@jax.tree_util.register_pytree_node_class
@dataclass(frozen=True)
class DiskValue:
    """``V = |p_r| − radius + c_phi cos φ_r + c_v v + c_vh v_h`` (HV, d = 5) or
    ``V = |p_r| − radius + c_v v`` (post, d = 3). With all ``c`` zero: the disk of the brief."""

    dim: int
    radius: float = 0.6
    c_phi: float = 0.0
    c_v: float = 0.0
    c_vh: float = 0.0

    def tree_flatten(self):
        return (), (self.dim, self.radius, self.c_phi, self.c_v, self.c_vh)

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(*aux)

    def value(self, x):
        return self.value_and_grad(x)[0]

    def value_and_grad(self, x):
        x = jnp.asarray(x)
        px, py = x[..., 0], x[..., 1]
        r = jnp.sqrt(px**2 + py**2)
        safe = jnp.where(r > 0, r, 1.0)
        gx, gy = jnp.where(r > 0, px / safe, 0.0), jnp.where(r > 0, py / safe, 0.0)
        if self.dim == 5:
            phi, v, vh = x[..., 2], x[..., 3], x[..., 4]
            value = r - self.radius + self.c_phi * jnp.cos(phi) + self.c_v * v + self.c_vh * vh
            grad = jnp.stack([gx, gy, -self.c_phi * jnp.sin(phi), self.c_v + 0 * v,
                              self.c_vh + 0 * vh], axis=-1)
        else:
            v = x[..., 2]
            value = r - self.radius + self.c_v * v
            grad = jnp.stack([gx, gy, self.c_v + 0 * v], axis=-1)
        return value, grad

    # numpy twin, for oracles
    def np_value_and_grad(self, x):
        value, grad = self.value_and_grad(jnp.asarray(x, dtype=jnp.float32))
        return np.asarray(value, float), np.asarray(grad, float)


@jax.tree_util.register_pytree_node_class
@dataclass(frozen=True)
class NaNValue:
    """A broken value function: NaN everywhere (for the fallback)."""

    dim: int

    def tree_flatten(self):
        return (), (self.dim,)

    @classmethod
    def tree_unflatten(cls, aux, children):
        return cls(*aux)

    def value(self, x):
        return jnp.full(jnp.shape(x)[:-1], jnp.nan)

    def value_and_grad(self, x):
        return self.value(x), jnp.full(jnp.shape(x), jnp.nan)


@dataclass(frozen=True)
class Pair:
    """Stand-in for ``SafetyValueFunctions``."""

    hv: object
    post: object


def exact_qp(u_nom, rows, rhs, low, high, c_eps, tol=1e-9):
    """Exact minimiser ``z = [w, a, ε]`` of ``‖u − u_nom‖² + c_ε ε²`` s.t. ``rows·u + ε ≥ rhs``,
    ``low ≤ u ≤ high``, ``ε ≥ 0``, by enumerating active sets of ≤ 3 constraints.

    The problem is strictly convex, so its minimiser is the equality-constrained minimiser of
    its own active set; taking the best primal-feasible candidate over all sets finds it.
    Each KKT system gets two steps of iterative refinement, for the 1e8 weight.
    """
    rows, rhs = np.asarray(rows, float), np.asarray(rhs, float)
    a = np.vstack([np.column_stack([rows, np.ones(len(rhs))]),
                   [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]]]).astype(float)
    b = np.concatenate([rhs, [low[0], -high[0], low[1], -high[1], 0.0]])
    hess = np.array([2.0, 2.0, 2.0 * c_eps])
    q = np.array([-2 * u_nom[0], -2 * u_nom[1], 0.0])
    best = None
    for k in range(4):
        for subset in itertools.combinations(range(len(b)), k):
            a_s = a[list(subset)]
            if k and np.linalg.matrix_rank(a_s) < k:
                continue
            kkt = np.zeros((3 + k, 3 + k))
            kkt[:3, :3] = np.diag(hess)
            kkt[:3, 3:] = -a_s.T
            kkt[3:, :3] = a_s
            right = np.concatenate([-q, b[list(subset)]])
            try:
                sol = np.linalg.solve(kkt, right)
                for _ in range(2):
                    sol = sol + np.linalg.solve(kkt, right - kkt @ sol)
            except np.linalg.LinAlgError:  # numerically dependent set: another set covers it
                continue
            z = sol[:3]
            if np.all(b - a @ z <= tol * (1 + np.abs(b) + np.abs(a) @ np.abs(z))):
                f = 0.5 * z @ (hess * z) + q @ z
                if best is None or f < best[0]:
                    best = (f, z)
    return best[1]


def best_margin(rows, rhs, low, high):
    """``max_{u ∈ box} min_i (rows_i·u − rhs_i)``: > 0 strictly feasible, < 0 infeasible (LP)."""
    rows, rhs = np.asarray(rows, float), np.asarray(rhs, float)
    # variables [w, a, t]; maximise t s.t. rows u − t ≥ rhs  <=>  −rows u + t ≤ −rhs
    res = linprog(c=[0, 0, -1], A_ub=np.column_stack([-rows, np.ones(len(rhs))]), b_ub=-rhs,
                  bounds=[(low[0], high[0]), (low[1], high[1]), (None, None)], method="highs")
    assert res.status == 0, res.message
    return -res.fun


def np_relative_hv(ego, hv):
    """Relative state by the spec's formula, in numpy (independent of shield.values.relative)."""
    c, s = np.cos(ego[2]), np.sin(ego[2])
    dx, dy = hv[0] - ego[0], hv[1] - ego[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy, (hv[2] - ego[2]) % (2 * np.pi), ego[3], hv[3]])


def np_relative_post(ego, post):
    c, s = np.cos(ego[2]), np.sin(ego[2])
    dx, dy = post[0] - ego[0], post[1] - ego[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy, ego[3]])


def np_hv_terms(grad, x, hv_low, hv_high):
    """``(L_GA V (2,), L_f0 V, min_{u_h} L_GB V u_h)`` from the spec's matrices; the minimum by
    brute force over the HV box's vertices."""
    px, py, phi, v, vh = x
    f0 = np.array([-v + vh * np.cos(phi), vh * np.sin(phi), 0, 0, 0])
    g_a = np.array([[py, 0], [-px, 0], [-1, 0], [0, 1], [0, 0]])
    g_b = np.array([[0, 0], [0, 0], [1, 0], [0, 0], [0, 1]])
    vertices = [np.array([w, a]) for w in (hv_low[0], hv_high[0]) for a in (hv_low[1], hv_high[1])]
    return grad @ g_a, grad @ f0, min(grad @ g_b @ u for u in vertices)


def np_post_terms(grad, x):
    px, py, v = x
    f0 = np.array([-v, 0, 0])
    g_a = np.array([[py, 0], [-px, 0], [0, 1]])
    return grad @ g_a, grad @ f0, 0.0
