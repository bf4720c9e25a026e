"""Grid presets of the HJ value functions: lattice, bounds and solver accuracy per game.

A :class:`GameGrid` is the lattice of one game (the 5D EV–HV game ``[px_r, py_r, φ_r, v, v_h]``,
the 5D lane game ``[s, y, ψ, v, v_h]`` or the 3D EV–post game ``[px_r, py_r, v]``); a
:class:`GridPreset` holds one of each under a name.
Positions in m, angles in rad (``φ_r`` periodic on ``[0, 2π)``, upper end point excluded),
speeds in m/s on ``[SPEED_MIN, SPEED_MAX]``. Accuracy is hj-reachability's
``SolverSettings.with_accuracy`` level: ``low`` (first order, RK1), ``medium`` (ENO2, RK2),
``high`` (WENO3, RK3), ``very_high`` (WENO5, RK3). Measurements per preset: docs/value_functions.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from highway_uturn.constants import SPEED_MAX, SPEED_MIN

ACCURACIES = ("low", "medium", "high", "very_high")
PRESET_NAMES = ("tiny", "default", "paper")
HV_PHI_AXIS = 2  # the periodic axis of the EV–HV game
# The lane game's gap s = x_ev − x_hv (m): it must hold the converged unsafe set, whose reach
# is the closing speed times the time the EV needs to leave the lane (docs/value_functions.md);
# beyond it, the edge's values answer (more distance is never less safe).
LANE_GAP_RANGE = (-8.0, 16.0)
# The EV's lateral position (m) in the HV lane's frame: from beyond the escapes below the lane
# (off the road, which the simulator allows: the EV's circles clear the band's below
# y ≈ −2) to beyond those above it, so that the lattice holds the whole converged boundary.
LANE_LATERAL_RANGE = (-4.0, 2.4)


@dataclass(frozen=True)
class GameGrid:
    """Lattice of one game: ``shape`` nodes over ``[lo, hi]`` per axis, ``periodic`` axes wrap.

    On a periodic axis the nodes are ``lo + k (hi − lo) / n``, ``k = 0..n−1`` (``hi`` excluded);
    on the others ``n`` nodes include both ends.
    """

    shape: tuple[int, ...]
    lo: tuple[float, ...]
    hi: tuple[float, ...]
    periodic: tuple[bool, ...]
    accuracy: str

    def __post_init__(self) -> None:
        d = len(self.shape)
        if not (len(self.lo) == len(self.hi) == len(self.periodic) == d):
            raise ValueError(f"GameGrid: shape, lo, hi, periodic must have one entry per axis, got {self}")
        if any(n < 2 for n in self.shape):
            raise ValueError(f"GameGrid: every axis needs at least 2 nodes, got shape {self.shape}")
        if any(h <= l for l, h in zip(self.lo, self.hi)):
            raise ValueError(f"GameGrid: need lo < hi on every axis, got lo={self.lo} hi={self.hi}")
        if self.accuracy not in ACCURACIES:
            raise ValueError(f"GameGrid: accuracy must be one of {ACCURACIES}, got {self.accuracy!r}")

    @classmethod
    def hv(cls, n_pos: int, n_phi: int, n_speed: int, half_width: float, accuracy: str) -> "GameGrid":
        """EV–HV lattice ``n_pos² × n_phi × n_speed²`` over ``[−w, w]² × [0, 2π) × [v_min, v_max]²``."""
        return cls(
            shape=(n_pos, n_pos, n_phi, n_speed, n_speed),
            lo=(-half_width, -half_width, 0.0, SPEED_MIN, SPEED_MIN),
            hi=(half_width, half_width, 2 * math.pi, SPEED_MAX, SPEED_MAX),
            periodic=(False, False, True, False, False),
            accuracy=accuracy,
        )

    @classmethod
    def lane(cls, n_gap: int, n_lateral: int, n_heading: int, n_speed: int, accuracy: str,
             gap: tuple[float, float] = LANE_GAP_RANGE,
             lateral: tuple[float, float] = LANE_LATERAL_RANGE) -> "GameGrid":
        """Lane-game lattice ``n_gap × n_lateral × n_heading × n_speed²`` over
        ``gap × lateral × [0, 2π) × [v_min, v_max]²`` (:mod:`shield.values.lane`)."""
        return cls(
            shape=(n_gap, n_lateral, n_heading, n_speed, n_speed),
            lo=(gap[0], lateral[0], 0.0, SPEED_MIN, SPEED_MIN),
            hi=(gap[1], lateral[1], 2 * math.pi, SPEED_MAX, SPEED_MAX),
            periodic=(False, False, True, False, False),
            accuracy=accuracy,
        )

    @classmethod
    def post(cls, n_pos: int, n_speed: int, half_width: float, accuracy: str) -> "GameGrid":
        """EV–post lattice ``n_pos² × n_speed`` over ``[−w, w]² × [v_min, v_max]``."""
        return cls(
            shape=(n_pos, n_pos, n_speed),
            lo=(-half_width, -half_width, SPEED_MIN),
            hi=(half_width, half_width, SPEED_MAX),
            periodic=(False, False, False),
            accuracy=accuracy,
        )

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    @property
    def spacings(self) -> tuple[float, ...]:
        """Node spacing per axis (same units as the axis)."""
        return tuple(
            (h - l) / (n if p else n - 1) for n, l, h, p in zip(self.shape, self.lo, self.hi, self.periodic)
        )

    def coordinates(self) -> tuple[np.ndarray, ...]:
        """Node coordinates per axis (float64)."""
        return tuple(l + s * np.arange(n) for n, l, s in zip(self.shape, self.lo, self.spacings))

    def to_hj(self) -> Any:
        """The equivalent ``hj_reachability.Grid`` (imported lazily: it is heavy)."""
        import hj_reachability as hj
        import jax.numpy as jnp

        periodic_dims = tuple(i for i, p in enumerate(self.periodic) if p)
        return hj.Grid.from_lattice_parameters_and_boundary_conditions(
            hj.sets.Box(jnp.array(self.lo), jnp.array(self.hi)), self.shape, periodic_dims=periodic_dims
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "shape": list(self.shape),
            "lo": list(self.lo),
            "hi": list(self.hi),
            "periodic": list(self.periodic),
            "accuracy": self.accuracy,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "GameGrid":
        return cls(
            shape=tuple(int(n) for n in data["shape"]),
            lo=tuple(float(x) for x in data["lo"]),
            hi=tuple(float(x) for x in data["hi"]),
            periodic=tuple(bool(p) for p in data["periodic"]),
            accuracy=str(data["accuracy"]),
        )


@dataclass(frozen=True)
class GridPreset:
    """Named lattices: ``hv`` (5D EV–HV game), ``post`` (3D EV–post game) and ``lane`` (5D lane
    game)."""

    name: str
    hv: GameGrid
    post: GameGrid
    lane: GameGrid

    @classmethod
    def tiny(cls) -> "GridPreset":
        """For tests: seconds to compute. Coarse (0.42 m, 2π/16, 1 m) over a ±5 m window."""
        return cls("tiny", GameGrid.hv(25, 16, 5, 5.0, "medium"), GameGrid.post(25, 5, 5.0, "high"),
                   GameGrid.lane(25, 17, 12, 5, "low"))

    @classmethod
    def default(cls) -> "GridPreset":
        """The built-in default: the paper's ±8 m window, about 3 min on a 2-core CPU.

        0.4 m × 2π/24 × 0.67 m/s; first order in space and time (anything finer or of higher
        order exceeds the 3-minute budget here, docs/value_functions.md).
        """
        return cls("default", GameGrid.hv(41, 24, 7, 8.0, "low"), GameGrid.post(81, 9, 8.0, "high"),
                   GameGrid.lane(49, 33, 24, 7, "low"))

    @classmethod
    def paper(cls) -> "GridPreset":
        """The paper's lattice ``100 × 100 × 64 × 8 × 8`` over ``[−8, 8]² × [0, 2π) × [0, 4]²``
        (the paper has no lane game: its lattice is the default's)."""
        return cls("paper", GameGrid.hv(100, 64, 8, 8.0, "low"), GameGrid.post(100, 8, 8.0, "high"),
                   GameGrid.lane(49, 33, 24, 7, "low"))

    @classmethod
    def from_name(cls, name: str) -> "GridPreset":
        """The preset called ``name`` (one of :data:`PRESET_NAMES`)."""
        if name not in PRESET_NAMES:
            raise ValueError(f"unknown grid preset {name!r}; choose one of {PRESET_NAMES}")
        return getattr(cls, name)()
