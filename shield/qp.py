"""The CBVF-QP over ``z = [w, a, ε]`` on PIQP, made exact where PIQP's tolerance is not.

``min ‖u − u_nom‖² + c_ε ε²`` s.t. ``rows · u + ε ≥ rhs``, ``u ∈ box``, ``ε ≥ 0``: the safety
filter's QP (:mod:`shield.filter` builds ``rows`` and ``rhs`` from the constraint terms).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import piqp

from highway_uturn.constants import EV_CONTROL_BOX, ControlBox
from shield.small_qp import exact_minimiser

DEFAULT_C_EPS = 1e8  # spec §4 / paper
# PIQP's answer is polished (made exact, see shield.small_qp) when its ε exceeds this: then
# the 2 c_ε ε term dominates PIQP's relative stopping test and the control can be off.
POLISH_ABOVE_SLACK = 1e-6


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
    polish_time_s: float = 0.0  # shield.small_qp's exact step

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
            # No real slack: every term is O(1) and PIQP's own tolerances hold (docs/shield_filter.md,
            # "Accuracy"); polishing would only cost time.
            return QPSolution(z, status_name, iterations, "none", t1 - t0)
        # The same QP as ½zᵀ diag(h) z + qᵀz s.t. A z ≥ b, bounds as rows (the lower bounds,
        # then the finite upper ones: PIQP's order), and PIQP's own active-set guess:
        # multiplier larger than slack. Each attribute of PIQP's result is a fresh array.
        work.a[:k] = work.g
        work.b[:k] = rhs
        dual = np.concatenate((result.z_l, result.z_bl, result.z_bu[:2]))
        slack = np.concatenate((result.s_l, result.s_bl, result.s_bu[:2]))
        hint = np.flatnonzero(dual > slack)
        found = exact_minimiser(work.h, work.c, work.a, work.b, z, tuple(hint.tolist()))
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
