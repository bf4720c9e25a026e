"""The worst-case HV policy: argmin over the HV box of ∇V · G_B u_h, bang-bang."""

from __future__ import annotations

import math

import numpy as np
import pytest

from _shield_helpers import DiskValue, np_relative_hv
from highway_uturn.constants import HV_CONTROL_BOX
from shield.values.adversary import WorstCaseHVPolicy, worst_case_disturbance

LOW, HIGH = HV_CONTROL_BOX.low, HV_CONTROL_BOX.high
VF = DiskValue(5, 0.6, c_phi=0.3, c_v=-0.2, c_vh=-0.15)


def test_name_and_output_type():
    policy = WorstCaseHVPolicy(VF)
    assert policy.name == "worst_case"
    # φ_r = 0.5 rad: ∂V/∂φ_r = −0.3 sin 0.5 < 0 and ∂V/∂v_h = −0.15 < 0: both at their maximum.
    u = policy(np.array([1.0, -0.7, 0.5, 1.0]), np.array([0.0, 0.0, 0.0, 1.0]))
    assert isinstance(u, tuple) and len(u) == 2 and all(isinstance(x, float) for x in u)
    assert u == pytest.approx((HIGH[0], HIGH[1]))


def test_minimises_the_disturbance_term_over_the_box():
    policy = WorstCaseHVPolicy(VF)
    rng = np.random.default_rng(0)
    vertices = np.array([[w, a] for w in (LOW[0], HIGH[0]) for a in (LOW[1], HIGH[1])])
    samples = rng.uniform(LOW, HIGH, size=(200, 2))
    for _ in range(50):
        ev = np.array([rng.uniform(-3, 3), rng.uniform(-1, 1), rng.uniform(-np.pi, np.pi), rng.uniform(0, 4)])
        hv = np.array([rng.uniform(-3, 3), rng.uniform(-1, 1), rng.uniform(-np.pi, np.pi), rng.uniform(0, 4)])
        x = np_relative_hv(ev, hv)
        _, grad = VF.np_value_and_grad(x)
        g = np.array([grad[2], grad[4]])  # ∇V · G_B
        u = np.array(policy(hv, ev))
        assert np.all(u >= LOW - 1e-12) and np.all(u <= HIGH + 1e-12)
        assert g @ u <= (vertices @ g).min() + 1e-6
        assert g @ u <= (samples @ g).min() + 1e-6


@pytest.mark.parametrize(
    "c_vh, theta_hv, theta_ev, expected",
    [
        # c_vh < 0: V falls with v_h, so the adversary accelerates; ∂V/∂φ_r = −0.3 sin φ_r.
        (-0.15, 1.0, 0.0, (HIGH[0], HIGH[1])),  # φ_r = 1: ∂V/∂φ_r < 0 -> w_h = max
        (-0.15, -1.0, 0.0, (LOW[0], HIGH[1])),  # φ_r = 2π − 1: ∂V/∂φ_r > 0 -> w_h = min
        (0.15, 2.0, 0.5, (HIGH[0], LOW[1])),  # φ_r = 1.5; V rises with v_h -> brake
        (0.15, 0.5, 2.0, (LOW[0], LOW[1])),  # φ_r = 2π − 1.5
    ],
)
def test_bang_bang_signs(c_vh, theta_hv, theta_ev, expected):
    policy = WorstCaseHVPolicy(DiskValue(5, 0.6, c_phi=0.3, c_vh=c_vh))
    ev = np.array([0.0, 0.0, theta_ev, 1.0])
    hv = np.array([2.0, 0.0, theta_hv, 1.0])
    assert policy(hv, ev) == pytest.approx(expected)


def test_insensitive_components_are_neutral():
    policy = WorstCaseHVPolicy(DiskValue(5, 0.6))  # no φ_r or v_h dependence
    assert policy(np.array([2.0, 0.0, 0.0, 1.0]), np.zeros(4)) == (0.0, 0.0)


def test_batched_matches_single_and_the_sign_rule():
    rng = np.random.default_rng(1)
    hv = rng.uniform(-2, 2, size=(7, 4))
    ev = rng.uniform(-2, 2, size=(7, 4))
    hv[:, 3] = np.abs(hv[:, 3])
    ev[:, 3] = np.abs(ev[:, 3])
    batched = np.asarray(worst_case_disturbance(VF, hv, ev))
    policy = WorstCaseHVPolicy(VF)
    np.testing.assert_allclose(batched, [policy(h, e) for h, e in zip(hv, ev)])
    # The rule by hand: per component, the lower bound where ∂V > 0, the upper where < 0.
    for u, h, e in zip(batched, hv, ev):
        _, grad = VF.np_value_and_grad(np_relative_hv(e, h))
        g = grad[[2, 4]]
        assert np.all(np.abs(g) > 1e-3), "the draw must stay off the switching surface"
        np.testing.assert_allclose(u, np.where(g > 0, LOW, HIGH))


@pytest.mark.parametrize("bad", [np.zeros(3), np.zeros((1, 4)), np.array([0, 0, math.nan, 1.0])])
def test_bad_states_raise(bad):
    policy = WorstCaseHVPolicy(VF)
    with pytest.raises(ValueError):
        policy(bad, np.zeros(4))
    with pytest.raises(ValueError):
        policy(np.zeros(4), bad)
    with pytest.raises(ValueError, match="value_and_grad"):
        WorstCaseHVPolicy(object())
