"""Determinism end to end: a seed fixes an episode of every planner, whatever the planner did
before (``reset`` means reset), and ``dualshield run --trial C,T`` reproduces the benchmark's
row of that trial."""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import pytest

import highway_uturn  # noqa: F401  (registers uturn-v0)
from dualshield import episode
from dualshield.cli import main
from dualshield.episode import EpisodeLog
from dualshield.results import ResultsFile
from planners.registry import make_planner, planner_names, uses_value_functions

# Small settings per planner (well under a second per closed loop once compiled); the HJ
# planners get the tiny grid's value functions of the game. A planner registered without an
# entry here runs with its defaults (slower, but checked).
SMALL_OPTIONS: dict[str, dict[str, Any]] = {
    "scripted": {},
    "mbd": {"n_samples": 32, "n_denoise": 20, "n_warm": 3},
    "nmpc": {"horizon": 20},
    "dualshield": {"n_samples": 32, "n_denoise": 20, "n_warm": 3},
    "dualguard_mppi": {"n_samples": 32, "horizon": 25},
}
VALUE_FUNCTIONS = {"paper": "tiny_value_functions", "lane": "tiny_lane_value_functions"}
# Every registered planner, those on the value functions once per HJ game.
CASES = [(name, game) for name in planner_names()
         for game in (tuple(VALUE_FUNCTIONS) if uses_value_functions(name) else (None,))]
# A random HV: the environment's own draws are part of the episode too; seed 1 is another scenario.
SCENARIO = {"hv_modes": ["cooperative", "random"]}
SEED, OTHER_SEED = 0, 1
# Steps of each closed loop. Before the CBVF-QP set PIQP up afresh for every solve, the paper
# game's DualShield reused after seed 1 left the fresh planner's seed-0 episode at its first
# QP with slack, step 27 here (28 on an AMD EPYC), by ~1e-15: 30 steps reach it.
STEPS = 30
# The metrics of a trial that depend on the episode alone (not on the planner's speed).
COMPARED_METRICS = ("success", "completion_time", "collision", "collided_with", "min_clearance_paper",
                    "min_clearance_footprint", "jerk", "steps")


def _closed_loop(planner: Any, seed: int, steps: int = STEPS) -> tuple[np.ndarray, np.ndarray]:
    """The executed actions ``(T, 2)`` of ``steps`` closed-loop steps of ``uturn-v0`` from
    ``seed`` (``T < steps`` if the episode ends first) and the first observation's HVs."""
    env = gymnasium.make("uturn-v0")
    try:
        observation, _ = env.reset(seed=seed, options=dict(SCENARIO))
        first_hvs = np.array(observation["hvs"], dtype=float)
        planner.reset(observation, seed)
        actions = []
        for _ in range(steps):
            action, _ = planner.act(observation)
            actions.append(np.array(action, dtype=float))
            observation, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                break
        return np.array(actions).reshape(-1, 2), first_hvs
    finally:
        env.close()


@pytest.mark.parametrize("name, game", CASES, ids=[name if game is None else f"{name}-{game}" for name, game in CASES])
def test_reset_means_reset(name, game, request):
    """A planner reused after an episode of another seed (as a benchmark worker reuses it)
    drives the same episode, bit for bit, as a fresh one (as ``dualshield run`` builds it)."""
    options = dict(SMALL_OPTIONS.get(name, {}))
    if game is not None:
        options.update(game=game, value_functions=request.getfixturevalue(VALUE_FUNCTIONS[game]))
    fresh, fresh_hvs = _closed_loop(make_planner(name, **options), SEED)
    reused = make_planner(name, **options)
    _, other_hvs = _closed_loop(reused, OTHER_SEED)
    again, again_hvs = _closed_loop(reused, SEED)
    assert not np.array_equal(other_hvs, fresh_hvs), "the other seed must be another scenario"
    np.testing.assert_array_equal(again_hvs, fresh_hvs)
    differ = [t for t in range(min(len(fresh), len(again))) if not np.array_equal(fresh[t], again[t])]
    assert len(again) == len(fresh) and not differ, (
        f"{name}: the reused planner's seed-{SEED} episode left the fresh one's at step "
        f"{differ[0] if differ else min(len(fresh), len(again))}")
    assert len(fresh) == STEPS, "a short episode would check little"


@pytest.mark.slow
def test_run_trial_reproduces_the_benchmark_row(tmp_path, monkeypatch, capsys):
    out = tmp_path / "bench"
    settings = ["--samples", "32"]
    argv = ["bench", "--planners", "scripted,mbd", "--configs", "2", "--trials", "2", "--workers", "2", *settings]
    assert main([*argv, "--out", str(out)]) == 0
    rows = ResultsFile(out).read()
    logs: list[EpisodeLog] = []
    real_run_episode = episode.run_episode
    monkeypatch.setattr(episode, "run_episode", lambda *a, **k: logs.append(real_run_episode(*a, **k)) or logs[-1])
    for planner in ("scripted", "mbd"):
        # The planner's longest episode of the benchmark: the most steps to diverge in.
        row = max((r for r in rows if r["planner"] == planner), key=lambda r: (r["steps"], r["config"], r["trial"]))
        trial = f"{row['config']},{row['trial']}"
        capsys.readouterr()
        assert main(["run", "--planner", planner, "--trial", trial, *settings, "--out", str(tmp_path / "a.gif")]) == 0
        printed = capsys.readouterr().out
        assert printed.startswith(f"{planner}, trial {trial} (seed {row['seed']}), HVs {row['hv_modes'].replace('|', ', ')}:")
        assert f"the episode ran {row['steps']} steps" in printed
        metrics = logs[-1].metrics().as_dict()
        np.testing.assert_equal({key: metrics[key] for key in COMPARED_METRICS},
                                {key: row[key] for key in COMPARED_METRICS}, err_msg=f"{planner} trial {trial}")
