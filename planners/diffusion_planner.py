"""Receding-horizon model-based diffusion (Alg. 1), the planner DualShield and MBD share.

One class, :class:`DiffusionPlanner`, parameterised by its safety term and an optional
shield. The first plan denoises ``N_d`` steps from ``N(0, I)``; every later plan warm-starts
from the previous nominal sequence shifted one step and noised to level ``N_ws``. The first
nominal control goes through the shield (DualShield, :mod:`planners.dualshield`) or straight to
the environment (MBD, :mod:`planners.mbd`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from highway_uturn.constants import DT, EV_CONTROL_BOX, SPEED_MAX, SPEED_MIN
from highway_uturn.geometry import nearest_posts
from highway_uturn.kinematics import clip_control, effective_acceleration, speed_after, unicycle_flow, wrap_angle
from planners.base import PlanRecord, posts_with_walls, read_divider, read_observation
from planners.commit import CommitSettings, TurnCommitment, rollouts
from planners.costs import CostWeights, Scene, WorldValuesFn, make_cost, predict_constant_velocity
from planners.diffusion import (DenoiseResult, DenoiseTrace, DiffusionConfig, cold_start, make_denoiser,
                                to_normalised, warm_start)
from shield.filters.base import Shield, call_shield


def unicycle_rollout(x0: jax.Array, controls: jax.Array) -> jax.Array:
    """States ``(N + 1, 4)`` from ``x0 (4,)`` under ``controls (N, 2)``: the simulator's step.

    The same exact zero-order-hold step as ``highway_uturn.kinematics.unicycle_step``
    (clipped controls, speed bounds), computed in parallel over time: only the speed depends
    on the past through a clip, so it alone is scanned; headings are a cumulative sum, the
    per-step displacements one vectorised flow from each step's start, the positions their
    cumulative sum. Equal to the step-by-step rollout up to float rounding, and several times
    faster on a CPU than scanning the whole step (benchmarks/bench_planner.py).
    """
    controls = clip_control(controls, EV_CONTROL_BOX, jnp)
    yaw_rate, accel = controls[..., 0], controls[..., 1]

    def speed_step(v, a):
        a_eff = effective_acceleration(v, a, DT, jnp)
        return speed_after(v, a_eff, DT, jnp), (v, a_eff)

    _, (v_start, a_eff) = jax.lax.scan(speed_step, x0[3], accel)
    theta_start = wrap_angle(x0[2] + DT * (jnp.cumsum(yaw_rate) - yaw_rate), jnp)
    start = jnp.stack([jnp.zeros_like(v_start), jnp.zeros_like(v_start), theta_start, v_start], axis=-1)
    flow = unicycle_flow(start, yaw_rate, a_eff, DT, jnp)  # (N, 4): displacement, θ_{k+1}, v_{k+1}
    xy = x0[:2] + jnp.cumsum(flow[:, :2], axis=0)
    states = jnp.concatenate([xy, flow[:, 2:]], axis=-1)
    return jnp.concatenate([x0[None], states], axis=0)


POST_FIELD_LATERAL_MARGIN = 1.0  # m beyond the road's lateral bounds the post field covers



@dataclass(frozen=True)
class PlannerOptions:
    """Planner settings beyond the diffusion core.

    Attributes:
        guidance_posts: how many posts, nearest to the EV now, a cost that queries posts one
            by one considers (MBD's clearance penalty; DualShield with a custom ``values_fn``).
            Ours: the horizon covers a few metres; farther posts cannot be reached.
        post_field_spacing, post_field_headings: lattice of the world-frame post field that
            the HJ guidance queries for all posts at once (:mod:`shield.values.post_field`).
        proposal_speeds: cruise speeds (m/s) of the scripted U-turns started now that every
            denoising step costs as fixed candidates, with braking to a stop
            (:func:`planners.scripted.uturn_proposals`); ``()`` none.
        commit: execute the proposals through the turn commitment stage
            (:mod:`planners.commit`: wait until the shield certifies a turn's look-ahead, then
            take it) instead of the diffusion's plan; ``None``: the diffusion's plan. Needs
            proposals and a backup-verified shield.
    """

    guidance_posts: int = 4
    post_field_spacing: float = 0.2
    post_field_headings: int = 32
    proposal_speeds: tuple[float, ...] = ()
    commit: CommitSettings | None = None

    def __post_init__(self) -> None:
        if self.guidance_posts < 0:
            raise ValueError(f"guidance_posts must be >= 0, got {self.guidance_posts}")
        speeds = tuple(float(c) for c in self.proposal_speeds)
        if not all(SPEED_MIN < c <= SPEED_MAX for c in speeds):
            raise ValueError(f"proposal_speeds must lie in ({SPEED_MIN}, {SPEED_MAX}] m/s, got {self.proposal_speeds}")
        object.__setattr__(self, "proposal_speeds", speeds)
        if self.commit is not None and not speeds:
            raise ValueError("commit needs proposal_speeds: the turns it commits to")
        if not self.post_field_spacing > 0 or self.post_field_headings < 4:
            raise ValueError(
                f"need post_field_spacing > 0 and post_field_headings >= 4, got "
                f"{self.post_field_spacing}, {self.post_field_headings}"
            )


class DiffusionPlanner:
    """Receding-horizon model-based diffusion with an optional safety shield.

    Args:
        name: registry name (``"dualshield"``, ``"mbd"``).
        config: diffusion hyperparameters.
        weights: cost weights.
        safety: safety term of the cost: ``"hj"``, ``"distance"`` or ``"none"``.
        value_functions: the HJ value functions (required for ``safety="hj"``).
        shield: a :class:`shield.filters.base.Shield` on the first control, or ``None``.
        options: :class:`PlannerOptions`.
        values_fn: batched world-value query. By default the HJ term fixes each HV's speed
            once per step (``shield.values.value_function.fix_hv_speeds``: the constant-velocity HVs
            keep it over the horizon) and queries the 4D sections
            (``fixed_speed_world_values``), the same values as ``world_values`` at half the
            gathers; and it reads all posts from one world-frame field
            (``shield.values.post_field.build_post_field``, built on the first step for the observed
            posts). Stand-ins (tests) see the full value functions and the nearest posts.
    """

    def __init__(
        self,
        name: str,
        config: DiffusionConfig = DiffusionConfig(),
        weights: CostWeights = CostWeights(),
        safety: str = "hj",
        value_functions: Any = None,
        shield: Shield | None = None,
        options: PlannerOptions = PlannerOptions(),
        values_fn: WorldValuesFn | None = None,
    ) -> None:
        if safety == "hj" and value_functions is None:
            raise ValueError("safety='hj' needs value_functions")
        self.name = name
        self.config = config
        self.weights = weights
        self.safety = safety
        self.value_functions = value_functions
        self.shield = shield
        self.options = options
        self._fix_speeds = safety == "hj" and values_fn is None
        if self._fix_speeds:
            from shield.values.value_function import fixed_speed_world_values

            values_fn = fixed_speed_world_values
        self.values_fn = values_fn
        self._cost = make_cost(weights, safety, values_fn)
        self._denoise = make_denoiser(config, unicycle_rollout, self._cost)
        self._proposals = None
        if options.proposal_speeds:
            from planners.scripted import jitted_uturn_proposals

            self._proposals = jitted_uturn_proposals(config.horizon, options.proposal_speeds)
        self.commitment = None if options.commit is None else TurnCommitment(shield, options.commit)
        self._rollouts = rollouts(unicycle_rollout)
        self._key: jax.Array | None = None
        self._z_prev: jax.Array | None = None
        self._post_field: tuple[bytes, Any] | None = None  # (posts it was built for, field)

    def reset(self, observation: Mapping[str, np.ndarray], seed: int) -> None:
        """Start an episode: forget the previous plan and seed the noise with ``seed``."""
        read_observation(observation)
        self._key = jax.random.PRNGKey(int(seed))
        self._z_prev = None
        if self.shield is not None:
            self.shield.reset()
        if self.commitment is not None:
            self.commitment.reset()

    def scene(self, ego: np.ndarray, hvs: np.ndarray, posts: np.ndarray) -> Scene:
        """The cost's view of the world: constant-velocity HVs, the posts (nearest ones, or all
        of them in the post field) and the value functions in the form :attr:`values_fn` reads."""
        value_functions, field = None, None
        if self.safety == "hj":
            value_functions = self.value_functions
            if self._fix_speeds:
                from shield.values.value_function import fix_hv_speeds

                field = self.post_field(posts)
                value_functions = fix_hv_speeds(value_functions, jnp.asarray(hvs[:, 3], jnp.float32), field)
        # The field holds every post; without it the cost queries the nearest ones.
        if field is not None:
            scene_posts = np.zeros((0, 2))
        else:
            posts = np.asarray(posts, dtype=float).reshape(-1, 2)
            scene_posts = posts[nearest_posts(ego, posts, self.options.guidance_posts)]
        return Scene(
            hv_predictions=predict_constant_velocity(jnp.asarray(hvs), self.config.horizon, self.config.dt),
            posts=jnp.asarray(scene_posts, jnp.float32),
            value_functions=value_functions,
        )

    def post_field(self, posts: np.ndarray) -> Any:
        """The world-frame post field (:func:`shield.values.post_field.build_post_field`) that the HJ
        guidance reads for ``posts (P, 2)`` (m): built on first use, again only when the posts
        change; ``None`` without posts."""
        posts = np.asarray(posts, dtype=np.float32).reshape(-1, 2)
        if len(posts) == 0:
            return None
        if self._post_field is None or self._post_field[0] != posts.tobytes():
            from shield.values.post_field import build_post_field

            post_vf = self.value_functions.post
            reach = max(abs(post_vf.lo[0]), abs(post_vf.lo[1]))  # beyond it every post is "far"
            # Laterally the road and a margin: candidates farther out already pay the boundary
            # cost, and a clamped query reads the field's edge, nearer the posts (lower).
            y_lo, y_hi = self.weights.y_min - POST_FIELD_LATERAL_MARGIN, self.weights.y_max + POST_FIELD_LATERAL_MARGIN
            field = build_post_field(
                post_vf,
                posts,
                lo=(float(posts[:, 0].min()) - reach, min(y_lo, float(posts[:, 1].min()))),
                hi=(float(posts[:, 0].max()) + reach, max(y_hi, float(posts[:, 1].max()))),
                spacing=self.options.post_field_spacing,
                n_headings=self.options.post_field_headings,
            )
            self._post_field = (posts.tobytes(), field)
        return self._post_field[1]

    def proposals(self, ego: np.ndarray) -> jax.Array | None:
        """The fixed candidates ``(1 + S, N, 2)`` (physical controls, float32) of
        :attr:`PlannerOptions.proposal_speeds` from ``ego (4,)``: braking to a stop, then the
        U-turns (:func:`planners.scripted.uturn_proposals`, compiled); ``None`` without proposals."""
        return None if self._proposals is None else self._proposals(jnp.asarray(ego, jnp.float32))

    def anchors(self, ego: np.ndarray) -> jax.Array | None:
        """:meth:`proposals` as the denoiser's anchors ``(P, N, 2)`` (normalised), or ``None``."""
        return self._anchors(self.proposals(ego))

    def _anchors(self, proposals: jax.Array | None) -> jax.Array | None:
        if proposals is None:
            return None
        return to_normalised(proposals, self.config.control_box)

    def _start(self, key: jax.Array) -> tuple[jax.Array, int]:
        """The next plan's level-``n_steps`` sequence and ``n_steps``: cold, or warm from the last plan."""
        if self._z_prev is None:
            return cold_start(self.config, key), self.config.n_denoise
        return warm_start(self.config, self._z_prev, key), self.config.warm_steps

    def denoising_trace(self, observation: Mapping[str, np.ndarray],
                        candidates: int = 64) -> tuple[DenoiseResult, DenoiseTrace]:
        """The plan :meth:`act` would make next from ``observation`` (the same noise) and the
        first ``candidates`` candidates of each of its denoising steps with their costs
        (:class:`planners.diffusion.DenoiseTrace`); the planner's state is left as it is.

        For figures: it compiles a denoiser of its own (``make_denoiser(..., trace=K)``).
        """
        if self._key is None:
            raise ValueError("call reset() before denoising_trace()")
        ego, hvs, posts = read_observation(observation)
        posts = posts_with_walls(posts, read_divider(observation))
        _, k_init, k_loop = jax.random.split(self._key, 3)
        z_start, n_steps = self._start(k_init)
        denoise = make_denoiser(self.config, unicycle_rollout, self._cost, min(candidates, self.config.n_samples))
        return denoise(z_start, jnp.asarray(ego), self.scene(ego, hvs, posts), k_loop, n_steps, self.anchors(ego))

    def act(self, observation: Mapping[str, np.ndarray]) -> tuple[np.ndarray, PlanRecord]:
        """Plan from ``observation``; return the action ``(2,)`` and the step's record."""
        if self._key is None:
            raise ValueError("call reset() before act()")
        t_start = time.perf_counter()
        ego, hvs, posts = read_observation(observation)
        divider = read_divider(observation)
        self._key, k_init, k_loop = jax.random.split(self._key, 3)
        z_start, n_steps = self._start(k_init)
        proposals = self.proposals(ego)
        result = self._denoise(z_start, jnp.asarray(ego), self.scene(ego, hvs, posts_with_walls(posts, divider)),
                               k_loop, n_steps, self._anchors(proposals))
        result = jax.block_until_ready(result)
        self._z_prev = result.z
        t_plan = time.perf_counter()

        nominal = np.asarray(result.controls, dtype=float)
        states = np.asarray(result.states, dtype=float)
        info: dict[str, Any] = {}
        if self.commitment is not None:
            proposal_states = np.asarray(self._rollouts(jnp.asarray(ego, jnp.float32), proposals))
            row = self.commitment.choose(ego, hvs, posts, divider, proposal_states, states)
            if row is not None:
                nominal, states = np.asarray(proposals[row], dtype=float), proposal_states[row].astype(float)
            info["commit_row"] = -1 if row is None else row  # -1: the diffusion's plan
        shielded = None
        action = nominal[0].copy()
        if self.shield is not None:
            shielded = call_shield(self.shield, ego, hvs, posts, action, divider)  # all posts: it picks its own
            action = np.asarray(shielded.control, dtype=float).copy()
            if self.commitment is not None:
                self.commitment.shielded(ego, shielded.source == "proposed")
        t_end = time.perf_counter()
        record = PlanRecord(
            nominal_controls=nominal,
            nominal_states=states,
            candidate_states=np.asarray(result.candidate_states, dtype=float),
            executed_control=action.copy(),
            shield=shielded,
            timings={"diffusion": t_plan - t_start, "shield": t_end - t_plan, "total": t_end - t_start},
            info={
                "denoising_steps": n_steps,
                "nominal_cost": float(result.cost),
                "nominal_safety_margin": float(result.safety),
                "step_cost": np.asarray(result.step_cost)[:n_steps],
                "step_unsafe_share": np.asarray(result.step_unsafe_share)[:n_steps],
                **info,
            },
        )
        return action, record
