"""The lane-aware EV–HV game: coordinates, failure set, convergence, and what its value says."""

from __future__ import annotations

import math

import hj_reachability as hj
import jax.numpy as jnp
import numpy as np
import pytest

from highway_uturn.constants import FOOTPRINT_HV_RADIUS, LANE_WIDTH, LOWER_LANE_Y, VEHICLE_LENGTH, VEHICLE_WIDTH
from highway_uturn.geometry import hv_clearance_footprint
from shield.values import precompute
from shield.values.cache import CacheError, cache_key, cache_path, load, load_or_compute
from shield.values.grids import GridPreset
from shield.values.lane import DEFAULT_BAND, LaneBand, lane_failure, lane_state


def world(ego, hv):
    return jnp.asarray(ego, jnp.float32), jnp.asarray(hv, jnp.float32)


def test_lane_state_by_hand():
    # HV eastbound in the lower lane: s = x_ev − x_hv, y and ψ as in the world
    x = np.asarray(lane_state(*world([3.0, 0.7, 3.0, 1.5], [-1.0, -0.8, 0.05, 2.0])))
    np.testing.assert_allclose(x, [4.0, 0.7, 3.0, 1.5, 2.0], atol=1e-6)
    # HV westbound in the upper lane: the road turned by π
    x = np.asarray(lane_state(*world([3.0, 0.7, 3.0, 1.5], [-1.0, 0.8, math.pi, 2.0])))
    np.testing.assert_allclose(x, [-4.0, -0.7, 3.0 + math.pi, 1.5, 2.0], atol=1e-6)


def test_lane_failure_is_the_clearance_to_every_in_lane_hv():
    """Never larger than the clearance to any HV pose the band allows (body inside the lane),
    and within 2 cm of the smallest one (the band's rectangle hull is the only slack)."""
    rng = np.random.default_rng(0)
    offsets = np.linspace(-DEFAULT_BAND.offset, DEFAULT_BAND.offset, 45)
    headings = np.linspace(-DEFAULT_BAND.heading, DEFAULT_BAND.heading, 31)
    half_width = LANE_WIDTH / 2 - 1e-9
    hv_poses = np.array([[0.0, LOWER_LANE_Y + e, h] for e in offsets for h in headings
                         if abs(e) + VEHICLE_LENGTH / 2 * abs(math.sin(h)) + VEHICLE_WIDTH / 2 * math.cos(h) <= half_width])
    for _ in range(200):
        ego = np.array([rng.uniform(-3, 3), rng.uniform(-1.6, 1.6), rng.uniform(-math.pi, math.pi)])
        sampled = hv_clearance_footprint(ego[None], hv_poses).min()
        bound = float(lane_failure(jnp.asarray([ego[0], ego[1], ego[2], 1.0, 1.0])))
        assert bound <= sampled + 1e-5
        assert bound >= sampled - 0.02


def test_lane_failure_by_hand():
    # EV heading east 2 m ahead on the lane centre: HV front circle at most 0.25 ahead, EV rear
    # circle 0.25 behind its centre: 2 − 0.5 − 0.6
    assert float(lane_failure(jnp.array([2.0, LOWER_LANE_Y, 0.0, 0.0, 0.0]))) == pytest.approx(0.9, abs=1e-6)
    # EV beside the band, heading east: an HV circle centre stays 0.2 m inside the lane edge
    # (y = 0), so the band reaches y = −0.2
    assert float(lane_failure(jnp.array([0.0, 1.0, 0.0, 0.0, 0.0]))) == pytest.approx(1.0 + 0.2 - FOOTPRINT_HV_RADIUS, abs=1e-6)
    # a band of straight HVs only (heading 0) reaches its offset, here less than the lane allows
    straight = LaneBand(offset=0.3, heading=0.0)
    assert straight.circle_reach == pytest.approx(0.3)
    assert float(lane_failure(jnp.array([0.0, 1.0, 0.0, 0.0, 0.0]), straight)) == pytest.approx(1.0 + 0.45 - FOOTPRINT_HV_RADIUS, abs=1e-6)


def test_band_validation():
    with pytest.raises(ValueError, match="LaneBand"):
        LaneBand(offset=0.8)
    box = DEFAULT_BAND.disturbance_box()
    assert box.w_min == pytest.approx(math.cos(DEFAULT_BAND.heading)) and box.w_max == 1.0


def test_converged_value_is_a_fixed_point(tiny_lane_value_functions):
    """One more window of the solver changes the converged lattice by at most the tolerance."""
    vf = tiny_lane_value_functions.hv
    assert vf.game == "lane" and vf.metadata["t_hj"] is None
    grid = GridPreset.tiny().lane
    settings = hj.SolverSettings.with_accuracy(grid.accuracy, hamiltonian_postprocessor=hj.solver.backwards_reachable_tube)
    values = jnp.asarray(vf.values)
    more = hj.step(settings, precompute.make_dynamics("lane"), grid.to_hj(), 0.0, values,
                   -precompute.CONVERGENCE_WINDOW_S, progress_bar=False)
    change = float(jnp.max(jnp.abs(more - values)))
    assert change <= precompute.CONVERGENCE_TOL
    assert vf.metadata["residual"] <= precompute.CONVERGENCE_TOL
    # and it is not the failure set itself: the game moved the boundary
    assert float(jnp.max(jnp.abs(values - lane_failure(_nodes(grid))))) > 0.5


def _nodes(grid):
    axes = [jnp.asarray(c, jnp.float32) for c in grid.coordinates()]
    return jnp.stack(jnp.meshgrid(*axes, indexing="ij"), axis=-1)


def test_far_outside_the_lane_is_safe(tiny_lane_value_functions):
    """The EV in the other lane (heading west, any HV speed beside it) is safe for an in-lane HV."""
    vf = tiny_lane_value_functions.hv
    for x_hv in (-6.0, -1.0, 0.0, 2.0, 5.0):
        for v_h in (0.0, 2.0, 4.0):
            for ego_y in (0.75, 1.2):
                value = float(vf.value_between(*world([0.0, ego_y, math.pi, 1.0], [x_hv, LOWER_LANE_Y, 0.0, v_h])))
                assert value > 0.1, (x_hv, v_h, ego_y, value)


def test_stopped_in_front_of_a_close_fast_hv_is_unsafe(tiny_lane_value_functions, tiny_value_functions):
    """The trap the paper's 1 s game cannot see: stopped in the HV's lane, 3 m ahead of it."""
    ego, hv = world([3.0, LOWER_LANE_Y, 0.0, 0.0], [0.0, LOWER_LANE_Y, 0.0, 2.0])
    assert float(tiny_lane_value_functions.hv.value_between(ego, hv)) < 0
    assert float(tiny_value_functions.hv.value_between(ego, hv)) > 0  # myopic: "safe" for 1 s
    # well ahead at the HV's own top speed, the EV keeps its gap forever
    ego, hv = world([3.0, LOWER_LANE_Y, 0.0, 4.0], [0.0, LOWER_LANE_Y, 0.0, 4.0])
    assert float(tiny_lane_value_functions.hv.value_between(ego, hv)) > 0.5


def test_the_two_lanes_are_mirror_images(tiny_lane_value_functions):
    vf = tiny_lane_value_functions.hv
    east = float(vf.value_between(*world([2.5, -0.6, 0.3, 1.0], [0.0, -0.75, 0.0, 2.0])))
    west = float(vf.value_between(*world([-2.5, 0.6, 0.3 + math.pi, 1.0], [0.0, 0.75, math.pi, 2.0])))
    assert east == pytest.approx(west, abs=1e-5)


def test_lane_file_of_other_settings_is_refused_and_nothing_unconverged_is_cached(
    tiny_lane_value_functions, shield_cache_dir, tmp_path, monkeypatch
):
    grid = GridPreset.tiny().lane
    key = cache_key("lane", grid, "footprint", None)
    path = cache_path(key, "tiny", shield_cache_dir)
    assert path.is_file()
    other = dict(key, lane_band={"offset": 0.3, "heading": 0.1})
    with pytest.raises(CacheError, match=str(path)):
        load(path, other)
    with pytest.raises(ValueError, match="no horizon"):
        load_or_compute("lane", "tiny", cache_dir=tmp_path, t_hj=1.0)
    monkeypatch.setattr(precompute, "MAX_CONVERGENCE_S", 1.0)
    with pytest.raises(precompute.NotConvergedError, match="nothing was cached"):
        load_or_compute("lane", "tiny", cache_dir=tmp_path, progress=False)
    assert not any(tmp_path.iterdir())
