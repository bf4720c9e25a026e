"""JAX's threefry hash lowered as straight-line code on the CPU: the same bits, 2.5–5× faster.

JAX lowers its ``threefry2x32`` primitive, the hash behind ``jax.random`` with the default
key, as straight-line code on every platform but the CPU. There it lowers it as a rolled loop
over the hash's five key injections, to keep compile times short. Each trip of that loop
writes the two ``uint32`` counter arrays to memory and reads them back. For the diffusion
planners' 199 900 normals per denoising step (``(N_m − 1) × N × 2``), a draw took 2.9–5.4 ms
that way and 1.1–1.7 ms straight-line on the 2-core development machine, and DualShield's
warm control step fell from 101–105 ms to 86–97 ms (``benchmarks/bench_planner.py`` times
both lowerings in one run; docs/planners.md).

:func:`unroll_threefry_on_cpu` registers JAX's own straight-line lowering for the CPU as well.
The arithmetic is the same, so every draw keeps its bits. Only computations lowered after
the call are affected, in this process, for every caller of ``jax.random``: the price is
JAX's reason for the loop, a longer compile for programs with many distinct random draws
(the planners' first call was not slower). The planner factories
(:func:`planners.diffusion.make_denoiser`, :func:`planners.dualguard_mppi.make_mppi_step`)
call it.

The straight-line rule is a private name of JAX, looked up at run time. When a JAX release
moves it, the function changes nothing and returns ``False``: the planners are then slower,
never different.
"""

from __future__ import annotations

import functools
import importlib

# Modules that have held the threefry primitive's lowering rules, newest first.
_THREEFRY_MODULES = ("jax._src.random.threefry2x32", "jax._src.prng")


@functools.cache
def unroll_threefry_on_cpu() -> bool:
    """Lower ``threefry2x32`` on the CPU with JAX's straight-line rule; ``True`` if it did.

    Idempotent and cheap after the first call. The draws are bit-identical either way
    (``tests/test_planners_threefry.py``).
    """
    from jax.extend.random import threefry2x32_p
    from jax.interpreters import mlir

    for name in _THREEFRY_MODULES:
        try:
            module = importlib.import_module(name)
        except ImportError:
            continue
        rule = getattr(module, "_threefry2x32_lowering_rule", None)
        if getattr(module, "threefry2x32_p", None) is threefry2x32_p and callable(rule):
            mlir.register_lowering(threefry2x32_p, rule, platform="cpu")
            return True
    return False
