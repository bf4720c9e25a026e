"""The NMPC baseline's nonlinear program in CasADi, built once and re-solved with IPOPT.

Transcription: **multiple shooting** on the exact zero-order-hold (ZOH) map of
``highway_uturn.kinematics``. Decision vector ``z = [vec(X), vec(U)]`` with states
``X (4, N+1)`` and controls ``U (2, N)``; the defects ``X[:, k+1] − F(X[:, k], U[:, k]) = 0`` are
equality constraints. Why multiple shooting and not single shooting or collocation:

- the simulator's discrete map ``F`` is known in closed form, so collocation (which would
  approximate the ODE between samples by a polynomial) would only add variables and a model
  mismatch; multiple shooting keeps the planner's model identical to the simulator's;
- over 50 steps single shooting makes every late state (and every collision constraint on it)
  a deeply nested function of all earlier controls — badly conditioned for IPOPT — while
  multiple shooting keeps each constraint local (sparse Jacobian/Hessian) and lets the warm
  start carry a state trajectory as well as controls.

``F`` is the same closed form as :func:`highway_uturn.kinematics.unicycle_flow` written again
over CasADi symbols (those functions index with ``state[..., i]`` and call ``xp.stack``,
which CasADi symbols do not support). Two deliberate differences, both exact on the feasible
set: (1) the heading is not wrapped — the NLP's ``θ`` is continuous so the dynamics stay
smooth, and the cost's heading error is periodic instead; (2) the simulator's speed-bound
clipping of the acceleration is replaced by the state bounds ``v_k ∈ [SPEED_MIN, SPEED_MAX]``
— the speed is affine in time over a period, so where those bounds hold the clipping is
inactive and both maps agree (tested against ``unicycle_step``).

Cost (analogue of ``J_perf``, spec §4), with the weights, goal ``x_g`` and road bounds of
``planners.costs.CostWeights`` (the diffusion planners' own)::

    J = Σ_{k=0..N−1}  w_goal (Q_x Δpx² + Q_y Δpy² + Q_θ · 2(1 − cos Δθ) + Q_v Δv²)
                    + w_reg (γ_turn m(py) m(cos θ) + γ_b (m(py − y_max)² + m(y_min − py)²)
                             + γ_spin w_k² exp(−c_v v²))
    with the state terms evaluated at x_{k+1} = [px, py, θ, v] (the state u_k leads to)

Departures needed for IPOPT (a C² problem), each small near the optimum:

- wrapped heading error squared → ``2(1 − cos Δθ)``: periodic and smooth, equal to ``Δθ²``
  up to ``O(Δθ⁴)``; the wrapped square has a kink at ``Δθ = ±π`` — exactly the start of the
  U-turn — where its gradient jumps from ``+2π`` to ``−2π``. (At ``±π`` the replacement is 4
  instead of ``π²``: the heading pull far from the goal is weaker.)
- ``max(0, x)`` → ``m(x) = (x + sqrt(x² + ε²)) / 2`` with ``ε = smooth_eps``: ``C^∞``,
  overestimates ``max`` by at most ``ε/2`` (at ``x = 0``) and by ``ε²/(4|x|)`` away from 0.
- as in ``planners.costs`` (the diffusion planners' cost), step ``k`` pairs ``u_k`` with the
  state it leads to, ``x_{k+1}``, where the paper writes ``x_k``: ``x_0`` is fixed (its terms
  are constant) and the last control would otherwise go unpenalised.

Constraints, besides the defects: ``U`` in ``EV_CONTROL_BOX`` and ``v`` in the speed range
(simple bounds on ``z``); collision avoidance at every step ``k = 1..N`` as
``|c − o|² − R² ≥ 0`` (squared, so smooth everywhere):

- HVs (every HV, constant-velocity prediction supplied as parameters): with the default
  footprint model, the 4 pairs of dual-circle centres, ``R = FOOTPRINT_HV_RADIUS + hv_margin``;
  with the paper's point model, EV centre to HV centre, ``R = POINT_MODEL_HV_RADIUS + hv_margin``;
- posts: ``posts_per_step`` posts per step (chosen by the caller, see ``planners.nmpc``),
  each against both EV circles, ``R = FOOTPRINT_POST_RADIUS + post_margin`` (point model: EV
  centre, ``POINT_MODEL_POST_RADIUS + post_margin``).

Each obstacle slot carries an ``active`` flag parameter: an inactive slot's constraint reads
``1 ≥ 0`` (no gradient), so absent HVs and missing posts cost nothing and the NLP's structure
(and the compiled solver) never changes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any

import casadi as ca
import numpy as np

from highway_uturn.constants import (
    CIRCLE_OFFSET,
    CIRCLE_RADIUS,
    DT,
    EV_CONTROL_BOX,
    FOOTPRINT_HV_RADIUS,
    FOOTPRINT_POST_RADIUS,
    HV_COUNT,
    POINT_MODEL_HV_RADIUS,
    POINT_MODEL_POST_RADIUS,
    SPEED_MAX,
    SPEED_MIN,
    VEHICLE_LENGTH,
    VEHICLE_WIDTH,
)
from highway_uturn.geometry import circle_centres
from highway_uturn.kinematics import flow_displacement
from planners.costs import CostWeights

STATE_DIM = 4
CONTROL_DIM = 2
COLLISION_MODELS = ("footprint", "point")

# The dual-circle model misses the rectangle's corners by this much (m, ≈ 0.020): the corner
# (L/2, W/2) lies that far outside the circle centred CIRCLE_OFFSET ahead of the centre.
CORNER_GAP = math.hypot(VEHICLE_LENGTH / 2 - CIRCLE_OFFSET, VEHICLE_WIDTH / 2) - CIRCLE_RADIUS
# Ours: hard constraints put the optimum exactly on the circles' boundary, where the
# simulator (which checks rectangles, also between samples) registers a corner contact. The
# margins must cover the corner gaps — the EV's against a post, the EV's plus the HV's
# between two vehicles — plus 1 cm for the motion between two samples.
INTERSAMPLE_ALLOWANCE = 0.01
DEFAULT_POST_MARGIN = CORNER_GAP + INTERSAMPLE_ALLOWANCE  # ≈ 0.030 m
CORNER_HV_MARGIN = 2 * CORNER_GAP + INTERSAMPLE_ALLOWANCE  # ≈ 0.050 m
# The default is the floor: a wider HV margin trades successes for fewer collisions on held-out
# seeds, no better setting (docs/results.md, "NMPC's HV margin").
DEFAULT_HV_MARGIN = CORNER_HV_MARGIN

# IPOPT's final statuses that mean "converged".
SUCCESS_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


@dataclass(frozen=True)
class NMPCConfig:
    """Settings of the NMPC baseline.

    ``weights``: the cost weights, goal and road boundaries, the very object the diffusion
    planners use (``planners.costs.CostWeights``: the paper's ``Q``, ``γ_turn``, ``γ_b``,
    ``γ_spin``, ``c_v``; the project's ``w_goal``, ``w_reg``; its safety weights are unused
    here, collisions being constraints). ``smooth_eps`` (m for ``py``, dimensionless for ``cos θ``) is the width of
    the smooth ``max``. ``hv_margin`` and ``post_margin`` (m) inflate the collision
    radii to HVs and posts (defaults ``DEFAULT_HV_MARGIN`` and ``DEFAULT_POST_MARGIN``). ``max_cpu_time`` (s, CPU
    time of the process, so that other processes sharing the cores do not trigger it) and
    ``max_iter`` bound one IPOPT solve.
    """

    horizon: int = 50
    dt: float = DT
    weights: CostWeights = CostWeights()
    smooth_eps: float = 0.05
    collision_model: str = "footprint"
    hv_margin: float = DEFAULT_HV_MARGIN
    post_margin: float = DEFAULT_POST_MARGIN
    max_hvs: int = HV_COUNT
    posts_per_step: int = 3
    max_iter: int = 500
    max_cpu_time: float = 2.0
    tol: float = 1e-6
    constraint_tol: float = 1e-5
    warm_multipliers: bool = True

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if not self.dt > 0:
            raise ValueError(f"dt must be > 0 s, got {self.dt}")
        if not isinstance(self.weights, CostWeights):
            raise ValueError(f"weights must be a planners.costs.CostWeights, got {type(self.weights).__name__}")
        w = self.weights
        if min(w.gamma_turn, w.gamma_b, w.gamma_spin, w.c_v) < 0:
            raise ValueError("cost weights must be non-negative")
        if not self.smooth_eps > 0:
            raise ValueError(f"smooth_eps must be > 0, got {self.smooth_eps}")
        if self.collision_model not in COLLISION_MODELS:
            raise ValueError(f"collision_model must be one of {COLLISION_MODELS}, got {self.collision_model!r}")
        if self.hv_margin < 0 or self.post_margin < 0:
            raise ValueError(f"margins must be >= 0 m, got {self.hv_margin}, {self.post_margin}")
        if self.max_hvs < 0 or self.posts_per_step < 0:
            raise ValueError("max_hvs and posts_per_step must be >= 0")
        if self.max_iter < 1 or not self.max_cpu_time > 0:
            raise ValueError("max_iter must be >= 1 and max_cpu_time > 0 s")

    @property
    def hv_radius(self) -> float:
        """Collision radius (m) between the modelled shapes of EV and HV."""
        base = FOOTPRINT_HV_RADIUS if self.collision_model == "footprint" else POINT_MODEL_HV_RADIUS
        return base + self.hv_margin

    @property
    def post_radius(self) -> float:
        """Collision radius (m) between the EV's modelled shape and a post centre."""
        base = FOOTPRINT_POST_RADIUS if self.collision_model == "footprint" else POINT_MODEL_POST_RADIUS
        return base + self.post_margin

    @property
    def circles(self) -> int:
        """Circles per vehicle in the collision model (2 dual-circle, 1 point)."""
        return 2 if self.collision_model == "footprint" else 1


# --- model and cost terms, generic over numpy and casadi --------------------------------


# The array functions flow_displacement needs, over CasADi symbols.
CASADI_MATH = SimpleNamespace(abs=ca.fabs, where=ca.if_else, cos=ca.cos, sin=ca.sin)


def zoh_unicycle_step(state: Any, control: Any, dt: float = DT) -> Any:
    """Exact ZOH unicycle step over CasADi symbols (``state (4,)``, ``control (2,)``).

    The simulator's closed form and small-``w`` Taylor branch (``flow_displacement``); no heading wrap and no
    acceleration clipping (see the module docstring). Returns a ``(4, 1)`` CasADi expression.
    """
    px, py, theta, v = state[0], state[1], state[2], state[3]
    w, a = control[0], control[1]
    theta1, v1 = theta + w * dt, v + a * dt
    dx, dy = flow_displacement(theta, v, w, a, dt, v1, CASADI_MATH)
    return ca.vertcat(px + dx, py + dy, theta1, v1)


def smooth_max0(x: Any, eps: float, xp: Any = np) -> Any:
    """Smooth ``max(0, x)``: ``(x + sqrt(x² + eps²)) / 2`` (``xp``: numpy or casadi)."""
    return 0.5 * (x + xp.sqrt(x * x + eps * eps))


def state_cost(state: Any, config: NMPCConfig, xp: Any = np) -> Any:
    """Smooth goal + rule + boundary cost of one state ``[px, py, θ, v]`` (``xp``: numpy or casadi)."""
    px, py, theta, v = state[0], state[1], state[2], state[3]
    w = config.weights
    qx, qy, qth, qv = w.q_diag
    gx, gy, gth, gv = (float(value) for value in w.goal)
    goal = qx * (px - gx) ** 2 + qy * (py - gy) ** 2 + qth * 2.0 * (1.0 - xp.cos(theta - gth)) + qv * (v - gv) ** 2
    eps = config.smooth_eps
    rule = w.gamma_turn * smooth_max0(py, eps, xp) * smooth_max0(xp.cos(theta), eps, xp)
    boundary = w.gamma_b * (smooth_max0(py - w.y_max, eps, xp) ** 2 + smooth_max0(w.y_min - py, eps, xp) ** 2)
    wait = 0.0
    if w.gamma_opening or w.gamma_edge:
        wait = smooth_max0(py, eps, xp) * (
            w.gamma_opening * smooth_max0(w.opening_x - px, eps, xp)
            + w.gamma_edge * smooth_max0(xp.sin(theta), eps, xp)
        )
    return w.w_goal * goal + w.w_reg * (rule + boundary + wait)


def spin_cost(speed: Any, yaw_rate: Any, config: NMPCConfig, xp: Any = np) -> Any:
    """``w_reg γ_spin w² exp(−c_v v²)`` (``xp``: numpy or casadi)."""
    w = config.weights
    return w.w_reg * w.gamma_spin * yaw_rate**2 * xp.exp(-w.c_v * speed**2)


def trajectory_cost(states: np.ndarray, controls: np.ndarray, config: NMPCConfig) -> float:
    """The NLP's objective evaluated in numpy on ``states (N+1, 4)`` and ``controls (N, 2)``."""
    states, controls = np.asarray(states, dtype=float), np.asarray(controls, dtype=float)
    terms = state_cost(states[1:].T, config) if len(states) > 1 else np.zeros(0)
    return float(np.sum(terms) + np.sum(spin_cost(states[1:, 3], controls[:, 0], config)))


def body_circle_centres(state: Any, circles: int, xp: Any = np) -> list[tuple[Any, Any]]:
    """Collision-circle centres ``[(x, y), ...]`` (m) of a state ``[px, py, θ, ...]`` indexed
    on its first axis: the footprint's front and rear (:func:`highway_uturn.geometry.circle_centres`)
    for ``circles == 2``, the centre for the point model's ``circles == 1``."""
    px, py, theta = state[0], state[1], state[2]
    if circles == 1:
        return [(px, py)]
    return list(circle_centres(px, py, theta, xp))


# --- the NLP ---------------------------------------------------------------------------


@dataclass(frozen=True)
class ParameterLayout:
    """Shapes of the NLP's parameter vector ``p = [hv, posts]`` (row-major flattening).

    ``hv``: ``(N, max_hvs, circles, 3)`` — predicted HV circle centre ``x, y`` (m) at step
    ``k + 1`` and the HV's ``active`` flag (1 or 0). ``posts``: ``(N, posts_per_step, 3)`` —
    post ``x, y`` (m) checked at step ``k + 1`` and its ``active`` flag.
    """

    horizon: int
    max_hvs: int
    circles: int
    posts_per_step: int

    @property
    def hv_shape(self) -> tuple[int, int, int, int]:
        return (self.horizon, self.max_hvs, self.circles, 3)

    @property
    def post_shape(self) -> tuple[int, int, int]:
        return (self.horizon, self.posts_per_step, 3)

    @property
    def size(self) -> int:
        return int(np.prod(self.hv_shape) + np.prod(self.post_shape))

    def pack(self, hv: np.ndarray, posts: np.ndarray) -> np.ndarray:
        """Flatten ``hv`` and ``posts`` (shapes above) into ``p``."""
        hv, posts = np.asarray(hv, dtype=float), np.asarray(posts, dtype=float)
        if hv.shape != self.hv_shape or posts.shape != self.post_shape:
            raise ValueError(f"parameters must be {self.hv_shape} and {self.post_shape}, got {hv.shape} and {posts.shape}")
        return np.concatenate([hv.ravel(), posts.ravel()])


@dataclass(frozen=True)
class NMPCProblem:
    """The compiled NLP: IPOPT ``nlpsol`` s (cold and primal-dual warm start), bounds, layout.

    ``z = [vec(X), vec(U)]`` (column-major: ``X[:, k]`` then ``U[:, k]`` contiguous);
    ``g = [defects (4N), HV constraints, post constraints]`` with bounds ``lbg``/``ubg``.
    """

    config: NMPCConfig
    layout: ParameterLayout
    solver: Any  # IPOPT's default initialisation from a primal guess
    warm_solver: Any  # IPOPT warm-started from a primal-dual point
    lbg: np.ndarray
    ubg: np.ndarray
    n_defects: int
    n_hv_constraints: int
    n_post_constraints: int
    constraint_function: Any  # ca.Function (z, p) -> g, for checks
    objective_function: Any  # ca.Function (z, p) -> f

    @classmethod
    def build(cls, config: NMPCConfig) -> "NMPCProblem":
        """Build the symbolic NLP (SX) and the IPOPT solver once."""
        n = config.horizon
        layout = ParameterLayout(n, config.max_hvs, config.circles, config.posts_per_step)
        x_sym = ca.SX.sym("X", STATE_DIM, n + 1)
        u_sym = ca.SX.sym("U", CONTROL_DIM, n)
        p_sym = ca.SX.sym("p", layout.size)
        n_hv_par = int(np.prod(layout.hv_shape))
        hv_par = p_sym[:n_hv_par]
        post_par = p_sym[n_hv_par:]

        def hv_entry(k: int, j: int, c: int, field: int) -> Any:
            return hv_par[((k * layout.max_hvs + j) * layout.circles + c) * 3 + field]

        def post_entry(k: int, q: int, field: int) -> Any:
            return post_par[(k * layout.posts_per_step + q) * 3 + field]

        objective = 0
        defects, hv_g, post_g = [], [], []
        r_hv2, r_post2 = config.hv_radius**2, config.post_radius**2
        for k in range(n):
            xk, uk, xk1 = x_sym[:, k], u_sym[:, k], x_sym[:, k + 1]
            defects.append(xk1 - zoh_unicycle_step(xk, uk, config.dt))
            objective += state_cost(xk1, config, ca) + spin_cost(xk1[3], uk[0], config, ca)
            ego_circles = body_circle_centres(xk1, config.circles, ca)
            for j in range(layout.max_hvs):
                for c in range(layout.circles):
                    ox, oy, active = hv_entry(k, j, c, 0), hv_entry(k, j, c, 1), hv_entry(k, j, c, 2)
                    for ex, ey in ego_circles:
                        gap = (ex - ox) ** 2 + (ey - oy) ** 2 - r_hv2
                        hv_g.append(active * gap + (1 - active))
            for q in range(layout.posts_per_step):
                ox, oy, active = post_entry(k, q, 0), post_entry(k, q, 1), post_entry(k, q, 2)
                for ex, ey in ego_circles:
                    gap = (ex - ox) ** 2 + (ey - oy) ** 2 - r_post2
                    post_g.append(active * gap + (1 - active))

        z = ca.vertcat(ca.vec(x_sym), ca.vec(u_sym))
        g = ca.vertcat(*defects, *hv_g, *post_g)
        n_def, n_hv, n_post = STATE_DIM * n, len(hv_g), len(post_g)
        lbg = np.concatenate([np.zeros(n_def), np.zeros(n_hv + n_post)])
        ubg = np.concatenate([np.zeros(n_def), np.full(n_hv + n_post, np.inf)])
        options = {
            "print_time": False,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",  # suppress IPOPT's banner
            "ipopt.max_iter": config.max_iter,
            "ipopt.max_cpu_time": config.max_cpu_time,
            "ipopt.tol": config.tol,
            "ipopt.constr_viol_tol": config.constraint_tol,
            "ipopt.acceptable_tol": 1e-4,
            "ipopt.acceptable_iter": 5,
        }
        # Primal-dual warm start: IPOPT starts from the given point and multipliers, pushed
        # only slightly inside the bounds, with a small barrier parameter. Measured: it needs
        # fewer iterations than a primal-only warm start once the previous multipliers exist,
        # but from zero multipliers (the first solve) it needs more iterations than IPOPT's
        # default initialisation (1.0–3.9× on four scenes), so the first solve of an episode
        # uses the cold solver.
        warm_options = dict(options)
        warm_options.update({
            "ipopt.warm_start_init_point": "yes",
            "ipopt.warm_start_bound_push": 1e-6,
            "ipopt.warm_start_mult_bound_push": 1e-6,
            "ipopt.mu_init": 1e-2,
        })
        nlp = {"x": z, "p": p_sym, "f": objective, "g": g}
        solver = ca.nlpsol("nmpc_cold", "ipopt", nlp, options)
        warm_solver = ca.nlpsol("nmpc_warm", "ipopt", nlp, warm_options)
        return cls(
            config=config,
            layout=layout,
            solver=solver,
            warm_solver=warm_solver,
            lbg=lbg,
            ubg=ubg,
            n_defects=n_def,
            n_hv_constraints=n_hv,
            n_post_constraints=n_post,
            constraint_function=ca.Function("g", [z, p_sym], [g]),
            objective_function=ca.Function("f", [z, p_sym], [objective]),
        )

    @property
    def n_variables(self) -> int:
        return STATE_DIM * (self.config.horizon + 1) + CONTROL_DIM * self.config.horizon

    def variable_bounds(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Simple bounds on ``z``: ``X[:, 0] = x0``, ``v_k`` in the speed range, ``U`` in the EV box."""
        n = self.config.horizon
        x_lo = np.tile([-np.inf, -np.inf, -np.inf, SPEED_MIN], (n + 1, 1))
        x_hi = np.tile([np.inf, np.inf, np.inf, SPEED_MAX], (n + 1, 1))
        x_lo[0] = x_hi[0] = x0
        u_lo = np.tile(EV_CONTROL_BOX.low, (n, 1))
        u_hi = np.tile(EV_CONTROL_BOX.high, (n, 1))
        return np.concatenate([x_lo.ravel(), u_lo.ravel()]), np.concatenate([x_hi.ravel(), u_hi.ravel()])

    def pack(self, states: np.ndarray, controls: np.ndarray) -> np.ndarray:
        """``z`` from ``states (N+1, 4)`` and ``controls (N, 2)``."""
        return np.concatenate([np.asarray(states, float).ravel(), np.asarray(controls, float).ravel()])

    def unpack(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``states (N+1, 4)``, ``controls (N, 2)`` from ``z``."""
        z = np.asarray(z, dtype=float).ravel()
        n = self.config.horizon
        split = STATE_DIM * (n + 1)
        return z[:split].reshape(n + 1, STATE_DIM), z[split:].reshape(n, CONTROL_DIM)

    def constraint_violation(self, z: np.ndarray, p: np.ndarray, x0: np.ndarray) -> float:
        """Largest violation of any constraint or bound of the NLP at ``z`` (0 when feasible)."""
        g = np.asarray(self.constraint_function(z, p)).ravel()
        lbx, ubx = self.variable_bounds(x0)
        z = np.asarray(z, dtype=float).ravel()
        worst = [np.max(self.lbg - g, initial=0.0), np.max(g - self.ubg, initial=0.0)]
        worst += [np.max(lbx - z, initial=0.0), np.max(z - ubx, initial=0.0)]
        return float(max(worst))
