"""One closed-loop episode: a planner drives the EV of ``uturn-v0`` until the episode ends.

Shared by ``dualshield run`` (one rendered episode) and ``dualshield bench`` (many trials).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import gymnasium
import numpy as np

import highway_uturn  # noqa: F401  (registers uturn-v0)
from dualshield.metrics import TrialMetrics, trial_metrics
from planners.base import Planner, PlanRecord

# HVs, posts, then the divider's walls (none in the "posts" world)
CLEARANCE_KEYS_PAPER = ("clearance_hv_paper", "clearance_post_paper", "clearance_divider_paper")
CLEARANCE_KEYS_FOOTPRINT = ("clearance_hv_footprint", "clearance_post_footprint", "clearance_divider_footprint")


@dataclass(frozen=True)
class EpisodeLog:
    """Trajectory of one episode.

    Attributes:
        ev_states: ``(T + 1, 4)`` EV states, index 0 the initial state.
        hv_states: ``(T + 1, M, 4)`` HV states.
        actions: ``(T, 2)`` executed controls.
        clearance_paper: ``(T + 1, M + P + S)`` clearances to HVs, posts, then the divider's walls
            (paper's definition).
        clearance_footprint: ``(T + 1, M + P + S)`` the same by the dual-circle definition.
        planning_times: ``(T,)`` wall time (s) of each planner call.
        collision: whether the episode ended in a collision; ``collided_with`` says with what.
        hv_modes: the behaviour of each HV.
        records: the planner's records, kept only when asked for.
    """

    ev_states: np.ndarray
    hv_states: np.ndarray
    actions: np.ndarray
    clearance_paper: np.ndarray
    clearance_footprint: np.ndarray
    planning_times: np.ndarray
    collision: bool
    collided_with: str | None
    hv_modes: tuple[str, ...]
    records: tuple[PlanRecord, ...] = field(default=(), repr=False)

    def metrics(self) -> TrialMetrics:
        return trial_metrics(
            self.ev_states,
            self.actions,
            self.clearance_paper,
            self.clearance_footprint,
            self.collision,
            self.collided_with,
            self.planning_times,
        )


StepCallback = Callable[[gymnasium.Env, Mapping[str, np.ndarray], PlanRecord | None], None]


def run_episode(
    planner: Planner,
    seed: int,
    options: Mapping[str, Any] | None = None,
    env: gymnasium.Env | None = None,
    keep_records: bool = False,
    on_step: StepCallback | None = None,
    until_success: bool = False,
) -> EpisodeLog:
    """Run one episode of ``uturn-v0`` with ``planner`` and return its log.

    Args:
        planner: the controller; reset with the first observation and ``seed``.
        seed: seeds the environment's scenario draw and the planner.
        options: ``env.reset`` options (HV speeds, positions, modes, policies).
        env: an environment to reuse (made with the defaults when ``None``).
        keep_records: keep every :class:`PlanRecord` in the log (memory: candidates!).
        on_step: called after reset (record ``None``) and after every step with the env,
            the observation and the step's record: the place to render frames.
        until_success: end the episode at the step that completes the paper's success (the
            benchmark runs the full episode, as the paper does).
    """
    own_env = env is None
    if own_env:
        env = gymnasium.make("uturn-v0", render_mode="rgb_array")
    try:
        observation, info = env.reset(seed=seed, options=dict(options or {}))
        planner.reset(observation, seed)
        if on_step is not None:
            on_step(env, observation, None)
        ev_states, hv_states = [observation["ego"]], [observation["hvs"]]
        paper, footprint = [_clearances(info, CLEARANCE_KEYS_PAPER)], [_clearances(info, CLEARANCE_KEYS_FOOTPRINT)]
        actions, planning_times, records = [], [], []
        terminated = truncated = False
        while not (terminated or truncated):
            started = time.perf_counter()
            action, record = planner.act(observation)
            planning_times.append(record.timings.get("total", time.perf_counter() - started))
            observation, _, terminated, truncated, info = env.step(action)
            actions.append(np.asarray(action, dtype=float))
            ev_states.append(observation["ego"])
            hv_states.append(observation["hvs"])
            paper.append(_clearances(info, CLEARANCE_KEYS_PAPER))
            footprint.append(_clearances(info, CLEARANCE_KEYS_FOOTPRINT))
            if keep_records:
                records.append(record)
            if on_step is not None:
                on_step(env, observation, record)
            if until_success and info.get("success"):
                break
        return EpisodeLog(
            ev_states=np.array(ev_states),
            hv_states=np.array(hv_states),
            actions=np.array(actions).reshape(-1, 2),
            clearance_paper=np.array(paper),
            clearance_footprint=np.array(footprint),
            planning_times=np.array(planning_times),
            collision=bool(info["collision"]),
            collided_with=info["collided_with"],
            hv_modes=tuple(info["hv_modes"]),
            records=tuple(records),
        )
    finally:
        if own_env:
            env.close()


def _clearances(info: Mapping[str, Any], keys: tuple[str, ...]) -> np.ndarray:
    return np.concatenate([np.atleast_1d(np.asarray(info[key], dtype=float)) for key in keys])
