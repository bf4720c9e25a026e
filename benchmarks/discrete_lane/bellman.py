"""One-hold feasibility of a lane value function at the margin check's sampled states.

For states sampled as :func:`dualshield.margin.sample_states` does (``V ≥ δ``, δ = 0.3), the share
with no candidate control (the sampled filter's ``9 × 5`` lattice of the EV box) whose
worst-case next value meets the sampled-data requirement ``h⁺ ≥ max(0, h − DT·α(h))``
(``h = V − δ``, the shield's default ``α``), per band of ``V``; both ways of checking inside the
hold (``mid="value"``: ``V`` at ``DT/2`` as the margin-diag branch did; ``mid="failure"``: ``l``
there, as the discrete programme does).

Usage: ``python benchmarks/discrete_lane/bellman.py [--solvers hj discrete] [--n 20000]``.
"""
import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from dualshield.margin import sample_states
from shield import load_value_functions
from shield.discrete import DISTURBANCES, control_set
from shield.filter import DEFAULT_K_ALPHA, DEFAULT_K_CUBIC
from shield.sampled import worst_next_values

parser = argparse.ArgumentParser()
parser.add_argument("--solvers", nargs="+", default=["hj", "discrete"])
parser.add_argument("--n", type=int, default=20000)
parser.add_argument("--delta", type=float, default=0.3)
parser.add_argument("--grid", default="default")
args = parser.parse_args()

U = jnp.asarray(control_set(n_w=9, n_a=5), jnp.float32)
D = jnp.asarray(DISTURBANCES, jnp.float32)
for solver in args.solvers:
    vf = load_value_functions(args.grid, game="lane", solver=solver, progress=False).hv
    egos, hvs, drawn = sample_states(vf, args.n, args.delta, np.random.default_rng(7))
    V = np.asarray(vf.value_between(egos.astype(np.float32), hvs.astype(np.float32)))
    h = V - args.delta
    need = np.maximum(h - 0.1 * h * (DEFAULT_K_ALPHA + DEFAULT_K_CUBIC * h * h), 0.0)
    print(f"solver {solver}: {args.n} states with V >= {args.delta} ({drawn} drawn, share safe {args.n / drawn:.3f})")
    for mid in ("value", "failure"):
        t0 = time.perf_counter()
        f = jax.jit(jax.vmap(lambda e, x: worst_next_values(vf, e, x, U, D, mid=mid)))
        best = np.concatenate([np.asarray(f(jnp.asarray(egos[i:i + 2000], jnp.float32),
                                            jnp.asarray(hvs[i:i + 2000], jnp.float32))).max(1)
                               for i in range(0, len(egos), 2000)])
        hp = best - args.delta
        for lo, hi in ((0.3, 0.5), (0.5, 1.0), (1.0, 2.0), (2.0, 99)):
            m = (V >= lo) & (V < hi)
            print(f"  mid={mid:7s} V in [{lo}, {hi}): n {m.sum():5d}  no feasible one-hold control {(hp[m] < need[m]).mean():.4f}  "
                  f"max_u min_d V+ < delta {(best[m] < args.delta).mean():.4f}  worst max_u(V+) - V {np.min(best[m] - V[m]):+.3f}")
        print(f"  ({time.perf_counter() - t0:.0f} s)")
