"""Solve (and cache) the discrete-time lane game on a preset; print the wall time and iterations.

Usage: ``python benchmarks/discrete_lane/solve.py [preset]`` (default ``default``).
"""
import sys
import time

from shield import load_value_functions

preset = sys.argv[1] if len(sys.argv) > 1 else "default"
started = time.perf_counter()
vfs = load_value_functions(preset, game="lane", solver="discrete")
meta = vfs.hv.metadata
print(f"discrete lane {preset}: {meta.get('iterations')} iterations ({meta.get('converged_after_s')} s of game time), "
      f"residual {meta.get('residual')}, compute {meta.get('compute_seconds')} s, wall incl. load {time.perf_counter() - started:.1f} s")
