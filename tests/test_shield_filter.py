"""The CBVF-QP safety filter: constraint assembly, QP answers, diagnostics and failures.

Uses analytic value-function stand-ins (tests/_shield_helpers.py) so that every Lie
derivative has an independent closed form; the closed-loop tests with the HJ value functions
live in tests/test_shield_closed_loop.py.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from _shield_helpers import (
    DiskValue,
    NaNValue,
    Pair,
    best_margin,
    exact_qp,
    np_hv_terms,
    np_post_terms,
    np_relative_hv,
    np_relative_post,
)
from highway_uturn.constants import EV_CONTROL_BOX, HV_CONTROL_BOX, POSTS_XY
from shield.filters.cbvf import (
    DEFAULT_C_EPS,
    STATUS_NOMINAL,
    SafetyFilter,
    fallback_control,
)
import shield.filters.qp as shield_qp
from shield.values.control import box_minimum
from shield.filters.qp import POLISH_EXACT

LOW, HIGH = EV_CONTROL_BOX.low, EV_CONTROL_BOX.high
HV_VF = DiskValue(5, 0.6, c_phi=0.3, c_v=-0.2, c_vh=-0.15)
POST_VF = DiskValue(3, 0.4, c_v=-0.25)
K_ALPHA = 2.0
K_CUBIC = 0.3  # exercise the cubic term of α(h) = k_α h + k_cubic h³
VALUE_MARGIN = 0.05


@pytest.fixture(scope="module")
def shield():
    return SafetyFilter.from_value_functions(Pair(HV_VF, POST_VF), k_alpha=K_ALPHA, k_cubic=K_CUBIC, value_margin=VALUE_MARGIN)


def alpha(h):
    return K_ALPHA * h + K_CUBIC * h**3


def expected_constraints(ego, hvs, posts, n_posts=3):
    """Independent numpy assembly: labels, V, L_GA V (K, 2) and L_f0 V + k_α V + min L_GB V u_h."""
    labels, values, rows, offsets = [], [], [], []
    for i, hv in enumerate(hvs):
        x = np_relative_hv(ego, hv)
        v, g = HV_VF.np_value_and_grad(x)
        lga, lf0, dmin = np_hv_terms(g, x, HV_CONTROL_BOX.low, HV_CONTROL_BOX.high)
        labels.append(f"hv{i}"), values.append(v), rows.append(lga), offsets.append(lf0 + alpha(v - VALUE_MARGIN) + dmin)
    nearest = np.argsort(np.linalg.norm(posts - ego[:2], axis=1), kind="stable")[:n_posts]
    for j in nearest:
        x = np_relative_post(ego, posts[j])
        v, g = POST_VF.np_value_and_grad(x)
        lga, lf0, dmin = np_post_terms(g, x)
        labels.append(f"post{j}"), values.append(v), rows.append(lga), offsets.append(lf0 + alpha(v - VALUE_MARGIN) + dmin)
    return labels, np.array(values), np.array(rows), np.array(offsets)


def check_result(result, shield, ego, hvs, posts, u_nom):
    """Every property of a returned result that holds for any input."""
    labels, values, rows, offsets = expected_constraints(ego, hvs, posts)
    assert np.all(np.isfinite(result.control))
    assert np.all(result.control >= LOW) and np.all(result.control <= HIGH)
    assert not result.fallback_used, result.reason
    # the filter's constraints are the independent numpy ones (float32 tolerance; nearest
    # posts: ties may swap order, so match by label)
    cons = shield.constraints(ego, hvs, posts)
    assert cons.labels == result.labels and set(result.labels) == set(labels)
    order = [labels.index(name) for name in result.labels]
    np.testing.assert_allclose(cons.values, values[order], atol=1e-5)
    np.testing.assert_allclose(cons.rows, rows[order], atol=1e-5)
    np.testing.assert_allclose(cons.offsets, offsets[order], atol=1e-4)
    np.testing.assert_allclose(result.values, cons.values)
    np.testing.assert_allclose(result.margins, cons.margins(result.control), atol=1e-12)
    # the QP answer is the exact one for the filter's own data (with ε > 0 the answer is
    # hypersensitive to the data, so float64 data would not be a fair reference)
    z = exact_qp(u_nom, cons.rows, -cons.offsets, LOW, HIGH, DEFAULT_C_EPS)
    np.testing.assert_allclose(result.control, z[:2], atol=1e-6)
    np.testing.assert_allclose(result.slack, z[2], atol=1e-8, rtol=1e-7)
    # every constraint holds with the reported slack; slack ≈ 0 iff feasible
    assert np.all(result.margins + result.slack >= -1e-7)
    t = best_margin(cons.rows, -cons.offsets, LOW, HIGH)
    if t > 1e-6:
        assert result.slack < 1e-6
        assert np.all(result.margins >= -1e-6)
    if t < -1e-6:
        assert result.slack >= -t - 1e-7
        assert result.active.any()
    assert result.modified == bool(np.any(np.abs(result.control - u_nom) > 1e-7))


def test_constraint_assembly_matches_numpy(shield):
    ego = np.array([1.2, 0.4, 2.5, 1.1])
    hvs = np.array([[0.3, -0.7, 0.1, 1.5], [-2.0, -0.8, -0.2, 0.9]])
    u_nom = np.array([0.9, 1.0])
    result = shield.filter(ego, hvs, POSTS_XY, u_nom)
    assert result.kinds == ("hv", "hv", "post", "post", "post")
    check_result(result, shield, ego, hvs, POSTS_XY, u_nom)
    # the disturbance term is really exercised: the HV stand-in depends on φ_r and v_h
    assert result.labels[:2] == ("hv0", "hv1")


def test_disturbance_minimum_closed_form():
    rng = np.random.default_rng(0)
    g = rng.normal(size=(50, 2))
    low, high = HV_CONTROL_BOX.low, HV_CONTROL_BOX.high
    vertices = np.array([[w, a] for w in (low[0], high[0]) for a in (low[1], high[1])])
    brute = (g @ vertices.T).min(axis=1)
    np.testing.assert_allclose(np.asarray(box_minimum(g, low, high, xp=np)), brute, atol=1e-12)


def test_nominal_unchanged_when_constraints_hold_with_margin(shield):
    ego = np.array([-15.0, 0.75, math.pi, 1.0])  # far west, no HV near, posts 6 m away
    hvs = np.array([[8.0, -0.75, 0.0, 1.0], [5.0, -0.75, 0.0, 1.5]])
    for u_nom in ([0.0, 0.0], [0.5, -1.0], [-1.0, 1.0], [0.01, 0.3]):
        u_nom = np.array(u_nom)
        result = shield.filter(ego, hvs, POSTS_XY, u_nom)
        assert result.status == STATUS_NOMINAL
        np.testing.assert_array_equal(result.control, u_nom)
        assert not result.modified and result.slack == 0.0 and not result.active.any()
        assert np.all(result.margins > 0.1)


def test_nominal_outside_box_is_projected(shield):
    ego = np.array([-15.0, 0.75, math.pi, 1.0])
    result = shield.filter(ego, np.zeros((0, 4)), POSTS_XY, np.array([3.0, -5.0]))
    np.testing.assert_array_equal(result.control, [HIGH[0], LOW[1]])
    assert result.modified


def test_filter_modifies_unsafe_nominal(shield):
    # heading straight at a post at full throttle, close: the filter must brake or turn
    ego = np.array([3.0, 1.0, -math.pi / 2, 2.0])
    u_nom = np.array([0.0, 1.0])
    result = shield.filter(ego, np.zeros((0, 4)), POSTS_XY, u_nom)
    assert result.modified and result.status == "PIQP_SOLVED" and result.iterations > 0
    check_result(result, shield, ego, np.zeros((0, 4)), POSTS_XY, u_nom)
    assert result.active.any()


def test_infeasible_gives_slack(shield):
    # deep inside an HV's failure region, closing fast
    ego = np.array([0.0, 0.0, 0.0, 3.0])
    hvs = np.array([[0.35, 0.0, math.pi, 3.0]])
    u_nom = np.array([0.0, 1.0])
    result = shield.filter(ego, hvs, POSTS_XY, u_nom)
    check_result(result, shield, ego, hvs, POSTS_XY, u_nom)
    assert result.slack > 1e-3 and result.modified


def test_no_constraints_and_few_posts(shield):
    result = shield.filter(np.zeros(4), np.zeros((0, 4)), np.zeros((0, 2)), np.array([0.2, 0.1]))
    assert result.status == "NO_CONSTRAINTS" and result.labels == ()
    np.testing.assert_array_equal(result.control, [0.2, 0.1])
    ego = np.array([0.0, 0.5, 0.0, 1.0])
    posts = np.array([[1.0, 0.0], [-3.0, 0.0]])
    result = shield.filter(ego, np.zeros((0, 4)), posts, np.array([0.2, 0.1]))
    assert set(result.labels) == {"post0", "post1"}


@pytest.mark.parametrize(
    "args, message",
    [
        ((np.zeros(3), np.zeros((1, 4)), POSTS_XY, np.zeros(2)), "ego"),
        ((np.zeros(4), np.zeros(4), POSTS_XY, np.zeros(2)), "hvs"),
        ((np.zeros(4), np.zeros((1, 4)), np.zeros((3, 3)), np.zeros(2)), "posts"),
        ((np.zeros(4), np.zeros((1, 4)), POSTS_XY, np.zeros(3)), "u_nom"),
        ((np.array([0, 0, np.nan, 1.0]), np.zeros((1, 4)), POSTS_XY, np.zeros(2)), "ego"),
        ((np.zeros(4), np.array([[0, 0, 0, np.inf]]), POSTS_XY, np.zeros(2)), "hvs"),
        ((np.zeros(4), np.zeros((1, 4)), POSTS_XY, np.array([np.nan, 0.0])), "u_nom"),
    ],
)
def test_bad_inputs_raise(shield, args, message):
    with pytest.raises(ValueError, match=message):
        shield(*args)


def test_bad_parameters_raise():
    vfs = Pair(HV_VF, POST_VF)
    for kwargs in ({"k_alpha": 0.0}, {"k_alpha": math.nan}, {"k_cubic": -1.0}, {"value_margin": -0.1},
                   {"c_eps": -1.0}, {"n_posts": -1},
                   {"n_posts": 1.5}, {"max_iter": 0}):
        with pytest.raises(ValueError):
            SafetyFilter.from_value_functions(vfs, **kwargs)
    with pytest.raises(ValueError, match="value_and_grad"):
        SafetyFilter.from_value_functions(Pair(object(), POST_VF))


def test_fallback_on_nan_value_function():
    shield = SafetyFilter.from_value_functions(Pair(NaNValue(5), POST_VF))
    ego = np.array([3.0, 1.0, -math.pi / 2, 2.0])
    hvs = np.array([[3.0, -0.7, 0.0, 1.0]])
    result = shield.filter(ego, hvs, POSTS_XY, np.array([0.0, 1.0]))
    assert result.fallback_used and "non-finite" in result.reason
    assert np.all(np.isfinite(result.control)) and np.all(np.isfinite(result.values) | (result.values == -np.inf))
    # the most critical usable constraint is a post; bang-bang on its Lie derivative
    assert "post" in result.reason
    assert result.values[0] == -np.inf


def test_fallback_when_all_broken_brakes():
    shield = SafetyFilter.from_value_functions(Pair(NaNValue(5), NaNValue(3)))
    result = shield.filter(np.array([0.0, 0.5, 0.0, 1.0]), np.zeros((1, 4)), POSTS_XY, np.array([0.3, 1.0]))
    assert result.fallback_used and "brake" in result.reason
    np.testing.assert_array_equal(result.control, [0.0, LOW[1]])


# Found by test_property_random_states on another machine (PIQP stopped at its iteration
# limit there; 39 iterations here): the EV slow, an HV beside it, another closing in.
ITERATION_LIMIT_CASE = dict(ego=np.array([-1.648, -0.396, 0.0, 0.047]),
                            hvs=np.array([[-1.648, -0.975, 1.94, 0.77], [-2.297, 0.070, -0.5, 2.49]]),
                            u_nom=np.array([-1.0, 0.0]))


@pytest.mark.parametrize("max_iter", [250, 5, 1])
def test_iteration_limit_case_is_solved_exactly(shield, max_iter):
    """The QP is always feasible: whether PIQP converges (default limit) or stops at its
    iteration limit, the filter answers with the QP's exact minimiser, never the fallback."""
    ego, hvs, u_nom = ITERATION_LIMIT_CASE["ego"], ITERATION_LIMIT_CASE["hvs"], ITERATION_LIMIT_CASE["u_nom"]
    limited = SafetyFilter.from_value_functions(Pair(HV_VF, POST_VF), k_alpha=K_ALPHA, k_cubic=K_CUBIC,
                                                value_margin=VALUE_MARGIN, max_iter=max_iter)
    result = limited.filter(ego, hvs, POSTS_XY, u_nom)
    assert not result.fallback_used, result.reason
    if result.status != "PIQP_SOLVED":
        assert result.status == "PIQP_MAX_ITER_REACHED" and result.polish == POLISH_EXACT
    if max_iter == 1:
        assert result.polish == POLISH_EXACT  # the exact solve really answered
    # feasible with the reported slack, and the exact minimiser (check_result: against
    # tests/_shield_helpers.exact_qp, an independent enumeration)
    check_result(result, limited, ego, hvs, POSTS_XY, u_nom)
    cons = limited.constraints(ego, hvs, POSTS_XY)
    assert np.all(cons.margins(result.control) + result.slack >= -1e-9)
    assert result.slack > 1.0  # this state needs real slack: the case the ε term makes hard


def test_answers_do_not_depend_on_earlier_calls_and_reset_restores_a_fresh_filter():
    """A filter that has filtered other states (another episode) answers bit for bit as a
    fresh one, before and after :meth:`SafetyFilter.reset` (which drops its caches)."""
    rng = np.random.default_rng(2024)
    cases = []
    for _ in range(25):
        ego = np.array([rng.uniform(-4, 4), rng.uniform(-1.2, 1.2), rng.uniform(-math.pi, math.pi), rng.uniform(0, 3)])
        hvs = np.array([[ego[0] + rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-math.pi, math.pi),
                         rng.uniform(0, 3)] for _ in range(2)])
        cases.append((ego, hvs, rng.uniform(-2, 2, size=2)))
    used = SafetyFilter.from_value_functions(Pair(HV_VF, POST_VF), k_alpha=K_ALPHA, k_cubic=K_CUBIC, value_margin=VALUE_MARGIN)
    solved = 0
    for reset in (False, True):
        if reset:
            used.reset()
            assert not used._qp._solvers and not used._posts_on_device
        for ego, hvs, u_nom in cases:
            fresh = SafetyFilter.from_value_functions(Pair(HV_VF, POST_VF), k_alpha=K_ALPHA, k_cubic=K_CUBIC,
                                                      value_margin=VALUE_MARGIN).filter(ego, hvs, POSTS_XY, u_nom)
            again = used.filter(ego, hvs, POSTS_XY, u_nom)
            np.testing.assert_array_equal(again.control, fresh.control)
            assert (again.slack, again.status, again.iterations) == (fresh.slack, fresh.status, fresh.iterations)
            solved += again.iterations > 0
    assert solved >= 10  # the QP was really exercised


def test_fallback_when_piqp_and_the_exact_solve_fail(monkeypatch):
    monkeypatch.setattr(shield_qp, "exact_minimiser", lambda *args, **kwargs: None)
    shield = SafetyFilter.from_value_functions(Pair(HV_VF, POST_VF), k_alpha=K_ALPHA, k_cubic=K_CUBIC, value_margin=VALUE_MARGIN, max_iter=1)
    ego = np.array([3.0, 1.0, -math.pi / 2, 2.0])
    result = shield.filter(ego, np.zeros((0, 4)), POSTS_XY, np.array([0.0, 1.0]))
    assert result.fallback_used and result.status == "PIQP_MAX_ITER_REACHED"
    assert "PIQP status" in result.reason and "exact solve" in result.reason
    # the fallback maximises the critical constraint's worst-case V̇: no box control does better
    _, values, rows, offsets = expected_constraints(ego, np.zeros((0, 4)), POSTS_XY)
    order = [expected_constraints(ego, np.zeros((0, 4)), POSTS_XY)[0].index(n) for n in result.labels]
    values, rows = values[order], rows[order]
    critical = int(np.argmin(values))
    corners = np.array([[w, a] for w in (LOW[0], HIGH[0]) for a in (LOW[1], HIGH[1])])
    assert rows[critical] @ result.control >= (corners @ rows[critical]).max() - 1e-9


def test_fallback_control_directions():
    values = np.array([0.5, -0.2, np.nan])
    rows = np.array([[1.0, 1.0], [-2.0, 0.0], [1.0, 1.0]])
    control, used = fallback_control(values, rows, np.array([0.1, 0.4]))
    assert used == 1
    np.testing.assert_array_equal(control, [LOW[0], 0.4])  # a insensitive: keeps the nominal


finite = dict(allow_nan=False, allow_infinity=False)
states = st.tuples(st.floats(-6, 6, **finite), st.floats(-1.5, 1.5, **finite),
                   st.floats(-math.pi, math.pi, **finite), st.floats(0, 4, **finite))


# derandomize: the same examples on every run and machine, so that a failure found once is
# found again (hypothesis's database is per machine)
@settings(max_examples=60, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(ego=states,
       hv_offsets=st.lists(states, min_size=0, max_size=2),
       u_nom=st.tuples(st.floats(-2, 2, **finite), st.floats(-2, 2, **finite)))
@example(ego=(-1.648, -0.396, 0.0, 0.047), hv_offsets=[(0.0, -0.975, 1.94, 0.77), (-1.947, 0.070, -0.5, 2.49)],
         u_nom=(-1.0, 0.0))  # ITERATION_LIMIT_CASE (HV x = ego x + offset / 3)
def test_property_random_states(shield, ego, hv_offsets, u_nom):
    ego, u_nom = np.array(ego), np.array(u_nom)
    # HVs placed near the EV so that constraints bind often
    hvs = np.array([[ego[0] + o[0] / 3, o[1], o[2], o[3]] for o in hv_offsets]).reshape(-1, 4)
    # The disk stand-ins' gradient |p_r|' has no direction at a centre: a float32 shield and
    # the float64 reference may pick opposite ones there (hypothesis found ego 1e-15 m off a post).
    centres = np.concatenate([POSTS_XY, hvs[:, :2]])
    assume(np.min(np.linalg.norm(centres - ego[:2], axis=1), initial=np.inf) > 1e-3)
    result = shield.filter(ego, hvs, POSTS_XY, u_nom)
    check_result(result, shield, ego, hvs, POSTS_XY, u_nom)
    if result.status == STATUS_NOMINAL:
        np.testing.assert_array_equal(result.control, np.clip(u_nom, LOW, HIGH))


def test_a_wall_counts_as_a_post_at_its_point_nearest_the_ev():
    from highway_uturn.geometry import divider_segments
    from shield.filters.cbvf import nearest_wall_points

    walls = divider_segments(POSTS_XY)
    np.testing.assert_allclose(nearest_wall_points(np.array([-4.3, 0.7, 0.0, 1.0]), walls), [[-4.3, 0.0], [3.0, 0.0]])
    np.testing.assert_allclose(nearest_wall_points(np.array([20.0, 0.7, 0.0, 1.0]), walls), [[0.0, 0.0], [12.0, 0.0]])
