"""Precompute the HJ value functions with hj-reachability: backward reachable tube to ``T_HJ``.

``V(x_r) = max_EV min_HV min_{τ∈[0,T_HJ]} l(x_r(τ))`` is obtained by integrating the HJ PDE
backward from ``V(·, T_HJ) = l`` to ``t = 0`` with the Hamiltonian clipped by
``hj.solver.backwards_reachable_tube`` (values only decrease), so ``V ≤ l``, ``V ≥ 0`` is safe
and ``V ≤ 0`` is the backward reachable tube. Accuracy is the grid's ``accuracy`` level.

The solve runs in chunks of :data:`CHUNK_S` seconds of game time, one jitted ``hj.step`` each,
so that a progress bar advances (and an interrupt loses at most one chunk of work, nothing
is written until the end).
"""

from __future__ import annotations

import time as _time
from dataclasses import dataclass

import hj_reachability as hj
import jax
import jax.numpy as jnp
import numpy as np

from highway_uturn.constants import EV_CONTROL_BOX, HV_CONTROL_BOX, ControlBox
from shield.dynamics import HvGameDynamics, PostGameDynamics
from shield.failure import hv_failure, post_failure
from shield.grids import GameGrid

T_HJ = 1.0  # s, the paper's time horizon of the reachability game (§IV-C)
CHUNK_S = 0.05  # s of game time per jitted hj.step call (progress granularity)
GAMES = ("hv", "post")


@dataclass(frozen=True)
class SolveResult:
    """Values ``(grid.shape)`` float32 on the lattice and the wall time of the solve (s)."""

    values: np.ndarray
    seconds: float


def failure_values(game: str, grid: GameGrid, failure: str) -> jax.Array:
    """``l`` on every node of ``grid`` for ``game`` (``"hv"`` or ``"post"``), float32."""
    states = _grid_states(grid)
    if game == "hv":
        return hv_failure(states, failure)
    if game == "post":
        return post_failure(states, failure)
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
    raise ValueError(f"unknown game {game!r}; choose one of {GAMES}")


def solve(
    game: str,
    grid: GameGrid,
    failure: str = "footprint",
    ev_box: ControlBox = EV_CONTROL_BOX,
    hv_box: ControlBox = HV_CONTROL_BOX,
    t_hj: float = T_HJ,
    progress: bool = True,
    stop_after_s: float | None = None,
) -> SolveResult:
    """Solve the backward reachable tube of ``game`` on ``grid`` to horizon ``t_hj`` (s).

    ``stop_after_s`` (game seconds) stops early — for measuring big grids; the result is then
    the tube to that horizon only.
    """
    t_hj = check_horizon(t_hj)
    start = _time.perf_counter()
    hj_grid = grid.to_hj()
    dynamics = make_dynamics(game, ev_box, hv_box)
    settings = hj.SolverSettings.with_accuracy(
        grid.accuracy, hamiltonian_postprocessor=hj.solver.backwards_reachable_tube
    )
    values = failure_values(game, grid, failure)
    horizon = t_hj if stop_after_s is None else min(t_hj, stop_after_s)
    n_chunks = max(1, int(np.ceil(horizon / CHUNK_S - 1e-9)))
    targets = -np.minimum(np.arange(1, n_chunks + 1) * CHUNK_S, horizon)
    bar = _progress_bar(n_chunks, f"HJ {game} {grid.shape} {grid.accuracy}") if progress else None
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
    out = np.asarray(values, dtype=np.float32)
    if not np.all(np.isfinite(out)):
        raise FloatingPointError(f"HJ solve of {game} on {grid.shape} produced non-finite values")
    return SolveResult(out, _time.perf_counter() - start)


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

    return tqdm.tqdm(total=total, desc=desc, unit="chunk", ascii=True, leave=True)
