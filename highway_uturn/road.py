"""The U-turn road: a highway-env road network of two opposite lanes and the posts between them.

- Upper lane (``y ∈ [0, 1.5]``) runs west (θ = π), lower lane (``y ∈ [-1.5, 0]``) runs east
  (θ = 0); both are ``StraightLane`` edges of one ``RoadNetwork``, bounded by continuous
  lines at ``y = ±1.5`` and separated by a dashed centre line at ``y = 0``.
- The 20 posts of ``constants.POSTS_XY`` are circular :class:`Post` obstacles of radius
  0.1 m; highway-env's collision check (polygon separating axes) sees each as a closed
  regular polygon that circumscribes the circle.
- :class:`UTurnRoad` runs highway-env's pairwise ``handle_collisions`` but pre-selects the
  candidate pairs with one vectorised distance test (the same bounding-circle test that
  ``RoadObject._is_colliding`` applies first), and records which pairs touched.
"""

from __future__ import annotations

import math

import numpy as np
from highway_env.road.lane import LineType, StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.objects import Obstacle, RoadObject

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

# Road network node names: the lower lane runs WEST -> EAST, the upper lane EAST -> WEST.
WEST, EAST = "west", "east"
LOWER_LANE_INDEX = (WEST, EAST, 0)
UPPER_LANE_INDEX = (EAST, WEST, 0)

# Sides of the circumscribing polygon of a post. The polygon overestimates the circle by
# r (1 / cos(pi / n) - 1) = 2 mm at n = 16: a contact is never missed, only reported
# at most 2 mm early.
POST_POLYGON_SIDES = 16


def make_network() -> RoadNetwork:
    """The two-lane road network (x from ``ROAD_X_MIN`` to ``ROAD_X_MAX``).

    The lanes' speed limit is the speed bound, so IDM targets are never clipped below it.
    ``line_types[0]`` is the lane's right-hand side (lateral −w/2), ``[1]`` its left-hand
    side; the centre line belongs to the lower lane only, so it is drawn once.
    """
    network = RoadNetwork()
    lanes = (  # (from, to, start x, end x, y, line types)
        (WEST, EAST, ROAD_X_MIN, ROAD_X_MAX, LOWER_LANE_Y, (LineType.CONTINUOUS_LINE, LineType.STRIPED)),
        (EAST, WEST, ROAD_X_MAX, ROAD_X_MIN, UPPER_LANE_Y, (LineType.CONTINUOUS_LINE, LineType.NONE)),
    )
    for start, end, x0, x1, y, line_types in lanes:
        network.add_lane(
            start, end, StraightLane([x0, y], [x1, y], width=LANE_WIDTH, line_types=line_types, speed_limit=SPEED_MAX)
        )
    return network


class Post(Obstacle):
    """A circular post (radius ``POST_RADIUS``) on the centre line.

    ``LENGTH``/``WIDTH`` are the circle's diameter, so highway-env's bounding-circle
    pre-check uses the circumscribed square's diagonal (conservative).
    """

    LENGTH = 2 * POST_RADIUS
    WIDTH = 2 * POST_RADIUS
    RADIUS = POST_RADIUS

    def __init__(self, road: Road, position: np.ndarray, index: int) -> None:
        super().__init__(road, position, heading=0.0, speed=0.0)
        self.index = index
        angles = 2 * math.pi * np.arange(POST_POLYGON_SIDES + 1) / POST_POLYGON_SIDES
        circumradius = self.RADIUS / math.cos(math.pi / POST_POLYGON_SIDES)
        polygon = self.position + circumradius * np.stack([np.cos(angles), np.sin(angles)], axis=1)
        polygon[-1] = polygon[0]  # closed exactly, as highway-env's SAT expects
        self._polygon = polygon

    @property
    def name(self) -> str:
        return f"post{self.index}"

    def polygon(self) -> np.ndarray:
        """Closed ``(POST_POLYGON_SIDES + 1, 2)`` polygon circumscribing the circle (posts do not move)."""
        return self._polygon


class Divider(Obstacle):
    """A wall from ``start (2,)`` to ``end (2,)`` (m), as thick as a post: with the posts at its
    ends, the posts swept along the segment. Touching it is a collision with ``"divider"``."""

    RADIUS = POST_RADIUS

    def __init__(self, road: Road, start: np.ndarray, end: np.ndarray) -> None:
        start, end = np.asarray(start, dtype=float), np.asarray(end, dtype=float)
        direction = end - start
        self.LENGTH = float(np.hypot(*direction))  # per instance: highway-env's pre-check reads it
        self.WIDTH = 2 * POST_RADIUS
        super().__init__(road, (start + end) / 2, heading=float(np.arctan2(direction[1], direction[0])), speed=0.0)
        normal = np.array([-direction[1], direction[0]]) / max(self.LENGTH, 1e-12) * POST_RADIUS
        self.segment = np.stack([start, end])
        self._polygon = np.array([start + normal, end + normal, end - normal, start - normal, start + normal])

    @property
    def name(self) -> str:
        return "divider"

    def polygon(self) -> np.ndarray:
        """Closed ``(5, 2)`` rectangle between the segment's ends (walls do not move)."""
        return self._polygon


class UTurnRoad(Road):
    """A highway-env ``Road`` whose collision pass is vectorised and records its contacts.

    ``contacts`` holds the ``(a, b)`` pairs found intersecting since :meth:`clear_contacts`.
    """

    def __init__(self, network: RoadNetwork, np_random: np.random.Generator) -> None:
        super().__init__(network=network, np_random=np_random, record_history=False)
        self.contacts: list[tuple[RoadObject, RoadObject]] = []

    def clear_contacts(self) -> None:
        self.contacts = []

    def step(self, dt: float) -> None:
        """Advance every vehicle by ``dt`` (s), then check collisions as highway-env does.

        Every pair (vehicle, vehicle) and (vehicle, object) whose bounding circles could
        touch is handed to highway-env's ``RoadObject.handle_collisions`` (polygon check).
        """
        for vehicle in self.vehicles:
            vehicle.step(dt)
        self.check_collisions(dt)

    def check_collisions(self, dt: float) -> None:
        """Hand every pair that may touch within ``dt`` (s) to highway-env's check; record contacts."""
        if not self.vehicles:
            return
        bodies = self.vehicles + self.objects
        n_vehicles = len(self.vehicles)
        object_positions, object_radii = self._static_objects()
        positions = np.concatenate([np.array([v.position for v in self.vehicles]), object_positions])
        radii = np.concatenate([[v.diagonal / 2 for v in self.vehicles], object_radii])
        reach = np.array([abs(v.speed) * dt for v in self.vehicles])
        distance = np.sqrt(np.sum((positions[:n_vehicles, None, :] - positions[None, :, :]) ** 2, axis=-1))
        # RoadObject._is_colliding skips a pair when distance > (d_a + d_b)/2 + speed_a dt.
        candidate = distance <= radii[:n_vehicles, None] + radii[None, :] + reach[:, None]
        candidate &= np.arange(len(bodies))[None, :] > np.arange(n_vehicles)[:, None]
        for i, j in zip(*np.nonzero(candidate)):
            self._check_pair(bodies[i], bodies[j], dt)

    def _static_objects(self) -> tuple[np.ndarray, np.ndarray]:
        # Road objects (posts) do not move: their positions are cached per object list.
        key = tuple(id(o) for o in self.objects)
        if getattr(self, "_objects_key", None) != key:
            self._objects_key = key
            self._objects_cache = (
                np.array([o.position for o in self.objects]).reshape(-1, 2),
                np.array([o.diagonal / 2 for o in self.objects]),
            )
        return self._objects_cache

    def _check_pair(self, a: RoadObject, b: RoadObject, dt: float) -> None:
        # handle_collisions only ever sets `crashed`; clear it to see whether this pair did.
        crashed = (a.crashed, b.crashed)
        a.crashed = b.crashed = False
        a.handle_collisions(b, dt)
        if a.crashed or b.crashed:
            self.contacts.append((a, b))
        a.crashed = a.crashed or crashed[0]
        b.crashed = b.crashed or crashed[1]


def make_posts(road: Road) -> list[Post]:
    """One :class:`Post` per row of ``constants.POSTS_XY``."""
    return [Post(road, np.array(xy, dtype=float), index) for index, xy in enumerate(POSTS_XY)]


def make_divider(road: Road, segments: np.ndarray) -> list[Divider]:
    """One :class:`Divider` per wall of ``segments (S, 2, 2)``
    (:func:`highway_uturn.geometry.divider_segments`)."""
    return [Divider(road, start, end) for start, end in np.asarray(segments, dtype=float).reshape(-1, 2, 2)]
