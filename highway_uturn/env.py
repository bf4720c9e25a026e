"""``uturn-v0``: the unprotected U-turn of the DualShield paper as a highway-env environment.

The EV starts in the upper (westbound) lane at ``EV_INITIAL_STATE`` and must U-turn through
the opening between the posts into the lower (eastbound) lane, where ``config["hv_count"]``
HVs (the paper's 2 by default, up to 8) approach from the west; ``config["oncoming_count"]``
more (none by default, up to 4) drive west in the EV's start lane from behind it. See
``docs/environment.md`` for the full description; in short:

- action ``[w, a]`` (rad/s, m/s²) in ``EV_CONTROL_BOX``, clipped to it; NaN, inf or a wrong
  shape raise ``ValueError`` (``config["action"]["normalized"]`` maps ``[-1, 1]²`` onto it);
- observation ``{"ego": (4,), "hvs": (M, 4), "posts": (20, 2), "divider": (W, 2, 2)}`` float64,
  headings in ``[-π, π)``; ``M = hv_count + oncoming_count``, the target lane's HVs first;
- one ``step`` is one control period ``DT``: every vehicle moves by the exact unicycle
  ``unicycle_step`` (EV box for the EV, HV box for the HVs); collisions are checked on
  ``simulation_frequency / policy_frequency`` intermediate states of the same exact flow;
- the episode terminates on an EV collision and is truncated after ``EPISODE_STEPS`` steps;
- config: only the keys of ``default_config()`` (an unknown key is a ``ValueError``, stricter
  than highway-env, which ignores them); ``render_mode`` is ``"rgb_array"`` or ``None``;
- ``reset(seed=..., options=...)`` options: ``"hv_count"``, ``"oncoming_count"`` (this
  episode's counts), ``"hv_speeds"`` (M,), ``"hv_x"`` (M,),
  ``"hv_modes"`` (M,) strings, ``"hv_policies"`` (M,) of ``None`` or
  ``policy(hv_state, ev_state) -> (w_h, a_h)``, ``"ev_state"`` (4,), ``"config"`` (dict);
  what is not fixed is drawn from the env's seeded RNG.
"""

from __future__ import annotations

import functools
import math
import numbers
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium
import numpy as np
from highway_env.envs.common.abstract import AbstractEnv

from highway_uturn import geometry
from highway_uturn.constants import (
    DT,
    EPISODE_STEPS,
    DIVIDER_MODES,
    EV_INITIAL_STATE,
    GOAL_STATE,
    HV_CONTROL_BOX,
    HV_COUNT,
    HV_MODES,
    HV_MODES_PAPER,
    HV_SPEED_RANGE,
    HV_X_RANGES,
    LOWER_LANE_Y,
    MAX_HV_COUNT,
    MAX_ONCOMING_COUNT,
    ONCOMING_COUNT,
    ONCOMING_X_RANGES,
    POSTS_XY,
    SPEED_MAX,
    SPEED_MIN,
    UPPER_LANE_Y,
    VEHICLE_LENGTH,
)
from highway_uturn.kinematics import wrap_angle
from highway_uturn.rendering import Polyline, ScalarField, UTurnRenderer
from highway_uturn.road import LOWER_LANE_INDEX, UPPER_LANE_INDEX, UTurnRoad, make_divider, make_network, make_posts
from highway_uturn.spaces import UnicycleAction, UTurnObservation
from highway_uturn.task import completion_time, in_target_state, off_road, success_onset
from highway_uturn.vehicles import EgoVehicle, HumanVehicle, HVPolicy, make_hv, plan_period

COUNT_KEYS = ("hv_count", "oncoming_count")
OPTION_KEYS = (*COUNT_KEYS, "hv_speeds", "hv_x", "hv_modes", "hv_policies", "ev_state", "config")
REWARD_KEYS = ("progress_reward", "target_reward", "collision_reward", "off_road_reward")

_KEEP = object()  # set_overlays: "leave this overlay as it is"


class UTurnEnv(AbstractEnv):
    """The U-turn environment (see the module docstring and ``docs/environment.md``)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    hvs: list[HumanVehicle]

    def __init__(self, config: dict | None = None, render_mode: str | None = None) -> None:
        check_render_mode(render_mode)
        self.hvs = []
        self._options: dict[str, Any] = {}
        self._renderer: UTurnRenderer | None = None
        self._polylines: tuple[Polyline, ...] = ()
        self._scalar_field: ScalarField | None = None
        super().__init__(config=config, render_mode=render_mode)

    # --- configuration -----------------------------------------------------------------
    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(
            {
                "observation": {"type": "UTurnObservation"},
                "action": {"type": "UnicycleAction", "normalized": False},
                # 3 collision checks per 0.1 s step: at 4 m/s a body moves 0.13 m between
                # checks, less than the thinnest pair of shapes (post 0.2 m + EV 0.4 m).
                "simulation_frequency": 30,
                "policy_frequency": round(1 / DT),
                "episode_steps": EPISODE_STEPS,
                # "solid": adjacent posts of each row joined by a wall (the opening the only way
                # across); "posts": the posts alone, 1 m apart (the permissive world).
                "divider": "solid",
                # HVs in the target lane (the paper's 2) and oncoming in the start lane (ours).
                "hv_count": HV_COUNT,
                "oncoming_count": ONCOMING_COUNT,
                # Defaults for the HVs, overridden by reset options; None = drawn per reset.
                "hv_modes": None,
                "hv_policies": None,
                # Reward (see _rewards and docs/environment.md).
                "progress_reward": 1.0,
                "target_reward": 0.1,
                "collision_reward": -5.0,
                "off_road_reward": -0.5,
                # Rendering: fixed camera on the whole scene, north up.
                "screen_width": 1040,
                "screen_height": 200,
                "scaling": 40.0,  # px per m
                "camera_center": [1.5, 0.0],  # world point (m) at the centre of the frame
                "show_hud": True,
            }
        )
        return config

    def configure(self, config: Mapping[str, Any] | None) -> None:
        """Update the config with ``config``; ``ValueError`` (and no change) for an unknown
        key or a value out of its domain (see :func:`check_config`)."""
        if config is not None and not isinstance(config, Mapping):
            raise ValueError(f"config must be a dict, got {type(config).__name__}")
        if config:
            check_config({**self.config, **config}, self.default_config())
        super().configure(dict(config) if config else None)

    @property
    def hv_counts(self) -> tuple[int, int]:
        """This episode's ``(target-lane HVs, oncoming HVs)``: the reset options', else the config's."""
        return (int(self._options.get("hv_count", self.config["hv_count"])),
                int(self._options.get("oncoming_count", self.config["oncoming_count"])))

    @property
    def hv_count(self) -> int:
        """HVs in the observation: ``sum(hv_counts)``, the target lane's first."""
        return sum(self.hv_counts)

    @property
    def divider(self) -> np.ndarray:
        """The divider's walls ``(S, 2, 2)`` (m): the rows of posts joined in the ``"solid"``
        world, none (``(0, 2, 2)``) in the ``"posts"`` one."""
        return _divider_walls(self.config["divider"])

    @property
    def substeps(self) -> int:
        return _substeps(self.config)

    def update_metadata(self, video_real_time_ratio: int = 1) -> None:
        # Stock highway-env writes into the class-level dict; keep ours per instance.
        self.metadata = {**type(self).metadata, "render_fps": video_real_time_ratio * self.config["policy_frequency"]}

    def define_spaces(self) -> None:
        action_config = {k: v for k, v in self.config["action"].items() if k != "type"}
        self.observation_type = UTurnObservation(self)
        self.action_type = UnicycleAction(self, **action_config)
        self.observation_space = self.observation_type.space()
        self.action_space = self.action_type.space()

    # --- reset -------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        self._options = self._validate_options(options)
        return super().reset(seed=seed, options=options)

    def _validate_options(self, options: Mapping[str, Any] | None) -> dict[str, Any]:
        options = dict(options or {})
        unknown = set(options) - set(OPTION_KEYS)
        if unknown:
            raise ValueError(f"unknown reset options {sorted(unknown)}; known: {', '.join(OPTION_KEYS)}")
        out: dict[str, Any] = {}
        config = {**self.config, **(options.get("config") or {})}  # the counts this reset will read
        for key in COUNT_KEYS:
            if options.get(key) is not None:
                _check_count(key, options[key], f"reset option {key}")
                out[key] = int(options[key])
        m = sum(out.get(key, config[key]) for key in COUNT_KEYS)
        if options.get("hv_speeds") is not None:
            speeds = _float_vector(options["hv_speeds"], m, "hv_speeds")
            if np.any(speeds < SPEED_MIN) or np.any(speeds > SPEED_MAX):
                raise ValueError(f"hv_speeds must lie in [{SPEED_MIN}, {SPEED_MAX}] m/s, got {speeds.tolist()}")
            out["hv_speeds"] = speeds
        if options.get("hv_x") is not None:
            out["hv_x"] = _float_vector(options["hv_x"], m, "hv_x")
        if options.get("hv_modes") is not None:
            out["hv_modes"] = _modes(options["hv_modes"], m, "hv_modes")
        if options.get("hv_policies") is not None:
            out["hv_policies"] = _policies(options["hv_policies"], m, "hv_policies")
        if options.get("ev_state") is not None:
            ev = _float_vector(options["ev_state"], 4, "ev_state")
            if not SPEED_MIN <= ev[3] <= SPEED_MAX:
                raise ValueError(f"ev_state speed must lie in [{SPEED_MIN}, {SPEED_MAX}] m/s, got {ev[3]}")
            out["ev_state"] = ev
        return out

    def _draw_scenario(self) -> tuple[np.ndarray, np.ndarray, tuple[str, ...], tuple[HVPolicy | None, ...]]:
        """HV speeds, x positions, modes and policies: options, else config, else the RNG.

        All random values are always drawn, in a fixed order, so fixing some of them does
        not change the others (nor the random HVs' later draws).
        """
        (n, k), rng = self.hv_counts, self.np_random
        m = n + k
        speeds = rng.uniform(HV_SPEED_RANGE[0], HV_SPEED_RANGE[1], size=n)
        xs = np.array([rng.uniform(low, high) for low, high in HV_X_RANGES[:n]])
        modes = tuple(HV_MODES_PAPER[i] for i in rng.integers(len(HV_MODES_PAPER), size=n))
        if k:  # drawn after the target lane's, so the paper's scene draws what it always drew
            speeds = np.concatenate([speeds, rng.uniform(HV_SPEED_RANGE[0], HV_SPEED_RANGE[1], size=k)])
            xs = np.concatenate([xs, [rng.uniform(low, high) for low, high in ONCOMING_X_RANGES[:k]]])
            modes += tuple(HV_MODES_PAPER[i] for i in rng.integers(len(HV_MODES_PAPER), size=k))
        xs = self._options.get("hv_x", xs)
        speeds = self._options.get("hv_speeds", _stoppable_behind(speeds, xs, n))
        config_modes = self.config.get("hv_modes")
        modes = self._options.get("hv_modes", _modes(config_modes, m, "config hv_modes") if config_modes else modes)
        config_policies = self.config.get("hv_policies")
        policies = self._options.get(
            "hv_policies", _policies(config_policies, m, "config hv_policies") if config_policies else (None,) * m
        )
        for lane, name in ((slice(0, n), "target-lane"), (slice(n, m), "oncoming")):
            lane_xs = np.sort(np.asarray(xs, dtype=float)[lane])
            if np.any(np.diff(lane_xs) < VEHICLE_LENGTH):
                raise ValueError(f"hv_x {np.asarray(xs).tolist()}: {name} HVs must start at least "
                                 f"{VEHICLE_LENGTH} m apart (centres)")
        return np.array(speeds, dtype=float), np.array(xs, dtype=float), modes, policies

    def _reset(self) -> None:
        check_config(self.config, self.default_config())  # also catches edits of env.config itself
        speeds, xs, modes, policies = self._draw_scenario()
        road = UTurnRoad(make_network(), np_random=self.np_random)
        ev_state = np.array(self._options.get("ev_state", EV_INITIAL_STATE), dtype=float)
        ev_state[2] = wrap_angle(ev_state[2])
        ev = EgoVehicle(road, ev_state)
        road.vehicles.append(ev)
        self.hvs = []
        n = self.hv_counts[0]
        for index in range(self.hv_count):
            oncoming = index >= n
            state = np.array([xs[index], UPPER_LANE_Y if oncoming else LOWER_LANE_Y, -math.pi if oncoming else 0.0,
                              speeds[index]])
            lane = UPPER_LANE_INDEX if oncoming else LOWER_LANE_INDEX
            hv = make_hv(road, state, lane, index, modes[index], policies[index])
            hv.ego = ev
            road.vehicles.append(hv)
            self.hvs.append(hv)
        road.objects = make_posts(road)
        if self.config["divider"] == "solid":
            road.objects += make_divider(road, self.divider)
        self.road = road
        self.controlled_vehicles = [ev]

        self._step_count = 0
        self._in_target = [bool(in_target_state(ev.state))]
        self._onset: int | None = None
        self._left_road = False
        self._collided_with: str | None = None
        self._hv_collisions: list[str] = []
        self._last_control = np.zeros(2)
        self._last_hv_controls = np.zeros((self.hv_count, 2))
        self._last_rewards = {"progress": 0.0, "target": 0.0, "collision": 0.0, "off_road": 0.0}
        road.check_collisions(0.0)  # a caller's ev_state may start in contact
        self._record_contacts()

    # --- step --------------------------------------------------------------------------
    def step(self, action: Any) -> tuple[dict, float, bool, bool, dict]:
        """One control period ``DT`` with the EV control ``action`` (see the module docstring)."""
        if self.road is None or self.vehicle is None:
            raise RuntimeError("call reset() before step()")
        control = self.action_type.to_control(action)  # ValueError before anything moves
        potential_before = _potential(self.vehicle.state)
        self._simulate(control)
        self._step_count += 1
        self.time = self._step_count * DT
        ev_state = self.vehicle.state
        self._in_target.append(bool(in_target_state(ev_state)))
        self._left_road = self._left_road or self._off_road()
        if self._onset is None:
            self._onset = success_onset(self._in_target)
        self._last_rewards = self._rewards_from(potential_before, ev_state)
        obs = self.observation_type.observe()
        reward = float(sum(self._last_rewards.values()))
        return obs, reward, self._is_terminated(), self._is_truncated(), self._info(obs, control)

    def _simulate(self, action: Any = None) -> None:
        """Advance the world by one control period with the EV control ``action`` ``(2,)``."""
        control = self.action_type.to_control(action)
        self.road.clear_contacts()
        self.action_type.act(control)
        for hv in self.hvs:  # every HV decides from the start-of-period states
            hv.act()
        substeps = self.substeps
        plan_period(self.road.vehicles, substeps)
        for _ in range(substeps):
            self.road.step(DT / substeps)
        self.steps += substeps
        self._last_control = self.vehicle.control.copy()
        self._last_hv_controls = np.array([hv.control for hv in self.hvs]).reshape(self.hv_count, 2)
        self._record_contacts()

    def _record_contacts(self) -> None:
        ev = self.vehicle
        for a, b in self.road.contacts:
            if ev in (a, b):
                if self._collided_with is None:
                    self._collided_with = (b if a is ev else a).name
            else:
                self._hv_collisions.append(f"{a.name}-{b.name}")

    # --- reward, termination -----------------------------------------------------------
    def _rewards_from(self, potential_before: float, ev_state: np.ndarray) -> dict[str, float]:
        cfg = self.config
        return {
            "progress": cfg["progress_reward"] * (_potential(ev_state) - potential_before),
            "target": cfg["target_reward"] * float(self._in_target[-1]),
            "collision": cfg["collision_reward"] * float(self._collided_with is not None),
            "off_road": cfg["off_road_reward"] * float(self._off_road()),
        }

    def _rewards(self, action: Any) -> dict[str, float]:
        return dict(self._last_rewards)

    def _reward(self, action: Any) -> float:
        return float(sum(self._last_rewards.values()))

    def _off_road(self) -> bool:
        """Whether a corner of the EV's rectangle is outside ``[Y_MIN, Y_MAX]``."""
        return bool(off_road(self.vehicle.state))

    def _is_terminated(self) -> bool:
        return self._collided_with is not None

    def _is_truncated(self) -> bool:
        return self._step_count >= self.config["episode_steps"]

    # --- info --------------------------------------------------------------------------
    @property
    def step_count(self) -> int:
        """Steps taken since the last reset."""
        return self._step_count

    @property
    def collided_with(self) -> str | None:
        """Name (``"hv0"``, ``"post7"``) of what the EV first hit in this episode, else ``None``."""
        return self._collided_with

    @property
    def success(self) -> bool:
        """The paper's success over the episode so far: 5 steps in the target state, no collision,
        and (ours) the road never left."""
        return self._onset is not None and self._collided_with is None and not self._left_road

    def _info(self, obs: dict, action: Any = None) -> dict:
        ev_state = obs["ego"]
        hv_states = obs["hvs"]
        posts = np.asarray(POSTS_XY)
        return {
            "step": int(self._step_count),
            "time": self._step_count * DT,
            "collision": self._collided_with is not None,
            "collided_with": self._collided_with,
            "hv_collisions": tuple(self._hv_collisions),
            "clearance_hv_paper": geometry.hv_clearance_point(ev_state[None, :], hv_states),
            "clearance_hv_footprint": geometry.hv_clearance_footprint(ev_state[None, :], hv_states),
            "clearance_post_paper": geometry.post_clearance_point(ev_state[None, :], posts),
            "clearance_post_footprint": geometry.post_clearance_footprint(ev_state[None, :], posts),
            "clearance_divider_paper": geometry.divider_clearance_point(ev_state, self.divider),
            "clearance_divider_footprint": geometry.divider_clearance_footprint(ev_state, self.divider),
            "in_target_state": self._in_target[-1],
            "success": self.success,
            "completion_time": completion_time(self._onset) if self.success else None,
            "off_road": self._off_road(),
            "hv_modes": tuple(hv.mode for hv in self.hvs),
            "ev_state": ev_state.copy(),
            "hv_states": hv_states.copy(),
            "control": self._last_control.copy(),
            "hv_controls": self._last_hv_controls.copy(),
            "rewards": dict(self._last_rewards),
        }

    # --- rendering ---------------------------------------------------------------------
    def set_overlays(self, polylines: Any = _KEEP, scalar_field: Any = _KEEP) -> None:
        """Drawings on top of the scene for every later ``render()``, until replaced.

        Args:
            polylines: a sequence of :class:`~highway_uturn.rendering.Polyline` (world
                coordinates, m); ``None`` or ``()`` clears them; omitted keeps them.
            scalar_field: a :class:`~highway_uturn.rendering.ScalarField` drawn as
                contours; ``None`` clears it; omitted keeps it.
        """
        if polylines is not _KEEP:
            polylines = tuple(polylines or ())
            for line in polylines:
                if not isinstance(line, Polyline):
                    raise ValueError(f"polylines must be Polyline objects, got {type(line).__name__}")
            self._polylines = polylines
        if scalar_field is not _KEEP:
            if scalar_field is not None and not isinstance(scalar_field, ScalarField):
                raise ValueError(f"scalar_field must be a ScalarField or None, got {type(scalar_field).__name__}")
            self._scalar_field = scalar_field

    def clear_overlays(self) -> None:
        self._polylines, self._scalar_field = (), None

    def render(self) -> np.ndarray | None:
        """The scene as an ``(H, W, 3)`` uint8 RGB array (offscreen; needs no display)."""
        if self.render_mode is None:
            gymnasium.logger.warn(
                'Calling render() without a render mode; make the env with render_mode="rgb_array".'
            )
            return None
        if self._renderer is None:
            self._renderer = UTurnRenderer.from_config(self.config)
        return self._renderer.render(self, self._polylines, self._scalar_field)

    def close(self) -> None:
        # Stock close() ends with pygame.quit() for the whole process; ours only drops surfaces.
        self._renderer = None
        self.viewer = None
        self.done = True


# --- config checks -------------------------------------------------------------------------
def check_render_mode(render_mode: Any) -> None:
    """``ValueError`` unless ``render_mode`` is ``"rgb_array"`` or ``None``."""
    if render_mode is not None and render_mode not in UTurnEnv.metadata["render_modes"]:
        raise ValueError(
            f"render_mode {render_mode!r} is not supported: uturn-v0 renders offscreen only, "
            'render_mode="rgb_array" (or None)'
        )


def make_env(config: dict | None = None, render_mode: str | None = None, **kwargs: Any) -> UTurnEnv:
    """``gymnasium.make``'s entry point for ``uturn-v0``.

    A function, not the class: ``gymnasium.make`` reads a class's ``metadata`` and would wrap a
    ``render_mode="human"`` env in ``HumanRendering`` instead of letting the env refuse it.
    """
    check_render_mode(render_mode)
    return UTurnEnv(config=config, render_mode=render_mode, **kwargs)


@functools.lru_cache(maxsize=None)
def _divider_walls(divider: str) -> np.ndarray:
    """The walls ``(S, 2, 2)`` of ``config["divider"]``, read-only (every step reads them)."""
    walls = geometry.divider_segments(POSTS_XY) if divider == "solid" else np.zeros((0, 2, 2))
    walls.setflags(write=False)
    return walls


def check_config(config: Mapping[str, Any], known: Mapping[str, Any]) -> None:
    """``ValueError`` for a key of ``config`` not in ``known`` or a value out of its domain.

    Checked: ``episode_steps`` (an integer >= 1), the HV counts (integers in range), the
    frequencies (``policy_frequency`` is ``1 / DT``, ``simulation_frequency`` a multiple of it),
    the reward weights (finite), the frame size (integers >= 1) and ``scaling`` (> 0). Nested
    dicts (``action``, ``observation``) are not looked into.
    """
    unknown = sorted(set(config) - set(known), key=str)
    if unknown:
        raise ValueError(
            f"unknown config key(s) {', '.join(map(repr, unknown))}; known: {', '.join(sorted(known))}"
        )
    _integer_at_least(config, "episode_steps", 1)
    for key in COUNT_KEYS:
        _check_count(key, config[key], f"config {key}")
    if config["divider"] not in DIVIDER_MODES:
        raise ValueError(f"config divider must be one of {DIVIDER_MODES}, got {config['divider']!r}")
    _substeps(config)
    for key in REWARD_KEYS:
        value = config[key]
        if not _is_real(value) or not math.isfinite(value):
            raise ValueError(f"config {key} must be a finite number, got {value!r}")
    _integer_at_least(config, "screen_width", 1)
    _integer_at_least(config, "screen_height", 1)
    scaling = config["scaling"]
    if not _is_real(scaling) or not (math.isfinite(scaling) and scaling > 0):
        raise ValueError(f"config scaling must be a finite number > 0 (px per m), got {scaling!r}")


def _stoppable_behind(speeds: np.ndarray, xs: np.ndarray, n: int) -> np.ndarray:
    """Drawn ``speeds`` (m/s) with each HV beyond the paper's two no faster than its lane's
    leader plus what braking at the HV box's limit takes back over their bumper gap (less a
    quarter metre), so that no follower of a dense scene starts unable to stop behind its
    leader. ``xs`` (m): the HVs' x, the first ``n`` in the eastbound lane (the paper's two
    first, then westwards), the rest westbound (eastwards)."""
    speeds = np.array(speeds, dtype=float)
    lanes = [range(2, n), range(n + 1, len(speeds))]  # followers; each one's leader is the previous HV
    for lane in lanes:
        for i in lane:
            gap = abs(xs[i] - xs[i - 1]) - VEHICLE_LENGTH - 0.25
            speeds[i] = min(speeds[i], speeds[i - 1] + math.sqrt(2 * -HV_CONTROL_BOX.a_min * max(gap, 0.0)))
    return speeds


def _check_count(key: str, value: Any, name: str) -> None:
    """``ValueError`` unless ``value`` is an integer in the range of count ``key``."""
    top = {"hv_count": MAX_HV_COUNT, "oncoming_count": MAX_ONCOMING_COUNT}[key]
    if not isinstance(value, numbers.Integral) or isinstance(value, bool) or not 0 <= value <= top:
        raise ValueError(f"{name} must be an integer in 0..{top}, got {value!r}")


def _is_real(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _integer_at_least(config: Mapping[str, Any], key: str, low: int) -> None:
    value = config[key]
    if not isinstance(value, numbers.Integral) or isinstance(value, bool) or value < low:
        raise ValueError(f"config {key} must be an integer >= {low}, got {value!r}")


def _substeps(config: Mapping[str, Any]) -> int:
    """Collision checks per control period; ``ValueError`` for frequencies that do not fit ``DT``."""
    sim, policy = config["simulation_frequency"], config["policy_frequency"]
    if not _is_real(policy) or policy != round(1 / DT):
        raise ValueError(f"policy_frequency must be {round(1 / DT)} Hz (DT = {DT} s), got {policy!r}")
    if not _is_real(sim) or sim < policy or sim % policy:
        raise ValueError(f"simulation_frequency ({sim!r}) must be a positive multiple of policy_frequency ({policy})")
    return int(sim // policy)


# --- helpers -------------------------------------------------------------------------------
def _potential(state: np.ndarray) -> float:
    """Shaping potential (≤ 0, 0 at the target lane-keeping state): −(|Δy|/1.4 + |Δθ|/π)."""
    lateral = abs(float(state[1]) - GOAL_STATE[1]) / (2 * abs(GOAL_STATE[1]))
    heading = abs(float(wrap_angle(state[2] - GOAL_STATE[2]))) / math.pi
    return -(lateral + heading)


def _float_vector(value: Any, length: int, name: str) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as error:
        raise ValueError(f"{name} must be {length} numbers, got {value!r}") from error
    if array.shape != (length,):
        raise ValueError(f"{name} must have shape ({length},), got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite, got {array.tolist()}")
    return array


def _modes(value: Any, length: int, name: str) -> tuple[str, ...]:
    if isinstance(value, str) or not isinstance(value, Sequence) or len(value) != length:
        raise ValueError(f"{name} must be a sequence of {length} mode names, got {value!r}")
    for mode in value:
        if mode not in HV_MODES:
            raise ValueError(f"{name}: unknown HV mode {mode!r}; choose from {', '.join(HV_MODES)}")
    return tuple(value)


def _policies(value: Any, length: int, name: str) -> tuple[HVPolicy | None, ...]:
    if not isinstance(value, Sequence) or len(value) != length:
        raise ValueError(f"{name} must be a sequence of {length} callables or None, got {value!r}")
    for policy in value:
        if policy is not None and not callable(policy):
            raise ValueError(f"{name}: {policy!r} is neither None nor callable")
    return tuple(value)
