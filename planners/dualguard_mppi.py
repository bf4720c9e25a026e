"""DualGuard-MPPI baseline (paper §IV-C, spec §5): MPPI whose rollouts are guarded by HJ values.

One planning step, one jitted function (:func:`make_mppi_step`):

1. **Sampling** (normalised control space ``z ∈ [−1, 1]^{N×2}`` of
   :mod:`planners.diffusion`): ``K = N_m`` sequences ``z_k = clip(z̄ + ε_k)``,
   ``ε_k ~ N(0, diag(σ_w², σ_a²))`` i.i.d. per step; the first sample is the mean ``z̄``
   itself (no noise), so an update never loses the current plan.
2. **Guarded rollouts** (``lax.scan`` over time, batched over samples): at every rollout
   state ``x_t`` the minimum HJ value ``V_min(x_t)`` over the HVs (constant-velocity
   prediction at time ``t``) and the ``n_posts`` posts nearest to ``x_t`` is computed; where it is below ``threshold`` the
   sampled control is replaced by the HJ-optimal safe control of the most critical
   constraint, ``argmax_{u ∈ U} ∇V · G_A u`` (bang-bang on the sign of ``L_GA V``,
   :func:`safe_control`), and the rollout continues with the replaced control.
3. **Update**: the costs of the guarded rollouts (with the *replaced* controls) — ``J_perf``
   of :mod:`planners.costs` plus, by default, MBD's failure-set (clearance) penalty, the
   analogue of the reference's obstacle cost — give softmax weights (z-scored costs over a
   temperature, as :func:`planners.diffusion.normalised_weights`), and the new mean is
   the weighted mean of the replaced controls, ``z̄ ← z̄ + Σ_k w_k (z_k^used − z̄)``.
4. **Switching filter** (least restrictive): the executed control is the safe control at
   the current state when ``V_min(x_0) < threshold``, the first control of the new mean
   otherwise.

Between steps the mean is shifted one step (last control repeated, as the diffusion
planners' warm start). Decisions and their reasons: docs/planners_dualguard_mppi.md and the
"DualGuard-MPPI" section of docs/decisions.md.

Units: states ``[px, py, θ, v]`` (m, m, rad, m/s), controls ``[w, a]`` (rad/s, m/s²), values
in the value functions' units (m for the footprint failure set), times in s.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, replace
from typing import Any, Callable, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from highway_uturn.constants import DT, EV_CONTROL_BOX, ControlBox
from highway_uturn.kinematics import constant_velocity, unicycle_step
from planners.base import PlanRecord, posts_with_walls, read_divider, read_observation
from planners.costs import CostWeights, Scene, WorldValuesFn, make_cost, predict_constant_velocity
from planners.diffusion import DEFAULT_N_RECORD, CostFn, normalised_weights, to_normalised, to_physical, warm_start_shift
from planners.diffusion_planner import unicycle_rollout
from shield.values.games import DEFAULT_GAME
from shield.filters.constraints import constraint_terms, critical_constraint
from shield.values.control import box_maximiser


@dataclass(frozen=True)
class MPPIConfig:
    """Every hyperparameter of DualGuard-MPPI (hashable: it keys the compile cache).

    Attributes:
        horizon: ``N``, control steps per sequence (paper: 50, as the diffusion planners).
        n_samples: ``K = N_m``, sampled sequences per iteration, the mean included (2000).
        dt: control period (s).
        noise_std: ``(σ_w, σ_a)`` of the sampling noise in *normalised* units (1 = half the
            box width: π/3 rad/s for ``w``, 1 m/s² for ``a``).
        temperature: ``λ`` applied to the z-scored costs (as the diffusion planners).
        std_floor: lower bound on the cost standard deviation in the z-scoring.
        threshold: value below which a rollout's control is replaced and the executed
            control switched to the safe control (value units, m).
        n_iterations: MPPI updates per planning step once warm (standard MPPI: 1).
        n_iterations_cold: MPPI updates of an episode's first step (from the zero mean).
        n_posts: how many posts, nearest to each rollout state (and to the current state in
            the switching filter), the guard considers; every post of the observation is a
            candidate.
        n_record: sampled rollouts of the last iteration returned for drawing (default:
            ``min(DEFAULT_N_RECORD, n_samples)``, see :attr:`record_count`).
        control_box: EV control bounds.
    """

    horizon: int = 50
    n_samples: int = 2000
    dt: float = DT
    noise_std: tuple[float, float] = (0.5, 0.5)
    temperature: float = 0.1
    std_floor: float = 1e-6
    threshold: float = 0.2
    n_iterations: int = 1
    n_iterations_cold: int = 1
    n_posts: int = 4
    n_record: int | None = None
    control_box: ControlBox = EV_CONTROL_BOX

    @property
    def record_count(self) -> int:
        """Rollouts returned for drawing: ``n_record``, or ``min(DEFAULT_N_RECORD, n_samples)`` by
        default (derived, so that any legal ``n_samples`` keeps a legal default)."""
        return min(DEFAULT_N_RECORD, self.n_samples) if self.n_record is None else self.n_record

    def __post_init__(self) -> None:
        for name in ("horizon", "n_iterations", "n_iterations_cold"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 1:
                raise ValueError(f"MPPIConfig.{name} must be an integer >= 1, got {getattr(self, name)}")
        if int(self.n_samples) != self.n_samples or self.n_samples < 2:
            raise ValueError(f"MPPIConfig.n_samples must be an integer >= 2, got {self.n_samples}")
        noise = tuple(float(s) for s in np.broadcast_to(np.asarray(self.noise_std, float), (2,)))
        if not all(np.isfinite(noise)) or min(noise) <= 0:
            raise ValueError(f"MPPIConfig.noise_std must be positive (one or two values), got {self.noise_std}")
        object.__setattr__(self, "noise_std", noise)
        if not (self.dt > 0 and self.temperature > 0 and self.std_floor > 0):
            raise ValueError("MPPIConfig: dt, temperature and std_floor must be positive")
        if not np.isfinite(self.threshold):
            raise ValueError(f"MPPIConfig.threshold must be finite, got {self.threshold}")
        if int(self.n_posts) != self.n_posts or self.n_posts < 0:
            raise ValueError(f"MPPIConfig.n_posts must be an integer >= 0, got {self.n_posts}")
        if self.n_record is not None and not 0 <= self.n_record <= self.n_samples:
            raise ValueError(f"MPPIConfig.n_record must be in [0, n_samples = {self.n_samples}], got {self.n_record}")
        box = self.control_box
        if not (box.w_min < box.w_max and box.a_min < box.a_max):
            raise ValueError(f"control box must have low < high, got {box}")


# --- the HJ guard --------------------------------------------------------------------------


def guard_constraint(vfs: Any, ego: Array, hvs: Array, posts: Array, n_posts: int | None = None) -> tuple[Array, Array]:
    """The most critical constraint at EV states ``ego (..., 4)``: ``(V_min (...), L_GA V (..., 2))``.

    ``V_min`` is the minimum HJ value over every HV of ``hvs (M, 4)`` and the posts of
    ``posts (P, 2)`` — all of them, or with ``n_posts`` (static) the ``n_posts`` nearest to
    each state (:func:`shield.filters.constraints.constraint_terms`); ``L_GA V`` is that constraint's
    sensitivity to ``[w, a]``. With no HV and no post: ``(+inf, 0)``.
    """
    terms = constraint_terms(vfs.hv, vfs.post, ego, hvs, posts, n_posts)
    v_min, lga, _ = critical_constraint(terms.values, terms.lga)
    return v_min, lga


def safe_control(lga: Array, keep: Array, box: ControlBox = EV_CONTROL_BOX) -> Array:
    """The HJ-optimal safe control ``argmax_{u ∈ box} L_GA V · u`` ``(..., 2)``, keeping the
    component of ``keep`` where the value is insensitive (:func:`shield.values.control.box_maximiser`)."""
    return box_maximiser(lga, box.low, box.high, keep=keep, xp=jnp)


class GuardedRollouts(NamedTuple):
    """Rollouts of ``K`` sampled sequences under the HJ guard.

    Attributes:
        states: ``(K, N + 1, 4)`` states, ``states[:, 0]`` the current state.
        controls: ``(K, N, 2)`` physical controls applied (sampled or replaced).
        sampled: ``(K, N, 2)`` physical controls as sampled (clipped to the box).
        values: ``(K, N)`` ``V_min`` at ``states[:, t]``, the state control ``t`` starts from.
        replaced: ``(K, N)`` whether control ``t`` was replaced (``values < threshold``).
    """

    states: Array
    controls: Array
    sampled: Array
    values: Array
    replaced: Array


def guarded_rollouts(
    vfs: Any,
    x0: Array,
    sampled: Array,
    hv_states: Array,
    posts: Array,
    threshold: float,
    dt: float = DT,
    box: ControlBox = EV_CONTROL_BOX,
    n_posts: int | None = None,
) -> GuardedRollouts:
    """Roll ``sampled (K, N, 2)`` physical controls out from ``x0 (4,)`` under the HJ guard.

    ``hv_states (N, M, 4)`` are the HVs at the times ``0, dt, …, (N−1) dt`` the controls
    start from; ``posts (P, 2)``, of which the ``n_posts`` nearest to each rollout state
    count (all with ``None``) (:func:`guard_constraint`). One ``lax.scan`` over time; every step queries all
    ``K × (M + n_posts)`` values at once.
    """
    sampled = jnp.clip(sampled, jnp.asarray(box.low, sampled.dtype), jnp.asarray(box.high, sampled.dtype))
    n_samples = sampled.shape[0]

    def step(state: Array, inputs: tuple[Array, Array]):
        u_sampled, hvs_t = inputs  # (K, 2), (M, 4)
        v_min, lga = guard_constraint(vfs, state, hvs_t, posts, n_posts)
        unsafe = v_min < threshold
        u = jnp.where(unsafe[:, None], safe_control(lga, u_sampled, box), u_sampled)
        nxt = unicycle_step(state, u, dt, box, xp=jnp)
        return nxt, (nxt, u, v_min, unsafe)

    start = jnp.broadcast_to(x0, (n_samples, 4)).astype(sampled.dtype)
    _, (states, controls, values, replaced) = jax.lax.scan(
        step, start, (jnp.swapaxes(sampled, 0, 1), hv_states)
    )
    return GuardedRollouts(
        states=jnp.concatenate([start[:, None], jnp.swapaxes(states, 0, 1)], axis=1),
        controls=jnp.swapaxes(controls, 0, 1),
        sampled=sampled,
        values=jnp.swapaxes(values, 0, 1),
        replaced=jnp.swapaxes(replaced, 0, 1),
    )


def hv_states_over_horizon(hvs: Array, horizon: int, dt: float = DT) -> Array:
    """HV states ``(horizon, M, 4)`` at ``t = 0, dt, …``: now, then constant velocity."""
    return constant_velocity(jnp.asarray(hvs), dt * jnp.arange(horizon), xp=jnp)


# --- one planning step -------------------------------------------------------------------


class MPPIStep(NamedTuple):
    """Output of one jitted planning step.

    Attributes:
        z: ``(N, 2)`` new mean in normalised space (the next step's warm start, unshifted).
        controls: ``(N, 2)`` the same in physical units (the nominal plan).
        states: ``(N + 1, 4)`` its unguarded rollout.
        executed: ``(2,)`` control after the switching filter.
        filter_active: whether the switching filter chose the safe control.
        value_now: ``V_min`` at the current state.
        cost: ``J`` of the nominal plan.
        rollouts: the last iteration's guarded rollouts (all ``K`` samples).
        sample_costs: ``(K,)`` their costs; ``weights``: ``(K,)`` their MPPI weights.
    """

    z: Array
    controls: Array
    states: Array
    executed: Array
    filter_active: Array
    value_now: Array
    cost: Array
    rollouts: GuardedRollouts
    sample_costs: Array
    weights: Array


def _mppi_step_impl(
    config: MPPIConfig,
    cost: CostFn,
    safety: str,
    z_mean: Array,
    x0: Array,
    hvs: Array,
    posts: Array,
    vfs: Any,
    key: Array,
    n_iterations: Array,
) -> MPPIStep:
    box = config.control_box
    dtype = z_mean.dtype
    x0 = x0.astype(dtype)
    hvs, posts = hvs.astype(dtype), posts.astype(dtype)
    scene = Scene(
        hv_predictions=predict_constant_velocity(hvs, config.horizon, config.dt),
        posts=posts,
        value_functions=vfs if safety == "hj" else None,
    )
    hv_states = hv_states_over_horizon(hvs, config.horizon, config.dt)
    sigma = jnp.asarray(config.noise_std, dtype)
    n_noisy = config.n_samples - 1

    def iterate(_, carry):
        z_bar, key, *_ = carry
        key, sub = jax.random.split(key)
        eps = sigma * jax.random.normal(sub, (n_noisy,) + z_bar.shape, dtype)
        z = jnp.clip(jnp.concatenate([z_bar[None], z_bar[None] + eps], axis=0), -1.0, 1.0)
        roll = guarded_rollouts(
            vfs, x0, to_physical(z, box), hv_states, posts, config.threshold, config.dt, box, config.n_posts,
        )
        total = cost(roll.controls, roll.states, scene).total
        weights = normalised_weights(total, config.temperature, config.std_floor)
        z_used = to_normalised(roll.controls, box)
        return jnp.tensordot(weights, z_used, axes=1), key, roll, total, weights

    shapes = jax.eval_shape(lambda: iterate(0, (z_mean, key, None, None, None))[2:])
    blank = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    z_new, _, roll, total, weights = jax.lax.fori_loop(0, n_iterations, iterate, (z_mean, key, *blank))

    controls = to_physical(z_new, box)
    states = unicycle_rollout(x0, controls)
    v_now, lga_now = guard_constraint(vfs, x0, hvs, posts, config.n_posts)
    active = v_now < config.threshold
    executed = jnp.where(active, safe_control(lga_now, controls[0], box), controls[0])
    return MPPIStep(
        z=z_new,
        controls=controls,
        states=states,
        executed=executed,
        filter_active=active,
        value_now=v_now,
        cost=cost(controls[None], states[None], scene).total[0],
        rollouts=roll,
        sample_costs=total,
        weights=weights,
    )


@functools.lru_cache(maxsize=16)
def make_mppi_step(
    config: MPPIConfig, cost: CostFn, safety: str = "none"
) -> Callable[..., MPPIStep]:
    """A jitted ``step(z_mean (N,2), x0 (4,), hvs (M,4), posts (P,2), vfs, key, n_iterations)``.

    ``z_mean`` is the current mean in normalised space (already shifted for a warm start);
    ``n_iterations`` is traced, so cold and warm steps share one compilation (one per
    ``(M, P)``). ``vfs`` is a :class:`shield.values.value_function.SafetyValueFunctions` (an
    argument, so new value functions do not recompile). ``safety`` says whether ``cost``
    reads the value functions from the scene (``"hj"``). Cached on its arguments.
    """
    impl = functools.partial(_mppi_step_impl, config, cost, safety)

    @jax.jit
    def step(z_mean, x0, hvs, posts, vfs, key, n_iterations) -> MPPIStep:
        n = jnp.maximum(jnp.asarray(n_iterations, jnp.int32), 1)
        return impl(jnp.asarray(z_mean), jnp.asarray(x0), jnp.asarray(hvs), jnp.asarray(posts), vfs, key, n)

    return step


# --- the receding-horizon planner ----------------------------------------------------------


class DualGuardMPPIPlanner:
    """Receding-horizon DualGuard-MPPI (see the module docstring).

    Args:
        value_functions: :class:`shield.values.value_function.SafetyValueFunctions`.
        config: MPPI hyperparameters.
        weights: cost weights (the diffusion planners' ``J_perf`` and penalty weights).
        safety: safety term added to ``J_perf`` (see :func:`planners.costs.make_cost`):
            ``"distance"`` (default: MBD's failure-set penalty on the dual-circle clearance,
            the analogue of the reference's obstacle cost; the value function is used only in
            the guard and the filter, as in the reference), ``"none"`` (``J_perf`` only) or
            ``"hj"`` (DualShield's HJ guidance; an ablation).
        values_fn: batched world-value query for ``safety="hj"`` (tests pass stand-ins).

    After :meth:`act`, :attr:`last_step` holds the device-side :class:`MPPIStep` (all
    rollouts, for diagnostics and tests) and :attr:`last_posts` the posts it considered.
    """

    name = "dualguard_mppi"

    def __init__(
        self,
        value_functions: Any,
        config: MPPIConfig = MPPIConfig(),
        weights: CostWeights = CostWeights(),
        safety: str = "distance",
        values_fn: WorldValuesFn | None = None,
    ) -> None:
        if not (hasattr(value_functions, "hv") and hasattr(value_functions, "post")):
            raise ValueError("value_functions must have the value functions .hv and .post")
        self.value_functions = value_functions
        self.config = config
        self.weights = weights
        self.safety = safety
        self._step = make_mppi_step(config, make_cost(weights, safety, values_fn), safety)
        self._key: Array | None = None
        self._z_prev: Array | None = None
        self.last_step: MPPIStep | None = None
        self.last_posts: np.ndarray | None = None

    def reset(self, observation: Mapping[str, np.ndarray], seed: int) -> None:
        """Start an episode: zero mean plan, noise seeded with ``seed``."""
        read_observation(observation)
        self._key = jax.random.PRNGKey(int(seed))
        self._z_prev = None
        self.last_step = None
        self.last_posts = None

    def act(self, observation: Mapping[str, np.ndarray]) -> tuple[np.ndarray, PlanRecord]:
        """One MPPI step from ``observation``; returns the filtered action ``(2,)`` and its record."""
        if self._key is None:
            raise ValueError("call reset() before act()")
        t_start = time.perf_counter()
        ego, hvs, posts = read_observation(observation)  # checked: shapes, finite values
        posts = posts_with_walls(posts, read_divider(observation))  # the divider's walls as posts
        self._key, key = jax.random.split(self._key)
        if self._z_prev is None:
            z_mean, n_iter = jnp.zeros((self.config.horizon, 2)), self.config.n_iterations_cold
        else:
            z_mean, n_iter = warm_start_shift(self._z_prev), self.config.n_iterations
        out = self._step(z_mean, ego, hvs, posts, self.value_functions, key, n_iter)
        out = jax.block_until_ready(out)
        self._z_prev = out.z
        self.last_step = out
        self.last_posts = posts
        t_plan = time.perf_counter()

        nominal = np.asarray(out.controls, dtype=float)
        # float32 bounds round outward (π/3 → 1.0471976): clip in float64 to the exact box
        box = self.config.control_box
        action = np.clip(np.asarray(out.executed, dtype=float), box.low, box.high)
        replaced = np.asarray(out.rollouts.replaced)
        record = PlanRecord(
            nominal_controls=nominal,
            nominal_states=np.asarray(out.states, dtype=float),
            candidate_states=np.asarray(out.rollouts.states[: self.config.record_count], dtype=float),
            executed_control=action.copy(),
            shield=None,
            timings={"mppi": t_plan - t_start, "total": time.perf_counter() - t_start},
            info={
                "iterations": n_iter,
                "nominal_cost": float(out.cost),
                "value_now": float(out.value_now),
                "filter_active": bool(out.filter_active),
                "replaced_share": float(replaced.mean()),
                "samples_replaced_share": float(replaced.any(axis=1).mean()),
                "effective_samples": float(1.0 / np.sum(np.asarray(out.weights, dtype=float) ** 2)),
            },
        )
        return action, record


def make_dualguard_mppi(
    value_functions: Any = None,
    *,
    config: MPPIConfig | None = None,
    weights: CostWeights = CostWeights(),
    safety: str = "distance",
    grid: str = "default",
    game: str = DEFAULT_GAME,
    t_hj: float | None = None,
    values_fn: WorldValuesFn | None = None,
    **config_overrides: Any,
) -> DualGuardMPPIPlanner:
    """DualGuard-MPPI; ``value_functions`` default to ``load_value_functions(preset=grid,
    game=game, t_hj=t_hj)`` (``game`` ``"paper"`` or ``"lane"``; ``t_hj=None``: the paper's 1 s horizon).

    ``config_overrides`` (e.g. ``n_samples=200``, ``threshold=0.1``) replace fields of
    ``config``; an unknown name raises ``ValueError``.
    """
    config = config or MPPIConfig()
    unknown = set(config_overrides) - set(MPPIConfig.__dataclass_fields__)
    if unknown:
        raise ValueError(f"unknown DualGuard-MPPI options {sorted(unknown)}")
    if config_overrides:
        config = replace(config, **config_overrides)
    if value_functions is None:
        from shield import load_value_functions

        value_functions = load_value_functions(preset=grid, game=game, t_hj=t_hj)
    return DualGuardMPPIPlanner(value_functions, config, weights, safety, values_fn)
