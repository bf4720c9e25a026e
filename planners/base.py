"""The interface every planner implements, and the record of one planning step.

A planner reads observations of ``uturn-v0`` (a dict with ``"ego"`` ``(4,)``, ``"hvs"``
``(M, 4)`` and ``"posts"`` ``(P, 2)``, see ``highway_uturn.env``) and returns a continuous
action ``[w, a]`` (rad/s, m/s²) together with a :class:`PlanRecord`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping, Protocol

import numpy as np


@dataclass(frozen=True)
class PlanRecord:
    """What one planning step produced, for drawing, metrics and diagnostics.

    Attributes:
        nominal_controls: ``(N, 2)`` planned control sequence before any shield.
        nominal_states: ``(N + 1, 4)`` its rollout from the current EV state.
        candidate_states: ``(K, N + 1, 4)`` rollouts of a subsample of candidates (may be empty).
        executed_control: ``(2,)`` the control sent to the environment.
        shield: diagnostics of the safety filter, or ``None`` when the planner has none.
        timings: wall times (s) of the step's parts, with ``"total"`` always present.
        info: anything else the planner reports (e.g. solver status, fallback counts).
    """

    nominal_controls: np.ndarray
    nominal_states: np.ndarray
    candidate_states: np.ndarray
    executed_control: np.ndarray
    shield: Any = None
    timings: Mapping[str, float] = field(default_factory=dict)
    info: Mapping[str, Any] = field(default_factory=dict)


def read_observation(observation: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``ego (4,)``, ``hvs (M, 4)``, ``posts (P, 2)`` of an observation, checked.

    Raises:
        ValueError: a key is missing, an array has the wrong shape or holds NaN/inf.
    """
    try:
        ego = np.asarray(observation["ego"], dtype=float)
        hvs = np.asarray(observation["hvs"], dtype=float).reshape(-1, 4)
        posts = np.asarray(observation["posts"], dtype=float).reshape(-1, 2)
    except KeyError as missing:
        raise ValueError(f"observation lacks {missing}; it needs 'ego', 'hvs' and 'posts'") from None
    except ValueError as bad:
        raise ValueError(f"observation arrays have wrong shapes: {bad}") from None
    if ego.shape != (4,):
        raise ValueError(f"observation['ego'] must have shape (4,), got {ego.shape}")
    for key, value in (("ego", ego), ("hvs", hvs), ("posts", posts)):
        if not np.all(np.isfinite(value)):
            raise ValueError(f"observation[{key!r}] holds non-finite values")
    return ego, hvs, posts


def read_divider(observation: Mapping[str, np.ndarray]) -> np.ndarray:
    """The divider's walls ``(W, 2, 2)`` of an observation (none where it has no ``"divider"``)."""
    walls = np.asarray(observation.get("divider", np.zeros((0, 2, 2))), dtype=float).reshape(-1, 2, 2)
    if not np.all(np.isfinite(walls)):
        raise ValueError("observation['divider'] holds non-finite values")
    return walls


# A planner's cost or constraints read a wall as posts this far apart: the post game's unsafe
# discs (0.4 m about each, for the EV's centre) then overlap, and miss the wall's by 2 cm at most.
WALL_POST_SPACING = 0.25  # m


def posts_with_walls(posts: np.ndarray, divider: np.ndarray) -> np.ndarray:
    """``posts (P, 2)`` and the divider's walls ``(W, 2, 2)`` as the planners read them: the
    posts, then each wall as posts every :data:`WALL_POST_SPACING` (m)."""
    if not len(divider):
        return posts
    from highway_uturn.geometry import wall_points

    return np.concatenate([posts, wall_points(divider, WALL_POST_SPACING)])


class Planner(Protocol):
    """A receding-horizon controller for ``uturn-v0``."""

    name: str

    def reset(self, observation: Mapping[str, np.ndarray], seed: int) -> None:
        """Start a new episode from its first observation; ``seed`` fixes all randomness."""

    def act(self, observation: Mapping[str, np.ndarray]) -> tuple[np.ndarray, PlanRecord]:
        """Plan from ``observation`` and return the action ``(2,)`` and the step's record."""
