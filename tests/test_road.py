"""highway_uturn.road: the network, the posts' polygons, and the vectorised collision pass
against highway-env's own pairwise check over every pair."""

from __future__ import annotations

import math

import numpy as np
import pytest

from highway_uturn.constants import (
    LANE_WIDTH,
    LOWER_LANE_Y,
    POST_RADIUS,
    POSTS_XY,
    ROAD_X_MAX,
    ROAD_X_MIN,
    SPEED_MAX,
    UPPER_LANE_Y,
)
from highway_uturn.road import (
    LOWER_LANE_INDEX,
    POST_POLYGON_SIDES,
    UPPER_LANE_INDEX,
    Post,
    UTurnRoad,
    make_network,
    make_posts,
)
from highway_uturn.vehicles import EgoVehicle


def test_network_has_the_two_opposite_lanes():
    network = make_network()
    lower, upper = network.get_lane(LOWER_LANE_INDEX), network.get_lane(UPPER_LANE_INDEX)
    np.testing.assert_allclose(lower.start, [ROAD_X_MIN, LOWER_LANE_Y])
    np.testing.assert_allclose(lower.end, [ROAD_X_MAX, LOWER_LANE_Y])
    np.testing.assert_allclose(upper.start, [ROAD_X_MAX, UPPER_LANE_Y])
    np.testing.assert_allclose(upper.end, [ROAD_X_MIN, UPPER_LANE_Y])
    assert lower.heading == pytest.approx(0.0) and abs(upper.heading) == pytest.approx(math.pi)
    assert lower.width == upper.width == LANE_WIDTH
    assert lower.speed_limit == upper.speed_limit == SPEED_MAX
    # The lanes meet at y = 0 and end at the road boundaries y = ±1.5.
    assert lower.on_lane(np.array([0.0, -0.01])) and not lower.on_lane(np.array([0.0, 0.01]))
    assert upper.on_lane(np.array([0.0, 0.01])) and not upper.on_lane(np.array([0.0, 1.51]))
    assert len(network.lanes_list()) == 2


def test_posts_are_closed_polygons_that_circumscribe_their_circle():
    road = UTurnRoad(make_network(), np.random.default_rng(0))
    posts = make_posts(road)
    assert [p.name for p in posts] == [f"post{i}" for i in range(len(POSTS_XY))]
    np.testing.assert_array_equal([p.position for p in posts], POSTS_XY)
    for post in posts:
        polygon = post.polygon()
        assert polygon.shape == (POST_POLYGON_SIDES + 1, 2)
        np.testing.assert_array_equal(polygon[0], polygon[-1])
        # Every edge's distance from the centre (the apothem) is the post radius: the circle
        # touches each edge from inside, so the polygon contains it and errs by at most 2 mm.
        a, b = polygon[:-1] - post.position, polygon[1:] - post.position
        apothem = np.abs(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]) / np.linalg.norm(b - a, axis=1)
        np.testing.assert_allclose(apothem, POST_RADIUS, rtol=1e-12)
        assert np.linalg.norm(a, axis=1).max() - POST_RADIUS < 2.1e-3
    assert Post.LENGTH == Post.WIDTH == 2 * POST_RADIUS


def _scene(rng, n_vehicles):
    road = UTurnRoad(make_network(), rng)
    for _ in range(n_vehicles):
        state = [rng.uniform(-1.5, 1.5), rng.uniform(-1.0, 1.0), rng.uniform(-math.pi, math.pi), rng.uniform(0, 4)]
        road.vehicles.append(EgoVehicle(road, np.array(state)))
    road.objects = [Post(road, np.array([x, 0.0]), i) for i, x in enumerate(np.arange(-1.5, 2.0, 0.5))]
    return road


def _brute_force_contacts(road, dt):
    """Pairs (indices into vehicles + objects) that highway-env's own check finds touching."""
    bodies = road.vehicles + road.objects
    pairs = []
    for i in range(len(road.vehicles)):
        for j in range(i + 1, len(bodies)):
            a, b = bodies[i], bodies[j]
            saved = a.crashed, b.crashed
            a.crashed = b.crashed = False
            a.handle_collisions(b, dt)
            if a.crashed or b.crashed:
                pairs.append((i, j))
            a.crashed, b.crashed = saved
    return pairs


@pytest.mark.parametrize("seed", range(6))
def test_check_collisions_finds_exactly_the_pairs_highway_env_finds(seed):
    rng = np.random.default_rng(seed)
    road = _scene(rng, 6)
    expected = _brute_force_contacts(road, 0.1)
    assert expected, "a scene this crowded has contacts"
    road.check_collisions(0.1)
    bodies = road.vehicles + road.objects
    index = {id(b): k for k, b in enumerate(bodies)}
    assert sorted((index[id(a)], index[id(b)]) for a, b in road.contacts) == expected
    touched = {k for pair in expected for k in pair}
    assert [b.crashed for b in bodies] == [k in touched for k in range(len(bodies))]


def test_contacts_are_recorded_per_pass_and_earlier_crashes_are_kept():
    road = UTurnRoad(make_network(), np.random.default_rng(0))
    ev = EgoVehicle(road, np.array([0.0, 0.5, 0.0, 1.0]))
    far = EgoVehicle(road, np.array([5.0, -0.75, 0.0, 1.0]))
    road.vehicles += [ev, far]
    road.objects = [Post(road, np.array([0.5, 0.35]), 0), Post(road, np.array([3.0, 0.0]), 1)]  # at a corner
    road.check_collisions(0.1)
    assert [(a.name, b.name) for a, b in road.contacts] == [("ev", "post0")]
    assert ev.crashed and road.objects[0].crashed and not far.crashed and not road.objects[1].crashed
    road.clear_contacts()
    ev.set_state(np.array([0.0, 0.75, 0.0, 1.0]))  # clear of every post now
    road.check_collisions(0.1)
    assert road.contacts == [] and ev.crashed  # the earlier crash stays on the vehicle
    assert UTurnRoad(make_network(), np.random.default_rng(0)).check_collisions(0.1) is None  # no vehicles


def test_road_step_moves_the_vehicles_then_checks():
    road = UTurnRoad(make_network(), np.random.default_rng(0))
    ev = EgoVehicle(road, np.array([0.0, 0.5, 0.0, 1.0]))  # front bumper at x = 0.5
    road.vehicles.append(ev)
    road.objects = [Post(road, np.array([0.85, 0.5]), 0)]  # its near edge at x = 0.75
    found = []
    for _ in range(3):
        ev.set_control(np.array([0.0, 0.0]))
        road.step(0.1)  # 0.1 m closer each period
        found.append([(a.name, b.name) for a, b in road.contacts])
    np.testing.assert_allclose(ev.state, [0.3, 0.5, 0.0, 1.0], atol=1e-12)
    assert found == [[], [], [("ev", "post0")]]  # gaps 0.15, 0.05, then −0.05 m
