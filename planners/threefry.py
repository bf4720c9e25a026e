"""Opt-in: JAX's threefry hash lowered as straight-line code on the CPU (the same bits, faster).

JAX lowers its ``threefry2x32`` primitive, the hash behind ``jax.random`` with the default
key, as straight-line code on every platform but the CPU. There it lowers it as a rolled loop
over the hash's five key injections, to keep compile times short; each trip of that loop
writes the two ``uint32`` counter arrays to memory and reads them back, which makes the
diffusion planners' noise several times slower than it need be (docs/planners.md,
``benchmarks/bench_planner.py`` times both lowerings in one run).

:func:`enable_fast_noise` registers JAX's own straight-line lowering for the CPU as well.
Nothing in this package calls it: the ``dualshield`` command line does, once, at start-up;
a library user opts in the same way.
"""

from __future__ import annotations

import functools
import importlib

# Modules that have held the threefry primitive's lowering rules, newest first.
_THREEFRY_MODULES = ("jax._src.random.threefry2x32", "jax._src.prng")


@functools.cache
def enable_fast_noise() -> bool:
    """Lower ``threefry2x32`` on the CPU with JAX's straight-line rule; ``True`` if it did.

    - **Process-wide**: it changes JAX's lowering table for the CPU, so every computation
      lowered after the call, in this process and by any caller of ``jax.random``, uses the
      straight-line code (programs compiled before keep theirs). The price is JAX's reason
      for the loop: a longer compile for programs with many distinct random draws.
    - **The same bits**: the arithmetic is unchanged, so every draw (normals, uniforms,
      splits, raw bits, typed keys, any size) is bit-identical with or without it
      (``tests/test_planners_threefry.py``); only speed changes.
    - **Best effort**: the straight-line rule is a private name of JAX, looked up at run time.
      When a JAX release moves it, the call changes nothing and returns ``False``.

    Idempotent: later calls return the first call's answer and do nothing.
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
