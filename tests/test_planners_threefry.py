"""Fast noise is an explicit opt-in that keeps every draw's bits (planners/threefry.py).

Both checks run in a fresh interpreter: JAX's lowering table is process-wide, and this test
process may have enabled fast noise already.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

_BITS_SCRIPT = textwrap.dedent(
    """
    import json
    import jax, jax.numpy as jnp, numpy as np

    def draws():
        key = jax.random.PRNGKey(7)
        typed = jax.random.key(11)
        fns = {
            "normal": jax.jit(lambda k: jax.random.normal(jax.random.split(k)[1], (1999, 50, 2))),
            "odd": jax.jit(lambda k: jax.random.uniform(k, (3, 7))),
            "split": jax.jit(lambda k: jax.random.split(k, 5)),
            "bits": jax.jit(lambda k: jax.random.bits(k, (4, 9), jnp.uint32)),
        }
        out = {name: np.asarray(f(key)) for name, f in fns.items()}
        out["typed"] = np.asarray(jax.jit(lambda k: jax.random.normal(k, (65,)))(typed))
        text = fns["normal"].lower(key).compile().as_text()
        return out, " while(" in text

    before, rolled_before = draws()
    from planners import enable_fast_noise
    applied = enable_fast_noise()
    again = enable_fast_noise()
    after, rolled_after = draws()
    same = {k: bool(np.array_equal(before[k].view(np.uint32), after[k].view(np.uint32))) for k in before}
    print(json.dumps(dict(applied=applied, again=again, same=same,
                          rolled_before=rolled_before, rolled_after=rolled_after)))
    """
)

# Building (and running) planners must leave JAX's lowering rules for threefry2x32 as they were.
_RULES_SCRIPT = textwrap.dedent(
    """
    import json, os, sys
    import numpy as np
    from jax.extend.random import threefry2x32_p
    from jax._src.interpreters import mlir  # where JAX keeps its lowering rules (private)

    def rules():
        tables = {"any platform": getattr(mlir, "_lowerings", None)}
        tables.update(getattr(mlir, "_platform_specific_lowerings", None) or {})
        return {name: table.get(threefry2x32_p) for name, table in tables.items() if table is not None}

    before = rules()
    if before.get("cpu") is None:
        print(json.dumps({"found": False}))
        sys.exit(0)

    import planners.registry as r
    from highway_uturn.constants import EV_INITIAL_STATE, POSTS_XY

    obs = {"ego": np.array(EV_INITIAL_STATE), "hvs": np.array([[-4.0, -0.75, 0.0, 1.0]]), "posts": POSTS_XY.copy()}
    mbd = r.make_planner("mbd", n_samples=16, n_denoise=2)
    mbd.reset(obs, 0)
    mbd.act(obs)  # compiles: lowering happens here, not only at build time
    from shield import load_value_functions

    vfs = load_value_functions("tiny", "footprint", cache_dir=os.environ["THREEFRY_TEST_CACHE_DIR"], progress=False, game="paper")
    r.make_planner("dualshield", game="paper", value_functions=vfs, n_samples=16)
    after = rules()
    changed = sorted(name for name in set(before) | set(after) if before.get(name) is not after.get(name))
    print(json.dumps({"found": True, "changed": changed}))
    """
)


def _run(script: str, env: dict[str, str] | None = None) -> dict:
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=300, env={**os.environ, **(env or {})}
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def report() -> dict:
    return _run(_BITS_SCRIPT)


def test_draws_keep_their_bits(report):
    if not report["applied"]:
        pytest.skip("this JAX has no straight-line threefry rule under a known name")
    assert all(report["same"].values()), report["same"]
    assert report["again"] is True


def test_lowering_is_straight_line_after_the_call(report):
    if not report["applied"]:
        pytest.skip("this JAX has no straight-line threefry rule under a known name")
    if not report["rolled_before"]:
        pytest.skip("JAX already lowers threefry straight-line on the CPU: planners/threefry.py can go")
    assert not report["rolled_after"]


def test_building_planners_leaves_the_lowering_rules_alone(tiny_value_functions, shield_cache_dir):
    # The fixture has built the tiny grid in shield_cache_dir: the subprocess loads it from there.
    result = _run(_RULES_SCRIPT, {"THREEFRY_TEST_CACHE_DIR": str(shield_cache_dir)})
    if not result["found"]:
        pytest.skip("this JAX keeps its lowering rules elsewhere")
    assert result["changed"] == [], f"building planners changed JAX's threefry lowering for {result['changed']}"
