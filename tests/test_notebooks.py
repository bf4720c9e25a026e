"""The demo notebooks run top to bottom (on the tiny grid, from this session's cache), and are
committed without outputs.

Each notebook's first code cell holds its parameters at the values these tests use (the tiny grid,
few samples and episodes); a markdown note above it says which values to use for the real thing.
The tests execute the notebooks as committed: to run one for real, edit that cell.
"""

from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOKS = sorted((Path(__file__).parents[1] / "notebooks").glob("*.ipynb"))


@pytest.fixture(scope="session")
def tiny_lane_default_value_functions(shield_cache_dir):
    """The tiny preset's lane game on its default solver (the discrete one), which the notebooks'
    DualShield planners and the value-function notebook load, built once in this session's cache."""
    from shield import load_value_functions

    return load_value_functions("tiny", cache_dir=shield_cache_dir, progress=False, game="lane")


def test_there_are_notebooks():
    assert NOTEBOOKS


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_is_committed_without_outputs(path):
    notebook = nbformat.read(path, as_version=4)
    dirty = [i for i, cell in enumerate(notebook.cells)
             if cell.cell_type == "code" and (cell.get("outputs") or cell.get("execution_count") is not None)]
    assert not dirty, (f"{path.name}: code cells {dirty} hold outputs or execution counts; "
                       f"strip them (e.g. `jupyter nbconvert --clear-output --inplace {path.name}`)")


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_runs(path, tiny_value_functions, tiny_lane_default_value_functions, shield_cache_dir, monkeypatch):
    monkeypatch.setenv("DUALSHIELD_CACHE_DIR", str(shield_cache_dir))  # the kernel inherits it
    notebook = nbformat.read(path, as_version=4)
    nbclient.NotebookClient(notebook, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}).execute()
    errors = [o for cell in notebook.cells if cell.cell_type == "code" for o in cell.get("outputs", []) if o.output_type == "error"]
    assert not errors
