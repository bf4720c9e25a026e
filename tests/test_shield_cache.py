"""shield.values.cache: directory resolution, metadata + checksum validation, corruption, atomic writes."""

from __future__ import annotations

import ast
import os
import sys
from pathlib import Path

import numpy as np
import pytest

import shield
from shield.values import cache, paths, precompute, value_function
from shield.values.grids import GameGrid, GridPreset

GRID = GameGrid.hv(5, 4, 3, 2.0, "low")


def _key(**changes):
    key = cache.cache_key("hv", GRID, "footprint", precompute.T_HJ)
    key.update(changes)
    return key


def _values(seed=0):
    return np.random.default_rng(seed).normal(size=GRID.shape).astype(np.float32)


def test_cache_directory_resolution(monkeypatch, tmp_path):
    monkeypatch.delenv(paths.ENV_VAR, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert paths.cache_directory() == tmp_path / "xdg" / "dualshield"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert paths.cache_directory() == Path.home() / ".cache" / "dualshield"
    monkeypatch.setenv(paths.ENV_VAR, str(tmp_path / "env"))
    assert paths.cache_directory() == tmp_path / "env"
    assert paths.cache_directory(tmp_path / "arg") == tmp_path / "arg"
    key = _key()
    assert cache.cache_path(key, "unit").parent == tmp_path / "env"


def test_the_loader_lives_in_the_cache_one_way():
    """The cache builds value functions; the value-function module knows nothing of the cache."""
    assert shield.load_value_functions is cache.load_value_functions
    assert not hasattr(value_function, "load_value_functions")
    tree = ast.parse(Path(value_function.__file__).read_text())
    imported = {node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom)}
    assert "shield.values.cache" not in imported
    leaf = ast.parse(Path(paths.__file__).read_text())  # stdlib only: anything may import it
    names = {node.module for node in ast.walk(leaf) if isinstance(node, ast.ImportFrom)}
    names |= {alias.name for node in ast.walk(leaf) if isinstance(node, ast.Import) for alias in node.names}
    assert names and {name.split(".")[0] for name in names} <= set(sys.stdlib_module_names)


def test_round_trip_and_distinct_files_per_setting(tmp_path):
    key = _key()
    path = cache.cache_path(key, "unit", tmp_path)
    values = _values()
    cache.save(path, values, key, {"compute_seconds": 1.0})
    loaded, metadata = cache.load(path, key)
    np.testing.assert_array_equal(loaded, values)
    assert metadata["key"]["grid"]["shape"] == list(GRID.shape) and metadata["info"]["compute_seconds"] == 1.0
    assert cache.cache_path(_key(failure="point"), "unit", tmp_path) != path
    assert cache.cache_path(_key(hv_box=[0.0, 0.0, 0.0, 0.0]), "unit", tmp_path) != path


@pytest.mark.parametrize(
    "change",
    [{"t_hj": 2.0}, {"accuracy": "high"}, {"failure": "point"}, {"ev_box": [0.0, 0.0, 0.0, 0.0]}, {"format_version": 0}],
)
def test_mismatched_metadata_is_refused(tmp_path, change):
    path = tmp_path / "f.npz"
    cache.save(path, _values(), _key(), {})
    with pytest.raises(cache.CacheError, match="other settings"):
        cache.load(path, _key(**change))


def test_truncated_and_corrupted_files_are_refused(tmp_path):
    key = _key()
    path = tmp_path / "f.npz"
    cache.save(path, _values(), key, {})
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(cache.CacheError, match="unreadable"):
        cache.load(path, key)
    corrupted = bytearray(data)
    corrupted[len(data) // 2] ^= 0xFF  # inside the values array
    path.write_bytes(bytes(corrupted))
    with pytest.raises(cache.CacheError):
        cache.load(path, key)
    # A well-formed file whose values were altered after writing fails the checksum.
    import io

    buffer = io.BytesIO(data)
    with np.load(buffer) as archive:
        entries = {name: archive[name] for name in archive.files}
    entries["values"] = entries["values"] + 1.0
    np.savez(path, **entries)
    with pytest.raises(cache.CacheError, match="checksum"):
        cache.load(path, key)
    with pytest.raises(cache.CacheError, match="does not exist"):
        cache.load(tmp_path / "missing.npz", key)


def test_non_finite_and_wrong_shape_are_refused(tmp_path):
    key = _key()
    bad = _values()
    bad[0, 0, 0, 0, 0] = np.nan
    cache.save(tmp_path / "nan.npz", bad, key, {})
    with pytest.raises(cache.CacheError, match="non-finite"):
        cache.load(tmp_path / "nan.npz", key)
    cache.save(tmp_path / "shape.npz", np.zeros((2, 2), np.float32), key, {})
    with pytest.raises(cache.CacheError, match="expected float32"):
        cache.load(tmp_path / "shape.npz", key)


def test_interrupted_write_leaves_no_file(tmp_path, monkeypatch):
    path = tmp_path / "f.npz"

    def interrupted(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        cache.save(path, _values(), _key(), {})
    assert list(tmp_path.iterdir()) == []


def test_interrupted_precompute_writes_nothing(tmp_path, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(precompute, "solve", interrupted)
    with pytest.raises(KeyboardInterrupt):
        cache.load_or_compute("post", "tiny", cache_dir=tmp_path, progress=False)
    assert list(tmp_path.iterdir()) == []


def test_load_or_compute_uses_valid_files_and_recomputes_corrupt_ones(tiny_value_functions, tmp_path, monkeypatch):
    source = Path(tiny_value_functions.post.metadata["path"])
    target = tmp_path / source.name
    target.write_bytes(source.read_bytes())
    calls = []

    def fake_solve(game, grid, *args, **kwargs):
        calls.append(game)
        return precompute.SolveResult(np.zeros(grid.shape, np.float32), 0.0)

    monkeypatch.setattr(precompute, "solve", fake_solve)
    vf = cache.load_or_compute("post", "tiny", cache_dir=tmp_path, progress=False)
    assert calls == [] and np.array_equal(vf.values, tiny_value_functions.post.values)
    target.write_bytes(target.read_bytes()[:-100])
    with pytest.raises(cache.CacheError):
        cache.load_or_compute("post", "tiny", cache_dir=tmp_path, on_corrupt="raise")
    with pytest.warns(RuntimeWarning, match="recomputing"):
        vf = cache.load_or_compute("post", "tiny", cache_dir=tmp_path, progress=False)
    assert calls == ["post"] and np.all(np.asarray(vf.values) == 0.0)
    cache.load(target, cache.cache_key("post", GridPreset.tiny().post, "footprint", precompute.T_HJ))


def test_each_horizon_is_cached_on_its_own(tmp_path, monkeypatch):
    horizons = []

    def fake_solve(game, grid, failure, ev_box, hv_box, t_hj, **kwargs):
        horizons.append(t_hj)
        return precompute.SolveResult(np.full(grid.shape, t_hj, np.float32), 0.0)

    monkeypatch.setattr(precompute, "solve", fake_solve)
    paper = cache.load_or_compute("post", "tiny", cache_dir=tmp_path, progress=False)
    longer = cache.load_or_compute("post", "tiny", cache_dir=tmp_path, progress=False, t_hj=2.0)
    again = cache.load_or_compute("post", "tiny", cache_dir=tmp_path, progress=False, t_hj=2)
    assert horizons == [precompute.T_HJ, 2.0]
    assert paper.metadata["t_hj"] == precompute.T_HJ and longer.metadata["t_hj"] == 2.0
    assert paper.metadata["path"] != longer.metadata["path"] == again.metadata["path"]
    for bad in (0.0, -1.0, float("nan"), "long"):
        with pytest.raises(ValueError, match="t_hj"):
            cache.load_or_compute("post", "tiny", cache_dir=tmp_path, progress=False, t_hj=bad)


def test_cli_precompute_reports_paths(tiny_value_functions, shield_cache_dir, capsys):
    from dualshield.cli import main

    assert main(["precompute", "--grid", "tiny", "--game", "paper", "--cache-dir", str(shield_cache_dir), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert tiny_value_functions.hv.metadata["path"] in out and tiny_value_functions.post.metadata["path"] in out


def test_default_packed_axes_respects_the_budget():
    paper = GridPreset.paper().hv
    assert cache.default_packed_axes(GridPreset.default().hv) == 5
    assert paper.size * 4 * 2**5 > cache.TABLE_BUDGET_BYTES and cache.default_packed_axes(paper) == 0
    assert cache.default_packed_axes(paper, budget_bytes=10 * 1024**3) == 5
