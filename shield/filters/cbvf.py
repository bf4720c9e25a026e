"""The CBVF-QP safety filter (paper §III-C, eq. ``safety_filter_qp``; spec §4) on PIQP.

Given the EV state, the HV states, the post positions and the planner's nominal control
``u_nom = [w, a]``, the filter returns the minimally modified safe control::

    min_{u, ε}  ‖u − u_nom‖² + c_ε ε²
    s.t.        L_GA V_i · u ≥ −L_f0 V_i − α(V_i − δ) − min_{u_h ∈ U_h} L_GB V_i · u_h − ε
                u ∈ U (EV box),  ε ≥ 0

with ``α(h) = k_α h + k_cubic h³``, the value margin ``δ``, and one constraint per HV (EV–HV
game) and per each of the ``n_posts`` nearest posts (EV–post game, no disturbance term).
The constraint terms come from :func:`shield.filters.constraints.constraint_terms` (one jitted call
and one host copy per control step), the QP from :class:`shield.filters.qp.CBVFQP`.

If the (box-clipped) nominal control already satisfies every constraint with ``ε = 0`` it is
the QP's exact minimiser, and the solver is skipped (status ``"NOMINAL_FEASIBLE"``). The QP
is always feasible (ε is unbounded above): where PIQP does not report solved (its iteration
limit), the exact small-QP solve of :mod:`shield.filters.small_qp` answers (``polish == "exact"``,
``status`` PIQP's). Only where that finds no minimiser either, or a value or gradient is
non-finite, or anything raises, does the filter fall back to the bang-bang control that
maximises the worst-case ``V̇`` of the most critical constraint (:func:`fallback_control`);
it never raises and never returns NaN inside the control loop.
Wrongly shaped or non-finite *inputs* raise ``ValueError`` at the API boundary.

Units: states ``[px, py, θ, v]`` (m, m, rad, m/s), controls ``[w, a]`` (rad/s, m/s²),
``k_α`` in 1/s, ``k_cubic`` in 1/(s·V²), values in the value function's units (m for the
footprint failure set). Tuning and timing: docs/shield_filter.md.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from highway_uturn.constants import EV_CONTROL_BOX
from highway_uturn.geometry import nearest_segment_points
from shield.filters.base import ShieldResult, intervened
from shield.filters.constraints import constraint_terms, critical_constraint
from shield.values.control import box_maximiser
from shield.values.games import hv_game
from shield.filters.qp import CBVFQP, DEFAULT_C_EPS
from shield.validation import check_array

# α(h) = k_α h + k_cubic h³ (ours). k_α (1/s) is the linear gain near the boundary; the cubic
# term releases the filter far from it, where V (a clearance in metres) is large, so that an
# HV passing in the other lane does not stall the EV. CONSERVATIVE_K_CUBIC restores a nearly
# linear α, which also saves a reckless nominal in front of a worst-case HV at the price of
# stalls (sweep and measurements: docs/shield_filter.md).
DEFAULT_K_ALPHA = 0.5
DEFAULT_K_CUBIC = 1.0
CONSERVATIVE_K_CUBIC = 0.1
DEFAULT_N_POSTS = 3  # spec §4
DEFAULT_MAX_ITER = 250  # PIQP's default; the filter's QPs take far fewer

# A constraint counts as active when its slack at the returned control, ε included, is
# below this (in V/s); PIQP's own tolerance is 1e-8.
ACTIVE_TOL = 1e-6
# |u − u_nom| above this (per component) means the filter changed the control.
MODIFIED_TOL = 1e-7
# |L_GA V| entries below this are float32 noise and are zeroed (V/s per control unit): with
# ε > 0 the multiplier 2 c_ε ε would turn that noise into a visible control change.
ROW_NOISE = 1e-6

# The EV box as arrays, built once: ControlBox.low/.high build a new array on every access.
_EV_LOW, _EV_HIGH = EV_CONTROL_BOX.low, EV_CONTROL_BOX.high
_EV_LOW.flags.writeable = _EV_HIGH.flags.writeable = False

STATUS_NOMINAL = "NOMINAL_FEASIBLE"
STATUS_NO_CONSTRAINTS = "NO_CONSTRAINTS"
STATUS_FALLBACK = "FALLBACK"


@dataclass(frozen=True)
class FilterTimings:
    """Where one call's wall time went (s): ``query`` the input checks and the constraint
    terms, ``build`` the nominal check and the QP's arrays, ``solve`` PIQP's update and solve,
    ``polish`` making PIQP's answer exact, ``total`` the whole call."""

    query: float = 0.0
    build: float = 0.0
    solve: float = 0.0
    polish: float = 0.0
    total: float = 0.0


@dataclass(frozen=True)
class Constraints:
    """The filter's constraints ``rows · u ≥ −offsets − ε`` at one state, HVs first.

    Attributes:
        kinds: per constraint ``"hv"`` or ``"post"``.
        labels: per constraint ``"hv<i>"`` (row of ``hvs``) or ``"post<j>"`` (row of ``posts``).
        values: ``(K,)`` ``V`` at the relative states (−inf where non-finite, in a fallback).
        rows: ``(K, 2)`` ``L_GA V`` (V/s per unit of ``w`` and ``a``).
        offsets: ``(K,)`` ``L_f0 V + α(V − δ) + min_{u_h} L_GB V · u_h`` (V/s).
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
class FilterResult:
    """What one call of the safety filter returned.

    Attributes:
        control: ``(2,)`` safe control ``[w, a]`` inside the EV box; never NaN.
        nominal: ``(2,)`` the nominal control as given.
        constraints: the constraints at this state (:class:`Constraints`).
        margins: ``(K,)`` slack of each constraint at ``control`` *without* ε (V/s): ``≥ 0``
            means it holds on its own, negative that it holds only thanks to ε (or not at all,
            in the fallback); −inf where non-finite.
        active: ``(K,)`` whether the constraint is tight at ``control``.
        slack: ``ε`` of the QP; in the fallback, the smallest ε that would make ``control``
            feasible (``max(0, −min margin)``).
        status: PIQP's status name (e.g. ``"PIQP_SOLVED"``), ``"NOMINAL_FEASIBLE"``,
            ``"NO_CONSTRAINTS"`` or ``"FALLBACK"`` when nothing was solved.
        iterations: PIQP iterations (0 when it was not called).
        polish: how PIQP's answer was made exact: ``"none"`` (no slack: accurate as is),
            ``"kkt"``, ``"enumeration"`` (:mod:`shield.filters.small_qp`), ``"exact"`` (PIQP did not
            solve; :mod:`shield.filters.small_qp`'s exact solve answered) or ``""`` (no QP answer used).
        reason: why the fallback was used (``""`` when it was not).
        timings: :class:`FilterTimings`.
    """

    control: np.ndarray
    nominal: np.ndarray
    constraints: Constraints
    margins: np.ndarray
    active: np.ndarray
    slack: float
    status: str
    iterations: int = 0
    polish: str = ""
    reason: str = ""
    timings: FilterTimings = FilterTimings()

    @property
    def kinds(self) -> tuple[str, ...]:
        return self.constraints.kinds

    @property
    def labels(self) -> tuple[str, ...]:
        return self.constraints.labels

    @property
    def values(self) -> np.ndarray:
        return self.constraints.values

    @property
    def fallback_used(self) -> bool:
        """Whether the bang-bang fallback produced ``control``."""
        return bool(self.reason)

    @property
    def modified(self) -> bool:
        """Whether ``control`` differs from ``nominal``."""
        (w, a), (w_nom, a_nom) = self.control.tolist(), self.nominal.tolist()
        return abs(w - w_nom) > MODIFIED_TOL or abs(a - a_nom) > MODIFIED_TOL

    @property
    def min_value(self) -> float:
        """Smallest value over all constraints (+inf when there are none)."""
        values = self.constraints.values
        return float(values.min()) if values.size else math.inf


def fallback_control(values: np.ndarray, rows: np.ndarray, u_nom: np.ndarray) -> tuple[np.ndarray, int]:
    """Bang-bang control maximising the worst-case ``V̇`` of the most critical constraint.

    The most critical constraint is the one with the lowest value among those whose value and
    Lie derivative ``rows (K, 2)`` are finite (:func:`shield.filters.constraints.critical_constraint`);
    its HJ-optimal control is :func:`shield.values.control.box_maximiser` of ``L_GA V``, keeping the
    clipped nominal where the value is insensitive. With no usable constraint the EV brakes
    straight (``w = 0``, ``a = a_min``), the safest control without information.

    Returns the control ``(2,)`` and the index of the constraint used (−1 for braking).
    """
    _, g, critical = critical_constraint(values, rows, xp=np)
    if critical < 0:
        return np.array([np.clip(0.0, _EV_LOW[0], _EV_HIGH[0]), _EV_LOW[1]]), -1
    control = box_maximiser(g, _EV_LOW, _EV_HIGH, keep=np.nan_to_num(u_nom), xp=np)
    return control, int(critical)


def _packed_terms(hv_vf: Any, post_vf: Any, vehicles: jax.Array, posts: jax.Array, n_posts: int) -> jax.Array:
    """:func:`constraint_terms` at ``vehicles[0]`` (the EV) against ``vehicles[1:]`` (the HVs)
    as one ``(K, 5)`` array ``[V, L_GA V (2), drift, post row]``, so that a call moves one
    buffer each way (``post row`` is −1 for HVs)."""
    terms = constraint_terms(hv_vf, post_vf, vehicles[0], vehicles[1:], posts, n_posts)
    rows = jnp.concatenate([jnp.full(vehicles.shape[0] - 1, -1, jnp.int32), terms.post_index])
    return jnp.column_stack([terms.values, terms.lga, terms.drift, rows.astype(terms.values.dtype)])


_jitted_terms = jax.jit(_packed_terms, static_argnames=("n_posts",))


@dataclass(frozen=True, kw_only=True)
class SafetyFilter:
    """The CBVF-QP shield. Build with :meth:`from_value_functions`; call it every control step.

    Attributes:
        hv_vf: the EV–HV value function (with ``value_and_grad``).
        post_vf: the EV–post value function.
        k_alpha: linear gain of ``α(h) = k_α h + k_cubic h³`` (1/s).
        k_cubic: cubic gain of ``α`` (1/(s·V²)); 0 makes ``α`` linear.
        value_margin: ``δ`` (units of V): the filter keeps ``h = V − δ ≥ 0`` invariant; ``None``
            (default): the HV game's own (:mod:`shield.values.games`: 0 for the paper's game, the
            measured margin for the lane game).
        post_value_margin: ``δ`` of the post constraints; ``None`` (default): ``value_margin``.
            A post neither moves nor plays, so its value errs only by the post game's
            discretisation, which the HV game's measured margin overstates (docs/planners.md,
            "Behind the lane certificate").
        n_posts: how many nearest posts get a constraint.
        c_eps: weight of ``ε²``.
        max_iter: PIQP's iteration limit (beyond it: the exact small-QP solve answers).

    Control bounds are the scenario's ``EV_CONTROL_BOX``; the disturbance bounds
    ``HV_CONTROL_BOX``. The filter keeps the QP's arrays per constraint count and the posts'
    device copy; neither changes a result (PIQP is set up afresh for every solve, see
    :mod:`shield.filters.qp`), so a call's answer is a function of its inputs alone, whatever was
    filtered before. :meth:`reset` drops them (a new episode). One filter serves one control
    loop: it is not meant to be called from several threads at once.
    """

    hv_vf: Any
    post_vf: Any
    k_alpha: float = DEFAULT_K_ALPHA
    k_cubic: float = DEFAULT_K_CUBIC
    value_margin: float | None = None
    post_value_margin: float | None = None
    n_posts: int = DEFAULT_N_POSTS
    c_eps: float = DEFAULT_C_EPS
    max_iter: int = DEFAULT_MAX_ITER
    _qp: CBVFQP = field(init=False, repr=False, compare=False)
    _posts_on_device: dict = field(init=False, default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name, vf in (("hv_vf", self.hv_vf), ("post_vf", self.post_vf)):
            if not callable(getattr(vf, "value_and_grad", None)):
                raise ValueError(f"{name} must have a value_and_grad(x) method")
        if self.value_margin is None:
            object.__setattr__(self, "value_margin", hv_game(self.hv_vf).value_margin)
        if self.post_value_margin is None:
            object.__setattr__(self, "post_value_margin", self.value_margin)
        checks: tuple[tuple[str, type, Callable[[float], bool], str], ...] = (
            ("k_alpha", float, lambda x: math.isfinite(x) and x > 0, "a positive finite number (1/s)"),
            ("k_cubic", float, lambda x: math.isfinite(x) and x >= 0, "a finite number >= 0 (1/(s·V²))"),
            ("value_margin", float, lambda x: math.isfinite(x) and x >= 0, "a finite number >= 0"),
            ("post_value_margin", float, lambda x: math.isfinite(x) and x >= 0, "a finite number >= 0"),
            ("c_eps", float, lambda x: math.isfinite(x) and x > 0, "a positive finite number"),
            ("n_posts", int, lambda x: x >= 0, "a non-negative integer"),
            ("max_iter", int, lambda x: x >= 1, "a positive integer"),
        )
        for name, kind, valid, wanted in checks:
            value = getattr(self, name)
            if isinstance(value, bool) or (kind is int and int(value) != value) or not valid(value):
                raise ValueError(f"{name} must be {wanted}, got {value!r}")
            object.__setattr__(self, name, kind(value))
        object.__setattr__(self, "_qp", CBVFQP(c_eps=self.c_eps, box=EV_CONTROL_BOX, max_iter=self.max_iter))

    @classmethod
    def from_value_functions(cls, vfs: Any, **options: Any) -> "SafetyFilter":
        """Filter over ``vfs`` (attributes ``hv`` and ``post``, e.g.
        :class:`shield.values.value_function.SafetyValueFunctions`); ``options`` are the other fields
        (``k_alpha``, ``k_cubic``, ``value_margin``, ``post_value_margin``, ``n_posts``, ``c_eps``,
        ``max_iter``)."""
        if not (hasattr(vfs, "hv") and hasattr(vfs, "post")):
            raise ValueError("vfs must have the value functions .hv and .post")
        return cls(hv_vf=vfs.hv, post_vf=vfs.post, **options)

    def reset(self) -> None:
        """Start an episode from a fresh filter's state: drop the QP's arrays and the posts'
        device copy (the shield protocol's ``reset``; no answer depends on them)."""
        self._qp.reset()
        self._posts_on_device.clear()

    def alpha(self, h: np.ndarray) -> np.ndarray:
        """The extended class-K function ``α(h) = k_α h + k_cubic h³`` (units of V per s)."""
        return h * (self.k_alpha + self.k_cubic * h * h)

    # -- the control-loop entry point ------------------------------------------------------

    def __call__(self, ego: Any, hvs: Any, posts: Any, u_nom: Any, divider: Any = None) -> ShieldResult:
        """:meth:`filter` as a :class:`shield.filters.base.Shield`: the QP's record is the result's
        ``details``; the control is certified when every constraint holds without slack, by
        the smallest margin (V/s; +inf with no constraint)."""
        result = self.filter(ego, hvs, posts, u_nom, divider)
        slack = float(result.margins.min()) if result.margins.size else math.inf
        source = "fallback" if result.fallback_used else ("qp" if result.modified else "nominal")
        return ShieldResult(result.control, result.nominal, intervened(result.control, result.nominal),
                            not result.fallback_used and slack >= 0, slack, source, result)

    def filter(self, ego: Any, hvs: Any, posts: Any, u_nom: Any, divider: Any = None) -> FilterResult:
        """Safe control for ``ego (4,)``, ``hvs (M, 4)``, ``posts (P, 2)`` and ``u_nom (2,)``.
        Each wall of ``divider (W, 2, 2)`` counts as a post at its point nearest the EV (the post
        game's value of the nearest point; the paper has no walls).

        Raises ValueError for wrongly shaped or non-finite inputs; never raises afterwards.
        """
        t0 = time.perf_counter()
        ego, hvs, posts = _checked_world(ego, hvs, posts)
        if divider is not None and np.size(divider):
            posts = np.concatenate([posts, nearest_wall_points(ego, divider)])
        u_nom = check_array("u_nom", u_nom, (2,))
        n_hv, n_post = hvs.shape[0], min(self.n_posts, posts.shape[0])
        if n_hv + n_post == 0:
            control = np.minimum(np.maximum(u_nom, _EV_LOW), _EV_HIGH)
            return FilterResult(control, u_nom, _no_constraints(), np.zeros(0), np.zeros(0, bool), 0.0,
                                STATUS_NO_CONSTRAINTS, timings=FilterTimings(total=time.perf_counter() - t0))
        try:
            return self._filter(t0, ego, hvs, posts, u_nom, n_post)
        except Exception as error:  # the control loop must go on: fall back, say why
            k = n_hv + n_post
            unknown = Constraints(_kinds(n_hv, n_post), _labels(n_hv, (-1.0,) * n_post), np.full(k, -np.inf),
                                  np.full((k, 2), np.nan), np.zeros(k))
            return self._fallback(t0, u_nom, unknown, f"exception: {type(error).__name__}: {error}",
                                  FilterTimings(), "FALLBACK", 0)

    def margins(self, n_hv: int, n_post: int) -> np.ndarray:
        """``δ`` of each constraint ``(n_hv + n_post,)``: the HVs first, then the posts."""
        return np.concatenate([np.full(n_hv, self.value_margin), np.full(n_post, self.post_value_margin)])

    def constraints(self, ego: Any, hvs: Any, posts: Any) -> Constraints:
        """The constraints the filter would impose at this state (inputs validated as in
        :meth:`__call__`); for diagnostics, plots and tests."""
        ego, hvs, posts = _checked_world(ego, hvs, posts)
        return self._constraints(ego, hvs, posts, min(self.n_posts, posts.shape[0]))

    def _constraints(self, ego: np.ndarray, hvs: np.ndarray, posts: np.ndarray, n_post: int) -> Constraints:
        vehicles = np.empty((1 + hvs.shape[0], 4), dtype=np.float32)
        vehicles[0], vehicles[1:] = ego, hvs
        # a copy (np.array): a float64 host view of a JAX buffer would be read-only
        terms = np.array(_jitted_terms(self.hv_vf, self.post_vf, vehicles, self._device_posts(posts),
                                       n_posts=n_post), dtype=float)
        values, rows, offsets = terms[:, 0], terms[:, 1:3], terms[:, 3]
        rows[np.abs(rows) < ROW_NOISE] = 0.0  # in place: ``terms`` is this call's own array
        n_hv = hvs.shape[0]
        offsets += self.alpha(values - self.margins(n_hv, n_post))
        return Constraints(_kinds(n_hv, n_post), _labels(n_hv, tuple(terms[n_hv:, 4].tolist())),
                           values, rows, offsets)

    def _device_posts(self, posts: np.ndarray) -> jax.Array:
        """The posts' device copy, kept while they stay the same (they rarely change)."""
        key = (posts.shape, posts.tobytes())
        cached = self._posts_on_device.get("posts")
        if cached is None or cached[0] != key:
            cached = (key, jnp.asarray(posts, dtype=jnp.float32))
            self._posts_on_device["posts"] = cached
        return cached[1]

    def _filter(self, t0: float, ego: np.ndarray, hvs: np.ndarray, posts: np.ndarray, u_nom: np.ndarray,
                n_post: int) -> FilterResult:
        constraints = self._constraints(ego, hvs, posts, n_post)
        t1 = time.perf_counter()
        rows, offsets = constraints.rows, constraints.offsets
        # the offsets carry α(V): a non-finite value makes them non-finite too
        if not (np.isfinite(offsets).all() and np.isfinite(rows).all()):
            return self._fallback(t0, u_nom, constraints, "non-finite value or gradient",
                                  FilterTimings(query=t1 - t0), STATUS_FALLBACK, 0)
        clipped = np.minimum(np.maximum(u_nom, _EV_LOW), _EV_HIGH)
        margins = rows @ clipped + offsets
        if np.minimum.reduce(margins) >= 0.0:  # the sign of a float sum is exact: rows·u ≥ −offset
            timings = FilterTimings(query=t1 - t0, build=time.perf_counter() - t1)
            return self._result(t0, clipped, u_nom, constraints, margins, 0.0, STATUS_NOMINAL, 0, "", timings)
        t2 = time.perf_counter()
        solution = self._qp.solve(rows, -offsets, u_nom)  # rows · u + ε ≥ −offsets
        timings = FilterTimings(query=t1 - t0, build=t2 - t1, solve=solution.solve_time_s,
                                polish=solution.polish_time_s)
        if not solution.solved:  # PIQP and the exact solve both failed
            why = (f"PIQP status {solution.status}" if solution.status != "PIQP_SOLVED"
                   else "non-finite solution") + "; the exact solve found no minimiser"
            return self._fallback(t0, u_nom, constraints, why, timings, solution.status, solution.iterations)
        z = solution.z
        control = np.minimum(np.maximum(z[:2], _EV_LOW), _EV_HIGH)  # exact to ~1e-9 already; make the box exact
        return self._result(t0, control, u_nom, constraints, rows @ control + offsets, max(float(z[2]), 0.0),
                            solution.status, solution.iterations, solution.polish, timings)

    # -- assembling results ----------------------------------------------------------------

    @staticmethod
    def _result(t0: float, control: np.ndarray, u_nom: np.ndarray, constraints: Constraints,
                margins: np.ndarray, slack: float, status: str, iterations: int, polish: str,
                timings: FilterTimings, reason: str = "") -> FilterResult:
        timings = FilterTimings(timings.query, timings.build, timings.solve, timings.polish,
                                time.perf_counter() - t0)
        return FilterResult(control, u_nom, constraints, margins, margins + slack <= ACTIVE_TOL, float(slack),
                            status, iterations, polish, reason, timings)

    def _fallback(self, t0: float, u_nom: np.ndarray, constraints: Constraints, why: str,
                  timings: FilterTimings, status: str, iterations: int) -> FilterResult:
        control, critical = fallback_control(constraints.values, constraints.rows, u_nom)
        used = constraints.labels[critical] if critical >= 0 else "none usable: brake straight"
        with np.errstate(invalid="ignore"):
            margins = constraints.margins(control)
        margins = np.where(np.isfinite(margins), margins, -np.inf)
        finite = margins[np.isfinite(margins)]
        slack = max(0.0, -float(finite.min())) if finite.size else 0.0
        values = constraints.values
        shown = Constraints(constraints.kinds, constraints.labels, np.where(np.isfinite(values), values, -np.inf),
                            constraints.rows, constraints.offsets)
        return self._result(t0, control, u_nom, shown, margins, slack, status, iterations, "", timings,
                            reason=f"{why}; bang-bang on {used}")


def nearest_wall_points(ego: np.ndarray, divider: Any) -> np.ndarray:
    """``(W, 2)``: the point of each wall of ``divider (W, 2, 2)`` nearest the EV's centre."""
    walls = np.asarray(divider, dtype=float).reshape(-1, 2, 2)
    return np.stack(nearest_segment_points(np.asarray(ego[0]), np.asarray(ego[1]), walls), axis=-1)


def _checked_world(ego: Any, hvs: Any, posts: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return (check_array("ego", ego, (4,)), check_array("hvs", hvs, (None, 4)),
            check_array("posts", posts, (None, 2)))


def _no_constraints() -> Constraints:
    return Constraints((), (), np.zeros(0), np.zeros((0, 2)), np.zeros(0))


def _kinds(n_hv: int, n_post: int) -> tuple[str, ...]:
    return ("hv",) * n_hv + ("post",) * n_post


@functools.lru_cache(maxsize=1024)  # a control loop meets the same few labels again and again
def _labels(n_hv: int, post_rows: tuple[float, ...]) -> tuple[str, ...]:
    posts = tuple(f"post{int(j)}" if j >= 0 else "post?" for j in post_rows)
    return tuple(f"hv{i}" for i in range(n_hv)) + posts
