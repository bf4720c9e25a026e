"""Planning time per step of DualShield (and MBD) at the paper's settings, and where it goes.

Paper settings: 2 HVs, 3 shield posts, ``N_m = 2000``, ``N = 50``, ``N_ws = 5`` warm-start
steps per control step (the first plan: ``N_d = 100``). Compile time is reported apart.
The scene is the task's start with two HVs in the target lane; the loop advances the EV with
the executed control and the HVs at constant velocity, so every step is a real warm start.

Breakdown: the parts of one denoising step are jitted and timed on their own at the same
batch size (rollout of ``N_m`` sequences, the batched value queries — on the 4D sections at
the HVs' fixed speeds, and the 5D queries they replace as the baseline of the same run — the
rest of the cost, the weights and weighted mean), times ``N_ws``; the shield's time comes from the planner's
record. The parts do not add up exactly to the fused step (XLA fuses across them). First,
the noise of one denoising step under JAX's own CPU lowering of threefry and under the
straight-line one of :func:`planners.enable_fast_noise`, with their ratio; the planners are
then timed with fast noise enabled, as the ``dualshield`` command line runs them.

``dualshield_lane`` in ``--planners`` is DualShield on the lane certificate
(:data:`planners.dualshield.LANE`: the lane game's guidance, proposals and the backup-verified
shield; ``dualshield`` is the :data:`planners.dualshield.PAPER` preset); with ``dualshield`` beside it, the two planners' warm steps
are then timed again in alternating rounds and their ratio printed (issue 16: the lane
DualShield's warm step against the paper's, one sitting).

Usage: ``python benchmarks/bench_planner.py [--samples 2000] [--steps 20] [--grid default]
[--planners dualshield,mbd] [--rounds 3]``.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np

from highway_uturn.constants import EV_INITIAL_STATE, POSTS_XY
from highway_uturn.geometry import nearest_posts
from highway_uturn.kinematics import unicycle_step
from planners import enable_fast_noise
from planners.costs import clearance_margins, hj_margins, performance_cost, safety_penalty
from planners.diffusion import DiffusionConfig, normalised_weights
from planners.diffusion_planner import DiffusionPlanner, unicycle_rollout
from planners.dualshield import make_dualshield
from planners.mbd import make_mbd
from timing import PLANNING_SCENE_HVS, time_compiled


def closed_loop(planner: DiffusionPlanner, steps: int) -> dict[str, float]:
    ego, hvs = np.array(EV_INITIAL_STATE), PLANNING_SCENE_HVS.copy()
    obs = {"ego": ego, "hvs": hvs, "posts": POSTS_XY}
    planner.reset(obs, 0)
    start = time.perf_counter()
    _, record = planner.act(obs)  # compiles, then the cold plan
    first = time.perf_counter() - start
    start = time.perf_counter()
    _, record = planner.act(obs)  # warm start: compiled already (one function for both)
    cold_warm_compiled = time.perf_counter() - start
    totals, shields = [], []
    for _ in range(steps):
        action, record = planner.act({"ego": ego, "hvs": hvs, "posts": POSTS_XY})
        totals.append(record.timings["total"])
        shields.append(record.timings["shield"])
        ego = unicycle_step(ego, action)
        hvs = hvs.copy()
        hvs[:, 0] += planner.config.dt * hvs[:, 3]
    # A cold plan once compiled: reset and plan again.
    planner.reset(obs, 1)
    start = time.perf_counter()
    planner.act(obs)
    cold = time.perf_counter() - start
    return {
        "first call (compile + cold plan)": first,
        "cold plan (N_d steps), compiled": cold,
        "second call": cold_warm_compiled,
        "warm step mean": float(np.mean(totals)),
        "warm step median": float(np.median(totals)),
        "warm step p90": float(np.percentile(totals, 90)),
        "shield mean": float(np.mean(shields)),
    }


def _sequential_rollout(x0: jax.Array, controls: jax.Array) -> jax.Array:
    def step(state, control):
        nxt = unicycle_step(state, control, xp=jnp)
        return nxt, nxt

    return jnp.concatenate([x0[None], jax.lax.scan(step, x0, controls)[1]], axis=0)


def breakdown(planner: DiffusionPlanner) -> dict[str, float]:
    config, weights = planner.config, planner.weights
    ego = np.array(EV_INITIAL_STATE)
    scene = planner.scene(ego, PLANNING_SCENE_HVS, POSTS_XY)
    key = jax.random.PRNGKey(0)
    z = jax.random.uniform(key, (config.n_samples, config.horizon, 2), minval=-1, maxval=1)
    box = config.control_box
    low, high = jnp.asarray(box.low), jnp.asarray(box.high)
    controls = (high + low) / 2 + (high - low) / 2 * z
    x0 = jnp.asarray(ego, jnp.float32)

    rollout = jax.jit(jax.vmap(unicycle_rollout, in_axes=(None, 0)))
    states = rollout(x0, controls)
    parts = {"rollout": time_compiled(rollout, x0, controls)}
    # Baseline of the same run: the simulator's whole step under lax.scan.
    sequential = jax.jit(jax.vmap(_sequential_rollout, in_axes=(None, 0)))
    parts["  same, whole step scanned"] = time_compiled(sequential, x0, controls)
    if planner.safety == "hj":
        from shield.values.value_function import world_values

        values = jax.jit(lambda s, sc: safety_penalty(hj_margins(s, sc, planner.values_fn), weights))
        parts["value queries (HVs + post field)"] = time_compiled(values, states, scene)
        # Baselines of the same run: the posts one by one (the nearest ones, exact), and
        # that without fixing the HV speeds (5D queries).
        nearest = jnp.asarray(POSTS_XY[nearest_posts(ego, POSTS_XY, planner.options.guidance_posts)], jnp.float32)
        by_post = scene._replace(posts=nearest, value_functions=replace(scene.value_functions, post_field=None))
        parts["  same, 4 nearest posts one by one"] = time_compiled(values, states, by_post)
        full_scene = scene._replace(posts=nearest, value_functions=planner.value_functions)
        full = jax.jit(lambda s, sc: safety_penalty(hj_margins(s, sc, world_values), weights))
        parts["  same, and 5D HV queries"] = time_compiled(full, states, full_scene)
    if planner.safety == "distance":
        clearance = jax.jit(lambda s, sc: safety_penalty(clearance_margins(s, sc), weights))
        parts["clearance penalty (HVs + posts)"] = time_compiled(clearance, states, scene)
    perf = jax.jit(lambda u, s: performance_cost(u, s, weights))
    parts["performance cost"] = time_compiled(perf, controls, states)
    costs = perf(controls, states)

    @jax.jit
    def weigh(c, zz):
        w = normalised_weights(c, config.temperature, config.std_floor)
        return jnp.tensordot(w, zz, axes=1)

    parts["weights + weighted mean"] = time_compiled(weigh, costs, z)
    noise = jax.jit(lambda k: jax.random.normal(k, z.shape))
    parts["sampling noise"] = time_compiled(noise, key)
    if planner.safety == "hj":
        # once per control step, not per denoising step
        from shield.values.value_function import fix_hv_speeds

        hv_speeds = jnp.asarray(PLANNING_SCENE_HVS[:, 3], jnp.float32)
        per_step = time_compiled(fix_hv_speeds, planner.value_functions, hv_speeds) / config.warm_steps
        parts["fixing HV speeds (per step / N_ws)"] = per_step
    return parts


def post_field_report(planner: DiffusionPlanner) -> None:
    """Build time of the post field, and its error against the exact minimum over all posts
    on the paper's batch of rollouts (uniform random controls) from the start."""
    from shield.values.relative import post_relative_state

    start = time.perf_counter()
    planner._post_field = None
    field = planner.post_field(POSTS_XY)
    build = time.perf_counter() - start
    ego = jnp.asarray(EV_INITIAL_STATE, jnp.float32)
    z = jax.random.uniform(jax.random.PRNGKey(1), (planner.config.n_samples, planner.config.horizon, 2), minval=-1, maxval=1)
    low, high = jnp.asarray(planner.config.control_box.low), jnp.asarray(planner.config.control_box.high)
    states = jax.vmap(unicycle_rollout, in_axes=(None, 0))(ego, (high + low) / 2 + (high - low) / 2 * z)[:, 1:]
    post_vf, posts = planner.value_functions.post, jnp.asarray(POSTS_XY, jnp.float32)
    exact = jnp.min(post_vf.value(post_relative_state(states[..., None, :], posts)), axis=-1)
    error = np.asarray(field.value(states) - exact)
    (x_lo, y_lo), (x_hi, y_hi) = field.grid.lo[:2], field.grid.hi[:2]
    s = np.asarray(states)
    inside = (s[..., 0] >= x_lo) & (s[..., 0] <= x_hi) & (s[..., 1] >= y_lo) & (s[..., 1] <= y_hi)
    e = np.abs(error[inside])
    print(f"  post field {field.shape}, table {field.table.size * 4 / 2**20:.0f} MiB, built in {build:.2f} s")
    print(f"  post field error vs exact min over all {len(POSTS_XY)} posts, {inside.mean():.2%} of states inside:"
          f" mean {e.mean():.4f}, p99 {np.quantile(e, 0.99):.3f}, max {e.max():.3f};"
          f" sign differs at {np.mean(np.sign(error + exact) != np.sign(exact)):.3%};"
          f" outside: max overestimate {max(0.0, float(error[~inside].max(initial=0.0))):.3f}")


def threefry_report(config: DiffusionConfig) -> None:
    """One denoising step's noise under JAX's own CPU lowering of threefry and under the
    straight-line one of :func:`planners.enable_fast_noise`, in this run; fast noise stays
    enabled (where this JAX has the rule)."""
    shape = (config.n_samples - 1, config.horizon, 2)
    key = jax.random.PRNGKey(0)
    rolled = jax.jit(lambda k: jax.random.normal(k, shape))
    rolled_time, rolled_bits = time_compiled(rolled, key), np.asarray(rolled(key))
    applied = enable_fast_noise()
    straight = jax.jit(lambda k: jax.random.normal(k, shape))
    straight_time, same = time_compiled(straight, key), np.array_equal(rolled_bits, np.asarray(straight(key)))
    second = "straight-line" if applied else "no straight-line rule found, JAX's again"
    print(f"noise of one denoising step {shape}: JAX's CPU lowering {rolled_time * 1e3:.2f} ms, "
          f"{second} {straight_time * 1e3:.2f} ms ({rolled_time / straight_time:.2f}x), same bits: {same}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=2000)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--grid", default="default")
    parser.add_argument("--planners", default="dualshield,mbd",
                        help="comma-separated: dualshield, dualshield_lane, mbd")
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds of the paired warm-step timing")
    args = parser.parse_args()
    names = args.planners.split(",")
    unknown = sorted(set(names) - {"dualshield", "dualshield_lane", "mbd"})
    if unknown:
        parser.error(f"unknown planner(s) {unknown}; choose from dualshield, dualshield_lane, mbd")
    if args.rounds < 1 or args.steps < 1:
        parser.error("--rounds and --steps must be >= 1")
    config = DiffusionConfig(n_samples=args.samples)
    print(f"jax {jax.__version__} on {jax.devices()[0].platform}; N_m={config.n_samples}, N={config.horizon}, "
          f"N_d={config.n_denoise}, N_ws={config.warm_steps}, 2 HVs, {3} shield posts")
    threefry_report(config)  # first: it needs JAX's own lowering for its baseline
    fast = enable_fast_noise()  # the planners run as the dualshield command line runs them
    print(f"planners timed with fast noise {'enabled' if fast else 'unavailable (JAX moved its rule)'}")
    planners = {}
    for name in names:
        if name == "dualshield":
            planner = make_dualshield(game="paper", grid=args.grid, n_samples=args.samples)
        elif name == "dualshield_lane":
            planner = make_dualshield(game="lane", grid=args.grid, n_samples=args.samples)
        else:
            planner = make_mbd(config=config)
        planners[name] = planner
        print(f"\n== {name} ==")
        for label, seconds in closed_loop(planner, args.steps).items():
            print(f"  {label:36s} {seconds * 1e3:9.1f} ms")
        print(f"  -- one denoising step, parts timed apart (x N_ws = {config.warm_steps} per control step) --")
        for label, seconds in breakdown(planner).items():
            print(f"  {label:36s} {seconds * 1e3:9.1f} ms   x{config.warm_steps}: {seconds * config.warm_steps * 1e3:7.1f} ms")
        if planner.safety == "hj":
            post_field_report(planner)
    if {"dualshield", "dualshield_lane"} <= set(planners):
        paired_report({name: planners[name] for name in ("dualshield", "dualshield_lane")}, args.steps, args.rounds)


def paired_report(planners: dict[str, DiffusionPlanner], steps: int, rounds: int) -> None:
    """Warm-step means of ``planners`` (compiled already) in ``rounds`` alternating rounds of
    ``steps`` steps each, and the second's over the first's: a ratio from one sitting."""
    means: dict[str, list[float]] = {name: [] for name in planners}
    for _ in range(rounds):
        for name, planner in planners.items():
            means[name].append(closed_loop(planner, steps)["warm step mean"])
    (base, base_means), (other, other_means) = means.items()
    ratios = np.array(other_means) / np.array(base_means)
    print(f"\n== paired warm steps, {rounds} alternating rounds of {steps} ==")
    for name, values in means.items():
        print(f"  {name:36s} " + " ".join(f"{v * 1e3:7.1f}" for v in values) + " ms")
    print(f"  {other} / {base}: median ratio {np.median(ratios):.3f} (rounds: "
          + ", ".join(f"{r:.3f}" for r in ratios) + ")")


if __name__ == "__main__":
    main()
