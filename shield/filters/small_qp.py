"""Exact solution of tiny strictly convex QPs by active sets: the CBVF-QP's polish and check.

Problems here are ``min ½ zᵀ diag(h) z + qᵀ z`` s.t. ``A z ≥ b`` (bounds included as rows of
``A``), with a handful of variables and constraints. For a strictly convex QP a point is the
minimiser iff it solves the equality-constrained QP of some set of constraints ``S`` and
satisfies the KKT conditions: primal feasibility and multipliers ``λ_S ≥ 0``.

Why this exists: PIQP's stopping test is relative to the largest term of the problem, and
with the CBVF-QP's weight ``c_ε = 1e8`` that term is ``2 c_ε ε``. When the QP needs slack,
PIQP stops with the control off by up to about 1 rad/s or m/s² in directions the ε term does
not see (measured on random instances; tighter or absolute tolerances make it fail instead).
Its answer still identifies the active constraints, so :func:`polish` solves the KKT system of
the constraints that are nearly active at PIQP's point, checks it, and, if no such set passes,
:func:`solve_by_enumeration` finds the exact minimiser over all sets of at most ``n``
constraints (a few milliseconds for the filter's sizes; the rare path).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

# Primal feasibility tolerance, relative to the size of each constraint's terms.
FEASIBILITY_TOL = 1e-9
# Multipliers may be this negative (relative to their natural scale) and count as ≥ 0.
DUAL_TOL = 1e-7
# Tiers of "nearly active" at the guess, relative to the constraint's scale.
_NEAR_ACTIVE_TIERS = (1e-6, 1e-3, 1e-1)
_MAX_NEAR_ACTIVE = 6


@dataclass(frozen=True)
class KKTPoint:
    """A verified minimiser ``z`` with its active set and multipliers."""

    z: np.ndarray
    active: tuple[int, ...]
    multipliers: np.ndarray


def _gauss_solve(m: list[list[float]], r: list[float]) -> list[float] | None:
    """Solve a tiny dense system by Gaussian elimination with partial pivoting (pure Python:
    for k ≤ 3 it is cheaper than ``np.linalg.solve``'s call overhead)."""
    k = len(r)
    m = [row[:] + [r[i]] for i, row in enumerate(m)]
    size = max((abs(x) for row in m for x in row[:k]), default=0.0)
    if size == 0.0:
        return None
    for col in range(k):
        pivot = max(range(col, k), key=lambda i: abs(m[i][col]))
        if abs(m[pivot][col]) <= 1e-13 * size:
            return None
        m[col], m[pivot] = m[pivot], m[col]
        for i in range(col + 1, k):
            f = m[i][col] / m[col][col]
            if f:
                for j in range(col, k + 1):
                    m[i][j] -= f * m[col][j]
    x = [0.0] * k
    for i in range(k - 1, -1, -1):
        x[i] = (m[i][k] - sum(m[i][j] * x[j] for j in range(i + 1, k))) / m[i][i]
    return x


def _rref(rows: list[list[float]], rhs: list[float]) -> tuple[list[list[float]], list[float], list[int]] | None:
    """Reduced row echelon form with complete pivoting; ``None`` if the rows are dependent.

    Returns the reduced rows, right-hand sides and the pivot column of each row.
    """
    k, n = len(rows), len(rows[0]) if rows else 0
    m = [row[:] for row in rows]
    r = rhs[:]
    size = max((abs(x) for row in m for x in row), default=0.0)
    pivots: list[int] = []
    for i in range(k):
        # largest remaining entry among rows i.. and non-pivot columns
        best, bi, bj = 0.0, -1, -1
        for ii in range(i, k):
            for j in range(n):
                if j not in pivots and abs(m[ii][j]) > best:
                    best, bi, bj = abs(m[ii][j]), ii, j
        if best <= 1e-12 * size:
            return None
        m[i], m[bi], r[i], r[bi] = m[bi], m[i], r[bi], r[i]
        p = m[i][bj]
        m[i] = [x / p for x in m[i]]
        r[i] /= p
        for ii in range(k):
            if ii != i and m[ii][bj] != 0.0:
                f = m[ii][bj]
                m[ii] = [x - f * y for x, y in zip(m[ii], m[i])]
                r[ii] -= f * r[i]
        pivots.append(bj)
    return m, r, pivots


def equality_qp(h: np.ndarray, q: np.ndarray, a_s: np.ndarray,
                b_s: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Minimiser and multipliers of ``½ zᵀ diag(h) z + qᵀ z`` s.t. ``a_s z = b_s``.

    Null-space method, so that the primal answer never comes out of a cancellation of the
    huge multipliers (``λ ≈ 2 c_ε ε ≈ 1e8``) the slack weight makes: ``z = z_p + N y`` with a
    particular solution and a null basis from the reduced row echelon form, ``y`` from the
    reduced Hessian, then ``λ`` from ``a_sᵀ λ = diag(h) z + q`` (normal equations). Pure
    Python: for these sizes it is much faster than numpy's per-call overhead. ``None`` if
    the set is (numerically) dependent.
    """
    hv, qv = h.tolist(), q.tolist()
    n, k = len(hv), int(b_s.size)
    if k > n:
        return None
    if k:
        reduced = _rref(a_s.tolist(), b_s.tolist())
        if reduced is None:
            return None
        m, r, pivots = reduced
    else:
        m, r, pivots = [], [], []
    free = [j for j in range(n) if j not in pivots]
    zp = [0.0] * n
    for i, j in enumerate(pivots):
        zp[j] = r[i]
    basis = []  # one null vector per free column: e_f − Σ_i m[i][f] e_{pivot_i}
    for f in free:
        v = [0.0] * n
        v[f] = 1.0
        for i, j in enumerate(pivots):
            v[j] = -m[i][f]
        basis.append(v)
    z = zp[:]
    if basis:
        grad_p = [hv[j] * zp[j] + qv[j] for j in range(n)]
        red = [[sum(u[j] * hv[j] * v[j] for j in range(n)) for v in basis] for u in basis]
        rhs = [-sum(u[j] * grad_p[j] for j in range(n)) for u in basis]
        y = _gauss_solve(red, rhs)
        if y is None:
            return None
        for c, v in enumerate(basis):
            for j in range(n):
                z[j] += y[c] * v[j]
    lam: list[float] = []
    if k:
        rows = a_s.tolist()
        grad = [hv[j] * z[j] + qv[j] for j in range(n)]
        gram = [[sum(ri[j] * rl[j] for j in range(n)) for rl in rows] for ri in rows]
        lam = _gauss_solve(gram, [sum(ri[j] * grad[j] for j in range(n)) for ri in rows])
        if lam is None:
            return None
    z_out, lam_out = np.array(z, dtype=float), np.array(lam, dtype=float)
    if not (np.all(np.isfinite(z_out)) and np.all(np.isfinite(lam_out))):
        return None
    return z_out, lam_out


def _scale(a: np.ndarray, b: np.ndarray, z: np.ndarray) -> np.ndarray:
    return 1.0 + np.abs(b) + np.abs(a) @ np.abs(z)


def _verified(h, q, a, b, subset: tuple[int, ...]) -> KKTPoint | None:
    index = list(subset)
    solved = equality_qp(h, q, a[index], b[index])
    if solved is None:
        return None
    z, lam = solved
    if np.any(b - a @ z > FEASIBILITY_TOL * _scale(a, b, z)):
        return None
    if lam.size:
        # A multiplier's natural size is that of the stationarity terms it balances, of the
        # variables its row touches (the most sensitive one): not that of the other
        # multipliers, which c_ε makes ~1e8.
        a_s = np.abs(a[index])
        terms = 1.0 + np.abs(h * z) + np.abs(q)
        with np.errstate(divide="ignore"):
            scale = np.min(np.where(a_s > 0, terms / a_s, np.inf), axis=1)
        if np.any(lam < -DUAL_TOL * scale):
            return None
    return KKTPoint(z, subset, lam)


def _independent(a_s: np.ndarray) -> bool:
    return a_s.shape[0] == 0 or np.linalg.matrix_rank(a_s) == a_s.shape[0]


def polish(h: np.ndarray, q: np.ndarray, a: np.ndarray, b: np.ndarray, guess: np.ndarray,
           hint: tuple[int, ...] | None = None) -> KKTPoint | None:
    """Exact minimiser from the constraints active at ``guess``, or ``None``.

    Tries first ``hint`` (e.g. the interior-point solver's own guess: multiplier larger than
    slack), then, for growing tolerance tiers, every subset (at most ``n`` constraints,
    largest first) of the constraints nearly active at ``guess``; returns the first set whose
    equality-constrained minimiser passes the KKT check, which makes it the unique minimiser.
    """
    n = h.size
    tried: set[tuple[int, ...]] = set()
    if hint is not None and len(hint) <= n:
        tried.add(tuple(hint))
        point = _verified(h, q, a, b, tuple(hint))
        if point is not None:
            return point
    residual = (a @ guess - b) / _scale(a, b, guess)
    for tier in _NEAR_ACTIVE_TIERS:
        near = tuple(int(i) for i in np.flatnonzero(residual <= tier))
        if len(near) > _MAX_NEAR_ACTIVE:
            return None
        for k in range(min(n, len(near)), -1, -1):
            for subset in itertools.combinations(near, k):
                if subset in tried:
                    continue
                tried.add(subset)
                point = _verified(h, q, a, b, subset)
                if point is not None:
                    return point
    return None


def solve_by_enumeration(h: np.ndarray, q: np.ndarray, a: np.ndarray,
                         b: np.ndarray) -> KKTPoint | None:
    """Exact minimiser by trying every independent set of at most ``n`` constraints.

    ``None`` only if the QP is infeasible (or numerically singular everywhere).
    """
    n = h.size
    for k in range(n + 1):
        for subset in itertools.combinations(range(b.size), k):
            if not _independent(a[list(subset)]):
                continue
            point = _verified(h, q, a, b, subset)
            if point is not None:
                return point
    return None


def exact_minimiser(h: np.ndarray, q: np.ndarray, a: np.ndarray, b: np.ndarray, guess: np.ndarray,
                    hint: tuple[int, ...] | None = None) -> tuple[np.ndarray, str] | None:
    """The minimiser ``z`` and how it was found: ``"kkt"`` (:func:`polish` from ``guess`` and
    ``hint``) or ``"enumeration"`` (:func:`solve_by_enumeration`); ``None`` if neither finds one."""
    point = polish(h, q, a, b, guess, hint)
    if point is not None:
        return point.z, "kkt"
    point = solve_by_enumeration(h, q, a, b)
    return None if point is None else (point.z, "enumeration")
