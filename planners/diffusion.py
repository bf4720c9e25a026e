"""Model-based diffusion over control sequences (paper §III-B, spec §4), in one jitted loop.

The target is the Gibbs density ``p0(u) ∝ exp(−J(Rollout(u, x0)) / λ)`` over control
sequences ``u`` of shape ``(N, 2)``. The diffusion runs in *normalised* control space
``z ∈ [−1, 1]^{N×2}``, ``u = centre + half_width · z`` for the control box, so one noise
scale suits both channels (rad/s and m/s²) and clipping to the box is clipping to ``[−1, 1]``.

Forward process: ``z⁽ⁱ⁾ ~ N(√ᾱ_i z⁽⁰⁾, (1 − ᾱ_i) I)``. Reverse step ``i → i−1``:

1. draw ``N_m`` clean candidates ``z_k ~ N(z⁽ⁱ⁾/√ᾱ_i, (1 − ᾱ_i)/ᾱ_i I)`` (the first one is the
   noiseless centre ``z⁽ⁱ⁾/√ᾱ_i`` itself, so the step never loses the current best guess; the
   caller's fixed *anchors*, if any, take the places after it), clip them to the box, roll
   them out and cost them;
2. weights ``w_k = softmax(−(J_k − mean J) / max(std J, floor) / λ)``;
3. ``z̄ = Σ w_k z_k`` and, with the Monte-Carlo score
   ``∇ log p⁽ⁱ⁾ ≈ (−z⁽ⁱ⁾ + √ᾱ_i z̄) / (1 − ᾱ_i)``, the reverse step
   ``z⁽ⁱ⁻¹⁾ = (z⁽ⁱ⁾ + (1 − ᾱ_i) ∇ log p⁽ⁱ⁾) / √α_i`` reduces to ``z⁽ⁱ⁻¹⁾ = √ᾱ_{i−1} z̄``
   (``ᾱ_0 = 1``): the code uses the reduced form.

The whole loop is one ``lax.fori_loop`` whose trip count is a traced argument, so the cold
start (``N_d`` steps from ``N(0, I)``) and the warm start (``N_ws`` steps) share one compiled
function. Rollouts are ``lax.scan`` over time, ``vmap`` over samples; the cost function gets
the whole batch at once so that value-function queries are batched in one call.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from highway_uturn.constants import DT, EV_CONTROL_BOX, ControlBox

DEFAULT_N_WARM = 5  # N_ws, the paper's
DEFAULT_N_RECORD = 32  # candidates returned for drawing


@dataclass(frozen=True)
class DiffusionConfig:
    """Every hyperparameter of the diffusion core (hashable: it keys the compile cache).

    Attributes:
        horizon: ``N``, control steps per sequence.
        n_samples: ``N_m``, Monte-Carlo candidates per denoising step (includes the centre).
        n_denoise: ``N_d``, denoising steps of a cold start; also the schedule's length.
        n_warm: ``N_ws``, denoising steps of a warm start (noise level it starts from), in
            ``1..n_denoise``; ``None``: ``min(DEFAULT_N_WARM, n_denoise)`` (:attr:`warm_steps`).
        dt: control period (s).
        beta_start, beta_end: linear ``β`` schedule over levels ``1..N_d`` (ours, as MBD's
            reference implementation); ``α_i = 1 − β_i``, ``ᾱ_i = Π_{j≤i} α_j``.
        temperature: ``λ`` applied to the *normalised* costs.
        std_floor: lower bound on the cost standard deviation in the normalisation.
        n_record: candidates of the final step whose rollouts are returned (for drawing), in
            ``0..n_samples``; ``None``: ``min(DEFAULT_N_RECORD, n_samples)`` (:attr:`record_count`).
        control_box: physical control bounds ``[w, a]``.
    """

    horizon: int = 50
    n_samples: int = 2000
    n_denoise: int = 100
    n_warm: int | None = None
    dt: float = DT
    beta_start: float = 1e-4
    beta_end: float = 1e-2
    temperature: float = 0.1
    std_floor: float = 1e-6
    n_record: int | None = None
    control_box: ControlBox = EV_CONTROL_BOX

    # Derived, not stored: a default bounded by another option must fit its every legal value,
    # also after ``dataclasses.replace`` changes that option.
    @property
    def warm_steps(self) -> int:
        """``N_ws``: ``n_warm``, or ``min(DEFAULT_N_WARM, n_denoise)`` by default."""
        return min(DEFAULT_N_WARM, self.n_denoise) if self.n_warm is None else self.n_warm

    @property
    def record_count(self) -> int:
        """Candidates returned for drawing: ``n_record``, or ``min(DEFAULT_N_RECORD, n_samples)``."""
        return min(DEFAULT_N_RECORD, self.n_samples) if self.n_record is None else self.n_record

    def __post_init__(self) -> None:
        for name in ("horizon", "n_samples", "n_denoise"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"DiffusionConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.n_samples < 2:
            raise ValueError(f"DiffusionConfig.n_samples must be >= 2, got {self.n_samples}")
        if self.n_warm is not None and not 1 <= self.n_warm <= self.n_denoise:
            raise ValueError(f"DiffusionConfig.n_warm must be in [1, n_denoise = {self.n_denoise}], got {self.n_warm}")
        if self.n_record is not None and not 0 <= self.n_record <= self.n_samples:
            raise ValueError(
                f"DiffusionConfig.n_record must be in [0, n_samples = {self.n_samples}], got {self.n_record}"
            )
        if not 0.0 < self.beta_start <= self.beta_end < 1.0:
            raise ValueError(
                f"need 0 < beta_start <= beta_end < 1, got {self.beta_start}, {self.beta_end}"
            )
        if self.dt <= 0 or self.temperature <= 0 or self.std_floor <= 0:
            raise ValueError("dt, temperature and std_floor must be positive")
        box = self.control_box
        if not (box.w_min < box.w_max and box.a_min < box.a_max):
            raise ValueError(f"control box must have low < high, got {box}")


class NoiseSchedule(NamedTuple):
    """``alpha[i]`` and ``alpha_bar[i]`` for levels ``i = 0..N_d`` (index 0: ``α = ᾱ = 1``)."""

    alpha: np.ndarray
    alpha_bar: np.ndarray

    @property
    def sigma(self) -> np.ndarray:
        """Std ``√((1 − ᾱ_i)/ᾱ_i)`` of the candidates around the centre at level ``i``."""
        return np.sqrt((1.0 - self.alpha_bar) / self.alpha_bar)


def noise_schedule(config: DiffusionConfig) -> NoiseSchedule:
    """The linear-β schedule of ``config`` (levels ``0..N_d``)."""
    betas = np.linspace(config.beta_start, config.beta_end, config.n_denoise)
    alpha = np.concatenate([[1.0], 1.0 - betas])
    return NoiseSchedule(alpha=alpha, alpha_bar=np.cumprod(alpha))


class CostOutput(NamedTuple):
    """What a batched cost function returns for ``K`` sequences.

    Attributes:
        total: ``(K,)`` cost ``J`` of each sequence.
        safety: ``(K,)`` a safety margin of each sequence (e.g. ``min_k V_min,k`` or the
            minimum clearance; ``+inf`` when the cost has none). ``< 0`` counts as unsafe.
    """

    total: Array
    safety: Array


# rollout(x0 (d,), controls (N, 2) physical) -> states (N + 1, d)
RolloutFn = Callable[[Array, Array], Array]
# cost(controls (K, N, 2), states (K, N + 1, d), params) -> CostOutput
CostFn = Callable[[Array, Array, Any], CostOutput]


class DenoiseResult(NamedTuple):
    """Output of one planning call.

    Attributes:
        controls: ``(N, 2)`` physical nominal sequence ``u⁽⁰⁾``.
        z: ``(N, 2)`` the same in normalised space (the warm start's input next time).
        states: ``(N + 1, d)`` its rollout.
        cost: scalar cost of the nominal sequence.
        safety: scalar safety margin of the nominal sequence.
        candidate_states: ``(record_count, N + 1, d)`` rollouts of final-step candidates.
        step_cost: ``(N_d,)`` cost of the denoised mean after each step (NaN past ``n_steps``).
        step_unsafe_share: ``(N_d,)`` share of each step's candidates with ``safety < 0``.
    """

    controls: Array
    z: Array
    states: Array
    cost: Array
    safety: Array
    candidate_states: Array
    step_cost: Array
    step_unsafe_share: Array


def to_physical(z: Array, box: ControlBox) -> Array:
    """Normalised controls ``z ∈ [−1, 1]`` → physical ``[w, a]``."""
    low, high = jnp.asarray(box.low), jnp.asarray(box.high)
    return (high + low) / 2 + (high - low) / 2 * z


def to_normalised(u: Array, box: ControlBox) -> Array:
    """Physical controls ``[w, a]`` → normalised ``z`` (``[−1, 1]`` inside the box)."""
    low, high = jnp.asarray(box.low), jnp.asarray(box.high)
    return (jnp.asarray(u) - (high + low) / 2) / ((high - low) / 2)


def normalised_weights(costs: Array, temperature: float, std_floor: float) -> Array:
    """Softmax weights ``(K,)`` of ``exp(−ĉ/λ)`` with ``ĉ`` the z-scored costs (ours, as MBD)."""
    costs = jnp.where(jnp.isfinite(costs), costs, jnp.nanmax(jnp.where(jnp.isfinite(costs), costs, -jnp.inf)))
    scaled = (costs - jnp.mean(costs)) / jnp.maximum(jnp.std(costs), std_floor)
    return jax.nn.softmax(-scaled / temperature)


def warm_start_shift(z_prev: Array) -> Array:
    """The previous sequence advanced one step, its last control repeated (ours)."""
    return jnp.concatenate([z_prev[1:], z_prev[-1:]], axis=0)


def forward_noise(z0: Array, alpha_bar: float, key: Array) -> Array:
    """One draw of the forward process ``N(√ᾱ z0, (1 − ᾱ) I)``."""
    return jnp.sqrt(alpha_bar) * z0 + jnp.sqrt(1.0 - alpha_bar) * jax.random.normal(key, z0.shape, z0.dtype)


class DenoiseTrace(NamedTuple):
    """The candidates of every denoising step of one call (``make_denoiser(..., trace=K)``).

    Row ``j`` is step ``j`` of the loop, from level ``n_steps − j`` to ``n_steps − j − 1``;
    rows past ``n_steps`` are NaN (``level`` −1).

    Attributes:
        level: ``(N_d,)`` the noise level ``i`` each row's candidates were drawn at.
        candidate_states: ``(N_d, K, N + 1, d)`` rollouts of the step's first ``K`` candidates
            (the centre, the anchors, then noisy ones), clipped to the box as costed.
        candidate_cost: ``(N_d, K)`` their costs ``J``.
        mean_states: ``(N_d, N + 1, d)`` the rollout of the step's weighted mean ``z̄``.
    """

    level: Array
    candidate_states: Array
    candidate_cost: Array
    mean_states: Array


def _denoise_impl(
    config: DiffusionConfig,
    rollout: RolloutFn,
    cost: CostFn,
    z_start: Array,
    x0: Array,
    params: Any,
    key: Array,
    n_steps: Array,
    anchors: Array | None = None,
    trace: int = 0,
) -> DenoiseResult | tuple[DenoiseResult, DenoiseTrace]:
    schedule = noise_schedule(config)
    alpha_bar = jnp.asarray(schedule.alpha_bar, dtype=z_start.dtype)
    box = config.control_box
    batch_rollout = jax.vmap(rollout, in_axes=(None, 0))
    if anchors is None:
        anchors = jnp.zeros((0,) + z_start.shape, z_start.dtype)
    n_noisy = config.n_samples - 1 - anchors.shape[0]
    if n_noisy < 1:
        raise ValueError(f"{anchors.shape[0]} anchors leave no noisy candidate of n_samples = {config.n_samples}")

    def evaluate(z_batch: Array) -> tuple[Array, CostOutput]:
        controls = to_physical(z_batch, box)
        states = batch_rollout(x0, controls)
        return states, cost(controls, states, params)

    def body(j, carry):
        z, key, step_cost, step_unsafe, _ = carry[:5]
        level = n_steps - j
        ab, ab_prev = alpha_bar[level], alpha_bar[level - 1]
        centre = z / jnp.sqrt(ab)
        key, sub = jax.random.split(key)
        eps = jax.random.normal(sub, (n_noisy,) + z.shape, z.dtype)
        sigma = jnp.sqrt((1.0 - ab) / ab)
        samples = jnp.clip(jnp.concatenate([centre[None], anchors, centre[None] + sigma * eps], axis=0), -1.0, 1.0)
        states, out = evaluate(samples)
        weights = normalised_weights(out.total, config.temperature, config.std_floor)
        z_bar = jnp.tensordot(weights, samples, axes=1)
        mean_states, mean_out = evaluate(z_bar[None])
        step_cost = step_cost.at[j].set(mean_out.total[0])
        step_unsafe = step_unsafe.at[j].set(jnp.mean(out.safety < 0))
        new = (jnp.sqrt(ab_prev) * z_bar, key, step_cost, step_unsafe, states[: config.record_count])
        if not trace:  # the planning path: nothing more is carried or computed
            return new
        level_row, states_row, cost_row, mean_row = carry[5]
        rows = (level_row.at[j].set(level), states_row.at[j].set(states[:trace]),
                cost_row.at[j].set(out.total[:trace]), mean_row.at[j].set(mean_states[0]))
        return (*new, rows)

    nan = jnp.full((config.n_denoise,), jnp.nan, z_start.dtype)
    d = jnp.shape(x0)[-1]
    cand0 = jnp.zeros((config.record_count, config.horizon + 1, d), z_start.dtype)
    init = (z_start, key, nan, nan, cand0)
    if trace:
        if not 1 <= trace <= config.n_samples:
            raise ValueError(f"trace must be in [1, n_samples = {config.n_samples}], got {trace}")
        steps, length = config.n_denoise, config.horizon + 1
        init += ((jnp.full((steps,), -1, jnp.int32), jnp.full((steps, trace, length, d), jnp.nan, z_start.dtype),
                  jnp.full((steps, trace), jnp.nan, z_start.dtype), jnp.full((steps, length, d), jnp.nan, z_start.dtype)),)
    z, _, step_cost, step_unsafe, cand, *rows = jax.lax.fori_loop(0, n_steps, body, init)
    controls = to_physical(z, box)
    states = rollout(x0, controls)
    final = cost(controls[None], states[None], params)
    result = DenoiseResult(
        controls=controls,
        z=z,
        states=states,
        cost=final.total[0],
        safety=final.safety[0],
        candidate_states=cand,
        step_cost=step_cost,
        step_unsafe_share=step_unsafe,
    )
    return (result, DenoiseTrace(*rows[0])) if trace else result


@functools.lru_cache(maxsize=32)
def make_denoiser(
    config: DiffusionConfig, rollout: RolloutFn, cost: CostFn, trace: int = 0
) -> Callable[[Array, Array, Any, Array, Any], DenoiseResult]:
    """A jitted ``denoise(z_start (N,2), x0 (d,), params, key, n_steps, anchors=None) -> DenoiseResult``.

    ``z_start`` is the level-``n_steps`` sequence in normalised space (``N(0, I)`` for a cold
    start, :func:`warm_start` for a warm one); ``n_steps`` in ``1..N_d`` is traced, so cold and
    warm starts share one compilation. ``params`` is any pytree the cost reads (HV
    predictions, posts, value functions); it is an argument, not a constant, so a new scene
    does not recompile. ``anchors`` ``(P, N, 2)`` (normalised) are fixed candidates that every
    denoising step costs beside its ``N_m − 1 − P`` noisy ones (proposals from a prior, as MBD
    with demonstrations); the weighting pulls the mean toward them only as far as they are
    cheaper. Cached on ``(config, rollout, cost)``: pass module-level or cached functions to
    share compilations between planners.

    ``trace`` ``K >= 1`` (off by default, for figures): the denoiser returns
    ``(DenoiseResult, DenoiseTrace)``, the :class:`DenoiseTrace` holding the first ``K``
    candidates of every step and their costs; the result is the same as without it.
    """
    impl = functools.partial(_denoise_impl, config, rollout, cost, trace=trace)

    @jax.jit
    def denoise(z_start: Array, x0: Array, params: Any, key: Array, n_steps: Any, anchors: Array | None = None) -> DenoiseResult:
        n_steps = jnp.clip(jnp.asarray(n_steps, jnp.int32), 1, config.n_denoise)
        return impl(z_start, x0, params, key, n_steps, anchors)

    return denoise


def cold_start(config: DiffusionConfig, key: Array) -> Array:
    """``z⁽ᴺᵈ⁾ ~ N(0, I)`` of shape ``(N, 2)`` (Alg. 1, first plan)."""
    return jax.random.normal(key, (config.horizon, 2))


def warm_start(config: DiffusionConfig, z_prev: Array, key: Array) -> Array:
    """Alg. 1 warm start: the shifted previous nominal ``z`` noised to level ``N_ws``."""
    z_prev = jnp.asarray(z_prev)
    if z_prev.shape != (config.horizon, 2):
        raise ValueError(f"previous sequence must have shape {(config.horizon, 2)}, got {z_prev.shape}")
    alpha_bar = noise_schedule(config).alpha_bar[config.warm_steps]
    return forward_noise(warm_start_shift(z_prev), float(alpha_bar), key)
