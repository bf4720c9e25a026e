"""NMPC baseline (paper §IV-C, spec §5): receding-horizon CasADi + IPOPT on ``uturn-v0``.

Each step the planner fills the parameters of the NLP of :mod:`planners.nmpc_problem` (built
once per planner) from the observation and re-solves it from a warm start:

- **HVs**: every HV of the observation, predicted with the shared constant-velocity model
  (:func:`highway_uturn.kinematics.constant_velocity`: heading and speed held, straight line).
- **Posts**: at each step ``k`` the ``posts_per_step`` posts (default 3, as the paper's shield)
  nearest to the warm start's position at step ``k``. After the solve every post is checked
  against the solution; if one left out is violated, the posts are re-selected around the
  solution and the NLP is solved once more (counted as ``n_post_reselects``). 3 per step
  suffice: a post constrains the EV only within 0.55 + 0.4 + post_margin ≈ 0.98 m of its
  centre, and the posts are 1 m apart, so at most 2 posts can matter at a step.
- **Warm start**: the previous solution shifted by one step (the last control repeated, the
  last state propagated), its bound and constraint multipliers shifted the same way, the
  heading shifted by the multiple of 2π that matches the (wrapped) observed heading. The
  first solve of an episode starts from the zero-control rollout (constant speed, straight).
- **Failures**: a solve is accepted when IPOPT converges, or when it stops early (iteration or
  CPU-time limit) at a point that satisfies every constraint within ``constraint_tol``
  (counted as ``feasible_unconverged``). Otherwise the planner executes the next control of
  the last accepted plan (``shifted``) and, once that plan is used up, brakes
  (``w = 0``, ``a = a_min``; ``brake``). Each outcome is counted in ``PlanRecord.info``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from highway_uturn.constants import DT, EV_CONTROL_BOX
from highway_uturn.geometry import nearest_posts, post_clearance_footprint, post_clearance_point
from highway_uturn.kinematics import constant_velocity, unicycle_step
from planners.base import PlanRecord, posts_with_walls, read_divider, read_observation
from planners.nmpc_problem import (
    CONTROL_DIM,
    STATE_DIM,
    SUCCESS_STATUSES,
    NMPCConfig,
    NMPCProblem,
    body_circle_centres,
)

BRAKE_CONTROL = np.array([0.0, EV_CONTROL_BOX.a_min])
BRAKE_CONTROL.setflags(write=False)
OUTCOMES = ("solved", "feasible_unconverged", "shifted", "brake")


def rollout(state: np.ndarray, controls: np.ndarray, dt: float = DT) -> np.ndarray:
    """States ``(N + 1, 4)`` of the simulator's exact step applied to ``controls (N, 2)``."""
    states = [np.asarray(state, dtype=float)]
    for control in controls:
        states.append(unicycle_step(states[-1], control, dt))
    return np.stack(states)


@dataclass(frozen=True)
class WarmStart:
    """A primal-dual point of the NLP aligned with the current step."""

    states: np.ndarray  # (N + 1, 4), continuous heading
    controls: np.ndarray  # (N, 2)
    lam_x: np.ndarray | None = None
    lam_g: np.ndarray | None = None


def _shift_rows(array: np.ndarray) -> np.ndarray:
    """Drop the first row, repeat the last: ``(R, ...)`` -> ``(R, ...)``."""
    return np.concatenate([array[1:], array[-1:]], axis=0)


class NMPCPlanner:
    """CasADi + IPOPT NMPC over the horizon and cost of spec §4 (see the module docstring).

    Args:
        config: an :class:`NMPCConfig`; or pass its fields as keyword ``options``.
    """

    name = "nmpc"

    def __init__(self, config: NMPCConfig | None = None, **options: Any) -> None:
        if config is not None and options:
            raise ValueError("pass either config or keyword options, not both")
        try:
            self.config = config if config is not None else NMPCConfig(**options)
        except TypeError as bad:
            raise ValueError(f"unknown NMPC option: {bad}") from None
        self.problem = NMPCProblem.build(self.config)
        # The configuration as given: an episode with more HVs than its slots grows
        # ``config``/``problem`` (_ensure_capacity); reset goes back to these, so that an
        # episode never depends on the ones before it. Grown problems are kept (built once).
        self._base_config = self.config
        self._problems: dict[int, NMPCProblem] = {self.config.max_hvs: self.problem}
        self._warm: WarmStart | None = None
        self._fallback_controls = np.zeros((0, CONTROL_DIM))
        self._counts = {outcome: 0 for outcome in OUTCOMES}
        self._counts.update(n_post_reselects=0)
        self.seed = 0

    # --- Planner protocol -------------------------------------------------------------

    def reset(self, observation: Mapping[str, np.ndarray], seed: int) -> None:
        """Forget the previous episode (warm start, fallback plan, counters, HV slots grown
        for it): the planner then acts as a fresh one would. No randomness."""
        _, hvs, _ = read_observation(observation)
        self.config = self._base_config
        self.problem = self._problems[self.config.max_hvs]
        self._ensure_capacity(len(hvs))
        self.seed = int(seed)
        self._warm = None
        self._fallback_controls = np.zeros((0, CONTROL_DIM))
        self._counts = {outcome: 0 for outcome in OUTCOMES}
        self._counts.update(n_post_reselects=0)

    def act(self, observation: Mapping[str, np.ndarray]) -> tuple[np.ndarray, PlanRecord]:
        """Solve the NLP from the observation; return ``[w, a]`` and the step's record."""
        start = time.perf_counter()
        ego, hvs, posts = read_observation(observation)
        posts = posts_with_walls(posts, read_divider(observation))  # the divider's walls as posts
        self._ensure_capacity(len(hvs))
        n = self.config.horizon
        guess = self._aligned_guess(ego)
        hv_params = self._hv_parameters(hvs)
        lbx, ubx = self.problem.variable_bounds(ego)
        prepared = time.perf_counter()

        solution = self._solve(guess, hv_params, posts, ego, lbx, ubx)
        reselected = False
        if solution["accepted"] and self._missed_post(solution["states"], posts, solution["post_indices"]):
            reselected = True
            self._counts["n_post_reselects"] += 1
            retry_guess = dataclasses.replace(
                guess, states=solution["states"], controls=solution["controls"], lam_x=solution["lam_x"], lam_g=solution["lam_g"]
            )
            solution = self._solve(retry_guess, hv_params, posts, ego, lbx, ubx)
            if solution["accepted"] and self._missed_post(solution["states"], posts, solution["post_indices"]):
                solution["accepted"] = False
                solution["outcome"] = "post_missed"
        solved = time.perf_counter()

        if solution["accepted"]:
            outcome = solution["outcome"]
            controls = solution["controls"]
            self._fallback_controls = controls[1:].copy()
            self._warm = self._shifted(
                WarmStart(solution["states"], controls, solution["lam_x"], solution["lam_g"])
            )
        else:
            if len(self._fallback_controls):
                outcome = "shifted"
                remaining = self._fallback_controls
                self._fallback_controls = remaining[1:]
                pad = np.tile(BRAKE_CONTROL, (n - len(remaining), 1))
                controls = np.concatenate([remaining, pad])[:n]
            else:
                outcome = "brake"
                controls = np.tile(BRAKE_CONTROL, (n, 1))
            self._warm = self._shifted(guess)
        self._counts[outcome] += 1

        action = np.clip(controls[0], EV_CONTROL_BOX.low, EV_CONTROL_BOX.high)
        nominal_states = rollout(ego, controls, self.config.dt)
        end = time.perf_counter()
        info = {
            "outcome": outcome,
            "solver_status": solution["status"],
            "solver_success": bool(solution["success"]),
            "iterations": int(solution["iterations"]),
            "objective": float(solution["objective"]),
            "constraint_violation": float(solution["violation"]),
            "post_reselected": reselected,
            "solution_states": solution["states"],
            "hv_prediction": constant_velocity(hvs, self.config.dt * np.arange(n + 1)),
            "post_indices": solution["post_indices"],
            "counts": dict(self._counts),
        }
        record = PlanRecord(
            nominal_controls=controls.copy(),
            nominal_states=nominal_states,
            candidate_states=np.zeros((0, n + 1, STATE_DIM)),
            executed_control=action.copy(),
            shield=None,
            timings={"prepare": prepared - start, "solve": solved - prepared, "total": end - start},
            info=info,
        )
        return action, record

    # --- internals --------------------------------------------------------------------

    def _ensure_capacity(self, hv_count: int) -> None:
        """Rebuild the NLP when an observation holds more HVs than it has slots for."""
        if hv_count > self.config.max_hvs:
            self.config = dataclasses.replace(self.config, max_hvs=hv_count)
            if hv_count not in self._problems:
                self._problems[hv_count] = NMPCProblem.build(self.config)
            self.problem = self._problems[hv_count]
            self._warm = None  # multiplier layout changed

    def _aligned_guess(self, ego: np.ndarray) -> WarmStart:
        """The warm start with its first state set to ``ego`` (heading branch matched)."""
        if self._warm is None:
            states = rollout(ego, np.zeros((self.config.horizon, CONTROL_DIM)), self.config.dt)
            states[:, 2] = ego[2]  # zero yaw rate: heading constant, unwrapped
            return WarmStart(states, np.zeros((self.config.horizon, CONTROL_DIM)))
        states = self._warm.states.copy()
        states[:, 2] += 2 * math.pi * round((ego[2] - states[0, 2]) / (2 * math.pi))
        states[0] = ego
        return dataclasses.replace(self._warm, states=states)

    def _shifted(self, warm: WarmStart) -> WarmStart:
        """``warm`` advanced one step: rows shifted, last state propagated, multipliers shifted."""
        states = np.concatenate([warm.states[1:], warm.states[-1:]])
        last = warm.states[-1]
        step = unicycle_step(last, warm.controls[-1], self.config.dt)
        states[-1] = [step[0], step[1], last[2] + (step[2] - last[2] + math.pi) % (2 * math.pi) - math.pi, step[3]]
        controls = _shift_rows(warm.controls)
        lam_x = lam_g = None
        if warm.lam_x is not None and warm.lam_g is not None:
            lam_x, lam_g = self._shift_multipliers(warm.lam_x, warm.lam_g)
        return WarmStart(states, controls, lam_x, lam_g)

    def _shift_multipliers(self, lam_x: np.ndarray, lam_g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = self.config.horizon
        p = self.problem
        split = STATE_DIM * (n + 1)
        lam_states = _shift_rows(lam_x[:split].reshape(n + 1, STATE_DIM))
        lam_states[0] = 0.0  # X[:, 0] is fixed; its multiplier is not used
        lam_controls = _shift_rows(lam_x[split:].reshape(n, CONTROL_DIM))
        blocks, offset = [], 0
        for size in (p.n_defects, p.n_hv_constraints, p.n_post_constraints):
            block = lam_g[offset : offset + size]
            blocks.append(_shift_rows(block.reshape(n, -1)).ravel() if size else block)
            offset += size
        return np.concatenate([lam_states.ravel(), lam_controls.ravel()]), np.concatenate(blocks)

    def _hv_parameters(self, hvs: np.ndarray) -> np.ndarray:
        """``(N, max_hvs, circles, 3)``: predicted circle centres at steps 1..N and flags."""
        layout = self.problem.layout
        params = np.zeros(layout.hv_shape)
        if len(hvs):
            steps = np.arange(1, self.config.horizon + 1)
            prediction = constant_velocity(hvs, self.config.dt * steps)  # (N, M, 4)
            centres = body_circle_centres(np.moveaxis(prediction, -1, 0), layout.circles)  # [(x, y)] (N, M)
            for c, (cx, cy) in enumerate(centres):
                params[:, : len(hvs), c, 0] = cx
                params[:, : len(hvs), c, 1] = cy
            params[:, : len(hvs), :, 2] = 1.0
        return params

    def _post_parameters(self, states: np.ndarray, posts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(N, posts_per_step, 3)`` posts near ``states[1:]`` and their indices ``(N, ≤K)``."""
        layout = self.problem.layout
        params = np.zeros(layout.post_shape)
        if len(posts) == 0 or layout.posts_per_step == 0:
            return params, np.zeros((self.config.horizon, 0), dtype=int)
        indices = nearest_posts(states[1:, :2], posts, layout.posts_per_step)
        params[:, : indices.shape[1], :2] = posts[indices]
        params[:, : indices.shape[1], 2] = 1.0
        return params, indices

    def _post_clearances(self, states: np.ndarray, posts: np.ndarray) -> np.ndarray:
        """Clearances ``(N + 1, P)`` (m) of ``states`` to every post, in the NLP's collision model."""
        clearance = post_clearance_footprint if self.config.collision_model == "footprint" else post_clearance_point
        return clearance(states[:, None, :], posts[None, :, :])

    def _missed_post(self, states: np.ndarray, posts: np.ndarray, indices: np.ndarray) -> bool:
        """Whether a post the NLP did not see at some step is violated there."""
        if len(posts) == 0:
            return False
        clearances = self._post_clearances(states, posts)[1:]  # (N, P)
        seen = np.zeros_like(clearances, dtype=bool)
        if indices.size:
            np.put_along_axis(seen, indices, True, axis=1)
        return bool(np.any((clearances < self.config.post_margin - 1e-4) & ~seen))

    def _solve(
        self, guess: WarmStart, hv_params: np.ndarray, posts: np.ndarray, ego: np.ndarray, lbx: np.ndarray, ubx: np.ndarray
    ) -> dict[str, Any]:
        """One IPOPT solve from ``guess``; posts are selected around ``guess.states``."""
        problem = self.problem
        post_params, post_indices = self._post_parameters(guess.states, posts)
        p = problem.layout.pack(hv_params, post_params)
        z0 = np.clip(problem.pack(guess.states, guess.controls), lbx, ubx)
        kwargs: dict[str, Any] = dict(x0=z0, p=p, lbx=lbx, ubx=ubx, lbg=problem.lbg, ubg=problem.ubg)
        solver = problem.solver
        if self.config.warm_multipliers and guess.lam_x is not None and guess.lam_g is not None:
            kwargs.update(lam_x0=guess.lam_x, lam_g0=guess.lam_g)
            solver = problem.warm_solver
        result = solver(**kwargs)
        stats = solver.stats()
        z = np.asarray(result["x"]).ravel()
        states, controls = problem.unpack(z)
        # IPOPT relaxes bounds by ~1e-8 (bound_relax_factor); the simulator would clip anyway.
        controls = np.clip(controls, EV_CONTROL_BOX.low, EV_CONTROL_BOX.high)
        violation = problem.constraint_violation(z, p, ego)
        status = str(stats.get("return_status", "unknown"))
        converged = status in SUCCESS_STATUSES
        feasible = bool(np.all(np.isfinite(z))) and violation <= self.config.constraint_tol
        accepted = feasible and (converged or status in ("Maximum_Iterations_Exceeded", "Maximum_CpuTime_Exceeded"))
        return {
            "accepted": accepted,
            "outcome": "solved" if converged else "feasible_unconverged",
            "success": converged,
            "status": status,
            "iterations": stats.get("iter_count", 0),
            "objective": float(result["f"]),
            "violation": violation,
            "states": states,
            "controls": controls,
            "lam_x": np.asarray(result["lam_x"]).ravel(),
            "lam_g": np.asarray(result["lam_g"]).ravel(),
            "post_indices": post_indices,
        }


def make_nmpc(config: NMPCConfig | None = None, **options: Any) -> NMPCPlanner:
    """Factory for ``planners.registry``: an ``NMPCConfig``, or its fields as keyword options
    (not both). The ``config`` keyword is how the registry finds NMPC's tunable parameters.

    An unknown option raises ``ValueError``.
    """
    return NMPCPlanner(config, **options)

