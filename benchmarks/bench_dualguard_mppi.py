"""Planning time per step of DualGuard-MPPI at the paper's settings (paper: 0.24 s), and where it goes.

Settings: 2 HVs, the 20 posts (the guard queries the 4 nearest to every rollout state),
``K = N_m = 2000`` samples, ``N = 50``, one MPPI update per control step. The scene is the
task's start with two HVs in the target lane; the loop advances the EV with the executed
control and the HVs at constant velocity, so every step is a real warm start. Compile time
is reported apart (first call minus the same call compiled).

Breakdown (each part jitted and timed alone at the same batch size; XLA fuses across them
in the real step, so the parts do not add up exactly): the guarded rollouts (value and
gradient queries inside the scan), the same rollouts without the guard, the cost.

Usage: ``python benchmarks/bench_dualguard_mppi.py [--samples 2000] [--steps 20] [--grid default]``.
Timings on a shared CPU are noisy: rerun and compare medians.
"""

from __future__ import annotations

import argparse
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from highway_uturn.constants import EV_CONTROL_BOX, EV_INITIAL_STATE, POSTS_XY
from highway_uturn.kinematics import unicycle_step
from planners import enable_fast_noise
from planners.costs import Scene, make_cost, predict_constant_velocity
from planners.diffusion_planner import unicycle_rollout
from planners.dualguard_mppi import (
    DualGuardMPPIPlanner,
    guarded_rollouts,
    hv_states_over_horizon,
    make_dualguard_mppi,
)
from timing import PLANNING_SCENE_HVS, time_compiled


def closed_loop(planner: DualGuardMPPIPlanner, steps: int) -> dict[str, float | np.ndarray]:
    """Per-step ``act`` times over ``steps`` warm steps, and the compile time apart."""
    ego, hvs = np.array(EV_INITIAL_STATE), PLANNING_SCENE_HVS.copy()
    obs = {"ego": ego, "hvs": hvs, "posts": POSTS_XY}
    planner.reset(obs, 0)
    start = time.perf_counter()
    planner.act(obs)  # compiles, then the cold step
    first = time.perf_counter() - start
    start = time.perf_counter()
    planner.act(obs)  # the same function, compiled
    compiled = time.perf_counter() - start
    totals, active = [], 0
    for _ in range(steps):
        action, record = planner.act({"ego": ego, "hvs": hvs, "posts": POSTS_XY})
        totals.append(record.timings["total"])
        active += record.info["filter_active"]
        ego = unicycle_step(ego, action)
        hvs = hvs.copy()
        hvs[:, 0] += planner.config.dt * hvs[:, 3]
    return {"compile": first - compiled, "times": np.array(totals), "filter_active": active}


def breakdown(planner: DualGuardMPPIPlanner) -> dict[str, float]:
    """Time of the parts of one MPPI update at the planner's batch size."""
    config = planner.config
    key = jax.random.PRNGKey(0)
    x0 = jnp.asarray(EV_INITIAL_STATE, jnp.float32)
    controls = jax.random.uniform(key, (config.n_samples, config.horizon, 2), minval=-1.0, maxval=1.0)
    controls = controls * jnp.asarray(EV_CONTROL_BOX.high, jnp.float32)
    hvs = jnp.asarray(PLANNING_SCENE_HVS, jnp.float32)
    hv_states = hv_states_over_horizon(hvs, config.horizon, config.dt)
    posts = jnp.asarray(POSTS_XY, jnp.float32)

    guarded = jax.jit(
        lambda vfs, u: guarded_rollouts(
            vfs, x0, u, hv_states, posts, config.threshold, config.dt, config.control_box, config.n_posts
        ).states
    )
    plain = jax.jit(jax.vmap(unicycle_rollout, in_axes=(None, 0)))
    states = plain(x0, controls)
    scene = Scene(predict_constant_velocity(hvs, config.horizon, config.dt), posts,
                  planner.value_functions if planner.safety == "hj" else None)
    cost = jax.jit(lambda u, x: make_cost(planner.weights, planner.safety)(u, x, scene).total)
    return {
        "guarded rollouts": time_compiled(guarded, planner.value_functions, controls),
        "plain rollouts": time_compiled(plain, x0, controls),
        f"cost ({planner.safety})": time_compiled(cost, controls, states),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=2000)
    parser.add_argument("--horizon", type=int, default=50)
    parser.add_argument("--steps", type=int, default=20, help="warm steps timed")
    parser.add_argument("--grid", default="default", help="value-function preset")
    parser.add_argument("--cache-dir", default=None, help="value-function cache directory")
    args = parser.parse_args()
    print(f"fast noise (planners.enable_fast_noise, as the CLI): {'on' if enable_fast_noise() else 'unavailable'}")

    from shield import load_value_functions

    print(f"machine: {platform.processor() or platform.machine()}, {jax.devices()[0].platform}, "
          f"python {platform.python_version()}, jax {jax.__version__}")
    start = time.perf_counter()
    vfs = load_value_functions(preset=args.grid, cache_dir=args.cache_dir, progress=False)
    print(f"value functions ({args.grid}): {time.perf_counter() - start:.1f} s to load or build")
    planner = make_dualguard_mppi(vfs, n_samples=args.samples, horizon=args.horizon)
    print(f"K = {args.samples} samples, N = {args.horizon}, threshold {planner.config.threshold}, "
          f"noise {planner.config.noise_std}, n_posts {planner.config.n_posts}")
    result = closed_loop(planner, args.steps)
    times = result["times"]
    print(f"compile: {result['compile']:.2f} s (once per HV and post count)")
    print(f"planning time per step (paper: 0.24 s): mean {times.mean():.3f} s  median "
          f"{np.median(times):.3f} s  p90 {np.percentile(times, 90):.3f} s  max {times.max():.3f} s "
          f"({len(times)} warm steps, switching filter active in {result['filter_active']})")
    for part, seconds in breakdown(planner).items():
        print(f"  {part:18s} {seconds * 1e3:8.1f} ms")


if __name__ == "__main__":
    main()
