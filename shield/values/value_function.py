"""Query API of the HJ value functions: batched, jittable ``V`` and ``∇V`` of relative states.

A :class:`ValueFunction` is the multilinear interpolant of the precomputed lattice values of
one game (5D EV–HV ``[px_r, py_r, φ_r, v, v_h]`` or 3D EV–post ``[px_r, py_r, v]``, see
:mod:`shield.values.relative`). It is a frozen dataclass registered as a JAX pytree (arrays are
leaves, lattice parameters and metadata are static), so it can be passed to or closed over by
``jit``/``vmap``-ed functions.

Semantics of a query ``x (..., d)``:

- ``φ_r`` is periodic (any real angle is accepted).
- Speeds are clamped to the grid's ``[0, 4]`` m/s; the gradient's speed component is 0 where
  the speed was clamped (it is the derivative of the clamped interpolant).
- Positions outside the grid's square (``|px_r|`` or ``|py_r|`` beyond the half width) are far
  for ``T_HJ``: the answer is the value at the nearest point of the grid's edge (position
  clamped onto the square, same ``φ_r`` and speeds) with a zero gradient: finite, continuous
  across the edge, no extra memory access, and lower than the true value wherever moving the
  other vehicle away makes it safer (a heuristic lower bound: near 4 m/s head-on even the ±8 m
  edge is not safe for 1 s, and its values say so). Never NaN for finite input.
- Gradients are the exact derivative of the multilinear interpolant, computed from the same
  ``2^d`` corners in the same pass as the value (units: value units per state unit).

Speed comes from the memory layout (measured in docs/value_functions.md): the lattice is
repacked into a table whose rows hold, contiguously, the ``2^k`` corner values of a cell of the
last ``k`` axes (``packed_axes``); one query gathers ``2^(d−k)`` contiguous rows in one fused
gather. ``k = d`` (one 128-byte row per 5D query) is fastest and costs ``2^d`` × the lattice's
memory; smaller ``k`` trades speed for memory.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from shield.values import native
from shield.values.grids import GameGrid
from shield.values.games import hv_game
from shield.values.relative import post_relative_state

POSITION_AXES = (0, 1)  # out-of-grid on these axes means "far": clamp and zero gradient
KERNELS = ("auto", "native", "jax")  # which code answers a ValueFunction's queries


def _cell_count(n_nodes: int, periodic: bool) -> int:
    """Cells of an axis of ``n_nodes``: a periodic axis has one more, spanning the seam."""
    return n_nodes if periodic else n_nodes - 1


def build_table(values: Any, periodic: tuple[bool, ...], packed_axes: int, xp: Any = np) -> Any:
    """Repack lattice ``values`` into rows of the ``2^k`` corners of the trailing ``k`` axes.

    Returns ``(n_lead_nodes · n_trailing_cells, 2^k)``: row ``lead_flat · n_tc + cell_flat``
    holds the corners (first trailing axis most significant) of trailing cell ``cell_flat`` at
    leading node ``lead_flat``. Periodic trailing axes wrap (their last cell spans the seam).
    ``xp``: ``numpy`` (at load time: slices, light on memory) or ``jax.numpy`` (inside
    ``jit``, for sections: one gather, see :func:`_build_table_by_gather`).
    """
    values = xp.asarray(values)
    d = values.ndim
    if not 0 <= packed_axes <= d:
        raise ValueError(f"packed_axes must be in [0, {d}], got {packed_axes}")
    if xp is jnp:
        return _build_table_by_gather(values, periodic, packed_axes)
    lead = d - packed_axes
    padded = values
    for axis in range(lead, d):
        if periodic[axis]:
            padded = np.concatenate([padded, np.take(padded, [0], axis=axis)], axis=axis)
    cells = [padded.shape[a] - 1 for a in range(lead, d)]
    columns = []
    for corner in range(2**packed_axes):
        bits = [(corner >> (packed_axes - 1 - j)) & 1 for j in range(packed_axes)]
        index = (slice(None),) * lead + tuple(slice(b, b + m) for b, m in zip(bits, cells))
        columns.append(padded[index].reshape(-1))
    return np.stack(columns, axis=-1)


def _build_table_by_gather(values: Array, periodic: tuple[bool, ...], packed_axes: int) -> Array:
    """:func:`build_table` under ``jit``: one gather from the flat lattice with iota indices,
    faster than slicing and stacking (benchmarks/bench_value_functions.py)."""
    d, lead = values.ndim, values.ndim - packed_axes
    shape = values.shape
    extent = tuple(shape[:lead]) + tuple(_cell_count(shape[i], periodic[i]) for i in range(lead, d))
    out_shape = extent + (2**packed_axes,)
    corner = jax.lax.broadcasted_iota(jnp.int32, out_shape, d)
    index = jnp.zeros(out_shape, jnp.int32)
    for i in range(d):
        node = jax.lax.broadcasted_iota(jnp.int32, out_shape, i)
        if i >= lead:  # trailing axis: the cell's lower or upper node, by the corner's bit
            node = node + ((corner >> (d - 1 - i)) & 1)
            if periodic[i]:
                node = jnp.where(node == shape[i], 0, node)
        index = index * shape[i] + node
    return jnp.take(values.reshape(-1), index.reshape(-1, 2**packed_axes), axis=0)


@partial(
    jax.tree_util.register_dataclass,
    data_fields=["table", "values"],
    meta_fields=["shape", "lo", "spacing", "periodic", "packed_axes", "metadata_json", "kernel", "game"],
)
@dataclass(frozen=True)
class ValueFunction:
    """Multilinear interpolant of one game's value lattice (see the module docstring).

    Fields: ``table (rows, 2^k)`` the repacked corners, ``values (shape)`` the lattice itself
    (float32; for inspection and plots); static: ``shape``, ``lo``, ``spacing`` (per axis),
    ``periodic`` flags, ``packed_axes = k``, the cache ``metadata_json`` and ``kernel``, which
    code answers queries: ``"auto"`` (the native CPU kernel of :mod:`shield.values.native` where it is
    built and the layout fully packed, else pure JAX), ``"native"`` (that kernel or an error) or
    ``"jax"`` (the pure-JAX interpolant). They agree to float32 rounding. ``game`` names the
    game the lattice solves (``"hv"``, ``"lane"`` or ``"post"``, :mod:`shield.values.games`): it
    decides how :meth:`value_between` maps world states to the game's coordinates.
    """

    table: Array
    values: Array
    shape: tuple[int, ...]
    lo: tuple[float, ...]
    spacing: tuple[float, ...]
    periodic: tuple[bool, ...]
    packed_axes: int
    metadata_json: str = field(default="{}")
    kernel: str = "auto"
    game: str = "hv"

    def __post_init__(self) -> None:
        if self.kernel not in KERNELS:
            raise ValueError(f"kernel must be one of {KERNELS}, got {self.kernel!r}")

    @classmethod
    def from_lattice(
        cls,
        values: np.ndarray,
        grid: GameGrid,
        metadata: dict[str, Any] | None = None,
        packed_axes: int | None = None,
        kernel: str = "auto",
    ) -> "ValueFunction":
        """Build from lattice ``values (grid.shape)``; ``packed_axes`` defaults to all axes."""
        values = np.asarray(values, dtype=np.float32)
        if values.shape != grid.shape:
            raise ValueError(f"values have shape {values.shape}, grid has {grid.shape}")
        if not np.all(np.isfinite(values)):
            raise ValueError("value lattice contains non-finite entries")
        k = grid.ndim if packed_axes is None else int(packed_axes)
        table = build_table(values, grid.periodic, k)
        return cls(
            table=jnp.asarray(table),
            values=jnp.asarray(values),
            shape=tuple(grid.shape),
            lo=tuple(float(x) for x in grid.lo),
            spacing=tuple(float(s) for s in grid.spacings),
            periodic=tuple(grid.periodic),
            packed_axes=k,
            metadata_json=json.dumps(metadata or {}, sort_keys=True),
            kernel=kernel,
            game=str((metadata or {}).get("game", "hv")),
        )

    @property
    def ndim(self) -> int:
        return len(self.shape)

    @property
    def metadata(self) -> dict[str, Any]:
        return json.loads(self.metadata_json)

    @property
    def grid(self) -> GameGrid:
        """The lattice this interpolant lives on."""
        hi = tuple(
            l + s * _cell_count(n, p) for l, s, n, p in zip(self.lo, self.spacing, self.shape, self.periodic)
        )
        return GameGrid(self.shape, self.lo, hi, self.periodic, self.metadata.get("accuracy", "low"))

    def with_packed_axes(self, packed_axes: int) -> "ValueFunction":
        """The same function with another memory layout (see the module docstring)."""
        table = build_table(np.asarray(self.values), self.periodic, packed_axes)
        return replace(self, table=jnp.asarray(table), packed_axes=int(packed_axes))

    def with_kernel(self, kernel: str) -> "ValueFunction":
        """The same function answered by another ``kernel`` (see the class docstring)."""
        return replace(self, kernel=kernel)

    def replace_table(self, table: Array) -> "ValueFunction":
        """The same lattice parameters over another ``table`` of the same layout."""
        return replace(self, table=table)

    def section(self, last: Array) -> "ValueFunction":
        """The interpolant with its last coordinate fixed to ``last`` (a scalar, clamped to the
        grid): a ``(d − 1)``-D :class:`ValueFunction` over the first ``d − 1`` axes.

        Exact — the interpolant is linear along each axis, so interpolating the lattice along
        the last axis first gives the same values — and jittable (``last`` may be traced). The
        DualShield planner fixes the HV's speed ``v_h`` this way once per planning step: its
        constant-velocity HVs keep their speed over the horizon, and a 4D query gathers 16
        corners instead of 32 (docs/value_functions.md, "Query throughput"). The last axis must
        not be periodic; its gradient is lost (only values are needed there).
        """
        axis = self.ndim - 1
        if self.periodic[axis] or self.ndim < 2:
            raise ValueError("section() fixes a non-periodic last axis of a function of >= 2 axes")
        n = self.shape[axis]
        p = jnp.clip((jnp.asarray(last, self.values.dtype) - self.lo[axis]) / self.spacing[axis], 0, n - 1)
        c = jnp.minimum(jnp.floor(p), n - 2)
        f = p - c
        c = c.astype(jnp.int32)
        lower = jax.lax.dynamic_index_in_dim(self.values, c, axis, keepdims=False)
        upper = jax.lax.dynamic_index_in_dim(self.values, c + 1, axis, keepdims=False)
        lattice = lower + f * (upper - lower)
        k = min(self.packed_axes, axis)
        table = build_table(lattice, self.periodic[:axis], k, xp=jnp)
        return ValueFunction(
            table, lattice, self.shape[:axis], self.lo[:axis], self.spacing[:axis],
            self.periodic[:axis], k, self.metadata_json, self.kernel, self.game,
        )

    # -- queries -----------------------------------------------------------------------

    def value(self, x: Array) -> Array:
        """``V (...)`` at relative states ``x (..., d)`` (jitted; inlines into callers' jit)."""
        return _value(self, x)

    def value_and_grad(self, x: Array) -> tuple[Array, Array]:
        """``(V (...), ∂V/∂x (..., d))`` at relative states ``x (..., d)``, one gather each."""
        return _value_and_grad(self, x)

    def _lattice(self) -> native.Lattice:
        """The lattice as the native kernel takes it (position axes: :data:`POSITION_AXES`)."""
        return native.Lattice(
            self.shape, self.lo, tuple(1.0 / s for s in self.spacing), self.periodic,
            tuple(i in POSITION_AXES for i in range(self.ndim)),
        )

    def _native(self, x: Array) -> bool:
        """Whether a query of ``x`` goes to the native kernel (checks the last axis of ``x`` first)."""
        if jnp.shape(x)[-1:] != (self.ndim,):
            raise ValueError(f"relative states must have shape (..., {self.ndim}), got {jnp.shape(x)}")
        if self.kernel == "jax":
            return False
        supported = native.supports(self.table, self._lattice())
        if self.kernel == "native":
            if not supported:
                raise ValueError(f"the native kernel needs the fully packed float32 layout, got packed_axes={self.packed_axes}")
            if not native.available():
                raise native.NativeKernelUnavailable(f"the native kernel is off: {native.unavailable_reason()}")
            return True
        return supported and native.available()

    def _reference(self, table: Array, x: Array) -> tuple[Array, Array]:
        """The pure-JAX ``value_and_grad`` over another ``table`` of this layout: the native
        kernel's fallback for a vmapped table."""
        return self.replace_table(table)._value_and_grad_by_jax(x)

    def _value(self, x: Array) -> Array:
        if self._native(x):
            return native.value(self.table, x, self._lattice(), self._reference)
        return self._value_by_jax(x)

    def _value_and_grad(self, x: Array) -> tuple[Array, Array]:
        if self._native(x):
            return native.value_and_grad(self.table, x, self._lattice(), self._reference)
        return self._value_and_grad_by_jax(x)

    def value_between(self, ego: Array, other: Array) -> Array:
        """``V (...)`` of the HV ``other (..., 4)`` against the EV ``ego (..., 4)`` (world states
        ``[px, py, θ, v]``, broadcast against each other), for a 5D EV–HV game or a 4D section of
        it at a fixed HV speed: ``value(state(ego, other)[..., :d])`` with the game's transform
        (:mod:`shield.values.games`), on either kernel (jitted: XLA writes the game states in one fused
        loop)."""
        return _value_between(self, ego, other)

    def _value_between(self, ego: Array, other: Array) -> Array:
        ego, other = jnp.asarray(ego), jnp.asarray(other)
        if ego.shape[-1:] != (4,) or other.shape[-1:] != (4,):
            raise ValueError(f"ego and other must be (..., 4) world states, got {ego.shape}, {other.shape}")
        if self.ndim not in (4, 5) or self.periodic[:3] != (False, False, True):
            raise ValueError(f"value_between needs the EV–HV game or a 4D section of it, got shape {self.shape}")
        return self._value(hv_game(self).state(ego, other)[..., : self.ndim])

    def _value_by_jax(self, x: Array) -> Array:
        corners, fractions, _, _ = self._corners(x)
        # Fold one axis at a time over a list of (...)-arrays: XLA fuses this into one loop
        # with unit-stride operands, faster than slicing the (..., 2^d) block.
        columns = [corners[..., j] for j in range(corners.shape[-1])]
        for f in fractions:
            half = len(columns) // 2
            columns = [a + f * (b - a) for a, b in zip(columns[:half], columns[half:])]
        return columns[0]

    def _value_and_grad_by_jax(self, x: Array) -> tuple[Array, Array]:
        corners, fractions, scales, outside = self._corners(x)
        columns = [corners[..., j] for j in range(corners.shape[-1])]
        partials: list[list[Array]] = []  # ∂/∂fraction_i, folded over the axes seen so far
        for f in fractions:
            half = len(columns) // 2
            partials = [[a + f * (b - a) for a, b in zip(p[:half], p[half:])] for p in partials]
            differences = [b - a for a, b in zip(columns[:half], columns[half:])]
            partials.append(differences)
            columns = [a + f * dv for a, dv in zip(columns[:half], differences)]
        grad = jnp.stack([p[0] for p in partials], axis=-1) * scales
        grad = jnp.where(outside[..., None], 0.0, grad)
        return columns[0], grad

    def _row_matrix(self, wrapping: list[int]) -> np.ndarray:
        """``(d + 1 + len(wrapping), 2^lead)`` int32: the table rows of a cell's ``2^lead``
        leading corners are ``[nodes, 1, wraps] @ matrix`` (first leading axis most significant).

        ``nodes`` are the cell's lower node per axis, ``wraps`` whether a periodic leading
        axis's upper node wraps to node 0. The rows come out of one integer ``dot``, which XLA
        does not fuse into the gather: on a CPU, index arithmetic fused into a gather is
        redone for every gathered scalar, and with several rows per query that made the
        lattice layout 1.9x and the 4- and 8-corner layouts 4-5x slower
        (docs/value_functions.md, "Query throughput").
        """
        d, lead = self.ndim, self.ndim - self.packed_axes
        cells = [_cell_count(self.shape[i], self.periodic[i]) for i in range(lead, d)]
        n_trailing_cells = int(np.prod(cells))
        strides = np.ones(d, dtype=np.int64)
        for i in range(d - 2, lead - 1, -1):  # trailing axes: mixed radix over their cells
            strides[i] = strides[i + 1] * cells[i + 1 - lead]
        for i in range(lead - 1, -1, -1):  # leading axes: over their nodes, times the cells
            strides[i] = (strides[i + 1] * self.shape[i + 1]) if i + 1 < lead else n_trailing_cells
        matrix = np.zeros((d + 1 + len(wrapping), 2**lead), dtype=np.int64)
        matrix[:d] = strides[:, None]
        for corner in range(2**lead):
            for i in range(lead):
                if (corner >> (lead - 1 - i)) & 1:  # upper node on leading axis i
                    matrix[d, corner] += strides[i]
                    if i in wrapping:
                        matrix[d + 1 + wrapping.index(i), corner] -= self.shape[i] * strides[i]
        if self.table.shape[0] >= 2**31:
            raise ValueError(f"a table of {self.table.shape[0]} rows is beyond int32 row indices")
        return matrix.astype(np.int32)

    def _corners(self, x: Array) -> tuple[Array, list[Array], Array, Array]:
        """Gather the ``2^d`` corners ``(..., 2^d)`` and the cell fractions of every axis.

        Also returns, per axis, ``scale = 1/spacing`` (0 where a speed was clamped) and the
        ``outside`` mask of positions beyond the grid.
        """
        x = jnp.asarray(x, dtype=self.table.dtype)
        d = self.ndim
        if x.shape[-1:] != (d,):
            raise ValueError(f"relative states must have shape (..., {d}), got {x.shape}")
        k = self.packed_axes
        lead = d - k
        wrapping = [i for i in range(lead) if self.periodic[i]]  # leading axes whose upper node wraps
        outside = jnp.zeros(x.shape[:-1], dtype=bool)
        fractions, scales, nodes = [], [], []
        for i in range(d):
            n, inv = self.shape[i], 1.0 / self.spacing[i]
            p = (x[..., i] - self.lo[i]) * inv
            scale = jnp.full(p.shape, inv, dtype=x.dtype)
            if self.periodic[i]:
                p = jnp.mod(p, n)
                c = jnp.clip(jnp.floor(p), 0, n - 1)
            else:
                inside = (p >= 0) & (p <= n - 1)
                p = jnp.clip(p, 0, n - 1)
                c = jnp.minimum(jnp.floor(p), n - 2)
                if i in POSITION_AXES:
                    outside = outside | ~inside
                else:
                    scale = jnp.where(inside, scale, 0.0)
            fractions.append(p - c)
            scales.append(scale)
            nodes.append(c.astype(jnp.int32))
        if lead == 0:
            # One row per query: fused index arithmetic was measured as fast as the dot below.
            rows = jnp.zeros(x.shape[:-1], dtype=jnp.int32)
            for i in range(d):
                rows = rows * _cell_count(self.shape[i], self.periodic[i]) + nodes[i]
            rows = rows[..., None]
        else:
            rows = jnp.dot(  # (..., 2^lead)
                jnp.stack(nodes + [jnp.ones_like(nodes[0])] + [nodes[i] == self.shape[i] - 1 for i in wrapping],
                          axis=-1).astype(jnp.int32),
                jnp.asarray(self._row_matrix(wrapping)),
                preferred_element_type=jnp.int32,
            )
        corners = jnp.take(self.table, rows, axis=0, mode="clip")  # (..., 2^lead, 2^k)
        corners = corners.reshape(x.shape[:-1] + (2**d,))
        return corners, fractions, jnp.stack(scales, axis=-1), outside


@jax.jit
def _value(vf: ValueFunction, x: Array) -> Array:
    return vf._value(x)


@jax.jit
def _value_and_grad(vf: ValueFunction, x: Array) -> tuple[Array, Array]:
    return vf._value_and_grad(x)


@jax.jit
def _value_between(vf: ValueFunction, ego: Array, other: Array) -> Array:
    return vf._value_between(ego, other)


@partial(jax.tree_util.register_dataclass, data_fields=["hv", "post"], meta_fields=[])
@dataclass(frozen=True)
class SafetyValueFunctions:
    """The two value functions of the shield: ``hv`` (5D EV–HV) and ``post`` (3D EV–post)."""

    hv: ValueFunction
    post: ValueFunction


class WorldValues(NamedTuple):
    """Values of a world state: ``hv (..., M)``, ``post (..., P)``, ``min (...)`` over all."""

    hv: Array
    post: Array
    min: Array


@jax.jit
def world_values(vfs: SafetyValueFunctions, ego: Array, hvs: Array, posts: Array) -> WorldValues:
    """HJ values of an EV state against every HV and every post, and their minimum.

    Args:
        vfs: the value functions.
        ego: ``(..., 4)`` EV states ``[px, py, θ, v]`` (m, m, rad, m/s).
        hvs: ``(M, 4)`` or ``(..., M, 4)`` HV states (broadcast against ``ego``'s batch).
        posts: ``(P, 2)`` post positions (m).

    Returns:
        :class:`WorldValues`; ``min`` is over the ``M + P`` values (needs ``M + P ≥ 1``).
    """
    ego, hvs, posts = _world_arrays("world_values", ego, hvs, posts)
    v_hv = vfs.hv.value_between(ego[..., None, :], hvs)
    return _with_minimum(v_hv, vfs.post.value(post_relative_state(ego[..., None, :], posts)))


def _world_arrays(caller: str, ego: Array, hvs: Array, posts: Array, extra: int = 0) -> tuple[Array, Array, Array]:
    """The arguments of the world-value queries as arrays, their shapes checked (``extra``:
    values the caller adds beyond the HVs and posts)."""
    ego, hvs, posts = jnp.asarray(ego), jnp.asarray(hvs), jnp.asarray(posts)
    if ego.shape[-1:] != (4,) or hvs.shape[-1:] != (4,) or hvs.ndim < 2 or posts.ndim != 2 or posts.shape[-1] != 2:
        raise ValueError(
            f"{caller} wants ego (..., 4), hvs (M, 4) or (..., M, 4), posts (P, 2); "
            f"got {ego.shape}, {hvs.shape}, {posts.shape}"
        )
    if hvs.shape[-2] + posts.shape[0] + extra == 0:
        raise ValueError(f"{caller} needs at least one HV or post")
    return ego, hvs, posts


def _with_minimum(v_hv: Array, v_post: Array) -> WorldValues:
    """``v_hv (..., M)`` and ``v_post (..., P)`` broadcast to one batch, and their minimum."""
    batch = jnp.broadcast_shapes(v_hv.shape[:-1], v_post.shape[:-1])
    v_hv = jnp.broadcast_to(v_hv, batch + v_hv.shape[-1:])
    v_post = jnp.broadcast_to(v_post, batch + v_post.shape[-1:])
    return WorldValues(v_hv, v_post, jnp.min(jnp.concatenate([v_hv, v_post], axis=-1), axis=-1))


@partial(jax.tree_util.register_dataclass, data_fields=["hv", "post", "post_field"], meta_fields=[])
@dataclass(frozen=True)
class FixedSpeedValueFunctions:
    """The value functions of one planning step, for HVs that keep their speeds: ``hv`` one 4D
    section of the EV–HV game per HV, at that HV's speed (:meth:`ValueFunction.section`);
    ``post`` the EV–post game, unchanged, for posts queried one by one; ``post_field``
    optionally the world-frame minimum over a fixed set of posts (:func:`shield.values.post_field.build_post_field`)."""

    hv: tuple[ValueFunction, ...]
    post: ValueFunction
    post_field: ValueFunction | None = None


def fix_hv_speeds(
    vfs: SafetyValueFunctions, hv_speeds: Array, post_field: ValueFunction | None = None
) -> FixedSpeedValueFunctions:
    """Sections of ``vfs.hv`` at each of ``hv_speeds (M,)`` (m/s), for
    :func:`fixed_speed_world_values`, with ``vfs.post`` and ``post_field`` passed through.
    Costs one pass over the lattice per HV."""
    hv_speeds = jnp.asarray(hv_speeds)
    if hv_speeds.ndim != 1:
        raise ValueError(f"hv_speeds must have shape (M,), got {hv_speeds.shape}")
    # Only the sections are jitted: a jitted function that returned the inputs it passes
    # through would copy them (the post field is tens of MiB, copied every planning step).
    return FixedSpeedValueFunctions(_hv_sections(vfs.hv, hv_speeds), vfs.post, post_field)


@jax.jit
def _hv_sections(hv: ValueFunction, hv_speeds: Array) -> tuple[ValueFunction, ...]:
    return tuple(hv.section(v) for v in hv_speeds)


@jax.jit
def fixed_speed_world_values(vfs: FixedSpeedValueFunctions, ego: Array, hvs: Array, posts: Array) -> WorldValues:
    """:func:`world_values` for HVs at the speeds ``vfs`` was fixed at (``hvs[..., m, 3]`` is
    not read): the same values, with 16 corners per EV–HV query instead of 32.

    Args as :func:`world_values`; ``hvs (..., M, 4)`` must have one row per section, and
    ``posts`` may be empty ``(0, 2)`` when ``vfs.post_field`` covers them. With a field,
    ``WorldValues.post`` has ``P + 1`` columns: the ``P`` posts, then the field's minimum.
    """
    field = vfs.post_field
    ego, hvs, posts = _world_arrays("fixed_speed_world_values", ego, hvs, posts, extra=int(field is not None))
    if hvs.shape[-2] != len(vfs.hv):
        raise ValueError(f"hvs has {hvs.shape[-2]} rows, the value functions were fixed for {len(vfs.hv)} HVs")
    # value_between per HV, but one transform for all of them: one XLA loop instead of M
    x_hv = hv_game(vfs.hv[0]).state(ego[..., None, :], hvs) if vfs.hv else None
    v_hv = [section.value(x_hv[..., m, : section.ndim]) for m, section in enumerate(vfs.hv)]
    v_hv = jnp.stack(v_hv, axis=-1) if v_hv else jnp.zeros(jnp.broadcast_shapes(ego.shape[:-1], hvs.shape[:-2]) + (0,))
    v_post = vfs.post.value(post_relative_state(ego[..., None, :], posts))
    if field is not None:
        v_post = jnp.concatenate([v_post, field.value(ego)[..., None]], axis=-1)
    return _with_minimum(v_hv, v_post)
