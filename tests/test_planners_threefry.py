"""The straight-line threefry lowering keeps every draw's bits (planners/threefry.py)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

# Run in a fresh interpreter: this test process may already have registered the rule.
_SCRIPT = textwrap.dedent(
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
    from planners.threefry import unroll_threefry_on_cpu
    applied = unroll_threefry_on_cpu()
    again = unroll_threefry_on_cpu()
    after, rolled_after = draws()
    same = {k: bool(np.array_equal(before[k].view(np.uint32), after[k].view(np.uint32))) for k in before}
    print(json.dumps(dict(applied=applied, again=again, same=same,
                          rolled_before=rolled_before, rolled_after=rolled_after)))
    """
)


@pytest.fixture(scope="module")
def report() -> dict:
    done = subprocess.run([sys.executable, "-c", _SCRIPT], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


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
