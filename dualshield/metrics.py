"""The paper's evaluation metrics (paper §IV-C, spec §6), defined once.

Per trial, from an episode's trajectory:

- ``success``: the EV enters the target lane-keeping state and stays in it for
  ``SUCCESS_HOLD_STEPS`` consecutive steps, without a collision (``highway_uturn.task``);
- ``completion_time`` (s): the onset of that stable period, NaN without success;
- ``collision`` and with what;
- ``min_clearance_paper`` / ``min_clearance_footprint`` (m): the minimum over the episode
  and over all HVs and posts of the clearance by the paper's point model and by the
  dual-circle footprint model (``highway_uturn.geometry``); ``≤ 0`` means contact;
- ``jerk`` (m/s³): mean absolute rate of change of the executed acceleration command,
  ``mean_k |a_k − a_{k−1}| / dt`` (ours: the paper says "average control jerk" only);
- ``planning_time_mean`` / ``planning_time_p95`` (s) per planning step.

Over trials (Table I): ``P_s`` and ``P_c`` in percent, ``l_r,min`` the mean over trials of
each trial's minimum clearance, ``T_m`` the mean completion time over successful trials,
``j`` the mean jerk and ``T_c`` the mean planning time per step.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Iterable, Mapping

import numpy as np

from highway_uturn.constants import DT
from highway_uturn.task import completion_time, in_target_state, success_onset


@dataclass(frozen=True)
class TrialMetrics:
    """Metrics of one closed-loop trial (units in the module docstring)."""

    success: bool
    completion_time: float
    collision: bool
    collided_with: str | None
    min_clearance_paper: float
    min_clearance_footprint: float
    jerk: float
    planning_time_mean: float
    planning_time_p95: float
    steps: int

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def success_and_completion_time(ev_states: np.ndarray, collision: bool, dt: float = DT) -> tuple[bool, float]:
    """Success flag and completion time (s) of an EV trajectory ``(T + 1, 4)`` (index 0 = start)."""
    ev_states = _as_trajectory(ev_states, "ev_states", 4)
    onset = success_onset(in_target_state(ev_states))
    if collision or onset is None:
        return False, float("nan")
    return True, completion_time(onset, dt)


def mean_jerk(actions: np.ndarray, dt: float = DT) -> float:
    """Mean absolute acceleration-command rate ``|a_k − a_{k−1}| / dt`` (m/s³) of ``(T, 2)`` actions."""
    actions = _as_trajectory(actions, "actions", 2)
    if len(actions) < 2:
        return 0.0
    return float(np.mean(np.abs(np.diff(actions[:, 1])) / dt))


def trial_metrics(
    ev_states: np.ndarray,
    actions: np.ndarray,
    clearance_paper: np.ndarray,
    clearance_footprint: np.ndarray,
    collision: bool,
    collided_with: str | None,
    planning_times: np.ndarray,
    dt: float = DT,
) -> TrialMetrics:
    """Metrics of one trial.

    Args:
        ev_states: ``(T + 1, 4)`` EV states, index 0 the initial state.
        actions: ``(T, 2)`` executed ``[w, a]``.
        clearance_paper: ``(T + 1, K)`` clearances to every HV and post, paper's definition.
        clearance_footprint: ``(T + 1, K)`` the same by the dual-circle definition.
        collision: whether the episode ended in a collision.
        collided_with: what the EV hit (``"hv0"``, ``"post7"``) or ``None``.
        planning_times: ``(T,)`` wall time (s) of each planning step.
        dt: control period (s).
    """
    success, t_complete = success_and_completion_time(ev_states, collision, dt)
    planning_times = np.asarray(planning_times, dtype=float).ravel()
    return TrialMetrics(
        success=success,
        completion_time=t_complete,
        collision=bool(collision),
        collided_with=collided_with,
        min_clearance_paper=float(np.min(clearance_paper)),
        min_clearance_footprint=float(np.min(clearance_footprint)),
        jerk=mean_jerk(actions, dt),
        planning_time_mean=float(np.mean(planning_times)) if planning_times.size else float("nan"),
        planning_time_p95=float(np.percentile(planning_times, 95)) if planning_times.size else float("nan"),
        steps=len(actions),
    )


@dataclass(frozen=True)
class TableRow:
    """One method's row of the paper's Table I."""

    method: str
    trials: int
    success_rate: float  # P_s, percent
    collision_rate: float  # P_c, percent
    min_clearance: float  # l_r,min (m), mean over trials
    completion_time: float  # T_m (s), mean over successes
    jerk: float  # j (m/s³)
    planning_time: float  # T_c (s)


def table_row(method: str, trials: Iterable[Mapping[str, Any]], clearance: str = "paper") -> TableRow:
    """Aggregate per-trial metric records (``TrialMetrics.as_dict()`` or results-file rows)."""
    if clearance not in ("paper", "footprint"):
        raise ValueError(f"clearance must be 'paper' or 'footprint', got {clearance!r}")
    trials = list(trials)
    if not trials:
        raise ValueError(f"no trials for method {method!r}")
    success = np.array([bool(t["success"]) for t in trials])
    collision = np.array([bool(t["collision"]) for t in trials])
    completion = np.array([float(t["completion_time"]) for t in trials])[success]
    return TableRow(
        method=method,
        trials=len(trials),
        success_rate=100.0 * success.mean(),
        collision_rate=100.0 * collision.mean(),
        min_clearance=float(np.mean([float(t[f"min_clearance_{clearance}"]) for t in trials])),
        completion_time=float(completion.mean()) if completion.size else float("nan"),
        jerk=float(np.mean([float(t["jerk"]) for t in trials])),
        planning_time=float(np.mean([float(t["planning_time_mean"]) for t in trials])),
    )


def format_table(rows: Iterable[TableRow], label: str = "method") -> str:
    """Markdown table in the paper's format (``–`` where a mean has no sample); ``label`` heads
    the first column (``"setting"`` for a tuning sweep)."""

    def number(value: float, digits: int) -> str:
        return "–" if math.isnan(value) else f"{value:.{digits}f}"

    lines = [
        f"| {label} | P_s | P_c | l_r,min (m) | T_m (s) | j (m/s³) | T_c (s) | trials |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row.method} | {row.success_rate:.0f}% | {row.collision_rate:.0f}% | "
            f"{number(row.min_clearance, 2)} | {number(row.completion_time, 2)} | "
            f"{number(row.jerk, 2)} | {number(row.planning_time, 3)} | {row.trials} |"
        )
    return "\n".join(lines)


def _as_trajectory(array: np.ndarray, name: str, width: int) -> np.ndarray:
    array = np.asarray(array, dtype=float)
    if array.ndim != 2 or array.shape[1] != width:
        raise ValueError(f"{name} must have shape (T, {width}), got {array.shape}")
    return array
