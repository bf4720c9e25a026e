"""The lane game in discrete time: the fixed point of a one-hold dynamic programme on the lattice.

The continuous-time solve (:mod:`shield.values.precompute`, hj-reachability's first-order
Lax–Friedrichs scheme) is optimistic near its boundary for the simulator's 0.1 s zero-order
hold: at many states with ``V`` just above the shield's margin no EV control held for one
period keeps the worst-case next value at the required level. Here the value is the fixed
point of the sampled-data game itself, with the executed motion::

    V_0 = l,
    V_{k+1}(x) = min( l(x), max_{u ∈ U} min_{d ∈ D} min( l(x_mid(u, d)), V_k(x⁺(u, d)) ) )

at every lattice node ``x``, iterated until ``max |V_{k+1} − V_k| ≤ tol`` (:data:`TOLERANCE`,
per iteration, i.e. per 0.1 s of game time; the returned lattice is the last iterate).

- ``x⁺(u, d)`` is the exact lane-frame state after holding the EV control ``u = [w, a]`` for
  :data:`highway_uturn.constants.DT` = 0.1 s: the EV's unicycle with speed clipping, the very
  flow the simulator integrates (:func:`highway_uturn.kinematics.held_control_flow`); the HV
  progresses along its lane by ``c`` times its own speed-clipped travel at acceleration
  ``a_h`` (``d = [c, a_h]``, :mod:`shield.values.lane`), so ``s⁺ = s + Δx_ev − c·travel_hv``,
  ``v_h⁺`` its clipped speed. ``x_mid`` is the same at ``DT/2``, so a collision inside the
  hold is seen (``l`` is evaluated there exactly, no interpolation).
- ``U`` (:data:`CONTROLS`): ``5 yaw rates × 3 accelerations``, the EV box's corners, edge
  midpoints and centre (``w ∈ {−π/3, −π/6, 0, π/6, π/3}``, ``a ∈ {−1, 0, 1}``). ``D``
  (:data:`DISTURBANCES`): ``c ∈ {cos 0.3, 1} × a_h ∈ {−1, 0, 1}``, the lane band's corners and
  the acceleration's midpoint. A finite ``U`` makes the value a lower bound of the game over the
  whole box (the EV may only use these controls); a finite ``D`` only checks these HVs.
- ``V_k(x⁺)`` is the multilinear interpolant of the lattice (the shield's own interpolant,
  :class:`shield.values.value_function.ValueFunction`): heading periodic; the speeds are never out of
  range (both flows clip them to ``[0, 4]``, the lattice's bounds); ``s`` and ``y`` are clamped
  onto the lattice's edges. Clamping is not optimistic on this lattice because its ranges
  (:data:`shield.values.grids.LANE_GAP_RANGE`, :data:`~shield.values.grids.LANE_LATERAL_RANGE`) were chosen
  to hold the whole converged unsafe set and every escape: a successor beyond an edge is
  farther from the HV's band (along the lane beyond ``s ∈ [−8, 16]``, or across it beyond
  ``y ∈ [−4, 2.4]``, both edges outside the band) than the clamped point with the same heading
  and speeds, and the EV's escapes from there never cross back past the HV, so the clamped
  value — the value of a state that is the same but closer to the band — is the smaller one.
  That last step is an argument about this lattice's ranges, not a proof (it assumes the
  optimal escape from beyond an edge does not pass the HV); hj's boundary condition for the
  continuous solve extrapolates away from zero, the more optimistic of the two. Not measured:
  the solution's change when the ranges grow.

Monotone: ``V_1 ≤ V_0`` and the operator is monotone, so the iterates decrease, and they are
bounded below by ``min l``: the iteration converges. At the result every node has, by
construction, a control in ``U`` whose worst-case successor value is at least ``V(x) − tol``
(the one-hold condition the sampled-data shield, :mod:`shield.sampled`, checks online).

The operator is fully vectorised and uses the lattice's structure: the heading, speed and HV
speed of ``x⁺`` depend only on the node's own heading and speeds (a 2-tap interpolation per
axis, shared by all ``(s, y)``), and ``s⁺ − s``, ``y⁺ − y`` do not depend on ``(s, y)``, so the
``(s, y)`` interpolation is a shift of the whole ``(s, y)`` slab by a few nodes, done by
weighted slices of the edge-padded lattice (the padding is the clamping). No per-node gathers; float32;
about ``15 × 6`` successor evaluations per node and iteration.
"""

from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass
from functools import partial
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from highway_uturn.constants import DT, EV_CONTROL_BOX, HV_CONTROL_BOX, SPEED_MAX, SPEED_MIN, ControlBox
from highway_uturn.kinematics import effective_acceleration, held_control_flow
from shield.values.grids import GameGrid
from shield.values.lane import DEFAULT_BAND, LaneBand, lane_failure

SOLVER = "discrete"
TOLERANCE = 1e-3  # m: largest change of V over one iteration (one 0.1 s hold) at convergence
MAX_ITERATIONS = 600  # 60 s of game time; beyond it NotConvergedError
N_YAW_RATES, N_ACCELERATIONS = 5, 3


def control_set(box: ControlBox = EV_CONTROL_BOX, n_w: int = N_YAW_RATES, n_a: int = N_ACCELERATIONS) -> np.ndarray:
    """``U`` ``(n_w · n_a, 2)`` ``[w, a]``: a ``n_w × n_a`` grid of ``box`` (its edges included)."""
    w = np.linspace(box.w_min, box.w_max, n_w)
    a = np.linspace(box.a_min, box.a_max, n_a)
    return np.stack(np.meshgrid(w, a, indexing="ij"), axis=-1).reshape(-1, 2)


def disturbance_set(band: LaneBand = DEFAULT_BAND, hv_box: ControlBox = HV_CONTROL_BOX) -> np.ndarray:
    """``D`` ``(6, 2)`` ``[c, a_h]``: ``c ∈ {cos band.heading, 1}``, ``a_h ∈ {a_min, 0, a_max}``."""
    box = band.disturbance_box(hv_box)
    return np.array([[c, a] for c in (box.w_min, box.w_max) for a in (box.a_min, 0.0, box.a_max)])


CONTROLS = control_set()
DISTURBANCES = disturbance_set()


def key_fields(controls: np.ndarray = CONTROLS, disturbances: np.ndarray = DISTURBANCES,
               tolerance: float = TOLERANCE, dt: float = DT) -> dict[str, Any]:
    """What of the discrete solve joins the cache key (:func:`shield.values.cache.cache_key`)."""
    return {
        "name": SOLVER,
        "dt": float(dt),
        "controls": [[round(float(x), 9) for x in u] for u in np.asarray(controls)],
        "disturbances": [[round(float(x), 9) for x in d] for d in np.asarray(disturbances)],
        "tolerance": float(tolerance),
        "hold_checks": ["mid:failure", "end:value"],
        "interpolation": "multilinear, heading periodic, s/y clamped",
    }


# -- the successors' interpolation data (numpy, float64, once per solve) --------------------


def _two_tap(coordinate: np.ndarray, lo: float, spacing: float, n: int, periodic: bool):
    """Lower node index, upper node index and the upper node's weight of ``coordinate``."""
    position = (coordinate - lo) / spacing
    if periodic:
        lower = np.floor(position)
        weight = position - lower
        lower = lower.astype(int) % n
        return lower, (lower + 1) % n, weight
    position = np.clip(position, 0.0, n - 1)
    lower = np.minimum(np.floor(position), n - 2).astype(int)
    return lower, lower + 1, position - lower


def _shift_weights(shift: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Offsets ``o`` (int, ascending) and weights ``W[..., o]`` with which a slab shifted by
    ``shift`` (in node spacings, any shape) is ``Σ_o W[o] · slab[index + o]``."""
    lower = np.floor(shift)
    frac = shift - lower
    lower = lower.astype(int)
    offsets = np.arange(lower.min(), lower.max() + 2)
    weights = np.zeros(shift.shape + (len(offsets),))
    for j, o in enumerate(offsets):
        weights[..., j] = np.where(lower == o, 1.0 - frac, 0.0) + np.where(lower + 1 == o, frac, 0.0)
    return offsets, weights


def hv_travel(v_h: np.ndarray, a_h: np.ndarray, t: float, dt: float = DT, xp: Any = np):
    """The HV's travel along its lane (m, before the share ``c``) and its speed after ``t`` of a
    hold of ``dt`` at acceleration ``a_h`` (speed-clipped as the simulator does)."""
    a = effective_acceleration(v_h, a_h, dt, xp)
    return v_h * t + 0.5 * a * t * t, xp.clip(v_h + a * t, SPEED_MIN, SPEED_MAX)


@dataclass(frozen=True)
class _Plan:
    """Static interpolation data of the successors (see :func:`_plan`)."""

    psi_taps: tuple  # per u: (lower offset, upper weight) of the heading's uniform shift
    v_taps: tuple  # per u: (lower (nv,), upper (nv,), weight (nv,)) of v⁺
    vh_taps: tuple  # per a_h: the same for v_h⁺
    y_offsets: tuple  # per u
    y_weights: np.ndarray  # (U, n_psi, n_v, n_oy)
    s_offsets: tuple  # per (u, d)
    s_weights: np.ndarray  # (U, D, n_psi, n_v, n_vh, n_os)
    mid: np.ndarray  # (U, D, n_psi, n_v, n_vh, 3): Δs, Δy, ψ of x_mid (ψ absolute)


def _plan(grid: GameGrid, controls: np.ndarray, disturbances: np.ndarray, dt: float) -> _Plan:
    s_lo, y_lo, psi_lo, v_lo, vh_lo = grid.lo
    h_s, h_y, h_psi, h_v, h_vh = grid.spacings
    _, _, psi, v, vh = grid.coordinates()
    n_psi, n_v, n_vh = grid.shape[2:]
    a_values = sorted({float(a) for a in disturbances[:, 1]})
    vh_taps = {a: _two_tap(hv_travel(vh, np.full_like(vh, a), dt, dt)[1], vh_lo, h_vh, n_vh, False) for a in a_values}
    psi_taps, v_taps, y_offsets, y_weights, s_offsets, s_weights, mids = [], [], [], [], [], [], []
    states = np.stack(np.broadcast_arrays(0.0, 0.0, psi[:, None], v[None, :]), axis=-1)  # (n_psi, n_v, 4)
    for w, a in controls:
        control = np.broadcast_to(np.array([w, a]), states.shape[:-1] + (2,))
        end = held_control_flow(states, control, dt, dt, EV_CONTROL_BOX)
        half = held_control_flow(states, control, dt / 2, dt, EV_CONTROL_BOX)
        shift = float(np.clip(w, EV_CONTROL_BOX.w_min, EV_CONTROL_BOX.w_max)) * dt / h_psi
        lower = math.floor(shift)
        psi_taps.append((lower, shift - lower))
        v_taps.append(_two_tap(end[..., 3][0], v_lo, h_v, n_v, False))  # v⁺ does not depend on ψ
        offsets, weights = _shift_weights(end[..., 1] / h_y)
        y_offsets.append(tuple(int(o) for o in offsets))
        y_weights.append(weights)
        per_d_off, per_d_w, per_d_mid = [], [], []
        for c, a_h in disturbances:
            travel, _ = hv_travel(vh, np.full_like(vh, a_h), dt, dt)
            travel_mid, _ = hv_travel(vh, np.full_like(vh, a_h), dt / 2, dt)
            ds = end[..., 0][:, :, None] - c * travel[None, None, :]  # (n_psi, n_v, n_vh)
            offsets, weights = _shift_weights(ds / h_s)
            per_d_off.append(tuple(int(o) for o in offsets))
            per_d_w.append(weights)
            ds_mid = half[..., 0][:, :, None] - c * travel_mid[None, None, :]
            dy_mid = np.broadcast_to(half[..., 1][:, :, None], ds_mid.shape)
            psi_mid = np.broadcast_to(half[..., 2][:, :, None], ds_mid.shape)
            per_d_mid.append(np.stack([ds_mid, dy_mid, psi_mid], axis=-1))
        s_offsets.append(tuple(per_d_off))
        s_weights.append(per_d_w)
        mids.append(per_d_mid)
    n_oy = max(len(o) for o in y_offsets)
    n_os = max(len(o) for per in s_offsets for o in per)
    yw = np.zeros((len(controls), n_psi, n_v, n_oy))
    sw = np.zeros((len(controls), len(disturbances), n_psi, n_v, n_vh, n_os))
    for i, weights in enumerate(y_weights):
        yw[i, ..., : weights.shape[-1]] = weights
    for i, per in enumerate(s_weights):
        for j, weights in enumerate(per):
            sw[i, j, ..., : weights.shape[-1]] = weights
    vh_by_d = tuple(vh_taps[float(a_h)] for a_h in disturbances[:, 1])
    return _Plan(tuple(psi_taps), tuple(v_taps), vh_by_d, tuple(y_offsets), yw, tuple(s_offsets), sw, np.array(mids))


# -- the operator ---------------------------------------------------------------------------


def _shifted(values: jax.Array, axis: int, offsets: tuple, weights: jax.Array) -> jax.Array:
    """``Σ_o weights[..., o] · values[index + o]`` along ``axis``, the index clamped to the
    edges (edge padding); ``weights`` broadcast against ``values`` (last axis: the offsets)."""
    n = values.shape[axis]
    low, high = max(0, -offsets[0]), max(0, offsets[-1])
    pad = [(0, 0)] * values.ndim
    pad[axis] = (low, high)
    padded = jnp.pad(values, pad, mode="edge")
    out = None
    for j, o in enumerate(offsets):
        term = weights[..., j] * jax.lax.slice_in_dim(padded, low + o, low + o + n, axis=axis)
        out = term if out is None else out + term
    return out


def _take_two(values: jax.Array, taps: tuple, axis: int) -> jax.Array:
    lower, upper, weight = taps
    shape = [1] * values.ndim
    shape[axis] = -1
    w = jnp.asarray(weight, values.dtype).reshape(shape)
    return jnp.take(values, jnp.asarray(lower), axis=axis) * (1 - w) + jnp.take(values, jnp.asarray(upper), axis=axis) * w


def _q_values(values: jax.Array, mid_failure: jax.Array, plan_arrays: dict, plan: _Plan, reduce: bool) -> jax.Array:
    """``Q[u] = min_d min(l(x_mid), V(x⁺))`` ``(U,) + grid.shape``, or ``max_u Q[u]`` (``reduce``)."""
    q, best = [], None
    for i, (psi_lower, psi_weight) in enumerate(plan.psi_taps):
        rolled = jnp.roll(values, -psi_lower, axis=2) * (1 - psi_weight) + jnp.roll(values, -psi_lower - 1, axis=2) * psi_weight
        t = _take_two(rolled, plan.v_taps[i], axis=3)
        y_w = plan_arrays["y"][i][None, None, :, :, None, : len(plan.y_offsets[i])]
        t = _shifted(t, 1, plan.y_offsets[i], y_w)
        worst = mid_failure[i]
        by_a: dict = {}
        for j, taps in enumerate(plan.vh_taps):
            key = id(taps)
            if key not in by_a:
                by_a[key] = _take_two(t, taps, axis=4)
            offsets = plan.s_offsets[i][j]
            s_w = plan_arrays["s"][i, j][None, None, ..., : len(offsets)]
            worst = jnp.minimum(worst, _shifted(by_a[key], 0, offsets, s_w))
        if reduce:
            best = worst if best is None else jnp.maximum(best, worst)
        else:
            q.append(worst)
    return best if reduce else jnp.stack(q)


class DiscreteLaneGame:
    """The one-hold operator of the lane game on ``grid`` (see the module docstring).

    ``failure`` (the argument) maps lattice states ``(..., 5)`` to ``l``: the lane game's
    :func:`shield.values.lane.lane_failure` by default; any failure set of the EV's pose works the same
    way, e.g. a static obstacle with the "HV" at rest (disturbances ``[[0, 0]]``).
    ``failure`` (the attribute) ``(grid.shape)`` is ``l`` at the nodes, ``mid_failure`` ``(U,) + grid.shape``
    ``min_d l(x_mid(u, d))``; :meth:`step` is ``V ↦ V_{k+1}`` and :meth:`q_values` the per-control
    worst case, both jitted.
    """

    def __init__(self, grid: GameGrid, controls: np.ndarray = CONTROLS, disturbances: np.ndarray = DISTURBANCES,
                 band: LaneBand = DEFAULT_BAND, dt: float = DT, failure: Callable[[jax.Array], jax.Array] | None = None
                 ) -> None:
        if tuple(grid.periodic) != (False, False, True, False, False):
            raise ValueError(f"the lane game's lattice has a periodic heading (axis 2) only, got {grid.periodic}")
        if not (math.isclose(grid.lo[3], SPEED_MIN) and math.isclose(grid.hi[3], SPEED_MAX)
                and math.isclose(grid.lo[4], SPEED_MIN) and math.isclose(grid.hi[4], SPEED_MAX)):
            raise ValueError("the discrete lane game needs both speed axes on the speed bounds (no clamping there)")
        self.grid, self.dt, self.band = grid, float(dt), band
        # l on lattice states (..., 5); the lane game's by default. Any failure set of the EV's
        # world pose works the same way (e.g. a static obstacle with the "HV" held at rest).
        self.failure_fn = partial(lane_failure, band=band) if failure is None else failure
        self.controls = np.asarray(controls, dtype=float)
        self.disturbances = np.asarray(disturbances, dtype=float)
        self.plan = _plan(grid, self.controls, self.disturbances, self.dt)
        self._arrays = {"y": jnp.asarray(self.plan.y_weights, jnp.float32),
                        "s": jnp.asarray(self.plan.s_weights, jnp.float32)}
        nodes = _nodes(grid)
        self.failure = self.failure_fn(nodes)
        self.mid_failure = self._mid_failure(nodes)
        plan = self.plan
        self._q = jax.jit(partial(_q_values, plan=plan, reduce=False))
        self._best = jax.jit(partial(_q_values, plan=plan, reduce=True))

    def _mid_failure(self, nodes: jax.Array) -> jax.Array:
        mid = jnp.asarray(self.plan.mid, jnp.float32)  # (U, D, n_psi, n_v, n_vh, 3)

        @jax.jit
        def one(mid_u):
            def per_d(m):
                s = nodes[..., 0] + m[None, None, ..., 0]
                y = nodes[..., 1] + m[None, None, ..., 1]
                psi = jnp.broadcast_to(m[None, None, ..., 2], s.shape)
                return self.failure_fn(jnp.stack([s, y, psi, nodes[..., 3], nodes[..., 4]], axis=-1))

            return jnp.min(jax.lax.map(per_d, mid_u), axis=0)

        return jnp.stack([one(mid[i]) for i in range(mid.shape[0])])

    def q_values(self, values: Any) -> jax.Array:
        """``(U,) + grid.shape``: ``min_d min(l(x_mid), V(x⁺))`` per control of ``U``."""
        return self._q(jnp.asarray(values, jnp.float32), self.mid_failure, self._arrays)

    def step(self, values: Any) -> jax.Array:
        """``V_{k+1} = min(l, max_u Q[u])``."""
        return jnp.minimum(self.failure, self._best(jnp.asarray(values, jnp.float32), self.mid_failure, self._arrays))


def _nodes(grid: GameGrid) -> jax.Array:
    axes = [jnp.asarray(c, dtype=jnp.float32) for c in grid.coordinates()]
    return jnp.stack(jnp.meshgrid(*axes, indexing="ij"), axis=-1)


@dataclass(frozen=True)
class DiscreteSolveResult:
    """Values ``(grid.shape)`` float32, wall time (s), iterations and the last ``max |ΔV|``."""

    values: np.ndarray
    seconds: float
    iterations: int
    residual: float

    @property
    def game_seconds(self) -> float:
        return self.iterations * DT


def solve(grid: GameGrid, controls: np.ndarray = CONTROLS, disturbances: np.ndarray = DISTURBANCES,
          tolerance: float = TOLERANCE, max_iterations: int | None = None, progress: bool = True,
          band: LaneBand = DEFAULT_BAND, failure: Callable[[jax.Array], jax.Array] | None = None
          ) -> DiscreteSolveResult:
    """Iterate the one-hold operator from ``V_0 = l`` until ``max |V_{k+1} − V_k| ≤ tolerance``
    (at most ``max_iterations``, default :data:`MAX_ITERATIONS`).

    Raises:
        shield.values.precompute.NotConvergedError: still changing after ``max_iterations``.
    """
    from shield.values.precompute import NotConvergedError

    if not (np.isfinite(tolerance) and tolerance > 0):
        raise ValueError(f"tolerance must be a finite number > 0 (m), got {tolerance!r}")
    max_iterations = MAX_ITERATIONS if max_iterations is None else int(max_iterations)
    start = _time.perf_counter()
    game = DiscreteLaneGame(grid, controls, disturbances, band, failure=failure)
    values = game.failure
    bar = None
    if progress:
        import tqdm

        bar = tqdm.tqdm(total=max_iterations, desc=f"discrete lane {grid.shape} to convergence", unit="hold",
                        ascii=True, leave=True)
    residual = math.inf
    try:
        for k in range(1, max_iterations + 1):
            updated = game.step(values)
            residual = float(jnp.max(jnp.abs(updated - values)))
            values = updated
            if bar is not None:
                bar.set_postfix_str(f"max|dV| {residual:.4f}")
                bar.update(1)
            if residual <= tolerance:
                out = np.asarray(values, dtype=np.float32)
                if not np.all(np.isfinite(out)):
                    raise FloatingPointError(f"discrete lane solve on {grid.shape} produced non-finite values")
                return DiscreteSolveResult(out, _time.perf_counter() - start, k, residual)
    finally:
        if bar is not None:
            bar.close()
    raise NotConvergedError(
        f"discrete lane {grid.shape}: max |dV| of the last iteration is {residual:.4g} > {tolerance} after "
        f"{max_iterations} iterations; nothing was cached"
    )
