"""The one-hold condition at lattice nodes vs off them, through the sampled filter's own code
path (shield.sampled.worst_next_values, world frame, the HV on its lane centre): share of nodes
(and of points a random fraction of a cell away) with V in a band where no control of U keeps
min_d min(l(x_mid), V(x+)) >= V(x) - tol. Usage: python benchmarks/discrete_lane/nodes.py [solver]."""
import sys

import jax
import jax.numpy as jnp
import numpy as np

from highway_uturn.constants import LOWER_LANE_Y
from shield import load_value_functions
from shield.discrete import CONTROLS, DISTURBANCES, TOLERANCE
from shield.sampled import worst_next_values

solver = sys.argv[1] if len(sys.argv) > 1 else "discrete"
vf = load_value_functions("default", game="lane", solver=solver, progress=False).hv
grid, values = vf.grid, np.asarray(vf.values)
rng = np.random.default_rng(3)
U, D = jnp.asarray(CONTROLS, jnp.float32), jnp.asarray(DISTURBANCES, jnp.float32)
f = jax.jit(jax.vmap(lambda e, x: worst_next_values(vf, e, x, U, D)))
coords = grid.coordinates()
for jitter in (0.0, 0.5):
    index = np.stack([rng.integers(0, n - 1, 200_000) for n in grid.shape], -1)
    x = np.stack([coords[a][index[:, a]] for a in range(5)], -1)
    x[:, :5] += jitter * rng.uniform(0, 1, x.shape) * np.array(grid.spacings)  # inside the cell
    V = np.asarray(vf.value(jnp.asarray(x, jnp.float32)))
    keep = (V >= 0.3) & (V < 1.0)
    x, V = x[keep][:20000], V[keep][:20000]
    n = len(x)
    ego = x[:, :4]
    hv = np.column_stack([np.zeros(n), np.full(n, LOWER_LANE_Y), np.zeros(n), x[:, 4]])
    best = np.concatenate([np.asarray(f(jnp.asarray(ego[i:i + 2000], jnp.float32), jnp.asarray(hv[i:i + 2000], jnp.float32))).max(1)
                           for i in range(0, n, 2000)])
    for lo, hi in ((0.3, 0.5), (0.5, 1.0)):
        m = (V >= lo) & (V < hi)
        print(f"{solver} {'nodes' if jitter == 0 else 'off-node (up to half a cell)'} V in [{lo}, {hi}): n {m.sum()}  "
              f"no u in U with worst next >= V - tol: {(best[m] < V[m] - TOLERANCE - 1e-5).mean():.4f}  worst {np.min(best[m] - V[m]):+.3f}")
