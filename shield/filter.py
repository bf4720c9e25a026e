"""The CBVF-QP safety filter (paper §III-C, eq. ``safety_filter_qp``; spec §4) on PIQP.

Given the EV state, the HV states, the post positions and the planner's nominal control
``u_nom = [w, a]``, the filter returns the minimally modified safe control::

    min_{u, ε}  ‖u − u_nom‖² + c_ε ε²
    s.t.        L_GA V_i · u ≥ −L_f0 V_i − k_α V_i − min_{u_h ∈ U_h} L_GB V_i · u_h − ε
                u ∈ U (EV box),  ε ≥ 0

with one constraint per HV (5D value function) and one per each of the ``n_posts`` nearest
posts (3D value function, no disturbance term). The disturbance minimum over the HV's box
has the closed form ``g · mid − |g| · half`` with ``g = L_GB V``, ``mid``/``half`` the box's
centre and half-widths.

Time per call is split into four parts (all reported in :class:`FilterResult`):

1. the constraint terms: relative states, the value and gradient queries of every
   constraint, the Lie derivatives and the disturbance minimum (the 3 nearest posts are
   chosen there too), as one ``(K, 5)`` array. On the native library they come from one C
   function called through ctypes (:class:`shield.native.FilterTerms`): an XLA dispatch
   costs more than the arithmetic of five queries. Without it (no compiler, value functions
   on ``kernel="jax"``, stand-ins), from one jitted JAX function and one host copy;
2. a numpy build of the dense QP over ``z = [w, a, ε]``;
3. PIQP's dense solver, set up once per constraint count and then only updated;
4. when the QP needs slack, the exact polish of PIQP's answer (:mod:`shield.small_qp`; its
   C twin in the native library).

If the (box-clipped) nominal control already satisfies every constraint with ``ε = 0`` it is
the QP's exact minimiser, and the solver is skipped (status ``"NOMINAL_FEASIBLE"``). If PIQP
does not report solved, or anything is non-finite, the filter falls back to a bang-bang
control that maximises the worst-case ``V̇`` of the most critical constraint (see
:func:`fallback_control`); it never raises and never returns NaN inside the control loop.
Wrongly shaped or non-finite *inputs* raise ``ValueError`` at the API boundary.

Units: states ``[px, py, θ, v]`` (m, m, rad, m/s), controls ``[w, a]`` (rad/s, m/s²),
``k_α`` in 1/s, values in the value function's units (m for the footprint failure set).
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import piqp

from highway_uturn.constants import EV_CONTROL_BOX, HV_CONTROL_BOX, ControlBox
from shield import native, small_qp
from shield.relative import (
    hv_control_jacobian,
    hv_disturbance_jacobian,
    hv_drift,
    post_control_jacobian,
    post_drift,
    post_relative_state,
    relative_state,
)
from shield.validation import check_array
from shield.value_function import ValueFunction

# k_α (1/s), the linear part of α: the largest linear gain that saved every reckless-nominal
# stress episode on the default grid (sweep in docs/shield_filter.md).
DEFAULT_K_ALPHA = 0.5
DEFAULT_VALUE_MARGIN = 0.0
# α(h) = k_α h + k_cubic h³ (ours). The cubic term releases the filter far from the boundary:
# V is a clearance in metres, and with a linear α = 0.5 h an HV passing in the other lane at
# V ≈ 3.6 m and a closing speed of 2.5 m/s already activates it, so DualShield stalled and
# drifted past the opening (2 of 6 closed-loop successes). With k_cubic = 1 it succeeded 6 of
# 6 with clearance ≥ 0.30 m; near V = 0 the filter is still the linear one. The price: a
# deliberately reckless nominal that stops in the lane in front of a worst-case HV is no longer
# saved, because the T_hj = 1 s value function is myopic; CONSERVATIVE_K_CUBIC saves it
# (and stalls the task). Measurements in docs/shield_filter.md.
DEFAULT_K_CUBIC = 1.0
CONSERVATIVE_K_CUBIC = 0.1
DEFAULT_C_EPS = 1e8  # spec §4 / paper
DEFAULT_N_POSTS = 3  # spec §4

# A constraint counts as active when its slack at the returned control, ε included, is
# below this (in V/s); PIQP's own tolerance is 1e-8.
ACTIVE_TOL = 1e-6
# |u − u_nom| above this (per component) means the filter changed the control.
MODIFIED_TOL = 1e-7
# |L_GA V| entries below this are float32 noise and are zeroed (V/s per control unit).
ROW_NOISE = 1e-6
# A Lie-derivative component smaller than this leaves that control component to the
# nominal in the fallback: the value does not care about it.
_FALLBACK_GRAD_TOL = 1e-9

# PIQP's answer is polished (made exact, see shield.small_qp) when its ε exceeds this: then
# the 2 c_ε ε term dominates PIQP's relative stopping test and the control can be off.
POLISH_ABOVE_SLACK = 1e-6

# The EV box as arrays, built once: ControlBox.low/.high build a new array on every access.
_EV_LOW, _EV_HIGH = EV_CONTROL_BOX.low, EV_CONTROL_BOX.high
_EV_LOW.flags.writeable = _EV_HIGH.flags.writeable = False

STATUS_NOMINAL = "NOMINAL_FEASIBLE"
STATUS_NO_CONSTRAINTS = "NO_CONSTRAINTS"
STATUS_FALLBACK = "FALLBACK"


@dataclass(frozen=True)
class FilterResult:
    """What one call of the safety filter returned.

    Attributes:
        control: ``(2,)`` safe control ``[w, a]`` inside the EV box; never NaN.
        nominal: ``(2,)`` the nominal control as given.
        kinds: per constraint ``"hv"`` or ``"post"``, HVs first.
        labels: per constraint ``"hv<i>"`` (row of ``hvs``) or ``"post<j>"`` (row of ``posts``).
        values: ``(K,)`` value ``V`` at the current relative state (−inf if non-finite).
        margins: ``(K,)`` slack of each constraint at the returned control *without* ε,
            ``L_GA V·u + L_f0 V + k_α V + min L_GB V·u_h`` (V/s): ``≥ 0`` means it holds on its
            own, negative means it holds only thanks to ε (or not at all, in the fallback);
            −inf if non-finite.
        active: ``(K,)`` whether the constraint is tight at the returned control.
        slack: ``ε`` of the QP; in the fallback, the smallest ε that would make the returned
            control feasible (``max(0, −min margin)``).
        modified: whether ``control`` differs from ``nominal``.
        status: PIQP's status name (e.g. ``"PIQP_SOLVED"``), ``"NOMINAL_FEASIBLE"``,
            ``"NO_CONSTRAINTS"`` or ``"FALLBACK"`` when nothing was solved.
        iterations: PIQP iterations (0 when it was not called).
        query_time_s: time of the input checks and the constraint terms (the native library's
            C function, or the jitted JAX function and its host copy).
        build_time_s: time to build the QP in numpy.
        solve_time_s: time of PIQP's update + solve.
        polish_time_s: time of making PIQP's answer exact (:mod:`shield.small_qp`).
        total_time_s: wall time of the whole call, validation included.
        fallback_used: whether the bang-bang fallback produced ``control``.
        reason: why the fallback was used ("" otherwise).
        polish: how PIQP's answer was made exact: ``"none"`` (no slack: PIQP's answer is
            accurate as is), ``"kkt"`` (the KKT system of its active set), ``"enumeration"``
            (all active sets) or ``""`` (PIQP not used or failed).
    """

    control: np.ndarray
    nominal: np.ndarray
    kinds: tuple[str, ...]
    labels: tuple[str, ...]
    values: np.ndarray
    margins: np.ndarray
    active: np.ndarray
    slack: float
    modified: bool
    status: str
    iterations: int
    query_time_s: float
    build_time_s: float
    solve_time_s: float
    polish_time_s: float
    total_time_s: float
    fallback_used: bool
    reason: str
    polish: str = ""

    @property
    def min_value(self) -> float:
        """Smallest value over all constraints (+inf when there are none)."""
        return float(self.values.min()) if self.values.size else math.inf


def disturbance_minimum(g: Any, low: Any, high: Any, xp: Any = jnp) -> Any:
    """``min_{u_h ∈ [low, high]} g · u_h`` in closed form, over the last axis of ``g (..., 2)``."""
    low, high = xp.asarray(low), xp.asarray(high)
    mid, half = (low + high) / 2, (high - low) / 2
    return xp.sum(g * mid - xp.abs(g) * half, axis=-1)


def _constraint_terms(hv_vf: Any, post_vf: Any, vehicles: jax.Array, posts: jax.Array,
                      n_posts: int) -> jax.Array:
    """Per-constraint ``[V, L_GA V (2), L_f0 V + min L_GB V u_h, index]``, ``(M + n_posts, 5)``.

    ``vehicles (1 + M, 4)``: the EV's state, then the HVs' (one array, so that a call moves
    one host buffer). ``n_posts`` (static) nearest posts by centre distance; ``index`` is the
    row in ``hvs`` or ``posts`` (as float, exact for these sizes).
    """
    dtype = jnp.result_type(float)
    vehicles = vehicles.astype(dtype)
    ego, hvs = vehicles[0], vehicles[1:]
    blocks = []
    if hvs.shape[0]:
        x_h = relative_state(ego[None, :], hvs)
        v_h, dv_h = hv_vf.value_and_grad(x_h)
        # products and sums rather than einsum: XLA fuses them into one loop (dot_general
        # would not fuse, and each unfused op costs microseconds on a CPU)
        lga_h = jnp.sum(dv_h[:, :, None] * hv_control_jacobian(x_h), axis=1)
        lf0_h = jnp.sum(dv_h * hv_drift(x_h), axis=-1)
        lgb_h = jnp.sum(dv_h[:, :, None] * hv_disturbance_jacobian(x_h), axis=1)
        dmin_h = disturbance_minimum(lgb_h, HV_CONTROL_BOX.low, HV_CONTROL_BOX.high)
        index_h = jnp.arange(hvs.shape[0], dtype=dtype)
        blocks.append(jnp.column_stack([v_h, lga_h, lf0_h + dmin_h, index_h]))
    if n_posts:
        posts = posts.astype(dtype)
        dist2 = jnp.sum((posts - ego[None, :2]) ** 2, axis=-1)
        _, nearest = jax.lax.top_k(-dist2, n_posts)
        x_p = post_relative_state(ego[None, :], posts[nearest])
        v_p, dv_p = post_vf.value_and_grad(x_p)
        lga_p = jnp.sum(dv_p[:, :, None] * post_control_jacobian(x_p), axis=1)
        lf0_p = jnp.sum(dv_p * post_drift(x_p), axis=-1)
        blocks.append(jnp.column_stack([v_p, lga_p, lf0_p, nearest.astype(dtype)]))
    return jnp.concatenate(blocks, axis=0)


def fallback_control(values: np.ndarray, rows: np.ndarray, u_nom: np.ndarray,
                     low: np.ndarray, high: np.ndarray) -> tuple[np.ndarray, int]:
    """Bang-bang control maximising the worst-case ``V̇`` of the most critical constraint.

    The most critical constraint is the one with the lowest value among those whose value and
    Lie derivative ``rows (K, 2)`` are finite. Each control component goes to the box's upper
    bound where ``L_GA V`` is positive, to the lower where negative, and stays at the clipped
    nominal where the value is insensitive to it. With no usable constraint the EV brakes
    straight (``w = 0``, ``a = a_min``), the safest control without information.

    Returns the control ``(2,)`` and the index of the constraint used (−1 for braking).
    """
    usable = np.isfinite(values) & np.all(np.isfinite(rows), axis=1)
    if not usable.any():
        return np.array([np.clip(0.0, low[0], high[0]), low[1]]), -1
    critical = int(np.flatnonzero(usable)[np.argmin(values[usable])])
    g = rows[critical]
    nominal = np.clip(np.nan_to_num(u_nom), low, high)
    control = np.where(g > _FALLBACK_GRAD_TOL, high, np.where(g < -_FALLBACK_GRAD_TOL, low, nominal))
    return control, critical


@dataclass(frozen=True)
class Constraints:
    """The filter's constraints ``rows · u ≥ −offsets − ε`` at one state, HVs first.

    Attributes:
        kinds, labels: as in :class:`FilterResult`.
        values: ``(K,)`` ``V`` at the relative states.
        rows: ``(K, 2)`` ``L_GA V`` (V/s per unit of ``w`` and ``a``).
        offsets: ``(K,)`` ``L_f0 V + k_α V + min_{u_h} L_GB V · u_h`` (V/s).
    """

    kinds: tuple[str, ...]
    labels: tuple[str, ...]
    values: np.ndarray
    rows: np.ndarray
    offsets: np.ndarray

    def margins(self, control: np.ndarray) -> np.ndarray:
        """``rows · u + offsets`` ``(K,)``: each constraint's slack at ``control (2,)``."""
        return self.rows @ np.asarray(control, dtype=float) + self.offsets


@dataclass(frozen=True)
class QPSolution:
    """The QP's answer: ``z = [w, a, ε]`` ``(3,)``, PIQP's status name and iteration count,
    and how the answer was made exact (``polish``: ``"none"`` when PIQP's own answer is
    accurate, ``"kkt"``, ``"enumeration"``, or ``""`` when PIQP failed)."""

    z: np.ndarray
    status: str
    iterations: int
    polish: str = ""
    solve_time_s: float = 0.0  # PIQP's update + solve
    polish_time_s: float = 0.0

    @property
    def solved(self) -> bool:
        return self.status == "PIQP_SOLVED" and bool(np.isfinite(self.z).all())


@dataclass(frozen=True)
class CBVFQP:
    """``min ‖u − u_nom‖² + c_ε ε²`` s.t. ``rows · u + ε ≥ rhs``, ``u ∈ box``, ``ε ≥ 0`` on PIQP.

    The QP over ``z = [w, a, ε]`` is ``½ zᵀ diag(2, 2, 2c_ε) z − 2 u_nomᵀ u``. PIQP's dense
    solver is set up once per constraint count ``K`` (``P`` and the bounds never change) and
    afterwards only ``c``, ``G`` and ``h_l`` are updated.

    ``c_ε = 1e8`` defeats PIQP's relative stopping test when the QP needs slack (see
    :mod:`shield.small_qp`): when it reports solved with ``ε > POLISH_ABOVE_SLACK``, its
    answer is polished by solving the KKT system of the constraints that
    are active at it and checking the KKT conditions (exact to ~1e-9); if that check fails, an
    exhaustive active-set enumeration gives the exact minimiser. PIQP not solving is reported
    as such (the filter then falls back).
    """

    c_eps: float = DEFAULT_C_EPS
    box: ControlBox = EV_CONTROL_BOX
    max_iter: int = 250  # PIQP's default; the QPs here take 10–60
    _solvers: dict = field(default_factory=dict, repr=False, compare=False)

    def solve(self, rows: np.ndarray, rhs: np.ndarray, u_nom: np.ndarray) -> QPSolution:
        """Solve for constraint rows ``(K, 2)``, right-hand sides ``(K,)`` and ``u_nom (2,)``."""
        k = rows.shape[0]
        rhs = np.ascontiguousarray(rhs, dtype=float)
        work = self._solvers.get(k)
        if work is None:
            work = self._setup(k)
        # PIQP copies what it is given: the workspace's arrays are reused call after call
        work.g[:, :2] = rows
        np.multiply(u_nom, -2.0, out=work.c[:2])
        t0 = time.perf_counter()
        solver = work.solver
        solver.update(c=work.c, G=work.g, h_l=rhs)
        status_name = solver.solve().name
        result = solver.result
        z = np.array(result.x, dtype=float)
        iterations = int(result.info.iter)
        t1 = time.perf_counter()
        z_list = z.tolist()  # three numbers: Python's math is cheaper than numpy's here
        if status_name != "PIQP_SOLVED" or not all(map(math.isfinite, z_list)):
            self._solvers.pop(k, None)  # start the next call from a fresh setup
            return QPSolution(z, status_name, iterations, "", t1 - t0)
        if z_list[2] <= POLISH_ABOVE_SLACK:
            # No real slack: every term is O(1) and PIQP's 1e-8 tolerances hold (measured
            # ≤ 3e-8 against the exact solver); polishing would only cost time.
            return QPSolution(z, status_name, iterations, "none", t1 - t0)
        # The same QP as ½zᵀ diag(h) z + qᵀz s.t. A z ≥ b, bounds as rows (the lower bounds,
        # then the finite upper ones: PIQP's order), and PIQP's own active-set guess:
        # multiplier larger than slack. Each attribute of PIQP's result is a fresh array.
        work.a[:k] = work.g
        work.b[:k] = rhs
        dual = np.concatenate((result.z_l, result.z_bl, result.z_bu[:2]))
        slack = np.concatenate((result.s_l, result.s_bl, result.s_bu[:2]))
        hint = np.flatnonzero(dual > slack)
        exact = native.small_qp_solver()
        found = (exact(work.h, work.c, work.a, work.b, hint) if exact is not None
                 else small_qp.exact_minimiser(work.h, work.c, work.a, work.b, z, tuple(hint.tolist())))
        if found is None:  # cannot happen for a feasible QP; keep PIQP's answer, say so
            return QPSolution(z, status_name, iterations, "", t1 - t0, time.perf_counter() - t1)
        return QPSolution(found[0], status_name, iterations, found[1], t1 - t0, time.perf_counter() - t1)

    def _setup(self, k: int) -> "_Workspace":
        """PIQP's dense solver for ``k`` constraints (``P`` and the bounds never change) and
        the arrays one call fills in."""
        low, high = self.box.low, self.box.high
        h = np.array([2.0, 2.0, 2.0 * self.c_eps])
        g = np.ones((k, 3), order="F")  # [rows | 1]: the slack's column
        c = np.zeros(3)
        solver = piqp.DenseSolver()
        solver.settings.verbose = False
        solver.settings.max_iter = self.max_iter
        solver.setup(P=np.diag(h), c=c, G=g, h_l=np.zeros(k), h_u=np.full(k, np.inf),
                     x_l=np.array([low[0], low[1], 0.0]), x_u=np.array([high[0], high[1], np.inf]))
        work = _Workspace(solver, h, g, c, np.concatenate([g, _BOUND_ROWS]),
                          np.concatenate([np.zeros(k), (low[0], low[1], 0.0, -high[0], -high[1])]))
        self._solvers[k] = work
        return work


class _Workspace(NamedTuple):
    """One constraint count's PIQP solver and arrays: ``h`` the Hessian's diagonal, ``g`` the
    constraint matrix ``[rows | 1]``, ``c`` the linear cost, ``a``/``b`` the polish's ``A z ≥ b``
    (the bounds as the last rows)."""

    solver: Any
    h: np.ndarray
    g: np.ndarray
    c: np.ndarray
    a: np.ndarray
    b: np.ndarray


# z ≥ [w_min, a_min, 0] and −z[:2] ≥ −[w_max, a_max] (ε has no upper bound)
_BOUND_ROWS = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [-1.0, 0, 0], [0, -1.0, 0]])

@dataclass(frozen=True)
class SafetyFilter:
    """The CBVF-QP shield. Build with :meth:`from_value_functions`; call it every control step.

    Attributes:
        hv_vf: the EV–HV value function (5D relative state).
        post_vf: the EV–post value function (3D relative state).
        k_alpha: gain of ``α(h) = k_α h`` (1/s).
        value_margin: ``δ`` (units of V): the filter keeps ``h = V − δ ≥ 0`` invariant, since
            coarse-grid HJ solutions overrate safety (docs/value_functions.md).
        n_posts: how many nearest posts get a constraint.
        c_eps: weight of ``ε²``.
        max_iter: PIQP's iteration limit (beyond it: the fallback).

    Control bounds are the scenario's ``EV_CONTROL_BOX``; the disturbance bounds
    ``HV_CONTROL_BOX``.

    The filter keeps one PIQP solver and its arrays per constraint count (set up once, then
    updated, see :class:`CBVFQP`); that cache is the only mutable state and does not change
    results. One filter serves one control loop: it is not meant to be called from several
    threads at once.
    """

    hv_vf: Any
    post_vf: Any
    k_alpha: float = DEFAULT_K_ALPHA
    value_margin: float = DEFAULT_VALUE_MARGIN
    k_cubic: float = DEFAULT_K_CUBIC
    n_posts: int = DEFAULT_N_POSTS
    c_eps: float = DEFAULT_C_EPS
    max_iter: int = 250
    _terms: Callable[..., jax.Array] = field(default=None, repr=False, compare=False)
    _qp: CBVFQP = field(default=None, repr=False, compare=False)
    # The same terms as _terms from the native kernel without XLA (None: not built, or the
    # value functions are not on the kernel); see shield.native.FilterTerms.
    _native_terms: Callable[..., np.ndarray] | None = field(default=None, repr=False, compare=False)
    # The posts rarely change between calls: their device copy is kept (keyed by content).
    _posts_on_device: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name, vf in (("hv_vf", self.hv_vf), ("post_vf", self.post_vf)):
            if not callable(getattr(vf, "value_and_grad", None)):
                raise ValueError(f"{name} must have a value_and_grad(x) method")
        if not (math.isfinite(self.k_alpha) and self.k_alpha > 0):
            raise ValueError(f"k_alpha must be a positive finite number (1/s), got {self.k_alpha}")
        if not (math.isfinite(self.c_eps) and self.c_eps > 0):
            raise ValueError(f"c_eps must be a positive finite number, got {self.c_eps}")
        if int(self.n_posts) != self.n_posts or self.n_posts < 0:
            raise ValueError(f"n_posts must be a non-negative integer, got {self.n_posts}")
        if int(self.max_iter) != self.max_iter or self.max_iter < 1:
            raise ValueError(f"max_iter must be a positive integer, got {self.max_iter}")
        if not (math.isfinite(self.value_margin) and self.value_margin >= 0):
            raise ValueError(f"value_margin must be a finite number >= 0, got {self.value_margin}")
        if not (math.isfinite(self.k_cubic) and self.k_cubic >= 0):
            raise ValueError(f"k_cubic must be a finite number >= 0 (1/(s·V²)), got {self.k_cubic}")
        for name, kind in (("k_alpha", float), ("value_margin", float), ("k_cubic", float), ("c_eps", float),
                           ("n_posts", int), ("max_iter", int)):
            object.__setattr__(self, name, kind(getattr(self, name)))
        if self._terms is None:
            object.__setattr__(self, "_terms",
                               jax.jit(_constraint_terms, static_argnames=("n_posts",)))
        if self._native_terms is None and all(isinstance(vf, ValueFunction) for vf in (self.hv_vf, self.post_vf)):
            object.__setattr__(self, "_native_terms", native.filter_terms(
                self.hv_vf, self.post_vf, HV_CONTROL_BOX.low, HV_CONTROL_BOX.high))
        if self._qp is None:
            object.__setattr__(self, "_qp", CBVFQP(float(self.c_eps), EV_CONTROL_BOX,
                                                   int(self.max_iter)))

    @classmethod
    def from_value_functions(cls, vfs: Any, k_alpha: float = DEFAULT_K_ALPHA,
                             n_posts: int = DEFAULT_N_POSTS, c_eps: float = DEFAULT_C_EPS,
                             max_iter: int = 250,
                             value_margin: float = DEFAULT_VALUE_MARGIN,
                             k_cubic: float = DEFAULT_K_CUBIC) -> "SafetyFilter":
        """Filter over ``vfs``, a :class:`shield.value_function.SafetyValueFunctions`
        (attributes ``hv`` and ``post``, each a JAX pytree with ``value_and_grad``)."""
        if not (hasattr(vfs, "hv") and hasattr(vfs, "post")):
            raise ValueError("vfs must have the value functions .hv and .post")
        return cls(vfs.hv, vfs.post, k_alpha, value_margin, k_cubic, n_posts, c_eps, max_iter)

    # -- the control-loop entry point ------------------------------------------------------

    def __call__(self, ego: Any, hvs: Any, posts: Any, u_nom: Any) -> FilterResult:
        """Safe control for ``ego (4,)``, ``hvs (M, 4)``, ``posts (P, 2)`` and ``u_nom (2,)``.

        Raises ValueError for wrongly shaped or non-finite inputs; never raises afterwards.
        """
        t0 = time.perf_counter()
        ego = check_array("ego", ego, (4,))
        hvs = check_array("hvs", hvs, (None, 4))
        posts = check_array("posts", posts, (None, 2))
        u_nom = check_array("u_nom", u_nom, (2,))
        n_hv, n_post = hvs.shape[0], min(self.n_posts, posts.shape[0])
        if n_hv + n_post == 0:
            control = np.minimum(np.maximum(u_nom, _EV_LOW), _EV_HIGH)
            empty = np.zeros(0)
            return FilterResult(control, u_nom, (), (), empty, empty, np.zeros(0, bool), 0.0,
                                _modified(control, u_nom), STATUS_NO_CONSTRAINTS, 0, 0.0, 0.0,
                                0.0, 0.0, time.perf_counter() - t0, False, "")
        try:
            return self._filter(t0, ego, hvs, posts, u_nom, n_hv, n_post)
        except Exception as error:  # the control loop must go on: fall back, say why
            return self._fallback(t0, u_nom, np.full(n_hv + n_post, -np.inf),
                                  np.full((n_hv + n_post, 2), np.nan), np.zeros(n_hv + n_post),
                                  _kinds(n_hv, n_post), _labels(n_hv, np.arange(n_post) * -1 - 1),
                                  f"exception: {type(error).__name__}: {error}", 0.0, 0.0, 0.0,
                                  "FALLBACK", 0)

    def alpha(self, h: np.ndarray) -> np.ndarray:
        """The extended class-K function ``α(h) = k_α h + k_cubic h³`` (units of V per s)."""
        return h * (self.k_alpha + self.k_cubic * h * h)

    def constraints(self, ego: Any, hvs: Any, posts: Any) -> Constraints:
        """The constraints the filter would impose at this state (validated inputs, as
        :meth:`__call__`); for diagnostics, plots and tests."""
        ego = check_array("ego", ego, (4,))
        hvs = check_array("hvs", hvs, (None, 4))
        posts = check_array("posts", posts, (None, 2))
        n_hv, n_post = hvs.shape[0], min(self.n_posts, posts.shape[0])
        terms, labels = self._constraints(ego, hvs, posts, n_hv, n_post)
        return Constraints(_kinds(n_hv, n_post), labels, terms[:, 0], terms[:, 1:3], terms[:, 3])

    def _constraints(self, ego: np.ndarray, hvs: np.ndarray, posts: np.ndarray, n_hv: int,
                     n_post: int) -> tuple[np.ndarray, tuple[str, ...]]:
        """``(K, 4)`` columns ``[V, L_GA V (2), offset]`` (see :class:`Constraints`) and the
        labels; the control loop reads the columns as views of one array."""
        if self._native_terms is not None:
            terms = self._native_terms(ego, hvs, posts, n_post)
        else:
            vehicles = np.empty((1 + n_hv, 4), dtype=np.float32)
            vehicles[0], vehicles[1:] = ego, hvs
            # a copy (np.array): a float64 host view of a JAX buffer would be read-only
            terms = np.array(self._terms(self.hv_vf, self.post_vf, vehicles,
                                         self._device_posts(posts), n_posts=n_post), dtype=float)
        # In place: ``terms`` is this call's own array.
        rows, values = terms[:, 1:3], terms[:, 0]
        # Lie derivatives come from float32 tables: entries below their resolution are noise,
        # and with ε > 0 the multiplier 2 c_ε ε (~1e7) would turn 1e-8 of noise into
        # 0.04 rad/s.
        rows[np.abs(rows) < ROW_NOISE] = 0.0
        terms[:, 3] += self.alpha(values - self.value_margin)
        return terms[:, :4], _labels(n_hv, terms[n_hv:, 4])

    def _device_posts(self, posts: np.ndarray) -> jax.Array:
        key = (posts.shape, posts.tobytes())
        cached = self._posts_on_device.get("posts")
        if cached is None or cached[0] != key:
            cached = (key, jnp.asarray(posts, dtype=jnp.float32))
            self._posts_on_device["posts"] = cached
        return cached[1]

    def _filter(self, t0: float, ego: np.ndarray, hvs: np.ndarray, posts: np.ndarray,
                u_nom: np.ndarray, n_hv: int, n_post: int) -> FilterResult:
        terms, labels = self._constraints(ego, hvs, posts, n_hv, n_post)
        t1 = time.perf_counter()
        kinds = _kinds(n_hv, n_post)
        values, rows, offset = terms[:, 0], terms[:, 1:3], terms[:, 3]
        # the offsets carry α(V): a non-finite value makes them non-finite too
        if not np.isfinite(terms).all():
            return self._fallback(t0, u_nom, values, rows, offset, kinds, labels,
                                  "non-finite value or gradient", t1 - t0, 0.0, 0.0,
                                  STATUS_FALLBACK, 0)

        clipped = np.minimum(np.maximum(u_nom, _EV_LOW), _EV_HIGH)
        margins = rows @ clipped + offset
        if np.minimum.reduce(margins) >= 0.0:  # the sign of a float sum is exact: rows·u ≥ −offset
            t2 = time.perf_counter()
            return self._result(t0, clipped, u_nom, values, rows, offset, 0.0, kinds, labels,
                                STATUS_NOMINAL, 0, t1 - t0, t2 - t1, 0.0, margins=margins)
        rhs = -offset  # constraint form: rows · u + ε ≥ rhs

        t2 = time.perf_counter()
        solution = self._qp.solve(rows, rhs, u_nom)
        if not solution.solved:
            why = (f"PIQP status {solution.status}" if solution.status != "PIQP_SOLVED"
                   else "non-finite solution")
            return self._fallback(t0, u_nom, values, rows, offset, kinds, labels, why,
                                  t1 - t0, t2 - t1, solution.solve_time_s, solution.status,
                                  solution.iterations)
        z = solution.z
        control = np.minimum(np.maximum(z[:2], _EV_LOW), _EV_HIGH)  # exact to ~1e-9 already; make the box exact
        return self._result(t0, control, u_nom, values, rows, offset, max(float(z[2]), 0.0),
                            kinds, labels, solution.status, solution.iterations, t1 - t0,
                            t2 - t1, solution.solve_time_s, polish=solution.polish,
                            polish_time=solution.polish_time_s)

    # -- assembling results ----------------------------------------------------------------

    def _result(self, t0: float, control: np.ndarray, u_nom: np.ndarray, values: np.ndarray,
                rows: np.ndarray, offset: np.ndarray, slack: float, kinds: tuple[str, ...],
                labels: tuple[str, ...], status: str, iterations: int, query: float,
                build: float, solve: float, fallback: bool = False,
                reason: str = "", polish: str = "", polish_time: float = 0.0,
                margins: np.ndarray | None = None) -> FilterResult:
        if fallback:  # inputs may be non-finite here; elsewhere they were checked
            with np.errstate(invalid="ignore"):
                margins = rows @ control + offset
            margins = np.where(np.isfinite(margins), margins, -np.inf)
            values = np.where(np.isfinite(values), values, -np.inf)
        elif margins is None:  # else the caller computed them at this control
            margins = rows @ control + offset
        active = margins + slack <= ACTIVE_TOL
        return FilterResult(control, u_nom, kinds, labels, values, margins, active, float(slack),
                            _modified(control, u_nom), status, iterations, query, build, solve,
                            polish_time, time.perf_counter() - t0, fallback, reason, polish)

    def _fallback(self, t0: float, u_nom: np.ndarray, values: np.ndarray, rows: np.ndarray,
                  offset: np.ndarray, kinds: tuple[str, ...], labels: tuple[str, ...],
                  why: str, query: float, build: float, solve: float, status: str,
                  iterations: int) -> FilterResult:
        control, critical = fallback_control(values, rows, u_nom, _EV_LOW, _EV_HIGH)
        used = labels[critical] if critical >= 0 else "none usable: brake straight"
        with np.errstate(invalid="ignore"):
            margins = rows @ control + offset
        finite = margins[np.isfinite(margins)]
        slack = max(0.0, -float(finite.min())) if finite.size else 0.0
        return self._result(t0, control, u_nom, values, rows, offset, slack, kinds, labels,
                            status, iterations, query, build, solve, True,
                            f"{why}; bang-bang on {used}")


def _modified(control: np.ndarray, u_nom: np.ndarray) -> bool:
    (w, a), (w_nom, a_nom) = control.tolist(), u_nom.tolist()  # two numbers: Python's math
    return abs(w - w_nom) > MODIFIED_TOL or abs(a - a_nom) > MODIFIED_TOL


def _kinds(n_hv: int, n_post: int) -> tuple[str, ...]:
    return ("hv",) * n_hv + ("post",) * n_post


def _labels(n_hv: int, post_index: np.ndarray) -> tuple[str, ...]:
    return _labels_of(n_hv, tuple(post_index.tolist()))


@functools.lru_cache(maxsize=1024)  # a control loop meets the same few labels again and again
def _labels_of(n_hv: int, post_index: tuple[float, ...]) -> tuple[str, ...]:
    posts = tuple(f"post{int(j)}" if j >= 0 else "post?" for j in post_index)
    return tuple(f"hv{i}" for i in range(n_hv)) + posts
