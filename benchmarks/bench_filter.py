"""Time one call of the CBVF-QP safety filter for 2 HVs and the 3 nearest posts.

Usage: ``python benchmarks/bench_filter.py [--preset default] [--states 200] [--repeats 5] [--sync]``.

``--sync`` turns off JAX's asynchronous dispatch on the CPU
(``jax_cpu_enable_async_dispatch``): the jitted part then runs on the calling thread instead
of being handed to XLA's worker threads, which saves their wake-up on every call. It is a
process-wide JAX setting, so the shield does not set it itself (docs/shield_filter.md).

Random EV/HV states around the U-turn opening (HVs within a few metres of the EV, so that
constraints bind) and random nominal controls are sorted by what the filter had to do:

- ``nominal``: the nominal control already satisfies every constraint (no QP);
- ``qp``: PIQP solves a QP that needs no slack (its own answer is exact);
- ``qp+polish``: the QP needs slack; PIQP's answer is polished by the exact active-set step.
- ``qp+exact``: PIQP stopped unsolved (its iteration limit); the exact small-QP solve answered.

For each class it prints the median and minimum wall time per call, value and gradient
queries included, and the split: terms (input checks, relative states, values, gradients, Lie
derivatives), QP build (numpy), PIQP (update + solve), polish. It also times the parts alone
in the same run: the jitted constraint terms and PIQP on the same QPs. Timings on a shared
2-core machine are noisy: the medians are what a loaded machine gives, the minima what it
gives when it is momentarily free.

Back-to-back calls are the optimistic case. A control loop calls the shield once per step,
after idling or planning; the last lines time the nominal class after ``--idle-ms`` of sleep
before each call (the shield's own cost plus whatever the machine loses waking up), and a
pure-Python loop of similar length the same way, for the machine's share.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from highway_uturn.constants import EV_CONTROL_BOX, POSTS_XY, SPEED_MAX
from shield import load_value_functions
from shield.filters.cbvf import SafetyFilter, _jitted_terms


def random_scenes(rng: np.random.Generator, n: int) -> list[tuple[np.ndarray, ...]]:
    """``n`` scenes ``(ego (4,), hvs (2, 4), u_nom (2,))`` near the opening."""
    scenes = []
    for _ in range(n):
        ego = np.array([rng.uniform(-1, 4), rng.uniform(-1.2, 1.2), rng.uniform(-np.pi, np.pi),
                        rng.uniform(0, SPEED_MAX / 2)])
        hvs = np.column_stack([ego[0] + rng.uniform(-3, 3, 2), rng.uniform(-1.2, 0, 2),
                               rng.normal(0, 0.2, 2), rng.uniform(0.5, 2.0, 2)])
        u_nom = rng.uniform(EV_CONTROL_BOX.low, EV_CONTROL_BOX.high)
        scenes.append((ego, hvs, u_nom))
    return scenes


def classify(result) -> str:
    if result.fallback_used:
        return "fallback"
    if result.status == "NOMINAL_FEASIBLE":
        return "nominal"
    if result.polish == "exact":  # PIQP stopped unsolved: the exact small-QP solve answered
        return "qp+exact"
    return "qp+polish" if result.polish in ("kkt", "enumeration") else "qp"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="default")
    parser.add_argument("--states", type=int, default=600, help="random scenes to sort")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per scene")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sync", action="store_true", help="JAX CPU dispatch on the calling thread")
    parser.add_argument("--idle-ms", type=float, default=100.0, help="sleep before each call of the idle timing")
    args = parser.parse_args()
    if args.sync:
        import jax

        jax.config.update("jax_cpu_enable_async_dispatch", False)

    vfs = load_value_functions(args.preset, game="paper", progress=True)  # the CBVF-QP is the paper's shield
    shield = SafetyFilter.from_value_functions(vfs)
    rng = np.random.default_rng(args.seed)
    scenes = random_scenes(rng, args.states)
    for ego, hvs, u_nom in scenes[:20]:  # compile every shape, build the PIQP solvers
        shield.filter(ego, hvs, POSTS_XY, u_nom)

    by_class: dict[str, list] = {}
    for scene in scenes:
        by_class.setdefault(classify(shield.filter(scene[0], scene[1], POSTS_XY, scene[2])), []).append(scene)

    print(f"preset {args.preset!r}, 2 HVs + 3 nearest posts, k_alpha={shield.k_alpha}, "
          f"{'synchronous' if args.sync else 'asynchronous (JAX default)'} CPU dispatch, "
          f"{args.repeats} calls per scene; times in microseconds (median / min: the min approximates "
          f"an unloaded machine)")
    time_classes(shield, by_class, args.repeats)

    # The parts alone: the jitted constraint terms, and PIQP on the QPs of the "qp" classes.
    ego, hvs, _ = scenes[0]
    vehicles = np.vstack([ego, hvs]).astype(np.float32)
    posts = shield._device_posts(POSTS_XY)
    times = []
    for _ in range(500):
        started = time.perf_counter()
        np.asarray(_jitted_terms(shield.hv_vf, shield.post_vf, vehicles, posts, n_posts=3))
        times.append(time.perf_counter() - started)
    print(f"constraint terms alone (5 queries + Lie derivatives + host copy): "
          f"median {np.median(times) * 1e6:.1f} us, min {np.min(times) * 1e6:.1f} us")
    group = by_class.get("qp", []) + by_class.get("qp+polish", [])
    if group:
        times, iterations = [], []
        for ego, hvs, u_nom in group:
            cons = shield.constraints(ego, hvs, POSTS_XY)
            for _ in range(args.repeats):
                solution = shield._qp.solve(cons.rows, -cons.offsets, u_nom)
                times.append(solution.solve_time_s)
                iterations.append(solution.iterations)
        print(f"PIQP alone (update + solve, {len(group)} QPs): median {np.median(times) * 1e6:.1f} us, "
              f"min {np.min(times) * 1e6:.1f} us, "
              f"iterations median {np.median(iterations):.0f}, max {max(iterations)}")

    idle_timing(shield, by_class.get("nominal", [])[:30], args.idle_ms / 1e3)


def time_classes(shield: SafetyFilter, by_class: dict[str, list], repeats: int) -> None:
    """Print the per-class table for ``shield``."""
    print(f"{'class':<10} {'scenes':>6} {'total':>15} {'terms':>13} {'build':>11} {'PIQP':>11} {'polish':>11}")
    for name in ("nominal", "qp", "qp+polish", "qp+exact", "fallback"):
        group = by_class.get(name, [])
        if not group:
            print(f"{name:<10} {0:>6}")
            continue
        parts = {k: [] for k in ("total", "query", "build", "solve", "polish")}
        for ego, hvs, u_nom in group:
            for _ in range(repeats):
                started = time.perf_counter()
                result = shield.filter(ego, hvs, POSTS_XY, u_nom)
                parts["total"].append(time.perf_counter() - started)
                parts["query"].append(result.timings.query)
                parts["build"].append(result.timings.build)
                parts["solve"].append(result.timings.solve)
                parts["polish"].append(result.timings.polish)
        cells = [f"{np.median(v) * 1e6:6.1f}/{np.min(v) * 1e6:6.1f}" for v in parts.values()]
        print(f"{name:<10} {len(group):>6} {cells[0]:>15} {cells[1]:>13} {cells[2]:>11} "
              f"{cells[3]:>11} {cells[4]:>11}")


def _python_work() -> None:
    total = 0
    for i in range(4000):
        total += i * i % 7


def idle_timing(shield: SafetyFilter, scenes: list, idle_s: float) -> None:
    """Median call time back to back and after ``idle_s`` of sleep, for the shield on
    ``scenes`` and for a pure-Python loop."""
    if not scenes:
        return

    def timed(call) -> tuple[float, float | None]:
        """Wall time of ``call()`` and, for a shield call, its terms part."""
        started = time.perf_counter()
        result = call()
        return time.perf_counter() - started, (None if result is None else result.timings.query)

    calls = {
        "shield, nominal class": [lambda scene=scene: shield.filter(scene[0], scene[1], POSTS_XY, scene[2]) for scene in scenes],
        "pure-Python loop (the machine's share)": [_python_work] * len(scenes),
    }
    for label, group in calls.items():
        back_to_back = [timed(call) for call in group for _ in range(3)]
        after_idle = []
        for call in group:
            time.sleep(idle_s)
            after_idle.append(timed(call))
        wall = [np.median([t for t, _ in runs]) * 1e6 for runs in (back_to_back, after_idle)]
        jax_part = [[j for _, j in runs if j is not None] for runs in (back_to_back, after_idle)]
        split = ""
        if jax_part[0]:
            split = f" (terms part {np.median(jax_part[0]) * 1e6:.0f} us and {np.median(jax_part[1]) * 1e6:.0f} us)"
        print(f"{label}: back to back median {wall[0]:.0f} us, after {idle_s * 1e3:.0f} ms "
              f"of sleep {wall[1]:.0f} us{split}")


if __name__ == "__main__":
    main()
