"""Benchmark of the HJ value functions: precompute time / peak memory and query throughput.

    python benchmarks/bench_value_functions.py                  # queries on the default preset
    python benchmarks/bench_value_functions.py --precompute tiny default
    python benchmarks/bench_value_functions.py --paper-partial 0.01  # paper grid, 0.01 s only

Query throughput: value and gradient together for a batch of 200 000 random 5D relative
states, jitted, median of repeats, against a naive interpolant (one gather per corner from the
lattice, gradient by autodiff) in the same run: the pure-JAX interpolant on each table layout,
and the native kernel (``shield/values/multilinear.cc``) on the fully packed one. Then the planner's
guidance queries: ``value_between`` of 2000 × 50 EV world states against 2 HVs on the 4D
sections at their speeds, on each kernel. Precompute: run each preset in a fresh process
under ``/usr/bin/time -v`` for its peak RSS. Timings on a shared CPU are noisy.
"""

from __future__ import annotations

import argparse
import itertools
import os
import re
import subprocess
import sys
import tempfile

import jax
import jax.numpy as jnp
import numpy as np

from shield.values import native
from shield import load_value_functions
from shield.values.value_function import SafetyValueFunctions, ValueFunction, fix_hv_speeds
from timing import time_compiled


def naive_value(vf: ValueFunction, x: jax.Array) -> jax.Array:
    """Reference interpolant: per-axis index math and one gather per corner from the lattice."""
    values = vf.values
    lows, highs, weights = [], [], []
    for i in range(vf.ndim):
        n = vf.shape[i]
        p = (x[..., i] - vf.lo[i]) / vf.spacing[i]
        if vf.periodic[i]:
            p = jnp.mod(p, n)
            c = jnp.clip(jnp.floor(p), 0, n - 1)
            hi = jnp.mod(c + 1, n)
        else:
            p = jnp.clip(p, 0, n - 1)
            c = jnp.minimum(jnp.floor(p), n - 2)
            hi = c + 1
        lows.append(c.astype(jnp.int32))
        highs.append(hi.astype(jnp.int32))
        weights.append(p - c)
    total = 0.0
    for bits in itertools.product((0, 1), repeat=vf.ndim):
        index = tuple(h if b else l for b, l, h in zip(bits, lows, highs))
        weight = 1.0
        for b, f in zip(bits, weights):
            weight = weight * (f if b else 1 - f)
        total = total + weight * values[index]
    return total


def naive_value_and_grad(vf: ValueFunction, x: jax.Array):
    return jax.vmap(jax.value_and_grad(lambda s: naive_value(vf, s)))(x)


def random_states(vf: ValueFunction, n: int, seed: int = 0) -> jax.Array:
    rng = np.random.default_rng(seed)
    lo = np.array(vf.lo)
    hi = lo + np.array(vf.spacing) * (np.array(vf.shape) - 1)
    return jnp.asarray(rng.uniform(lo, hi, size=(n, vf.ndim)), dtype=jnp.float32)


def bench_queries(vfs: SafetyValueFunctions, preset: str, batch: int) -> None:
    vf = vfs.hv
    x = random_states(vf, batch)
    print(f"query throughput, {preset} HV grid {vf.shape}, batch {batch}, value + gradient, float32:")
    naive = jax.jit(naive_value_and_grad)  # the reference the issue asks to beat
    t_naive = time_compiled(naive, vf, x, repeats=5)
    print(f"  naive (one gather per corner, autodiff)  {t_naive * 1e3:8.2f} ms  {batch / t_naive:10.3g} /s")
    fused = jax.jit(lambda v, s: v.value_and_grad(s))
    values_only = jax.jit(lambda v, s: v.value(s))
    results = {}
    for k in (0, 2, 3, vf.ndim):
        layout = vf.with_packed_axes(k).with_kernel("jax")
        t = time_compiled(fused, layout, x, repeats=20)
        results[f"jax, packed_axes={k}"] = t
        mib = layout.table.size * 4 / 2**20
        print(f"  jax, packed_axes={k} ({2 ** (vf.ndim - k):2d} rows of {2 ** k:2d}, table {mib:7.1f} MiB)"
              f"  {t * 1e3:8.2f} ms  {batch / t:10.3g} /s  ratio to naive {t_naive / t:5.1f}x")
    t_value = time_compiled(values_only, vf.with_kernel("jax"), x, repeats=20)
    print(f"  jax, value only, packed_axes={vf.packed_axes}              {t_value * 1e3:8.2f} ms  {batch / t_value:10.3g} /s")
    if native.available():
        t = time_compiled(fused, vf.with_kernel("native"), x, repeats=20)
        results["native kernel"] = t
        print(f"  native kernel (shield/values/multilinear.cc), packed_axes={vf.ndim}  {t * 1e3:8.2f} ms  {batch / t:10.3g} /s"
              f"  ratio to naive {t_naive / t:5.1f}x")
        t_value = time_compiled(values_only, vf.with_kernel("native"), x, repeats=20)
        print(f"  native kernel, value only                 {t_value * 1e3:8.2f} ms  {batch / t_value:10.3g} /s")
    else:
        print("  native kernel: off (no C++ compiler, or $DUALSHIELD_NATIVE=0)")
    closed = jax.jit(lambda s: vf.value_and_grad(s))
    t_closed = time_compiled(closed, x, repeats=20)
    print(f"  closed over (constant), kernel {vf.kernel!r}      {t_closed * 1e3:8.2f} ms  {batch / t_closed:10.3g} /s")
    best = min(results, key=results.get)
    print(f"  best: {best}, {batch / results[best]:.3g} /s (target 2e7), ratio to naive {t_naive / results[best]:.1f}x")


def bench_value_between(vfs: SafetyValueFunctions, samples: int = 2000, horizon: int = 50) -> None:
    """``value_between`` as the planner's guidance calls it: ``samples × horizon`` EV states
    (samples, steps, 4) against 2 constant-velocity HVs (steps, 2, 4), one 4D section per HV."""
    rng = np.random.default_rng(1)
    n = samples * horizon
    ego = np.column_stack([rng.uniform(-6, 6, n), rng.uniform(-1.5, 1.5, n), rng.uniform(-np.pi, np.pi, n),
                           rng.uniform(0, 3, n)])
    ego = jnp.asarray(ego.reshape(samples, horizon, 4), jnp.float32)
    hvs = jnp.asarray([[[-4.0 + 0.14 * k, -0.75, 0.0, 1.4], [-9.0 + 0.09 * k, -0.75, 0.0, 0.9]] for k in range(horizon)],
                      jnp.float32)
    sections = fix_hv_speeds(vfs, hvs[0, :, 3]).hv
    query = jax.jit(lambda secs, e, o: [s.value_between(e, o[:, m]) for m, s in enumerate(secs)])
    print(f"value_between, {samples} x {horizon} EV states x {len(sections)} HV sections {sections[0].shape}, values:")
    for kernel in ("jax", "native") if native.available() else ("jax",):
        t = time_compiled(query, tuple(s.with_kernel(kernel) for s in sections), ego, hvs, repeats=20)
        print(f"  {kernel:6s}  {t * 1e3:8.2f} ms  {n * len(sections) / t:10.3g} /s")


def bench_precompute(preset: str, cache_dir: str) -> None:
    code = (
        "from shield import load_value_functions;"
        f"v = load_value_functions({preset!r}, cache_dir={cache_dir!r}, progress=False);"
        "print('SECONDS', v.hv.metadata['compute_seconds'], v.post.metadata['compute_seconds'])"
    )
    out = subprocess.run(["/usr/bin/time", "-v", sys.executable, "-c", code], capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-2000:])
    seconds = re.search(r"SECONDS (\S+) (\S+)", out.stdout)
    rss = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", out.stderr).group(1))
    wall = re.search(r"Elapsed \(wall clock\) time \(h:mm:ss or m:ss\): (\S+)", out.stderr).group(1)
    print(f"precompute {preset}: HV solve {seconds.group(1)} s, post solve {seconds.group(2)} s, "
          f"process wall {wall}, peak RSS {rss / 2**20:.2f} GiB")


def bench_paper_partial(game_seconds: float) -> None:
    code = (
        "from shield.values.grids import GridPreset; from shield.values.precompute import solve;"
        f"r = solve('hv', GridPreset.paper().hv, stop_after_s={game_seconds}, progress=False);"
        "print('SECONDS', r.seconds)"
    )
    out = subprocess.run(["/usr/bin/time", "-v", sys.executable, "-c", code], capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(out.stderr[-2000:])
    seconds = float(re.search(r"SECONDS (\S+)", out.stdout).group(1))
    rss = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", out.stderr).group(1))
    print(f"paper HV grid, {game_seconds} s of game time: {seconds:.1f} s (incl. compile), peak RSS {rss / 2**20:.2f} GiB")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="default", help="preset for the query benchmark")
    parser.add_argument("--batch", type=int, default=200_000)
    parser.add_argument("--cache-dir", default=None)
    parser.add_argument("--precompute", nargs="*", default=[], help="presets to precompute afresh")
    parser.add_argument("--paper-partial", type=float, default=None, help="game seconds of the paper grid")
    parser.add_argument("--no-queries", action="store_true")
    args = parser.parse_args()
    print(f"machine: {os.cpu_count()} CPU cores, jax {jax.__version__}, backend {jax.default_backend()}")
    for preset in args.precompute:
        with tempfile.TemporaryDirectory() as tmp:
            bench_precompute(preset, tmp)
    if args.paper_partial is not None:
        bench_paper_partial(args.paper_partial)
    if not args.no_queries:
        vfs = load_value_functions(args.preset, cache_dir=args.cache_dir)
        bench_queries(vfs, args.preset, args.batch)
        bench_value_between(vfs)


if __name__ == "__main__":
    main()
