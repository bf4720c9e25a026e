"""Vehicles of the U-turn world: the unicycle EV and the HVs, as highway-env ``Vehicle``s.

Every vehicle moves by the exact zero-order-hold unicycle of ``highway_uturn.kinematics``:
``act`` fixes the control ``[w, a]`` for one control period (clipped to the vehicle's box,
acceleration reduced to respect the speed bounds over the whole period), and each ``step(dt)``
of the simulator evaluates ``unicycle_flow`` from the start-of-period state at the elapsed
time, so that after the period the state is exactly ``unicycle_step(state, control, DT, box)``
however many substeps the simulator takes.

HVs (:class:`HumanVehicle` subclasses of highway-env's ``IDMVehicle``) decide their control
once per period from their own state and the EV's (both at the start of the period):

- ``cooperative``: IDM behind the nearest leader in its lane, which may be the EV once the
  EV's body reaches into the lane (it yields to a preceding EV);
- ``oblivious``: IDM behind HVs only, at its initial speed (ignores the EV);
- ``adversarial``: maximum acceleration, braking only by the IDM interaction term for a
  preceding HV (contests the right of way, but does not rear-end the other HV);
- ``random``: uniform random controls in the HV box from the environment's RNG;
- a caller's ``policy(hv_state, ev_state) -> (w_h, a_h)``.

All of them steer by the same lane keeping (except ``random`` and caller policies), and
every output is clipped to ``HV_CONTROL_BOX``: no HV can leave its bounds.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np
from highway_env.road.road import LaneIndex, Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from highway_uturn.constants import (
    DT,
    EV_CONTROL_BOX,
    HV_CONTROL_BOX,
    IDM_ACC_MAX,
    IDM_COMFORT_ACC_MAX,
    IDM_COMFORT_ACC_MIN,
    IDM_DELTA,
    IDM_DISTANCE_WANTED,
    IDM_TIME_WANTED,
    SPEED_MAX,
    SPEED_MIN,
    VEHICLE_LENGTH,
    VEHICLE_WIDTH,
    ControlBox,
)
from highway_uturn.kinematics import clip_control, effective_acceleration, lane_keeping_yaw_rate, unicycle_flow

HVPolicy = Callable[[np.ndarray, np.ndarray], Any]
"""``policy(hv_state (4,), ev_state (4,)) -> (w_h, a_h)``; its output is clipped to the HV box."""

# Elapsed times within this much of DT count as the end of the period (float sums of dt).
_PERIOD_TOLERANCE = 1e-9


def half_extent(length: float, width: float, angle: float) -> float:
    """Half the extent (m) of a ``length`` × ``width`` rectangle along the axis at ``angle``
    (rad) to its normal, i.e. how far its corners reach sideways when it is turned by ``angle``."""
    return length / 2 * abs(math.sin(angle)) + width / 2 * abs(math.cos(angle))


class UnicycleKinematics:
    """Mixin for highway-env vehicles: exact ZOH unicycle motion over one control period.

    ``BOX`` bounds the control. ``control`` is the ``(2,)`` control of the current period.
    """

    BOX: ClassVar[ControlBox] = EV_CONTROL_BOX
    LENGTH = VEHICLE_LENGTH
    WIDTH = VEHICLE_WIDTH
    MAX_SPEED = SPEED_MAX
    MIN_SPEED = SPEED_MIN

    # Attributes of highway-env's RoadObject that this mixin reads and writes.
    position: np.ndarray
    heading: float
    speed: float
    impact: Any

    def _init_kinematics(self) -> None:
        self.control = np.zeros(2)
        self._period_start = self.state
        self._period_accel = 0.0
        self._elapsed = 0.0
        self._segment: np.ndarray | None = None  # (S, 4) states at the planned substeps
        self._segment_dt = 0.0
        self._substep = 0

    @property
    def state(self) -> np.ndarray:
        """``(4,)`` ``[px, py, θ, v]`` (a new array)."""
        return np.array([self.position[0], self.position[1], self.heading, self.speed])

    def set_state(self, state: np.ndarray) -> None:
        self.position = np.array(state[:2], dtype=float)
        self.heading = float(state[2])
        self.speed = float(state[3])

    def set_control(self, control: np.ndarray) -> None:
        """Hold ``control`` ``[w, a]`` (clipped to ``BOX``) for the period starting now."""
        self.control = clip_control(np.asarray(control, dtype=float), self.BOX)
        self._period_start = self.state
        self._period_accel = float(effective_acceleration(self.speed, self.control[1], DT))
        self._elapsed = 0.0
        self._segment = None
        self._substep = 0

    def set_segment(self, segment: np.ndarray, dt: float) -> None:
        """Precomputed ``(S, 4)`` states of this period at ``dt, 2 dt, …, DT`` (see :func:`plan_period`)."""
        self._segment, self._segment_dt, self._substep = segment, dt, 0

    def step(self, dt: float) -> None:
        """Advance ``dt`` (s) along the period's exact flow (highway-env's ``impact`` is ignored)."""
        self._elapsed += dt
        if self._elapsed > DT + _PERIOD_TOLERANCE:
            raise RuntimeError(f"stepped {self._elapsed} s into a {DT} s control period without a new control")
        if self._segment is not None and dt == self._segment_dt and self._substep < len(self._segment):
            state = self._segment[self._substep]
        else:
            t = DT if self._elapsed >= DT - _PERIOD_TOLERANCE else self._elapsed
            state = unicycle_flow(self._period_start, self.control[0], self._period_accel, t)
        self._substep += 1
        self.set_state(state)
        self.impact = None

    @property
    def name(self) -> str:
        return getattr(self, "_name", type(self).__name__)


class EgoVehicle(UnicycleKinematics, Vehicle):
    """The EV: a unicycle with ``EV_CONTROL_BOX`` bounds, driven by the env's action."""

    BOX = EV_CONTROL_BOX

    def __init__(self, road: Road, state: np.ndarray) -> None:
        super().__init__(road, np.array(state[:2], dtype=float), float(state[2]), float(state[3]))
        self._name = "ev"
        self._init_kinematics()

    def act(self, action: Any = None) -> None:
        """Controls come from the env's action (``set_control``); highway-env's ``act`` is a no-op."""

    def on_state_update(self) -> None:
        """No lane bookkeeping: the EV leaves its lane on purpose."""


class HumanVehicle(UnicycleKinematics, IDMVehicle):
    """An HV: IDM longitudinal control, lane keeping, unicycle with ``HV_CONTROL_BOX`` bounds.

    Subclasses set ``MODE`` and override :meth:`decide`. The HV follows the lane it starts on
    (no lane changes) and looks for leaders among ``road.vehicles`` only: posts are ignored.
    """

    BOX = HV_CONTROL_BOX
    MODE: ClassVar[str] = "idm"
    YIELDS_TO_EV: ClassVar[bool] = False

    ACC_MAX = IDM_ACC_MAX
    COMFORT_ACC_MAX = IDM_COMFORT_ACC_MAX
    COMFORT_ACC_MIN = IDM_COMFORT_ACC_MIN
    DISTANCE_WANTED = IDM_DISTANCE_WANTED
    TIME_WANTED = IDM_TIME_WANTED
    DELTA = IDM_DELTA

    def __init__(self, road: Road, state: np.ndarray, lane_index: LaneIndex, index: int) -> None:
        super().__init__(
            road,
            np.array(state[:2], dtype=float),
            heading=float(state[2]),
            speed=float(state[3]),
            target_lane_index=lane_index,
            target_speed=float(state[3]),
            enable_lane_change=False,
        )
        self.lane_index = lane_index
        self.lane = road.network.get_lane(lane_index)
        self.index = index
        self._name = f"hv{index}"
        self.ego: UnicycleKinematics | None = None
        self._init_kinematics()

    @property
    def mode(self) -> str:
        return self.MODE

    def on_state_update(self) -> None:
        """The HV keeps the lane it started on: no closest-lane search."""

    def act(self, action: Any = None) -> None:
        """Decide this period's control from the current (start-of-period) states."""
        ev_state = self.ego.state if self.ego is not None else None
        control = np.asarray(self.decide(ev_state), dtype=float)
        if control.shape != (2,) or not np.all(np.isfinite(control)):
            raise ValueError(f"{self.name} ({self.mode}) produced control {control!r}; expected 2 finite numbers")
        self.set_control(control)

    def decide(self, ev_state: np.ndarray | None) -> np.ndarray:
        """``(2,)`` ``[w_h, a_h]`` before clipping (overridden per mode)."""
        return np.array([self.lane_keeping_yaw_rate(), self.idm_acceleration(include_ev=self.YIELDS_TO_EV)])

    # --- lateral -------------------------------------------------------------------
    def lane_keeping_yaw_rate(self) -> float:
        """Yaw rate (rad/s) that steers back to the lane centre line."""
        _, lateral = self.lane.local_coordinates(self.position)
        return float(lane_keeping_yaw_rate(lateral, self.heading - self.lane.heading))

    # --- longitudinal --------------------------------------------------------------
    def leader(self, include_ev: bool) -> Vehicle | None:
        """Nearest vehicle ahead in this HV's lane (other HVs; the EV when ``include_ev``).

        An HV counts when its centre is in the lane; the EV when any corner of its
        footprint is inside the lane's lateral extent. Posts (road objects) never count.
        """
        s_self, _ = self.lane.local_coordinates(self.position)
        half_width = self.lane.width / 2
        best, best_s = None, math.inf
        for other in self.road.vehicles:
            if other is self:
                continue
            if other is self.ego:
                if not include_ev:
                    continue
                s_other, lateral = self.lane.local_coordinates(other.position)
                reach = half_extent(other.LENGTH, other.WIDTH, other.heading - self.lane.heading)
                if abs(lateral) - reach >= half_width:
                    continue
            else:
                s_other, lateral = self.lane.local_coordinates(other.position)
                if abs(lateral) >= half_width:
                    continue
            if s_self < s_other < best_s:
                best, best_s = other, s_other
        return best

    def idm_acceleration(self, include_ev: bool) -> float:
        """IDM acceleration (m/s²) towards ``target_speed`` behind :meth:`leader`."""
        return float(self.acceleration(self, front_vehicle=self.leader(include_ev)))

    def interaction_acceleration(self, front: Vehicle | None) -> float:
        """The IDM's interaction term alone: ``−a (s*/s)²`` (0 without a leader)."""
        if front is None:
            return 0.0
        gap = max(self.lane_distance_to(front), 1e-3)
        return -self.COMFORT_ACC_MAX * (self.desired_gap(self, front) / gap) ** 2


class CooperativeVehicle(HumanVehicle):
    """Yields to a preceding EV: IDM with the EV as a possible leader."""

    MODE = "cooperative"
    YIELDS_TO_EV = True


class ObliviousVehicle(HumanVehicle):
    """Ignores the EV: IDM at its initial speed behind other HVs only."""

    MODE = "oblivious"


class AdversarialVehicle(HumanVehicle):
    """Accelerates at the maximum to contest the right of way; brakes only for a preceding HV."""

    MODE = "adversarial"

    def decide(self, ev_state: np.ndarray | None) -> np.ndarray:
        accel = self.ACC_MAX + self.interaction_acceleration(self.leader(include_ev=False))
        return np.array([self.lane_keeping_yaw_rate(), accel])


class RandomVehicle(HumanVehicle):
    """Uniform random controls in the HV box, drawn each period from the road's (env's) RNG."""

    MODE = "random"

    def decide(self, ev_state: np.ndarray | None) -> np.ndarray:
        return self.road.np_random.uniform(self.BOX.low, self.BOX.high)


class PolicyVehicle(HumanVehicle):
    """Driven by a caller's ``policy(hv_state, ev_state) -> (w_h, a_h)``, clipped to the HV box.

    Its mode is ``getattr(policy, "name", "custom")``.
    """

    MODE = "custom"

    def __init__(self, road: Road, state: np.ndarray, lane_index: LaneIndex, index: int, policy: HVPolicy) -> None:
        if not callable(policy):
            raise ValueError(f"HV policy {index} must be callable, got {type(policy).__name__}")
        self.policy = policy
        super().__init__(road, state, lane_index, index)

    @property
    def mode(self) -> str:
        return str(getattr(self.policy, "name", "custom"))

    def decide(self, ev_state: np.ndarray | None) -> np.ndarray:
        ev = ev_state if ev_state is not None else np.full(4, np.nan)
        return np.asarray(self.policy(self.state, ev), dtype=float).reshape(-1)


def plan_period(vehicles: list[UnicycleKinematics], substeps: int) -> None:
    """Give every vehicle its states at the ``substeps`` equal substeps of this period.

    One vectorised ``unicycle_flow`` over all vehicles and substeps; the last substep is
    evaluated at exactly ``DT``, so it equals ``unicycle_step`` of each vehicle's control.
    Call after every vehicle's ``set_control``.
    """
    if not vehicles:
        return
    times = DT * np.arange(1, substeps + 1) / substeps
    times[-1] = DT
    starts = np.array([v._period_start for v in vehicles])  # (N, 4)
    yaw_rates = np.array([v.control[0] for v in vehicles])
    accels = np.array([v._period_accel for v in vehicles])
    states = unicycle_flow(starts[None], yaw_rates[None], accels[None], times[:, None])  # (S, N, 4)
    dt = DT / substeps
    for index, vehicle in enumerate(vehicles):
        vehicle.set_segment(states[:, index], dt)


HV_CLASSES: dict[str, type[HumanVehicle]] = {
    cls.MODE: cls for cls in (CooperativeVehicle, ObliviousVehicle, AdversarialVehicle, RandomVehicle)
}


def make_hv(
    road: Road, state: np.ndarray, lane_index: LaneIndex, index: int, mode: str, policy: HVPolicy | None = None
) -> HumanVehicle:
    """An HV of ``mode`` (ignored when ``policy`` is given) at ``state`` on ``lane_index``."""
    if policy is not None:
        return PolicyVehicle(road, state, lane_index, index, policy)
    if mode not in HV_CLASSES:
        raise ValueError(f"unknown HV mode {mode!r} for hv{index}; choose one of {', '.join(HV_CLASSES)}")
    return HV_CLASSES[mode](road, state, lane_index, index)
