"""Determinism end to end: a seed fixes a whole episode of every planner, and ``dualshield run
--trial C,T`` reproduces the benchmark's row of that trial."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from dualshield import episode
from dualshield.cli import main
from dualshield.episode import EpisodeLog, run_episode
from dualshield.results import ResultsFile
from planners.registry import make_planner, uses_value_functions

# Small settings per planner (a few seconds an episode once compiled); the HJ planners get
# the tiny grid's value functions.
SMALL_OPTIONS: dict[str, dict[str, Any]] = {
    "scripted": {},
    "mbd": {"n_samples": 32, "n_denoise": 20, "n_warm": 3},
    "nmpc": {"horizon": 20},
    "dualshield": {"n_samples": 32, "n_denoise": 20, "n_warm": 3},
    "dualguard_mppi": {"n_samples": 32, "horizon": 25},
}
# A random HV: the environment's own draws are part of the episode too. Seed 0 runs the full
# 100 steps with every planner above; seed 1 is another scenario.
SCENARIO = {"hv_modes": ["cooperative", "random"]}
SEED, OTHER_SEED = 0, 1
# Wall times differ from run to run; everything else of a log must not.
UNTIMED_FIELDS = [f.name for f in dataclasses.fields(EpisodeLog) if f.name not in ("planning_times", "records")]
# The metrics of a trial that depend on the episode alone (not on the planner's speed).
COMPARED_METRICS = ("success", "completion_time", "collision", "collided_with", "min_clearance_paper",
                    "min_clearance_footprint", "jerk", "steps")


def _assert_same_episode(a: EpisodeLog, b: EpisodeLog) -> None:
    for name in UNTIMED_FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.mark.parametrize("name", list(SMALL_OPTIONS))
def test_a_seed_fixes_the_whole_episode(name, request):
    options = dict(SMALL_OPTIONS[name])
    if uses_value_functions(name):
        options.update(game="paper", value_functions=request.getfixturevalue("tiny_value_functions"))
    planner = make_planner(name, **options)
    first = run_episode(planner, SEED, SCENARIO)
    other = run_episode(planner, OTHER_SEED, SCENARIO)
    # The same planner object after another episode (as a benchmark worker reuses it) ...
    _assert_same_episode(first, run_episode(planner, SEED, SCENARIO))
    # ... and a fresh one (as `dualshield run` builds it) drive the same episode.
    _assert_same_episode(first, run_episode(make_planner(name, **options), SEED, SCENARIO))
    assert len(first.actions) == 100, "a short episode would check little"
    assert not np.array_equal(first.actions, other.actions), "the seed must matter"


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
