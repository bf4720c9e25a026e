"""The benchmark's trial plan: planners × configurations × trials, all from one master seed.

A *configuration* fixes the HVs' initial speeds and positions (drawn by the environment's own
scenario sampler from the configuration's seed, so the ranges live in one place); a *trial*
adds a seed of its own, from which the environment draws the HV behaviours (unless a suite
fixes them) and the planner draws its noise. Every planner sees the same configurations,
trials and behaviours.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, Mapping

import gymnasium
import numpy as np

import highway_uturn  # noqa: F401  (registers uturn-v0)
from highway_uturn.constants import HV_COUNT, HV_MODES, MAX_HV_COUNT, MAX_ONCOMING_COUNT, ONCOMING_COUNT

PAPER_SUITE = "paper"
# Table I as reported (docs/results.md): 10 configurations × 10 trials from master seed 0.
# Tuning draws its trials from another master seed (dualshield.tune), never these.
TABLE_I_SEED = 0
TABLE_I_CONFIGS = 10
TABLE_I_TRIALS = 10
# Environment behaviours, and the caller-supplied HJ-optimal adversary of the shield package.
ENV_MODES = HV_MODES
WORST_CASE = "worst_case"  # the paper game's adversary: swerves anywhere its box allows
WORST_CASE_LANE = "worst_case_lane"  # the lane game's adversary: brakes or accelerates in its lane
ADVERSARIES = {WORST_CASE: "paper", WORST_CASE_LANE: "lane"}  # mode -> the game it plays
HV_MODE_CHOICES = (*ENV_MODES, *ADVERSARIES)
SUITES = (PAPER_SUITE, *HV_MODE_CHOICES)
# Traffic: (HVs in the target lane, oncoming HVs in the start lane) of every trial.
PAPER_TRAFFIC = "paper"
TRAFFIC = {PAPER_TRAFFIC: (HV_COUNT, ONCOMING_COUNT), "dense": (6, 2), "full": (MAX_HV_COUNT, MAX_ONCOMING_COUNT)}


@dataclass(frozen=True)
class Trial:
    """One episode of the benchmark (the same for every planner but ``planner``)."""

    planner: str
    config: int
    trial: int
    seed: int
    hv_speeds: tuple[float, ...]
    hv_x: tuple[float, ...]
    suite: str
    traffic: str = PAPER_TRAFFIC

    @property
    def key(self) -> tuple[str, int, int]:
        return (self.planner, self.config, self.trial)

    def reset_options(self, grid: str = "default") -> dict[str, Any]:
        """``env.reset`` options of this trial (the worst-case adversary plays on ``grid``)."""
        modes = None if self.suite == PAPER_SUITE else [self.suite] * len(self.hv_speeds)
        return {**traffic_options(self.traffic), "hv_speeds": list(self.hv_speeds), "hv_x": list(self.hv_x),
                **scenario_options(modes, grid)}


def traffic_options(traffic: str) -> dict[str, int]:
    """``env.reset`` options of ``traffic`` (:data:`TRAFFIC`): its counts, none for the paper's
    scene (the environment's defaults)."""
    if traffic not in TRAFFIC:
        raise ValueError(f"unknown traffic {traffic!r}; choose one of {', '.join(TRAFFIC)}")
    if traffic == PAPER_TRAFFIC:
        return {}
    hv_count, oncoming_count = TRAFFIC[traffic]
    return {"hv_count": hv_count, "oncoming_count": oncoming_count}


def with_env_config(options: Mapping[str, Any], **config: Any) -> dict[str, Any]:
    """``env.reset`` ``options`` with ``config`` merged into their ``"config"`` (the world's
    settings, e.g. ``divider="solid"``); the others as they are."""
    return {**options, "config": {**options.get("config", {}), **config}}


def scenario_options(hv_modes: list[str] | None, grid: str = "default") -> dict[str, Any]:
    """``env.reset`` options for one mode per HV, the adversaries included.

    A worst-case HV is the shield's HJ-optimal adversary (``shield.values.adversary``) of the paper's
    game (``"worst_case"``) or of the lane game (``"worst_case_lane"``), handed to the
    environment as a caller-supplied policy; the environment itself stays shield-free.
    """
    if hv_modes is None:
        return {}
    unknown = [mode for mode in hv_modes if mode not in HV_MODE_CHOICES]
    if unknown:
        raise ValueError(f"unknown HV mode(s) {unknown}; choose from {', '.join(HV_MODE_CHOICES)}")
    options: dict[str, Any] = {"hv_modes": ["oblivious" if mode in ADVERSARIES else mode for mode in hv_modes]}
    if any(mode in ADVERSARIES for mode in hv_modes):
        options["hv_policies"] = [
            worst_case_policy(grid, ADVERSARIES[mode]) if mode in ADVERSARIES else None for mode in hv_modes
        ]
    return options


@functools.lru_cache(maxsize=None)
def worst_case_policy(grid: str, game: str) -> Any:
    """The HJ-optimal adversary of ``game`` (:data:`ADVERSARIES` names each mode's: ``"paper"``,
    its 1 s relative game; ``"lane"``) on the value functions of ``grid`` (built and cached on
    first use).

    Memoised per process: a benchmark worker loads the grid once, not once per trial.
    """
    from shield.values.adversary import WorstCaseHVPolicy
    from shield import load_value_functions

    return WorstCaseHVPolicy(load_value_functions(preset=grid, game=game).hv)


def parse_suite(text: str) -> str:
    """Validate a ``--hv-modes`` value."""
    if text not in SUITES:
        raise ValueError(f"unknown HV-mode suite {text!r}; choose one of {', '.join(SUITES)}")
    return text


def configuration(seed: int, traffic: str = PAPER_TRAFFIC) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """HV initial speeds and x positions that the environment draws for ``seed`` in ``traffic``."""
    env = gymnasium.make("uturn-v0")
    try:
        observation, _ = env.reset(seed=seed, options=traffic_options(traffic))
    finally:
        env.close()
    hvs = observation["hvs"]
    return tuple(float(v) for v in hvs[:, 3]), tuple(float(x) for x in hvs[:, 0])


def trial_plan(
    planners: list[str], configs: int, trials: int, master_seed: int, suite: str = PAPER_SUITE,
    traffic: str = PAPER_TRAFFIC,
) -> list[Trial]:
    """All trials, ordered trial-major so that an early stop leaves every planner comparable."""
    if configs < 1 or trials < 1:
        raise ValueError(f"configs and trials must be >= 1, got {configs} and {trials}")
    if not planners:
        raise ValueError("no planners given")
    suite = parse_suite(suite)
    traffic_options(traffic)  # checked before the first environment is made
    plan = []
    for c, (config_seed, trial_seeds) in enumerate(plan_seeds(master_seed, configs, trials)):
        speeds, xs = configuration(config_seed, traffic)
        for t, seed in enumerate(trial_seeds):
            plan.extend(Trial(p, c, t, seed, speeds, xs, suite, traffic) for p in planners)
    return plan


def plan_seeds(master_seed: int, configs: int, trials: int) -> list[tuple[int, list[int]]]:
    """``(configuration seed, its trial seeds)`` per configuration: the seeds of
    :func:`trial_plan`, without the environment (cheap: for comparing plans)."""
    seeds = []
    for config_sequence in np.random.SeedSequence(master_seed).spawn(configs):
        config_seed = int(config_sequence.generate_state(1)[0])
        seeds.append((config_seed, [int(s.generate_state(1)[0]) for s in config_sequence.spawn(trials)]))
    return seeds
