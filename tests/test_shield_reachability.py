"""Correctness of the precomputed HJ value functions (tiny grid; a small grid for variants)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from highway_uturn.constants import EV_CONTROL_BOX, HV_CONTROL_BOX, ControlBox
from highway_uturn.geometry import hv_clearance_footprint
from highway_uturn.kinematics import unicycle_step
from shield.values.failure import hv_failure, post_failure
from shield.values.grids import GameGrid
from shield.values.precompute import failure_values, solve
from shield.values.relative import hv_control_jacobian, hv_disturbance_jacobian, relative_state

SMALL = GameGrid.hv(13, 12, 4, 3.0, "low")  # 32 k nodes: variant solves take seconds
ZERO_BOX = ControlBox(0.0, 0.0, 0.0, 0.0)
HALF_HV_BOX = ControlBox(*(0.5 * b for b in HV_CONTROL_BOX))


@pytest.fixture(scope="module")
def small_variants():
    """Values on SMALL for the nominal boxes, a halved HV box and no controls at all."""
    return {
        "nominal": solve("hv", SMALL, progress=False).values,
        "half_hv": solve("hv", SMALL, hv_box=HALF_HV_BOX, progress=False).values,
        "frozen": solve("hv", SMALL, ev_box=ZERO_BOX, hv_box=ZERO_BOX, progress=False).values,
    }


@pytest.mark.parametrize("game", ["hv", "post"])
def test_value_never_exceeds_the_failure_function(tiny_value_functions, game):
    vf = getattr(tiny_value_functions, game)
    l = np.asarray(failure_values(game, vf.grid, "footprint"))
    values = np.asarray(vf.values)
    assert np.all(values <= l + 1e-5)
    assert np.any(values < l - 0.1)  # the tube does grow
    # Where l is at its global minimum nothing can lower it: V = l.
    at_min = l <= l.min() + 1e-6
    np.testing.assert_allclose(values[at_min], l[at_min], atol=1e-5)


def test_value_equals_failure_where_no_relative_motion_is_possible(small_variants):
    """With both control boxes {0}, nothing moves where v = v_h = 0, or φ_r = 0 and v = v_h."""
    frozen = small_variants["frozen"]
    l = np.asarray(failure_values("hv", SMALL, "footprint"))
    px, py, phi, v, v_h = np.meshgrid(*SMALL.coordinates(), indexing="ij")
    still = ((v == 0) & (v_h == 0)) | ((phi == 0) & (v == v_h))
    assert still.sum() > 0
    np.testing.assert_allclose(frozen[still], l[still], atol=1e-6)
    assert np.all(frozen <= l + 1e-6)
    assert np.any(frozen[~still] < l[~still] - 0.1)  # elsewhere the pair drifts and V drops


def test_mirror_symmetry(tiny_value_functions):
    """V(px, py, φ, v, v_h) = V(px, −py, −φ, v, v_h): mirror the lattice through py = 0."""
    values = np.asarray(tiny_value_functions.hv.values)
    mirrored = np.roll(values[:, ::-1, ::-1], 1, axis=2)  # φ index k ↦ (−k) mod n
    np.testing.assert_allclose(mirrored, values, atol=3e-3)  # float32 round-off of the solve
    post = np.asarray(tiny_value_functions.post.values)
    np.testing.assert_allclose(post[:, ::-1], post, atol=1e-4)


# The first-order scheme's dissipation scales with the boxes, so the smaller box is solved with
# less smoothing (i.e. less optimism): node values may fall by this much (measured 0.046 m).
MONOTONE_TOL = 0.06


def test_shrinking_the_hv_box_never_shrinks_the_safe_set(small_variants):
    nominal, half = small_variants["nominal"], small_variants["half_hv"]
    assert np.all(half >= nominal - MONOTONE_TOL)
    assert np.all(half[nominal >= MONOTONE_TOL] >= 0)
    assert np.sum(half >= 0) > np.sum(nominal >= 0)
    assert np.max(half - nominal) > MONOTONE_TOL  # a weaker HV is less dangerous (0.14 m here)


# --- Monte-Carlo check of the guarantee ------------------------------------------------

DT_SIM = 0.01  # s, sample-and-hold period of the feedback controls
DELTA = 0.3  # m, margin on V to absorb interpolation and sampling error
N_SAMPLES = 4000


def _simulate(vf, x_r, ev_mode: str, hv_mode: str, seed: int) -> np.ndarray:
    """Minimum footprint clearance (m) over T_HJ of two world-frame unicycles from ``x_r``.

    EV: ``"optimal"`` (``argmax_u ∇V·G_A u``) or ``"random"``; HV: ``"worst"``
    (``argmin_{u_h} ∇V·G_B u_h``) or ``"random"`` (uniform in its box, redrawn every step).
    """
    ev_lo, ev_hi = jnp.asarray(EV_CONTROL_BOX.low), jnp.asarray(EV_CONTROL_BOX.high)
    hv_lo, hv_hi = jnp.asarray(HV_CONTROL_BOX.low), jnp.asarray(HV_CONTROL_BOX.high)
    n = x_r.shape[0]
    ego = jnp.stack([jnp.zeros(n), jnp.zeros(n), jnp.zeros(n), x_r[:, 3]], axis=-1)
    hv = jnp.stack([x_r[:, 0], x_r[:, 1], x_r[:, 2], x_r[:, 4]], axis=-1)

    def step(carry, key):
        e, h, clearance = carry
        rel = relative_state(e, h)
        _, grad = vf.value_and_grad(rel)
        k1, k2 = jax.random.split(key)
        if ev_mode == "optimal":
            u = jnp.where(jnp.einsum("ni,nij->nj", grad, hv_control_jacobian(rel)) < 0, ev_lo, ev_hi)
        else:
            u = jax.random.uniform(k1, (n, 2), minval=ev_lo, maxval=ev_hi)
        if hv_mode == "worst":
            u_h = jnp.where(jnp.einsum("ni,nij->nj", grad, hv_disturbance_jacobian(rel)) < 0, hv_hi, hv_lo)
        else:
            u_h = jax.random.uniform(k2, (n, 2), minval=hv_lo, maxval=hv_hi)
        e = unicycle_step(e, u, DT_SIM, box=EV_CONTROL_BOX, xp=jnp)
        h = unicycle_step(h, u_h, DT_SIM, box=HV_CONTROL_BOX, xp=jnp)
        return (e, h, jnp.minimum(clearance, hv_clearance_footprint(e, h, xp=jnp))), None

    steps = int(round(1.0 / DT_SIM))
    start = (ego, hv, hv_clearance_footprint(ego, hv, xp=jnp))
    (_, _, clearance), _ = jax.lax.scan(jax.jit(step), start, jax.random.split(jax.random.PRNGKey(seed), steps))
    return np.asarray(clearance)


def _samples(vf, seed: int, half_width: float = 3.0):
    rng = np.random.default_rng(seed)
    w = half_width
    x = np.column_stack(
        [rng.uniform(-w, w, N_SAMPLES), rng.uniform(-w, w, N_SAMPLES), rng.uniform(0, 2 * np.pi, N_SAMPLES),
         rng.uniform(0, 3, N_SAMPLES), rng.uniform(0, 3, N_SAMPLES)]
    ).astype(np.float32)
    x = jnp.asarray(x)
    return x, np.asarray(vf.value(x)), np.asarray(hv_failure(x))


def test_monte_carlo_unsafe_states_are_unsafe(tiny_value_functions):
    """From V < −δ (and l > 0) the worst-case HV collides against random EV controls."""
    vf = tiny_value_functions.hv
    x, values, l = _samples(vf, seed=11, half_width=2.0)  # closer: more unsafe states
    unsafe = (values < -DELTA) & (l > 0)
    assert unsafe.sum() >= 5
    clearance = _simulate(vf, x[unsafe], "random", "worst", seed=1)
    assert np.all(clearance <= 0), f"{np.sum(clearance > 0)} of {unsafe.sum()} states escaped"


def test_monte_carlo_safe_states_violation_rate(tiny_value_functions):
    """From V > δ the HJ-optimal EV rarely collides — a regression bound, not the guarantee.

    The tiny grid (and first-/second-order hj schemes on coarse grids generally) is optimistic:
    numerical dissipation smooths the kinks of l, see docs/value_functions.md.
    """
    vf = tiny_value_functions.hv
    x, values, _ = _samples(vf, seed=12)
    safe = values > DELTA
    worst = _simulate(vf, x[safe], "optimal", "worst", seed=2)
    rand = _simulate(vf, x[safe], "optimal", "random", seed=3)
    assert np.mean(worst <= 0) < 0.02 and np.mean(rand <= 0) < 0.005


@pytest.mark.xfail(strict=True, reason="coarse-grid HJ solutions are optimistic (docs/value_functions.md)")
def test_monte_carlo_guarantee_holds_exactly(tiny_value_functions):
    """The guarantee itself: from V > δ the HJ-optimal EV never collides with a worst-case HV."""
    vf = tiny_value_functions.hv
    x, values, _ = _samples(vf, seed=13)
    safe = values > DELTA
    assert np.all(_simulate(vf, x[safe], "optimal", "worst", seed=4) > 0)


def test_post_value_bounds(tiny_value_functions):
    vf = tiny_value_functions.post
    x = jnp.asarray([[1.0, 0.0, 0.0], [1.0, 0.0, 3.0], [0.0, 2.0, 2.0]])
    values = vf.value(x)
    assert values[0] > values[1]  # faster towards a post ahead is less safe
    assert np.all(np.asarray(values) <= np.asarray(post_failure(x)) + 0.2)
