"""The shield's value margin ``δ``, measured: closed-loop rollouts from sampled safe states.

A certificate says that from every state with ``V ≥ δ`` the shield keeps the EV collision-free
against every HV the game allows. The grid's interpolation, the solver's first-order
dissipation and the 10 Hz zero-order hold all make the computed ``V`` only approximately
that; ``δ`` covers the difference, and it is chosen by sampling, not by hand:

1. draw EV and HV states uniformly (EV anywhere on the road, any heading and speed; the HV in
   its lane, on the centre line, any speed), keep those with ``V ≥ δ``;
2. from each, run the shield in closed loop for ``horizon_s`` with the simulator's exact
   unicycle step at 10 Hz (zero-order hold) behind a random nominal control (one uniform draw
   from the EV box per second: the shield, not the nominal, must keep it safe), against the
   value function's HJ-optimal HV (:class:`shield.values.adversary.WorstCaseHVPolicy`: in the lane
   game, it brakes or accelerates and keeps its lane);
3. count collisions of the two 1.0 m × 0.4 m rectangles (separating axes, checked at every
   step and ``substeps`` times in between), and *unsafe* rollouts: those whose dual-circle
   clearance, the failure function the certificate is about, went below 0 (a collision, or
   a graze of the circles that the rectangles survive: the state left the safe set either way).

Zero unsafe rollouts in ``n`` independent ones bound the violation rate ``p`` by
``1 − (1 − confidence)^(1/n)`` at that confidence (``n = 14 000``: ``p ≤ 1e-3`` at
``1 − 1e-6``). Posts are not part of this check (one HV, no posts).

:func:`reckless_nominal` is the nominal of the other check of the shield on its own
(``benchmarks/reckless_shield.py``): one that crashes without it; :func:`lane_leaving_hv` is
that check's HV that breaks the shield's model by leaving its lane.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from highway_env.utils import are_polygons_intersecting, rect_corners

from highway_uturn.constants import (
    DT,
    EV_CONTROL_BOX,
    GOAL_STATE,
    HV_CONTROL_BOX,
    LOWER_LANE_Y,
    SPEED_MAX,
    SPEED_MIN,
    VEHICLE_LENGTH,
    VEHICLE_WIDTH,
    Y_MAX,
    Y_MIN,
)
from highway_uturn.geometry import hv_clearance_footprint, post_clearance_footprint
from highway_uturn.kinematics import held_control_flow, wrap_angle

NOMINAL_HOLD_STEPS = 10  # the random nominal control is redrawn once a second
GAP_RANGE = (-8.0, 12.0)  # x_ev − x_hv of the sampled states (m)
SCENE_X_RANGE = (-10.0, 6.0)  # the backup check's HV x (m): the scene slides along the posts
POST_X_MARGIN = 3.0  # m: the post check draws the EV this far beyond the sampled posts' x range


@dataclass(frozen=True)
class MarginCheck:
    """The outcome of :func:`check_margin`.

    Attributes:
        delta: the margin checked (units of V).
        rollouts: closed-loop rollouts run (all from states with ``V ≥ δ``).
        collisions: rollouts that ended in a rectangle overlap.
        unsafe: rollouts that collided or whose dual-circle clearance went below 0.
        drawn: states drawn to find them (the rest had ``V < δ``).
        min_clearance: smallest dual-circle clearance over every rollout (m).
        worst: ``(ego (4,), hv (4,))`` of the rollout with that clearance.
    """

    delta: float
    rollouts: int
    collisions: int
    unsafe: int
    drawn: int
    min_clearance: float
    worst: tuple[np.ndarray, np.ndarray]

    def violation_bound(self, confidence: float = 1 - 1e-6) -> float:
        """Upper bound on the violation rate at ``confidence`` (zero unsafe rollouts; else +inf)."""
        return violation_bound(self.unsafe, self.rollouts, confidence)


def violation_bound(unsafe: int, rollouts: int, confidence: float = 1 - 1e-6) -> float:
    """Upper bound on the violation rate at ``confidence`` from ``rollouts`` independent rollouts
    of which ``unsafe`` were unsafe: ``1 − (1 − confidence)^(1/n)`` if none was, else +inf."""
    if unsafe:
        return math.inf
    return 1.0 - (1.0 - confidence) ** (1.0 / rollouts)


def reckless_nominal(observation: dict) -> np.ndarray:
    """A nominal that crashes on its own: a full left turn at once and, once it points east,
    full throttle along the target lane with a lane-keeping yaw rate (``[w, a]``)."""
    _, y, theta, _ = observation["ego"]
    if abs(wrap_angle(theta)) > 0.3:
        return np.array([EV_CONTROL_BOX.w_max, 0.5])
    w = 2.0 * (GOAL_STATE[1] - y) - 2.0 * wrap_angle(theta)
    return np.array([np.clip(w, EV_CONTROL_BOX.w_min, EV_CONTROL_BOX.w_max), EV_CONTROL_BOX.a_max])


LANE_LEAVING_TARGET_Y = -0.25  # m: hugging the divider, the body's edge 5 cm short of the centre line


def lane_leaving_hv(hv_state: np.ndarray, ev_state: np.ndarray) -> tuple[float, float]:
    """An HV caller policy (``uturn-v0``'s ``hv_policies``) that breaks the lane model: it keeps
    its speed and steers for :data:`LANE_LEAVING_TARGET_Y` with too little heading damping, so it
    overshoots onto the centre line, out of its band for a few seconds (at 1–2 m/s), and then
    hugs the divider (``(w_h, a_h)``, clipped by the env to the HV box)."""
    _, y, theta, _ = hv_state
    w = 2.0 * (LANE_LEAVING_TARGET_Y - y) - wrap_angle(theta)
    return float(np.clip(w, HV_CONTROL_BOX.w_min, HV_CONTROL_BOX.w_max)), 0.0


lane_leaving_hv.name = "lane_leaving"


def sample_states(vf: Any, n: int, delta: float, rng: np.random.Generator,
                  batch: int = 4096) -> tuple[np.ndarray, np.ndarray, int]:
    """``n`` pairs ``(ego (n, 4), hv (n, 4))`` with ``V ≥ δ``, and how many were drawn."""
    egos, hvs, drawn = [], [], 0
    while sum(len(e) for e in egos) < n:
        ego = np.column_stack([
            rng.uniform(*GAP_RANGE, batch), rng.uniform(Y_MIN, Y_MAX, batch),
            rng.uniform(-math.pi, math.pi, batch), rng.uniform(SPEED_MIN, SPEED_MAX, batch),
        ])
        hv = np.column_stack([np.zeros(batch), np.full(batch, LOWER_LANE_Y), np.zeros(batch),
                              rng.uniform(SPEED_MIN, SPEED_MAX, batch)])
        values = np.asarray(vf.value_between(ego.astype(np.float32), hv.astype(np.float32)))
        keep = values >= delta
        egos.append(ego[keep])
        hvs.append(hv[keep])
        drawn += batch
    return np.concatenate(egos)[:n], np.concatenate(hvs)[:n], drawn


def _rectangle(state: np.ndarray) -> np.ndarray:
    corners = rect_corners(state[:2], VEHICLE_LENGTH, VEHICLE_WIDTH, state[2])
    return np.array(corners + [corners[0]])


def _overlap(a: np.ndarray, b: np.ndarray) -> bool:
    zero = np.zeros(2)
    return bool(are_polygons_intersecting(_rectangle(a), _rectangle(b), zero, zero)[0])


def rollout(shield: Any, policy: Any, ego: np.ndarray, hv: np.ndarray, steps: int,
            rng: np.random.Generator, substeps: int = 4, posts: Any = None) -> tuple[bool, float]:
    """One closed-loop rollout; ``(collided, min dual-circle clearance)`` to the HV and to
    ``posts (P, 2)`` (none by default). A shield with a ``reset()`` is reset first."""
    posts = np.zeros((0, 2)) if posts is None else np.asarray(posts, dtype=float).reshape(-1, 2)
    if hasattr(shield, "reset"):
        shield.reset()

    def clearance_at(ego_t: np.ndarray, hv_t: np.ndarray) -> float:
        to_posts = float(post_clearance_footprint(ego_t[None], posts).min()) if len(posts) else math.inf
        return min(float(hv_clearance_footprint(ego_t, hv_t)), to_posts)

    clearance = clearance_at(ego, hv)
    nominal = rng.uniform(EV_CONTROL_BOX.low, EV_CONTROL_BOX.high)
    for k in range(steps):
        if k % NOMINAL_HOLD_STEPS == 0:
            nominal = rng.uniform(EV_CONTROL_BOX.low, EV_CONTROL_BOX.high)
        u = shield(ego, hv[None], posts, nominal).control
        u_h = np.asarray(policy(hv, ego), dtype=float)
        for j in range(1, substeps + 1):
            t = DT * j / substeps
            ego_t, hv_t = held_control_flow(ego, u, t, box=EV_CONTROL_BOX), held_control_flow(hv, u_h, t, box=HV_CONTROL_BOX)
            clearance = min(clearance, clearance_at(ego_t, hv_t))
            if _overlap(ego_t, hv_t):
                return True, clearance
        ego, hv = ego_t, hv_t
    return False, clearance


def _check_request(delta: float, n: int) -> None:
    if not (math.isfinite(delta) and delta >= 0):
        raise ValueError(f"delta must be a finite number >= 0, got {delta!r}")
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")


def check_margin(vfs: Any, delta: float, n: int, seed: int | tuple[int, ...] = 0, horizon_s: float = 5.0,
                 **shield_options: Any) -> MarginCheck:
    """Run ``n`` rollouts of ``horizon_s`` from sampled states with ``V ≥ δ`` (module docstring)
    for the value functions ``vfs`` (``.hv``, ``.post``) and a shield with ``value_margin=δ``."""
    from shield.values.adversary import WorstCaseHVPolicy
    from shield.filters.cbvf import SafetyFilter

    _check_request(delta, n)
    shield = SafetyFilter.from_value_functions(vfs, value_margin=delta, **shield_options)
    policy = WorstCaseHVPolicy(vfs.hv)
    rng = np.random.default_rng(seed)
    egos, hvs, drawn = sample_states(vfs.hv, n, delta, rng)
    steps = int(round(horizon_s / DT))
    collisions, unsafe, worst, best = 0, 0, (egos[0], hvs[0]), math.inf
    for ego, hv in zip(egos, hvs):
        collided, clearance = rollout(shield, policy, ego, hv, steps, rng)
        collisions += collided
        unsafe += collided or clearance < 0.0
        if clearance < best:
            best, worst = clearance, (ego, hv)
    return MarginCheck(float(delta), n, collisions, unsafe, drawn, best, worst)


def sample_certified_states(certified: Any, posts: np.ndarray, n: int, rng: np.random.Generator,
                            batch: int = 32) -> tuple[np.ndarray, np.ndarray, int]:
    """``n`` pairs ``(ego (n, 4), hv (n, 4))`` where ``certified(egos (B, 4), hvs (B, 1, 4),
    posts) -> (B,) bool`` holds, and how many were drawn: the HV on its lane's centre at an x of
    :data:`SCENE_X_RANGE`, any speed; the EV ``GAP_RANGE`` from it, on the road, any heading and
    speed."""
    egos, hvs, drawn = [], [], 0
    while sum(len(e) for e in egos) < n:
        hv = np.column_stack([rng.uniform(*SCENE_X_RANGE, batch), np.full(batch, LOWER_LANE_Y), np.zeros(batch),
                              rng.uniform(SPEED_MIN, SPEED_MAX, batch)])
        ego = np.column_stack([
            hv[:, 0] + rng.uniform(*GAP_RANGE, batch), rng.uniform(Y_MIN, Y_MAX, batch),
            rng.uniform(-math.pi, math.pi, batch), rng.uniform(SPEED_MIN, SPEED_MAX, batch),
        ])
        keep = np.asarray(certified(ego, hv[:, None, :], posts), dtype=bool)
        egos.append(ego[keep])
        hvs.append(hv[keep])
        drawn += batch
    return np.concatenate(egos)[:n], np.concatenate(hvs)[:n], drawn


def check_backup(shield: Any, policy: Any, posts: np.ndarray, n: int, seed: int | tuple[int, ...] = 0,
                 horizon_s: float = 5.0) -> MarginCheck:
    """The backup shield's check (:class:`shield.filters.backup.BackupShield`): ``n`` rollouts of
    ``horizon_s`` among one in-lane HV driven by ``policy`` and ``posts (P, 2)`` from sampled
    states its certificate holds in (:func:`sample_certified_states`), behind the random nominal;
    *unsafe* when the dual-circle clearance to the HV or a post went below 0. ``delta`` of the
    result is the shield's ``margin``."""
    _check_request(shield.margin, n)
    posts = np.asarray(posts, dtype=float).reshape(-1, 2)
    rng = np.random.default_rng(seed)
    egos, hvs, drawn = sample_certified_states(shield.certified, posts, n, rng)
    steps = int(round(horizon_s / DT))
    collisions, unsafe, worst, best = 0, 0, (egos[0], hvs[0]), math.inf
    for ego, hv in zip(egos, hvs):
        collided, clearance = rollout(shield, policy, ego, hv, steps, rng, posts=posts)
        collisions += collided
        unsafe += collided or clearance < 0.0
        if clearance < best:
            best, worst = clearance, (ego, hv)
    return MarginCheck(float(shield.margin), n, collisions, unsafe, drawn, best, worst)
