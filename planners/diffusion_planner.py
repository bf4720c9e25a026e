"""Receding-horizon model-based diffusion (Alg. 1): DualShield and the MBD baseline.

One class, :class:`DiffusionPlanner`, parameterised by its safety term and an optional
shield. The first plan denoises ``N_d`` steps from ``N(0, I)``; every later plan warm-starts
from the previous nominal sequence shifted one step and noised to level ``N_ws``. The first
nominal control goes through the shield (DualShield) or straight to the environment (MBD).

- :func:`make_dualshield`: HJ-guided cost + CBVF-QP shield on the first control.
- :func:`make_mbd`: distance-penalty cost, no shield.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, fields, replace
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from highway_uturn.constants import DT, EV_CONTROL_BOX, SPEED_MAX, SPEED_MIN
from highway_uturn.geometry import nearest_posts
from highway_uturn.kinematics import clip_control, effective_acceleration, speed_after, unicycle_flow, wrap_angle
from planners.base import PlanRecord, read_observation
from planners.costs import CostWeights, Scene, WorldValuesFn, make_cost, predict_constant_velocity
from planners.diffusion import DiffusionConfig, cold_start, make_denoiser, to_normalised, warm_start
from planners.lookahead import FALLBACKS, choose_proposal
from shield.games import LANE_VALUE_MARGIN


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
        shield_posts: how many nearest posts the shield constrains (paper: 3); passed to
            the default filter of :func:`make_dualshield`.
        post_field_spacing, post_field_headings: lattice of the world-frame post field that
            DualShield's HJ guidance queries for all posts at once (:mod:`shield.post_field`;
            ours, docs/value_functions.md "Post field"): position spacing (m) and heading nodes.
        proposal_speeds: cruise speeds (m/s) of the scripted U-turns started now that every
            denoising step costs as fixed candidates, with braking to a stop
            (:func:`planners.scripted.uturn_proposals`); ``()`` none (the paper's). Ours: behind
            a sound certificate the EV must wait and then take a gap within a step or two, and
            a sampler around a turn-now or wait-now guess finds neither reliably.
        lookahead_steps: with a backup-verified shield, propose the nominal's first control
            only if the shield accepts its first ``lookahead_steps`` controls as one sequence
            (a library manoeuvre after them verified against every in-lane HV motion from
            now), else the first such U-turn of the proposals, else the wait
            (:mod:`planners.lookahead`); ``0`` off. Ours, behind the backup shield: a turn it
            refuses half-way makes the EV roll on while it waits.
        lookahead_fallback: what the look-ahead proposes when neither the nominal nor a
            proposal turn is committed: ``"wait"`` (braking to a stop) or ``"nominal"`` (the
            nominal, checked by the shield step by step as without the look-ahead).
    """

    guidance_posts: int = 4
    shield_posts: int = 3
    post_field_spacing: float = 0.2
    post_field_headings: int = 32
    proposal_speeds: tuple[float, ...] = ()
    lookahead_steps: int = 0
    lookahead_fallback: str = "wait"

    def __post_init__(self) -> None:
        if self.guidance_posts < 0 or self.shield_posts < 0:
            raise ValueError("post counts must be >= 0")
        if self.lookahead_steps < 0:
            raise ValueError(f"lookahead_steps must be >= 0, got {self.lookahead_steps}")
        if self.lookahead_fallback not in FALLBACKS:
            raise ValueError(f"lookahead_fallback must be one of {FALLBACKS}, got {self.lookahead_fallback!r}")
        if self.lookahead_steps and not self.proposal_speeds:
            raise ValueError("lookahead_steps needs proposal_speeds: without the turns and the wait to fall "
                             "back on, the look-ahead has nothing to choose")
        speeds = tuple(float(c) for c in self.proposal_speeds)
        if not all(SPEED_MIN < c <= SPEED_MAX for c in speeds):
            raise ValueError(f"proposal_speeds must lie in ({SPEED_MIN}, {SPEED_MAX}] m/s, got {self.proposal_speeds}")
        object.__setattr__(self, "proposal_speeds", speeds)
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
        shield: ``shield(ego, hvs, posts, u_nom) -> FilterResult`` with ``.control``, or ``None``.
        options: post counts.
        values_fn: batched world-value query. By default the HJ term fixes each HV's speed
            once per step (``shield.value_function.fix_hv_speeds``: the constant-velocity HVs
            keep it over the horizon) and queries the 4D sections
            (``fixed_speed_world_values``), the same values as ``world_values`` at half the
            gathers; and it reads all posts from one world-frame field
            (``shield.post_field.build_post_field``, built on the first step for the observed
            posts). Stand-ins (tests) see the full value functions and the nearest posts.
    """

    def __init__(
        self,
        name: str,
        config: DiffusionConfig = DiffusionConfig(),
        weights: CostWeights = CostWeights(),
        safety: str = "hj",
        value_functions: Any = None,
        shield: Callable[..., Any] | None = None,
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
        if options.lookahead_steps and not hasattr(shield, "accepts"):
            raise ValueError("options.lookahead_steps needs a backup-verified shield (shield.backup.BackupShield), "
                             f"got {type(shield).__name__}")
        self._fix_speeds = safety == "hj" and values_fn is None
        if self._fix_speeds:
            from shield.value_function import fixed_speed_world_values

            values_fn = fixed_speed_world_values
        self.values_fn = values_fn
        self._denoise = make_denoiser(config, unicycle_rollout, make_cost(weights, safety, values_fn))
        self._proposals = None
        if options.proposal_speeds:
            from planners.scripted import jitted_uturn_proposals

            self._proposals = jitted_uturn_proposals(config.horizon, options.proposal_speeds)
        self._key: jax.Array | None = None
        self._z_prev: jax.Array | None = None
        self._post_field: tuple[bytes, Any] | None = None  # (posts it was built for, field)

    def reset(self, observation: Mapping[str, np.ndarray], seed: int) -> None:
        """Start an episode: forget the previous plan and seed the noise with ``seed``."""
        read_observation(observation)
        self._key = jax.random.PRNGKey(int(seed))
        self._z_prev = None
        if hasattr(self.shield, "reset"):  # a shield that keeps a manoeuvre between steps
            self.shield.reset()

    def scene(self, ego: np.ndarray, hvs: np.ndarray, posts: np.ndarray) -> Scene:
        """The cost's view of the world: constant-velocity HVs, the posts (nearest ones, or all
        of them in the post field) and the value functions in the form :attr:`values_fn` reads."""
        value_functions, field = None, None
        if self.safety == "hj":
            value_functions = self.value_functions
            if self._fix_speeds:
                from shield.value_function import fix_hv_speeds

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
        """The world-frame post field (:func:`shield.post_field.build_post_field`) that the HJ
        guidance reads for ``posts (P, 2)`` (m): built on first use, again only when the posts
        change; ``None`` without posts."""
        posts = np.asarray(posts, dtype=np.float32).reshape(-1, 2)
        if len(posts) == 0:
            return None
        if self._post_field is None or self._post_field[0] != posts.tobytes():
            from shield.post_field import build_post_field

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

    def act(self, observation: Mapping[str, np.ndarray]) -> tuple[np.ndarray, PlanRecord]:
        """Plan from ``observation``; return the action ``(2,)`` and the step's record."""
        if self._key is None:
            raise ValueError("call reset() before act()")
        t_start = time.perf_counter()
        ego, hvs, posts = read_observation(observation)
        self._key, k_init, k_loop = jax.random.split(self._key, 3)
        if self._z_prev is None:
            z_start, n_steps = cold_start(self.config, k_init), self.config.n_denoise
        else:
            z_start, n_steps = warm_start(self.config, self._z_prev, k_init), self.config.warm_steps
        proposals = self.proposals(ego)
        result = self._denoise(z_start, jnp.asarray(ego), self.scene(ego, hvs, posts), k_loop, n_steps,
                               self._anchors(proposals))
        result = jax.block_until_ready(result)
        self._z_prev = result.z
        t_plan = time.perf_counter()

        nominal = np.asarray(result.controls, dtype=float)
        diagnostics = None
        action, proposed_by = nominal[0].copy(), "nominal"
        if self.shield is not None:
            if self.options.lookahead_steps:
                action, proposed_by = choose_proposal(self.shield, ego, hvs, posts, nominal,
                                                      None if proposals is None else np.asarray(proposals, float),
                                                      self.options.lookahead_steps,
                                                      self.options.lookahead_fallback)
            # All posts: the filter picks its nearest ones itself and labels them by row.
            diagnostics = self.shield(ego, hvs, posts, action)
            action = np.asarray(diagnostics.control, dtype=float).copy()
        t_end = time.perf_counter()
        record = PlanRecord(
            nominal_controls=nominal,
            nominal_states=np.asarray(result.states, dtype=float),
            candidate_states=np.asarray(result.candidate_states, dtype=float),
            executed_control=action.copy(),
            shield=diagnostics,
            timings={"diffusion": t_plan - t_start, "shield": t_end - t_plan, "total": t_end - t_start},
            info={
                "denoising_steps": n_steps,
                "proposed_by": proposed_by,
                "nominal_cost": float(result.cost),
                "nominal_safety_margin": float(result.safety),
                "step_cost": np.asarray(result.step_cost)[:n_steps],
                "step_unsafe_share": np.asarray(result.step_unsafe_share)[:n_steps],
            },
        )
        return action, record


def _config_with(config: DiffusionConfig | None, overrides: Mapping[str, Any]) -> DiffusionConfig:
    """``config`` (default: ``DiffusionConfig()``) with ``overrides``; an unknown name raises ``ValueError``."""
    config = config or DiffusionConfig()
    unknown = sorted(set(overrides) - {f.name for f in fields(DiffusionConfig)})
    if unknown:
        raise ValueError(f"unknown diffusion option(s) {unknown}")
    return replace(config, **overrides) if overrides else config


def make_dualshield(
    value_functions: Any = None,
    shield: Callable[..., Any] | None = None,
    *,
    config: DiffusionConfig | None = None,
    weights: CostWeights = CostWeights(),
    options: PlannerOptions = PlannerOptions(),
    grid: str = "default",
    game: str = "paper",
    t_hj: float | None = None,
    solver: str | None = None,
    k_alpha: float | None = None,
    value_margin: float | None = None,
    post_value_margin: float | None = None,
    sampled_shield: bool = False,
    decay: float | None = None,
    post_decay: float | None = None,
    post_row: Any = None,
    backup: bool = False,
    backup_fallback: str = "nearest_stop",
    values_fn: WorldValuesFn | None = None,
    **config_overrides: Any,
) -> DiffusionPlanner:
    """DualShield: HJ-guided diffusion + CBVF-QP shield on the first control.

    ``value_functions`` default to ``shield.load_value_functions(preset=grid, game=game,
    t_hj=t_hj, solver=solver)`` (built and cached on first use; ``game`` ``"paper"`` or
    ``"lane"``, ``t_hj=None`` the paper's 1 s horizon, ``solver=None`` the game's default);
    ``shield`` defaults to ``SafetyFilter.from_value_functions(value_functions,
    n_posts=options.shield_posts)`` with ``k_alpha``, ``value_margin`` and ``post_value_margin``
    where given, wrapped in :class:`shield.sampled.SampledDataFilter` (with ``decay``, ``post_decay`` and
    ``post_row``, a :class:`shield.post_row.PostRow` for the posts' certificate) if
    ``sampled_shield`` (the lane game only), and that in :class:`shield.backup.BackupShield` if
    ``backup`` (the control executed only with a verified manoeuvre after it; ``backup_fallback``
    its :attr:`shield.backup.BackupShield.fallback`).
    ``config_overrides`` (e.g. ``n_samples=200``)
    replace fields of ``config``; an unknown name raises ``ValueError``. On the lane game
    :func:`make_dualshield_lane` holds the settings that work behind its certificate.
    """
    if value_functions is None:
        from shield import load_value_functions

        value_functions = load_value_functions(preset=grid, game=game, t_hj=t_hj, solver=solver)
    if shield is None:
        from shield.filter import SafetyFilter

        given = {"k_alpha": k_alpha, "value_margin": value_margin, "post_value_margin": post_value_margin}
        kwargs = {name: value for name, value in given.items() if value is not None}
        shield = SafetyFilter.from_value_functions(value_functions, n_posts=options.shield_posts, **kwargs)
        if sampled_shield:
            from shield.sampled import SampledDataFilter

            shield = SampledDataFilter(shield, decay=decay, post_decay=post_decay, post_row=post_row)
        if backup:
            from shield.backup import BackupShield

            shield = BackupShield(shield, fallback=backup_fallback)
    return DiffusionPlanner(
        "dualshield",
        _config_with(config, config_overrides),
        weights,
        safety="hj",
        value_functions=value_functions,
        shield=shield,
        options=options,
        values_fn=values_fn,
    )


# MBD's clearance penalty charges γ max(d_safe − l, 0) with d_safe = 0.3 m (ours; the paper's
# form is d_safe = 0, which charges only penetration, so a plan grazing an HV at 1 cm costs
# nothing): chosen by `dualshield tune` on held-out master seeds 1 and 2 (docs/results.md, "Tuning").
MBD_WEIGHTS = CostWeights(safety_threshold=0.3)


def make_mbd(
    *,
    config: DiffusionConfig | None = None,
    weights: CostWeights = MBD_WEIGHTS,
    options: PlannerOptions = PlannerOptions(),
    **config_overrides: Any,
) -> DiffusionPlanner:
    """The paper's MBD baseline: the same diffusion and warm start, distance penalty, no shield;
    its penalty keeps a safety distance (:data:`MBD_WEIGHTS`).

    ``config_overrides`` replace fields of ``config`` as in :func:`make_dualshield`.
    """
    return DiffusionPlanner(
        "mbd", _config_with(config, config_overrides), weights, safety="distance", options=options
    )


# DualShield behind the lane certificate (ours; docs/planners.md, "Behind the lane certificate"):
# guidance that charges values below the shield's margin δ (``s_0 = δ``) at a weight that
# outweighs the goal term; J_wait against rolling west past the opening while waiting; and the
# two manoeuvres of a certified U-turn, waiting and turning now, as proposals.
LANE_WEIGHTS = CostWeights(gamma=100.0, safety_threshold=LANE_VALUE_MARGIN, gamma_opening=50.0, gamma_edge=50.0)
LANE_OPTIONS = PlannerOptions(proposal_speeds=(0.5, 1.0, 2.0, 3.0))
LANE_POST_VALUE_MARGIN = 0.1  # m; see docs/planners.md
# The sampled-data shield lets h = V − δ fall by at most this share per hold: at 1 (down to δ in
# one hold) the EV rides the margin, where the interpolant's off-node error shows most often
# (docs/value_functions.md, "The certificate DualShield uses").
LANE_DECAY = 0.2


def make_dualshield_lane(
    value_functions: Any = None,
    shield: Callable[..., Any] | None = None,
    *,
    config: DiffusionConfig | None = None,
    weights: CostWeights = LANE_WEIGHTS,
    options: PlannerOptions = LANE_OPTIONS,
    grid: str = "default",
    solver: str | None = None,
    value_margin: float | None = None,
    post_value_margin: float = LANE_POST_VALUE_MARGIN,
    decay: float = LANE_DECAY,
    post_decay: float | None = None,
    post_row: bool = True,
    backup: bool = True,
    backup_fallback: str = "nearest_stop",
    value_filter: bool = False,
    values_fn: WorldValuesFn | None = None,
    **config_overrides: Any,
) -> DiffusionPlanner:
    """DualShield on the lane game (``dualshield ... --game lane``): :func:`make_dualshield` with
    the lane certificate's value functions (``solver=None``: the game's default, the one-hold
    programme) in the guidance, the cost and proposals of :data:`LANE_WEIGHTS` and
    :data:`LANE_OPTIONS`, and the backup-verified shield (:class:`shield.backup.BackupShield`)
    on the executed control: the lattice values guide, a verified manoeuvre certifies
    (docs/shield_filter.md, "The backup-verified shield"); ``backup_fallback`` is its
    :attr:`shield.backup.BackupShield.fallback`.

    ``value_filter=True`` puts the sampled-data filter on the value functions
    (:class:`shield.sampled.SampledDataFilter`, with ``decay``, the share of ``V − δ`` one hold
    may lose, and ``post_decay``) before the backup shield (or alone, ``backup=False``);
    ``post_row``: that filter checks the posts by the row's value function
    (:func:`shield.post_row.load_post_row` on ``grid``'s lattice, built and cached on first
    use) instead of post by post."""
    if not value_filter:
        if not backup:
            raise ValueError("value_filter=False leaves no shield: it needs backup=True")
        if shield is None:
            from shield.backup import BackupShield

            shield = BackupShield(fallback=backup_fallback)
    row = None
    if post_row and shield is None and value_filter:
        from shield.post_row import load_post_row

        row = load_post_row(grid)
    return make_dualshield(
        value_functions, shield, config=config, weights=weights, options=options, grid=grid, game="lane",
        solver=solver, value_margin=value_margin, post_value_margin=post_value_margin, sampled_shield=True,
        decay=decay, post_decay=post_decay, post_row=row, backup=backup, backup_fallback=backup_fallback,
        values_fn=values_fn, **config_overrides,
    )
