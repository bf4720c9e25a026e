"""Fault injection through the public ``shield.load_value_functions`` path, on the ``tiny`` grid
in a temporary cache directory: a half-written, a bit-flipped and another grid's value-function
file, and a corrupt compiled kernel, are each refused and rebuilt with a warning naming the file.

The session's ``tiny`` files (tests/conftest.py) are copied into each test's directory, so only
the damaged file is solved again: the post game (about 2 s) unless a test says otherwise.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest

from shield import load_value_functions
from shield.values import cache, native
from shield.values.grids import GridPreset
from shield.values.precompute import T_HJ


def _copy_tiny(tiny_value_functions, directory: Path) -> dict[str, Path]:
    """The session's tiny files copied into ``directory``: ``{"hv": path, "post": path}``."""
    paths = {}
    for game in ("hv", "post"):
        source = Path(getattr(tiny_value_functions, game).metadata["path"])
        paths[game] = directory / source.name
        shutil.copyfile(source, paths[game])
    return paths


def _load_with_warnings(directory: Path):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        vfs = load_value_functions("tiny", "footprint", cache_dir=directory, progress=False, game="paper")
    return vfs, [str(w.message) for w in caught if issubclass(w.category, RuntimeWarning)]


def _assert_refused_and_rebuilt(tiny_value_functions, directory, game, paths, words):
    """Load, and check: one warning naming ``paths[game]`` (with ``words``), a rebuilt file that
    loads cleanly and holds the session's values, the other file untouched."""
    vfs, messages = _load_with_warnings(directory)
    naming = [m for m in messages if str(paths[game]) in m]
    assert len(naming) == 1, f"expected one warning naming {paths[game]}, got {messages}"
    assert words in naming[0] and "recomputing" in naming[0]
    rebuilt = getattr(vfs, game)
    assert rebuilt.metadata["path"] == str(paths[game])
    np.testing.assert_array_equal(np.asarray(rebuilt.values), np.asarray(getattr(tiny_value_functions, game).values))
    grid = getattr(GridPreset.tiny(), game)
    cache.load(paths[game], cache.cache_key(game, grid, "footprint", T_HJ))  # valid on disk now
    _, again = _load_with_warnings(directory)
    assert again == [], "the rebuilt file is used without complaint"


def test_a_half_written_file_is_refused_and_rebuilt(tiny_value_functions, tmp_path):
    paths = _copy_tiny(tiny_value_functions, tmp_path)
    data = paths["post"].read_bytes()
    paths["post"].write_bytes(data[: len(data) // 2])
    _assert_refused_and_rebuilt(tiny_value_functions, tmp_path, "post", paths, "unreadable")


@pytest.mark.slow
def test_a_half_written_hv_file_is_refused_and_rebuilt(tiny_value_functions, tmp_path):
    paths = _copy_tiny(tiny_value_functions, tmp_path)
    data = paths["hv"].read_bytes()
    paths["hv"].write_bytes(data[: len(data) // 2])
    _assert_refused_and_rebuilt(tiny_value_functions, tmp_path, "hv", paths, "unreadable")


def _flip_one_bit(data: bytes, values: np.ndarray) -> bytes:
    """``data`` with one bit of the middle value of ``values`` flipped where it is stored."""
    data = bytearray(data)
    middle = values.size // 2
    offset = data.find(values.reshape(-1)[middle:middle + 4].tobytes())
    assert offset > 0
    data[offset + 1] ^= 0x10
    return bytes(data)


@pytest.mark.parametrize("where", ["on_disk", "before_zipping"])
def test_a_bit_flipped_file_is_refused_and_rebuilt(tiny_value_functions, tmp_path, where):
    paths = _copy_tiny(tiny_value_functions, tmp_path)
    values = np.asarray(tiny_value_functions.post.values, np.float32)
    if where == "on_disk":  # the zip member's CRC-32 no longer matches
        paths["post"].write_bytes(_flip_one_bit(paths["post"].read_bytes(), values))
        words = "unreadable"
    else:  # flipped before the archive was written: only the file's own checksum can tell
        with zipfile.ZipFile(paths["post"]) as archive:
            members = {name: archive.read(name) for name in archive.namelist()}
        members["values.npy"] = _flip_one_bit(members["values.npy"], values)
        with zipfile.ZipFile(paths["post"], "w") as archive:
            for name, data in members.items():
                archive.writestr(name, data)
        words = "checksum"
    _assert_refused_and_rebuilt(tiny_value_functions, tmp_path, "post", paths, words)


def test_another_grids_file_under_the_expected_name_is_refused_and_rebuilt(tiny_value_functions, tmp_path):
    paths = _copy_tiny(tiny_value_functions, tmp_path)
    shutil.copyfile(paths["hv"], paths["post"])  # a valid file, of the 5D EV–HV lattice
    vfs, messages = _load_with_warnings(tmp_path)
    naming = [m for m in messages if str(paths["post"]) in m]
    assert len(naming) == 1 and "other settings" in naming[0] and "'grid'" in naming[0], messages
    assert vfs.post.shape == GridPreset.tiny().post.shape
    np.testing.assert_array_equal(np.asarray(vfs.post.values), np.asarray(tiny_value_functions.post.values))
    _, again = _load_with_warnings(tmp_path)
    assert again == []


# The kernel is loaded once per process (an lru_cache): a fresh interpreter meets the corrupt file.
_NATIVE_SCRIPT = """
import json, sys, warnings
import jax.numpy as jnp
from shield import load_value_functions
from shield.values import native
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    vfs = load_value_functions("tiny", "footprint", cache_dir=sys.argv[1], progress=False, game="paper")
    x = jnp.array([[1.0, 0.5, 0.3, 1.0, 1.5], [-0.7, 2.0, 4.0, 2.5, 0.5]])
    fast = vfs.hv.value(x)
print(json.dumps({
    "available": native.available(),
    "warnings": [str(w.message) for w in caught],
    "native": [float(v) for v in fast],
    "jax": [float(v) for v in vfs.hv.with_kernel("jax").value(x)],
}))
"""


@pytest.mark.slow
def test_a_corrupt_compiled_kernel_is_refused_and_rebuilt(tiny_value_functions, tmp_path):
    if native._compiler() is None:
        pytest.skip("no C++ compiler: the kernel is never built here")
    _copy_tiny(tiny_value_functions, tmp_path)
    library = native.library_path(cache_dir=tmp_path)  # what the subprocess will look for
    library.parent.mkdir(parents=True)
    library.write_bytes(b"\x7fELF garbage, not a shared library" * 64)
    env = {k: v for k, v in os.environ.items() if k != native.ENV_SWITCH}
    env["DUALSHIELD_CACHE_DIR"] = str(tmp_path)
    result = subprocess.run([sys.executable, "-c", _NATIVE_SCRIPT, str(tmp_path)], capture_output=True, text=True,
                            env=env, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    out = json.loads(result.stdout.strip().splitlines()[-1])
    naming = [m for m in out["warnings"] if str(library) in m]
    assert len(naming) == 1 and "does not load" in naming[0], out["warnings"]
    assert not any("kernel is off" in m for m in out["warnings"]), out["warnings"]
    assert out["available"] is True
    assert library.read_bytes()[:4] == b"\x7fELF" and b"garbage" not in library.read_bytes()
    np.testing.assert_allclose(out["native"], out["jax"], rtol=1e-5, atol=1e-6)
    assert [p.name for p in library.parent.iterdir()] == [library.name]  # no temporary files left
