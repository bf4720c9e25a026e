"""Run episodes of trials into a results directory: the lock, the sidecar, resumption, the
workers and one row per finished episode, shared by ``dualshield bench`` and ``dualshield
tune``. A :class:`Job` is a trial of the plan and the planner's tuned parameters.

Two backends run the jobs: ``"process"`` (a pool of spawned processes on this machine, the
default) and ``"ray"`` (one Ray actor per worker, on a local Ray or on the cluster at
``address``; ``pip install -e ".[ray]"``). Either way the value functions are solved once,
here, before any worker starts; Ray's actors get the cache files through the object store and
write them into their own node's cache, so a node of a cluster never solves them again.
Episodes are deterministic given their trial, so both backends write the same rows (all but
the timings)."""

from __future__ import annotations

import argparse
import contextlib
import os
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Mapping

from dualshield.cli import positive_int
from dualshield.results import ResultsFile, locked, parameter_column, trial_row, write_sidecar
from dualshield.trials import ADVERSARIES, Trial, with_env_config

TABLE_FILE = "table.md"
BACKENDS = ("process", "ray")
RAY_MISSING = '--backend ray needs Ray: pip install -e ".[ray]"'


class BackendError(OSError):
    """The chosen backend cannot run on this machine (Ray missing, or its cluster out of reach):
    the setup is at fault, not the input, and the command line says so in one line."""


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
    backend: str = "process",
    address: str | None = None,
) -> Path:
    """Run (or resume) ``jobs`` into ``out``: the lock, the sidecar (``settings``), the jobs not
    yet in the results file on ``workers`` processes or Ray actors (``backend``; ``address``:
    the Ray cluster's, ``None`` for a local Ray of ``workers`` CPUs), one row each as it
    finishes, then ``out/table.md`` from ``table(out)``. Every job has the same parameter
    names (the results file's columns). Returns the results file's path.

    Raises:
        BackendError: Ray is not installed, or its cluster cannot be reached (before any row
            is written).
    """
    if not jobs:
        raise ValueError("no trials to run")
    check_backend(backend, address)
    parameters = [name for name, _ in jobs[0].params]
    suite = jobs[0].trial.suite
    planners = list(dict.fromkeys(job.trial.planner for job in jobs))
    with _ray_session(workers, address) if backend == "ray" else contextlib.nullcontext(), locked(out):
        grid_metadata = _prepare_value_functions(planners, suite, planner_options)
        write_sidecar(out, settings, {"grid": grid_metadata})
        results = ResultsFile(out, parameters)
        done = results.finished_keys()
        todo = [job for job in jobs if job.key not in done]
        from tqdm.auto import tqdm

        bar = tqdm(total=len(jobs), initial=len(jobs) - len(todo), desc="trials", disable=not progress)
        if backend == "ray" and todo:
            files = _value_function_files(planners, suite, planner_options)
            for row in _ray_rows(todo, planner_options, fast_noise, workers, files):
                results.append(row)
                bar.update()
        elif workers == 1 or len(todo) <= 1:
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


def add_worker_arguments(parser: argparse.ArgumentParser) -> None:
    """``--workers``, ``--backend`` and ``--address``: where a command's trials run (bench, tune)."""
    parser.add_argument("--workers", type=positive_int, default=2, help="parallel workers (processes or Ray actors)")
    parser.add_argument("--backend", choices=BACKENDS, default="process",
                        help="run the trials in a pool of processes here, or as Ray actors (pip install -e \".[ray]\")")
    parser.add_argument("--address", default=None,
                        help="with --backend ray: the cluster's address ('auto': the one this machine belongs to); "
                        "default: a local Ray of --workers CPUs")


def check_backend(backend: str, address: str | None) -> None:
    """Refuse an unknown ``backend``, an ``address`` without Ray, and Ray where it is not installed."""
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if address is not None and backend != "ray":
        raise ValueError(f"an address is for --backend ray, got backend {backend!r} with address {address!r}")
    if backend == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise BackendError(RAY_MISSING) from None


def _value_function_settings(planners: list[str], suite: str, planner_options: Mapping[str, Any]
                             ) -> list[dict[str, Any]]:
    """The ``load_value_functions`` arguments the jobs need: the adversary's game, then the
    planners' (none when nothing reads a value function)."""
    from planners.registry import uses_value_functions
    from shield.values.games import DEFAULT_GAME

    grid = planner_options.get("grid", "default")
    settings = [{"preset": grid, "game": ADVERSARIES[suite]}] if suite in ADVERSARIES else []
    if settings or any(uses_value_functions(name) for name in planners):
        settings.append({"preset": grid, "game": planner_options.get("game", DEFAULT_GAME),
                         "t_hj": planner_options.get("t_hj")})
    return settings


def _prepare_value_functions(planners: list[str], suite: str, planner_options: Mapping[str, Any]) -> dict[str, Any] | None:
    """Build (or load) the value functions once, before workers race to compute them; the
    planners' metadata for the sidecar."""
    from shield import load_value_functions

    vfs = None
    for setting in _value_function_settings(planners, suite, planner_options):
        vfs = load_value_functions(**setting)
    return None if vfs is None else {"hv": vfs.hv.metadata, "post": vfs.post.metadata}


def _value_function_files(planners: list[str], suite: str, planner_options: Mapping[str, Any]) -> dict[str, bytes]:
    """The cache files of :func:`_prepare_value_functions`, by name, as bytes."""
    from shield.values.cache import value_function_files

    paths = [path for setting in _value_function_settings(planners, suite, planner_options)
             for path in value_function_files(**setting)]
    return {path.name: path.read_bytes() for path in dict.fromkeys(paths)}


@contextlib.contextmanager
def _ray_session(workers: int, address: str | None) -> Iterator[None]:
    """Ray, connected before anything is written: a local one of ``workers`` CPUs or the
    cluster at ``address``, shut down at the end if started here; one the caller had running is
    used and left as it was."""
    import ray

    if ray.is_initialized():
        yield
        return
    _check_reachable(address)
    try:
        if address is None:
            ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    except (ConnectionError, RuntimeError, ValueError) as error:
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise BackendError(f"cannot start Ray at {address or 'a local instance'}: {reason}") from None
    try:
        yield
    finally:
        ray.shutdown()


def _ray_rows(todo: Sequence[Job], planner_options: Mapping[str, Any], fast_noise: bool, workers: int,
              files: dict[str, bytes]) -> Iterator[dict[str, Any]]:
    """The rows of ``todo`` as ``workers`` Ray actors finish them (module docstring)."""
    import ray
    from ray.util import ActorPool

    shared = ray.put(files)
    actor = ray.remote(num_cpus=1)(_RayWorker)
    pool = ActorPool([actor.remote(planner_options, fast_noise, shared) for _ in range(min(workers, len(todo)))])
    yield from pool.map_unordered(lambda worker, job: worker.run.remote(job), list(todo))


RAY_CONNECT_TIMEOUT_S = 5.0  # Ray itself waits about a minute for a head that is not there


def _check_reachable(address: str | None) -> None:
    """Refuse a ``host:port`` (or ``ray://host:port``) address nothing listens on, at once.
    ``None`` and ``"auto"`` are Ray's to resolve."""
    import socket

    if address is None or address == "auto":
        return
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        raise BackendError(f"cannot start Ray at {address}: expected 'auto' or HOST:PORT (the head's, e.g. 10.0.0.1:6379)")
    try:
        socket.create_connection((host, int(port)), timeout=RAY_CONNECT_TIMEOUT_S).close()
    except OSError as error:
        raise BackendError(f"cannot start Ray at {address}: nothing answers there ({error.strerror or error}); "
                           "start the head with `ray start --head` or give its address") from None


class _RayWorker:
    """A Ray actor: one worker process's planners, reused across its jobs (as :func:`_init_worker`)."""

    def __init__(self, planner_options: Mapping[str, Any], fast_noise: bool, files: dict[str, bytes]) -> None:
        _install_cache_files(files)
        _init_worker(planner_options, fast_noise)

    def run(self, job: Job) -> dict[str, Any]:
        return _run_trial(job)


def _install_cache_files(files: dict[str, bytes]) -> None:
    """Write the value functions' cache files that this node lacks (atomically: a worker beside
    this one may be reading the directory)."""
    import tempfile

    from shield.values.paths import cache_directory

    directory = cache_directory()
    directory.mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        target = directory / name
        if target.exists() and target.stat().st_size == len(data):
            continue
        with tempfile.NamedTemporaryFile(dir=directory, suffix=".part", delete=False) as handle:
            handle.write(data)
        os.replace(handle.name, target)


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
