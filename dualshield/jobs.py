"""Run episodes of trials into a results directory: the lock, the sidecar, resumption, the
worker pool and one row per finished episode, shared by ``dualshield bench`` and ``dualshield
tune``. A :class:`Job` is a trial of the plan and the planner's tuned parameters."""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Mapping

from dualshield.results import ResultsFile, locked, parameter_column, trial_row, write_sidecar
from dualshield.trials import ADVERSARIES, Trial, with_env_config

TABLE_FILE = "table.md"


@dataclass(frozen=True)
class Job:
    """One episode: a trial of the plan, run by its planner with ``params`` set.

    Attributes:
        trial: the trial (planner name, configuration, seed, suite).
        params: ``(parameter, canonical text)`` pairs of a tuning setting
            (:meth:`planners.tunables.Tunable.format`); empty for the benchmark.
        world: ``(key, value)`` pairs of the environment's config for the episode (e.g. the
            divider); empty: the environment's defaults.
    """

    trial: Trial
    params: tuple[tuple[str, str], ...] = ()
    world: tuple[tuple[str, Any], ...] = ()

    @property
    def key(self) -> tuple[Any, ...]:
        """The results file's key of this episode (:meth:`ResultsFile.finished_keys`)."""
        return (*self.trial.key, *(text for _, text in self.params))


def run_jobs(
    jobs: Sequence[Job],
    out: Path,
    settings: Mapping[str, Any],
    planner_options: Mapping[str, Any],
    *,
    workers: int,
    progress: bool,
    fast_noise: bool,
    table: Callable[[Path], str],
) -> Path:
    """Run (or resume) ``jobs`` into ``out``: the lock, the sidecar (``settings``), the jobs not
    yet in the results file on ``workers`` processes, one row each as it finishes, then
    ``out/table.md`` from ``table(out)``. Every job has the same parameter names (the results
    file's columns). Returns the results file's path."""
    if not jobs:
        raise ValueError("no trials to run")
    parameters = [name for name, _ in jobs[0].params]
    suite = jobs[0].trial.suite
    planners = list(dict.fromkeys(job.trial.planner for job in jobs))
    with locked(out):
        grid_metadata = _prepare_value_functions(planners, suite, planner_options)
        write_sidecar(out, settings, {"grid": grid_metadata})
        results = ResultsFile(out, parameters)
        done = results.finished_keys()
        todo = [job for job in jobs if job.key not in done]
        from tqdm.auto import tqdm

        bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc="trials", disable=not progress)
        if workers == 1 or len(todo) <= 1:
            _init_worker(planner_options, fast_noise)
            for job in todo:
                results.append(_run_trial(job))
                bar.update()
        else:
            # Spawned, not forked: JAX's threads do not survive a fork.
            pool = ProcessPoolExecutor(
                max_workers=workers,
                mp_context=get_context("spawn"),
                initializer=_init_worker,
                initargs=(planner_options, fast_noise, os.getpid()),
            )
            try:
                futures = [pool.submit(_run_trial, job) for job in todo]
                for future in as_completed(futures):
                    results.append(future.result())
                    bar.update()
            finally:
                # On an error, the trials not yet started are dropped rather than run for nothing.
                pool.shutdown(wait=True, cancel_futures=True)
        bar.close()
        (out / TABLE_FILE).write_text(table(out) + "\n")
    return results.path


def _prepare_value_functions(planners: list[str], suite: str, planner_options: Mapping[str, Any]) -> dict[str, Any] | None:
    """Build (or load) the value functions once, before workers race to compute them."""
    from planners.registry import uses_value_functions

    if suite not in ADVERSARIES and not any(uses_value_functions(name) for name in planners):
        return None
    from shield import load_value_functions
    from shield.values.games import DEFAULT_GAME

    grid, game, t_hj = planner_options.get("grid", "default"), planner_options.get("game", DEFAULT_GAME), planner_options.get("t_hj")
    if suite in ADVERSARIES:
        load_value_functions(preset=grid, game=ADVERSARIES[suite])  # the adversary's game
    vfs = load_value_functions(preset=grid, game=game, t_hj=t_hj)
    return {"hv": vfs.hv.metadata, "post": vfs.post.metadata}


# --- worker side: one planner object per name and process, reused across trials ------------
_WORKER: dict[str, Any] = {}


PARENT_POLL_S = 0.5  # how often a worker checks that the benchmark that spawned it still runs


def _exit_with_parent(parent: int) -> None:
    """End this worker process soon after ``parent`` is gone, however it ended (SIGKILL
    included): an orphaned worker would finish its trial for no one and then wait forever,
    holding a core and a gigabyte while the resumed benchmark runs."""
    import threading

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _init_worker(planner_options: Mapping[str, Any], fast_noise: bool, parent: int | None = None) -> None:
    if parent is not None:
        _exit_with_parent(parent)
    if fast_noise:
        from planners import enable_fast_noise

        enable_fast_noise()
    _WORKER.clear()
    _WORKER["options"] = dict(planner_options)
    _WORKER["planners"] = {}


def _run_trial(job: Job) -> dict[str, Any]:
    from dualshield.episode import run_episode
    from planners.registry import make_planner, parse_parameters

    trial, planners = job.trial, _WORKER["planners"]
    name = (trial.planner, job.params)
    if name not in planners:
        params = parse_parameters(trial.planner, dict(job.params), _WORKER["options"].get("game"))
        planners[name] = make_planner(trial.planner, params=params, **_WORKER["options"])
    options = trial.reset_options(_WORKER["options"].get("grid") or "default")
    if job.world:
        options = with_env_config(options, **dict(job.world))
    started = time.perf_counter()
    log = run_episode(planners[name], trial.seed, options)
    row = trial_row(trial, log.hv_modes, log.metrics(), time.perf_counter() - started)
    return {**row, **{parameter_column(key): text for key, text in job.params}}
