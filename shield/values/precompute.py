"""Precompute the HJ value functions with hj-reachability: a horizon's tube, or converged.

``V(x) = max_EV min_HV min_{τ∈[0,T]} l(x(τ))`` is obtained by integrating the HJ PDE
backward from ``V(·, T) = l`` to ``t = 0`` with the Hamiltonian clipped by
``hj.solver.backwards_reachable_tube`` (values only decrease), so ``V ≤ l``, ``V ≥ 0`` is safe
and ``V ≤ 0`` is the backward reachable tube. Accuracy is the grid's ``accuracy`` level.

With a horizon ``t_hj`` (the paper's game: 1 s) the solve stops at ``T = t_hj``. Without one
(``t_hj=None``) it runs until the value stops changing — the largest change over
:data:`CONVERGENCE_WINDOW_S` of game time below :data:`CONVERGENCE_TOL` — so that ``V ≥ 0`` is
a control-invariant set with no horizon to choose; a game that has not converged by
:data:`MAX_CONVERGENCE_S` raises instead of returning an unconverged value.

The solve runs in chunks of game time, one jitted ``hj.step`` each, so that a progress bar
advances; nothing is written until the end (an interrupt loses the solve, never a file).
"""

from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass
from typing import Any

import hj_reachability as hj
import jax
import jax.numpy as jnp
import numpy as np

from highway_uturn.constants import EV_CONTROL_BOX, HV_CONTROL_BOX, ControlBox
from shield.values.dynamics import HvGameDynamics, LaneGameDynamics, PostGameDynamics
from shield.values.failure import hv_failure, post_failure
from shield.values.grids import GameGrid
from shield.values.lane import lane_failure

T_HJ = 1.0  # s, the paper's time horizon of the reachability game (§IV-C)
CHUNK_S = 0.05  # s of game time per jitted hj.step call of a horizon's solve
GAMES = ("hv", "post", "lane")
# How a game is solved: "hj" (hj-reachability, continuous time: a horizon's tube or converged)
# or "discrete" (the lane game only: the one-hold dynamic programme of shield.values.discrete).
SOLVERS = ("hj", "discrete")
# Convergence (t_hj=None): the largest change of V (m) over a window of game time (s).
CONVERGENCE_TOL = 2e-3
CONVERGENCE_WINDOW_S = 0.5
MAX_CONVERGENCE_S = 40.0


class NotConvergedError(RuntimeError):
    """A converged solve's value was still changing at :data:`MAX_CONVERGENCE_S`."""


@dataclass(frozen=True)
class SolveResult:
    """Values ``(grid.shape)`` float32 on the lattice, the wall time of the solve (s), the game
    time it integrated (s) and, for a converged solve, the last window's ``max |ΔV|``."""

    values: np.ndarray
    seconds: float
    game_seconds: float = 0.0
    residual: float | None = None


def failure_values(game: str, grid: GameGrid, failure: str) -> jax.Array:
    """``l`` on every node of ``grid`` for ``game`` (one of :data:`GAMES`), float32."""
    states = _grid_states(grid)
    if game == "hv":
        return hv_failure(states, failure)
    if game == "post":
        return post_failure(states, failure)
    if game == "lane":
        if failure != "footprint":
            raise ValueError(f"the lane game has the footprint failure set only, got {failure!r}")
        return lane_failure(states)
    raise ValueError(f"unknown game {game!r}; choose one of {GAMES}")


def _grid_states(grid: GameGrid) -> jax.Array:
    axes = [jnp.asarray(c, dtype=jnp.float32) for c in grid.coordinates()]
    return jnp.stack(jnp.meshgrid(*axes, indexing="ij"), axis=-1)


def make_dynamics(game: str, ev_box: ControlBox = EV_CONTROL_BOX, hv_box: ControlBox = HV_CONTROL_BOX):
    """The hj dynamics of ``game`` with the given control boxes."""
    if game == "hv":
        return HvGameDynamics(ev_box, hv_box)
    if game == "post":
        return PostGameDynamics(ev_box)
    if game == "lane":
        return LaneGameDynamics(ev_box, hv_box)
    raise ValueError(f"unknown game {game!r}; choose one of {GAMES}")


def solve(
    game: str,
    grid: GameGrid,
    failure: str = "footprint",
    ev_box: ControlBox = EV_CONTROL_BOX,
    hv_box: ControlBox = HV_CONTROL_BOX,
    t_hj: float | None = T_HJ,
    progress: bool = True,
    stop_after_s: float | None = None,
    tolerance: float = CONVERGENCE_TOL,
) -> SolveResult:
    """Solve ``game`` on ``grid``: the tube to horizon ``t_hj`` (s), or to convergence
    (``t_hj=None``, ``max |ΔV|`` per :data:`CONVERGENCE_WINDOW_S` at most ``tolerance``).

    ``stop_after_s`` (game seconds) stops a horizon's solve early — for measuring big grids;
    the result is then the tube to that horizon only.

    Raises:
        NotConvergedError: ``t_hj=None`` and the value still changes at :data:`MAX_CONVERGENCE_S`.
    """
    start = _time.perf_counter()
    hj_grid = grid.to_hj()
    dynamics = make_dynamics(game, ev_box, hv_box)
    settings = hj.SolverSettings.with_accuracy(
        grid.accuracy, hamiltonian_postprocessor=hj.solver.backwards_reachable_tube
    )
    values = failure_values(game, grid, failure)
    label = f"HJ {game} {grid.shape} {grid.accuracy}"
    if t_hj is None:
        if not (np.isfinite(tolerance) and tolerance > 0):
            raise ValueError(f"tolerance must be a finite number > 0 (m), got {tolerance!r}")
        values, game_seconds, residual = _converge(settings, dynamics, hj_grid, values, tolerance, label, progress)
    else:
        t_hj = check_horizon(t_hj)
        game_seconds = t_hj if stop_after_s is None else min(t_hj, stop_after_s)
        n_chunks = max(1, int(np.ceil(game_seconds / CHUNK_S - 1e-9)))
        targets = -np.minimum(np.arange(1, n_chunks + 1) * CHUNK_S, game_seconds)
        values = _integrate(settings, dynamics, hj_grid, values, targets, label, progress)
        residual = None
    out = np.asarray(values, dtype=np.float32)
    if not np.all(np.isfinite(out)):
        raise FloatingPointError(f"HJ solve of {game} on {grid.shape} produced non-finite values")
    return SolveResult(out, _time.perf_counter() - start, float(game_seconds), residual)


def _integrate(settings: Any, dynamics: Any, hj_grid: Any, values: jax.Array, targets: np.ndarray,
               label: str, progress: bool) -> jax.Array:
    """``values`` integrated backward through the game times ``targets`` (negative, s)."""
    bar = _progress_bar(len(targets), label) if progress else None
    t = 0.0
    try:
        for target in targets:
            values = hj.step(settings, dynamics, hj_grid, t, values, float(target), progress_bar=False)
            values.block_until_ready()
            t = float(target)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return values


def _converge(settings: Any, dynamics: Any, hj_grid: Any, values: jax.Array, tolerance: float,
              label: str, progress: bool) -> tuple[jax.Array, float, float]:
    """``values`` integrated window by window until a window changes them by ``tolerance`` at
    most; returns them, the game time (s) and the last window's ``max |ΔV|``."""
    n_windows = int(round(MAX_CONVERGENCE_S / CONVERGENCE_WINDOW_S))
    bar = _progress_bar(n_windows, f"{label} to convergence") if progress else None
    t, residual = 0.0, math.inf
    try:
        for _ in range(n_windows):
            target = t - CONVERGENCE_WINDOW_S
            updated = hj.step(settings, dynamics, hj_grid, t, values, target, progress_bar=False)
            residual = float(jnp.max(jnp.abs(updated - values)))
            values, t = updated, target
            if bar is not None:
                bar.set_postfix_str(f"max|dV| {residual:.4f}")
                bar.update(1)
            if residual <= tolerance:
                return values, -t, residual
    finally:
        if bar is not None:
            bar.close()
    raise NotConvergedError(
        f"{label}: max |dV| over the last {CONVERGENCE_WINDOW_S} s of game time is {residual:.4g} > "
        f"{tolerance} after {MAX_CONVERGENCE_S} s; nothing was cached"
    )


def check_horizon(t_hj: float) -> float:
    """``t_hj`` as a float, or ``ValueError`` unless it is a finite number of seconds > 0."""
    try:
        value = float(t_hj)
    except (TypeError, ValueError):
        raise ValueError(f"t_hj must be a number of seconds, got {t_hj!r}") from None
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"t_hj must be a finite number of seconds > 0, got {t_hj!r}")
    return value


def _progress_bar(total: int, desc: str):
    import tqdm

    return tqdm.tqdm(total=total, desc=desc, unit="step", ascii=True, leave=True)
