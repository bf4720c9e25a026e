"""The CBVF-QP over ``z = [w, a, ε]`` on PIQP, made exact where PIQP's tolerance is not.

``min ‖u − u_nom‖² + c_ε ε²`` s.t. ``rows · u + ε ≥ rhs``, ``u ∈ box``, ``ε ≥ 0``: the safety
filter's QP (:mod:`shield.filters.cbvf` builds ``rows`` and ``rhs`` from the constraint terms).

The QP is always feasible (ε has no upper bound and the box is not empty), so an answer is
never missing for want of feasibility: where PIQP stops unsolved (its iteration limit, a
numerical failure) the exact small-QP solve of :mod:`shield.filters.small_qp` answers instead.

Each solve sets PIQP up afresh: a reused PIQP solver carries state from one solve to the next
(the same QP's answer differed in its last bits after other QPs, with or without
``preconditioner_reuse_on_update``; tests/test_shield_qp.py), which made an episode depend on
the episodes before it. The setup's cost is in benchmarks/bench_filter.py.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import piqp

from highway_uturn.constants import EV_CONTROL_BOX, ControlBox
from shield.filters.small_qp import exact_minimiser

DEFAULT_C_EPS = 1e8  # spec §4 / paper
# PIQP's answer is polished (made exact, see shield.filters.small_qp) when its ε exceeds this: then
# the 2 c_ε ε term dominates PIQP's relative stopping test and the control can be off.
POLISH_ABOVE_SLACK = 1e-6


# ``QPSolution.polish`` when PIQP did not converge and shield.filters.small_qp's exact solve answered.
POLISH_EXACT = "exact"


@dataclass(frozen=True)
class QPSolution:
    """The QP's answer: ``z = [w, a, ε]`` ``(3,)``, PIQP's status name and iteration count,
    and how the answer was made exact (``polish``: ``"none"`` when PIQP's own answer is
    accurate, ``"kkt"`` or ``"enumeration"`` when PIQP's answer was polished, ``"exact"``
    (:data:`POLISH_EXACT`) when PIQP did not solve and the exact small-QP solve answered,
    ``""`` when nothing gave an answer)."""

    z: np.ndarray
    status: str
    iterations: int
    polish: str = ""
    solve_time_s: float = 0.0  # PIQP's update + solve
    polish_time_s: float = 0.0  # shield.filters.small_qp's exact step

    @property
    def solved(self) -> bool:
        """Whether ``z`` is the QP's minimiser: PIQP solved it, or the exact solve did."""
        return (self.status == "PIQP_SOLVED" or self.polish == POLISH_EXACT) and bool(np.isfinite(self.z).all())

    @property
    def rescued(self) -> bool:
        """Whether PIQP did not solve and the exact small-QP solve gave ``z``."""
        return self.polish == POLISH_EXACT


@dataclass(frozen=True)
class CBVFQP:
    """``min ‖u − u_nom‖² + c_ε ε²`` s.t. ``rows · u + ε ≥ rhs``, ``u ∈ box``, ``ε ≥ 0`` on PIQP.

    The QP over ``z = [w, a, ε]`` is ``½ zᵀ diag(2, 2, 2c_ε) z − 2 u_nomᵀ u``. The arrays are
    kept per constraint count ``K`` (``P`` and the bounds never change); PIQP's dense solver is
    set up afresh for every solve, so that an answer is a function of the QP alone, not of the
    QPs solved before it (module docstring).

    ``c_ε = 1e8`` defeats PIQP's relative stopping test when the QP needs slack (see
    :mod:`shield.filters.small_qp`): when it reports solved with ``ε > POLISH_ABOVE_SLACK``, its
    answer is polished by solving the KKT system of the constraints that
    are active at it and checking the KKT conditions (exact to ~1e-9); if that check fails, an
    exhaustive active-set enumeration gives the exact minimiser. When PIQP does not report
    solved (or its answer is not finite), the exact small-QP solve
    (:func:`shield.filters.small_qp.exact_minimiser`) answers: ``polish == "exact"``, ``status`` still
    PIQP's; only if that finds no minimiser either (numerically impossible data) is the
    solution unsolved (the filter then falls back).
    """

    c_eps: float = DEFAULT_C_EPS
    box: ControlBox = EV_CONTROL_BOX
    max_iter: int = 250  # PIQP's default; the QPs here take 10–60
    # constraint count -> _Workspace: arrays only (every entry a call reads is written first),
    # so the cache never changes an answer
    _solvers: dict = field(default_factory=dict, repr=False, compare=False)

    def reset(self) -> None:
        """Drop the cached arrays (a fresh state; answers never depend on them anyway)."""
        self._solvers.clear()

    def solve(self, rows: np.ndarray, rhs: np.ndarray, u_nom: np.ndarray) -> QPSolution:
        """Solve for constraint rows ``(K, 2)``, right-hand sides ``(K,)`` and ``u_nom (2,)``."""
        k = rows.shape[0]
        rhs = np.ascontiguousarray(rhs, dtype=float)
        work = self._solvers.get(k)
        if work is None:
            work = self._workspace(k)
        # PIQP copies what it is given: the workspace's arrays are reused call after call
        work.g[:, :2] = rows
        np.multiply(u_nom, -2.0, out=work.c[:2])
        work.a[:k] = work.g
        work.b[:k] = rhs
        t0 = time.perf_counter()
        solver = piqp.DenseSolver()  # afresh: a reused solver's answers depend on its history
        solver.settings.verbose = False
        solver.settings.max_iter = self.max_iter
        solver.setup(P=work.p, c=work.c, G=work.g, h_l=rhs, h_u=work.h_u, x_l=work.x_l, x_u=work.x_u)
        status_name = solver.solve().name
        result = solver.result
        z = np.array(result.x, dtype=float)
        iterations = int(result.info.iter)
        t1 = time.perf_counter()
        z_list = z.tolist()  # three numbers: Python's math is cheaper than numpy's here
        if status_name != "PIQP_SOLVED" or not all(map(math.isfinite, z_list)):
            # Not for want of feasibility (module docstring): solve exactly instead, from
            # PIQP's last iterate where it is finite, else from the clipped nominal.
            if not all(map(math.isfinite, z_list)):
                u = np.minimum(np.maximum(np.asarray(u_nom, dtype=float), work.x_l[:2]), work.x_u[:2])
                z = np.array([u[0], u[1], max(0.0, float(np.max(rhs - rows @ u, initial=0.0)))])
            found = exact_minimiser(work.h, work.c, work.a, work.b, z)
            t2 = time.perf_counter()
            if found is None:
                return QPSolution(z, status_name, iterations, "", t1 - t0, t2 - t1)
            return QPSolution(found[0], status_name, iterations, POLISH_EXACT, t1 - t0, t2 - t1)
        if z_list[2] <= POLISH_ABOVE_SLACK:
            # No real slack: every term is O(1) and PIQP's own tolerances hold (docs/shield_filter.md,
            # "Accuracy"); polishing would only cost time.
            return QPSolution(z, status_name, iterations, "none", t1 - t0)
        # The same QP as ½zᵀ diag(h) z + qᵀz s.t. A z ≥ b (work.a, work.b: bounds as rows, the
        # lower bounds, then the finite upper ones: PIQP's order), and PIQP's own active-set
        # guess: multiplier larger than slack. Each attribute of PIQP's result is a fresh array.
        dual = np.concatenate((result.z_l, result.z_bl, result.z_bu[:2]))
        slack = np.concatenate((result.s_l, result.s_bl, result.s_bu[:2]))
        hint = np.flatnonzero(dual > slack)
        found = exact_minimiser(work.h, work.c, work.a, work.b, z, tuple(hint.tolist()))
        if found is None:  # cannot happen for a feasible QP; keep PIQP's answer, say so
            return QPSolution(z, status_name, iterations, "", t1 - t0, time.perf_counter() - t1)
        return QPSolution(found[0], status_name, iterations, found[1], t1 - t0, time.perf_counter() - t1)

    def _workspace(self, k: int) -> "_Workspace":
        """The arrays of a QP with ``k`` constraints (``P`` and the bounds never change; ``g``'s
        rows, ``c[:2]``, ``a[:k]`` and ``b[:k]`` are written by each call)."""
        low, high = self.box.low, self.box.high
        h = np.array([2.0, 2.0, 2.0 * self.c_eps])
        g = np.ones((k, 3), order="F")  # [rows | 1]: the slack's column
        work = _Workspace(h, np.asfortranarray(np.diag(h)), g, np.zeros(3), np.full(k, np.inf),
                          np.array([low[0], low[1], 0.0]), np.array([high[0], high[1], np.inf]),
                          np.concatenate([g, _BOUND_ROWS]),
                          np.concatenate([np.zeros(k), (low[0], low[1], 0.0, -high[0], -high[1])]))
        self._solvers[k] = work
        return work


class _Workspace(NamedTuple):
    """One constraint count's arrays: ``h`` the Hessian's diagonal (``p`` the Hessian), ``g``
    the constraint matrix ``[rows | 1]``, ``c`` the linear cost, ``h_u``/``x_l``/``x_u`` PIQP's
    other bounds, ``a``/``b`` the exact solves' ``A z ≥ b`` (the bounds as the last rows)."""

    h: np.ndarray
    p: np.ndarray
    g: np.ndarray
    c: np.ndarray
    h_u: np.ndarray
    x_l: np.ndarray
    x_u: np.ndarray
    a: np.ndarray
    b: np.ndarray


# z ≥ [w_min, a_min, 0] and −z[:2] ≥ −[w_max, a_max] (ε has no upper bound)
_BOUND_ROWS = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [-1.0, 0, 0], [0, -1.0, 0]])
