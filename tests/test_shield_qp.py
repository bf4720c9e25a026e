"""The CBVF-QP on PIQP against an exact active-set enumeration, despite c_ε = 1e8."""

from __future__ import annotations

import numpy as np
import pytest

from _shield_helpers import best_margin, exact_qp
from highway_uturn.constants import EV_CONTROL_BOX
import shield.filters.qp
from shield.filters.qp import CBVFQP, DEFAULT_C_EPS, POLISH_ABOVE_SLACK, POLISH_EXACT

LOW, HIGH = EV_CONTROL_BOX.low, EV_CONTROL_BOX.high


def test_exact_solver_hand_cases():
    # No binding constraint: the (box-clipped) nominal, no slack.
    z = exact_qp(np.array([0.1, 0.2]), [[1.0, 0.0]], [-5.0], LOW, HIGH, 1e8)
    np.testing.assert_allclose(z, [0.1, 0.2, 0.0], atol=1e-12)
    z = exact_qp(np.array([3.0, -2.0]), [[1.0, 0.0]], [-5.0], LOW, HIGH, 1e8)
    np.testing.assert_allclose(z, [HIGH[0], LOW[1], 0.0], atol=1e-12)
    # One binding half-plane a + ε >= 0.5: the soft constraint's trade-off, 2a = λ = 2c_ε ε,
    # leaves ε = a / c_ε > 0 although u = [0, 0.5] would be feasible: ε ≈ λ / (2 c_ε) ≈ 5e-9.
    z = exact_qp(np.array([0.0, 0.0]), [[0.0, 1.0]], [0.5], LOW, HIGH, 1e8)
    a = 0.5 / (1 + 1e-8)
    np.testing.assert_allclose(z, [0.0, a, a * 1e-8], atol=1e-15)
    # Infeasible a >= 1.5 with a <= 1: a = 1 and ε = 0.5.
    z = exact_qp(np.array([0.0, 0.0]), [[0.0, 1.0]], [1.5], LOW, HIGH, 1e8)
    np.testing.assert_allclose(z, [0.0, 1.0, 0.5], atol=1e-12)
    # Infeasible inside the box only through the nominal's pull: w >= 2 (w_max ≈ 1.047).
    z = exact_qp(np.array([0.0, 0.3]), [[1.0, 0.0]], [2.0], LOW, HIGH, 1e8)
    np.testing.assert_allclose(z, [HIGH[0], 0.3, 2.0 - HIGH[0]], atol=1e-12)


def _instance(rng, k):
    """Random QPs, including the hard cases for PIQP: large violations (ε up to ~10, so the
    ε term dwarfs the control's) and controls the constraints do not see (zero columns)."""
    scale = rng.choice([0.0, 0.05, 1.0, 5.0], size=(k, 1))
    rows = rng.normal(size=(k, 2)) * scale
    if rng.random() < 0.3:
        rows[:, rng.integers(2)] = 0.0
    rhs = rng.normal(size=k) * rng.choice([0.1, 1.0, 3.0, 10.0])
    u_nom = rng.uniform(-2.0, 2.0, size=2)
    return rows, rhs, u_nom


def _assert_exact(solution, rows, rhs, u_nom):
    """``solution`` is solved and equals the independent exact solve, which it returns."""
    assert solution.solved, solution.status
    z_exact = exact_qp(u_nom, rows, rhs, LOW, HIGH, DEFAULT_C_EPS)
    np.testing.assert_allclose(solution.z[:2], z_exact[:2], atol=1e-7)
    np.testing.assert_allclose(solution.z[2], z_exact[2], atol=1e-8, rtol=1e-9)
    return z_exact


@pytest.mark.parametrize("k", [1, 3, 5])
def test_piqp_matches_exact_solver(k):
    rng = np.random.default_rng(k)
    qp = CBVFQP(DEFAULT_C_EPS)
    n_infeasible = 0
    for _ in range(150):
        rows, rhs, u_nom = _instance(rng, k)
        solution = qp.solve(rows, rhs, u_nom)
        z_exact = _assert_exact(solution, rows, rhs, u_nom)
        # PIQP's own answer is kept exactly when it needs no slack, and polished otherwise
        if solution.z[2] <= POLISH_ABOVE_SLACK:
            assert solution.polish == "none"
        else:
            assert solution.polish in ("kkt", "enumeration")
        n_infeasible += z_exact[2] > 1e-6
    # the instances exercise both regimes
    assert 10 < n_infeasible < 140


def test_piqp_slack_zero_iff_feasible():
    rng = np.random.default_rng(7)
    qp = CBVFQP(DEFAULT_C_EPS)
    for _ in range(200):
        rows, rhs, u_nom = _instance(rng, 4)
        t = best_margin(rows, rhs, LOW, HIGH)
        eps = qp.solve(rows, rhs, u_nom).z[2]
        if t > 1e-6:
            # feasible: only the soft constraint's ε = λ / (2 c_ε) with λ = O(1..100)
            assert eps < 1e-6
        elif t < -1e-6:
            assert eps > 0.9 * (-t) / (1 + np.abs(rows).sum(axis=1).max())  # a real, not a rounding, slack
            assert eps >= -t - 1e-7  # ε cannot undercut the best achievable violation


def test_solver_reused_and_resized():
    qp = CBVFQP(DEFAULT_C_EPS)
    rng = np.random.default_rng(3)
    for k in (2, 2, 3, 2):
        rows, rhs, u_nom = _instance(rng, k)
        z = qp.solve(rows, rhs, u_nom).z
        np.testing.assert_allclose(z, exact_qp(u_nom, rows, rhs, LOW, HIGH, DEFAULT_C_EPS), atol=1e-7)
    assert sorted(qp._solvers) == [2, 3]
    qp.reset()
    assert not qp._solvers


def test_answer_does_not_depend_on_earlier_solves():
    """A reused PIQP solver answered the same QP differently (last bits) after other QPs; the
    QP sets PIQP up afresh, so its answer is a function of the QP alone (bit for bit)."""
    rng = np.random.default_rng(11)
    instances = [_instance(rng, 3) for _ in range(60)]
    reused = CBVFQP(DEFAULT_C_EPS)
    for rows, rhs, u_nom in instances:
        again = reused.solve(rows, rhs, u_nom)
        fresh = CBVFQP(DEFAULT_C_EPS).solve(rows, rhs, u_nom)
        np.testing.assert_array_equal(again.z, fresh.z)
        assert (again.status, again.iterations, again.polish) == (fresh.status, fresh.iterations, fresh.polish)


def test_polish_makes_a_slack_instance_exact():
    """An instance where the ε term dominates PIQP's stopping test (ε = 0.55): the returned
    control is the exact minimiser, not only close to it."""
    rows, rhs, u_nom = np.array([[0.0, -0.25]] * 3), np.array([0.8, -1.2, -3.2]), np.array([1.0, 0.0])
    exact = exact_qp(u_nom, rows, rhs, LOW, HIGH, DEFAULT_C_EPS)
    np.testing.assert_allclose(exact, [1.0, -1.0, 0.55], atol=1e-9)
    polished = CBVFQP(DEFAULT_C_EPS).solve(rows, rhs, u_nom)
    assert polished.polish in ("kkt", "enumeration")
    np.testing.assert_allclose(polished.z, exact, atol=1e-9)


def test_iteration_limit_gets_the_exact_answer():
    """PIQP stopped by its iteration limit: the exact small-QP solve answers (the QP is always
    feasible), PIQP's status is kept."""
    qp = CBVFQP(DEFAULT_C_EPS, max_iter=1)
    rows, rhs = np.array([[1.0, 1.0], [-1.0, 2.0]]), np.array([0.5, 3.0])
    solution = qp.solve(rows, rhs, np.zeros(2))
    assert solution.status == "PIQP_MAX_ITER_REACHED"
    assert solution.solved and solution.rescued and solution.polish == POLISH_EXACT
    np.testing.assert_allclose(solution.z, exact_qp(np.zeros(2), rows, rhs, LOW, HIGH, DEFAULT_C_EPS), atol=1e-9)


@pytest.mark.parametrize("k", [1, 3, 5])
def test_iteration_limit_answers_match_exact_solver(k):
    rng = np.random.default_rng(100 + k)
    qp = CBVFQP(DEFAULT_C_EPS, max_iter=2)
    for _ in range(40):
        rows, rhs, u_nom = _instance(rng, k)
        _assert_exact(qp.solve(rows, rhs, u_nom), rows, rhs, u_nom)


def test_unsolved_only_when_the_exact_solve_fails_too(monkeypatch):
    monkeypatch.setattr(shield.filters.qp, "exact_minimiser", lambda *args, **kwargs: None)
    solution = CBVFQP(DEFAULT_C_EPS, max_iter=1).solve(np.array([[1.0, 1.0]]), np.array([0.5]), np.zeros(2))
    assert not solution.solved and not solution.rescued
    assert solution.status == "PIQP_MAX_ITER_REACHED"
