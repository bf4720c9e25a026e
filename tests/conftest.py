"""Shared pytest fixtures (one section per area; keep each fixture documented)."""

from __future__ import annotations

import pytest


# --- shield: HJ value functions ------------------------------------------------------


@pytest.fixture(scope="session")
def shield_cache_dir(tmp_path_factory: pytest.TempPathFactory):
    """A fresh value-function cache directory for this test session."""
    return tmp_path_factory.mktemp("dualshield-cache")


@pytest.fixture(scope="session")
def tiny_value_functions(shield_cache_dir):
    """``SafetyValueFunctions`` of the ``tiny`` preset's paper games (footprint failure set), built once."""
    from shield import load_value_functions

    return load_value_functions("tiny", "footprint", cache_dir=shield_cache_dir, progress=False, game="paper")


@pytest.fixture(scope="session")
def tiny_lane_value_functions(shield_cache_dir):
    """``SafetyValueFunctions`` of the ``tiny`` preset's lane game (lane-aware EV–HV game and
    post game, both converged by hj-reachability: the lane game's default solver is the
    discrete one, which tests/test_shield_discrete.py builds itself), built once."""
    from shield import load_value_functions

    return load_value_functions("tiny", cache_dir=shield_cache_dir, progress=False, game="lane", solver="hj")


# --- shield: safety filter (closed loop) ---------------------------------------------


@pytest.fixture(scope="session")
def default_value_functions():
    """``SafetyValueFunctions`` of the ``default`` preset's paper games from the user cache
    (computed there on first use: about 3 minutes), for the closed-loop shield tests."""
    from shield import load_value_functions

    return load_value_functions("default", "footprint", progress=False, game="paper")


@pytest.fixture(scope="session")
def default_lane_value_functions():
    """The ``default`` preset's lane game (lane-aware EV–HV game and post game, converged) from
    the user cache (computed there on first use: about 3 minutes), for closed-loop tests."""
    from shield import load_value_functions

    return load_value_functions("default", progress=False, game="lane")
