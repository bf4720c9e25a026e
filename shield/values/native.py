"""A native CPU kernel of multilinear interpolation on a packed lattice: build, cache, load, call.

``shield/values/multilinear.cc`` interpolates a table that holds, per cell of a regular lattice, one
contiguous row of the cell's ``2^d`` corner values (first axis most significant), as an XLA
FFI custom call: states in, values (and gradients) out, one pass per query, value and gradient
folded together. It knows no game: what it needs of the lattice is a :class:`Lattice`, and the
caller brings the states in the lattice's coordinates (docs/value_functions.md, "Native kernel").

It is compiled on first use with the system's C++ compiler (``$CXX``, else ``c++``, ``g++``
or ``clang++``) against the FFI headers that ship with jaxlib, into the cache directory
(:func:`shield.values.paths.cache_directory`), keyed by the source, the jaxlib version, the compiler
flags and the CPU's feature flags; the write is atomic, and a cached library that does not load
is built again. If there is no compiler, the build fails, or ``$DUALSHIELD_NATIVE=0``,
:func:`available` is ``False`` with a warning (once) that says why.

Queries (:func:`value`, :func:`value_and_grad`) take states of any batch shape and work under
``jit``, ``vmap`` and (:func:`value`) ``grad`` in the states, whose derivative is the kernel's
gradient. A vmapped table (one per vmapped element) is beyond the kernel: that call goes to the
caller's pure-JAX ``reference``, which must compute the same function.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import math
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

from shield.values.paths import cache_directory

SOURCE = Path(__file__).with_name("multilinear.cc")
# -march=native: the kernel's block loops are vectorised for this CPU; the library's cache
# key carries the CPU's feature flags, so a cache shared between machines keeps one per CPU.
FLAGS = ("-O3", "-march=native", "-std=c++17", "-shared", "-fPIC", "-pthread")
_TARGETS = {"value": "dualshield_multilinear_value", "value_and_grad": "dualshield_multilinear_value_and_grad"}
_SYMBOLS = {"value": "MultilinearValue", "value_and_grad": "MultilinearValueAndGrad"}
ENV_SWITCH = "DUALSHIELD_NATIVE"  # "0" turns the kernel off
MAX_DIMS = 6  # the kernel's fold is instantiated for 1 to 6 axes

# ``reference(table, x (..., d)) -> (value (...), grad (..., d))``: the pure-JAX twin of the kernel
Reference = Callable[[Array, Array], tuple[Array, Array]]


class Lattice(NamedTuple):
    """What the kernel knows of a regular lattice, per axis (hashable: a static argument).

    ``shape``: nodes per axis; ``lo``: the first node (state units); ``inv_spacing``: 1 /
    node spacing (1 / state units); ``periodic``: the axis wraps, one more cell spanning the
    seam; ``position``: beyond the lattice on this (non-periodic) axis the query is clamped
    onto its edge and the whole gradient is 0. A non-periodic axis that is not a position is
    clamped with a zero gradient component on that axis only.
    """

    shape: tuple[int, ...]
    lo: tuple[float, ...]
    inv_spacing: tuple[float, ...]
    periodic: tuple[bool, ...]
    position: tuple[bool, ...]

    @property
    def ndim(self) -> int:
        return len(self.shape)

    def cells(self) -> int:
        """Cells of the lattice: the rows of its packed table."""
        return math.prod(n if p else n - 1 for n, p in zip(self.shape, self.periodic))


class NativeKernelUnavailable(RuntimeError):
    """The native kernel could not be built or loaded (the message says why)."""


def _compiler() -> str | None:
    for candidate in (os.environ.get("CXX"), "c++", "g++", "clang++"):
        if candidate and shutil.which(candidate):
            return candidate
    return None


def _cpu_signature() -> str:
    """The machine and its CPU feature flags (what ``-march=native`` compiles for)."""
    flags = ""
    try:
        with open("/proc/cpuinfo") as cpuinfo:
            flags = next((line for line in cpuinfo if line.startswith(("flags", "Features"))), "")
    except OSError:
        pass
    return f"{platform.machine()} {platform.processor()} {flags}"


def library_path(cache_dir: str | os.PathLike | None = None) -> Path:
    """Where the compiled kernel for this source, jaxlib and flag set lives."""
    import jaxlib

    digest = hashlib.sha256(
        SOURCE.read_bytes() + jaxlib.__version__.encode() + " ".join(FLAGS).encode() + _cpu_signature().encode()
    ).hexdigest()[:16]
    return cache_directory(cache_dir) / "native" / f"multilinear-{digest}.so"


def build(cache_dir: str | os.PathLike | None = None) -> Path:
    """Compile the kernel into the cache (if not there yet) and return the library's path.

    Raises:
        NativeKernelUnavailable: no C++ compiler, or the compilation failed.
    """
    path = library_path(cache_dir)
    if path.exists():
        return path
    compiler = _compiler()
    if compiler is None:
        raise NativeKernelUnavailable("no C++ compiler found (set $CXX, or install g++)")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    command = [compiler, *FLAGS, "-isystem", jax.ffi.include_dir(), str(SOURCE), "-o", tmp]
    try:
        result = subprocess.run(command, capture_output=True, text=True, timeout=300)
        if result.returncode != 0:
            raise NativeKernelUnavailable(f"{' '.join(command)} failed:\n{result.stderr[-2000:]}")
        os.chmod(tmp, 0o755)
        os.replace(tmp, path)  # atomic: a concurrent or interrupted build leaves no half library
    except (OSError, subprocess.TimeoutExpired) as error:
        raise NativeKernelUnavailable(f"{' '.join(command)} failed: {error}") from error
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def open_library(cache_dir: str | os.PathLike | None = None) -> ctypes.CDLL:
    """The compiled kernel, built first if needed; a cached library that does not load (a
    corrupt file) is deleted and built again, with a warning that names it.

    Raises:
        NativeKernelUnavailable: it cannot be built, or the fresh build does not load either.
    """
    path = build(cache_dir)
    try:
        return ctypes.CDLL(str(path))
    except OSError as error:
        reason = str(error).removeprefix(f"{path}: ")  # the loader's message starts with the path
        warnings.warn(f"the cached native kernel {path} does not load ({reason}); building it again",
                      RuntimeWarning, stacklevel=2)
        path.unlink(missing_ok=True)
    try:
        return ctypes.CDLL(str(build(cache_dir)))
    except OSError as error:
        raise NativeKernelUnavailable(f"the freshly built {path} does not load: {error}") from error


@functools.lru_cache(maxsize=1)
def _load() -> str | None:
    """Build, load and register the kernel once per process: ``None`` if it works, else why not."""
    if os.environ.get(ENV_SWITCH, "1") == "0":
        return f"${ENV_SWITCH}=0"
    try:
        library = open_library()
        for kind, target in _TARGETS.items():
            jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(getattr(library, _SYMBOLS[kind])), platform="cpu")
    except (NativeKernelUnavailable, OSError, AttributeError) as error:
        return str(error)
    return None


def available() -> bool:
    """Whether the native kernel is built and registered (builds it on the first call)."""
    reason = _load()
    if reason is not None:
        _warn_once(reason)
    return reason is None


def unavailable_reason() -> str | None:
    """Why the native kernel is off (``None`` if it is available)."""
    return _load()


@functools.lru_cache(maxsize=1)
def _warn_once(reason: str) -> None:
    warnings.warn(
        f"the native value-function kernel is off ({reason}); queries use the pure-JAX interpolant",
        RuntimeWarning,
        stacklevel=3,
    )


def supports(table: Array, lattice: Lattice) -> bool:
    """Whether the kernel reads ``table``: float32 ``(cells, 2^d)``, one row of corners per
    cell of ``lattice``, for 1 to :data:`MAX_DIMS` axes."""
    d = lattice.ndim
    return 1 <= d <= MAX_DIMS and table.dtype == jnp.float32 and tuple(table.shape) == (lattice.cells(), 2**d)


def _attributes(lattice: Lattice) -> dict[str, np.ndarray]:
    return {
        "shape": np.asarray(lattice.shape, np.int64),
        "lo": np.asarray(lattice.lo, np.float32),
        # rounded to float32 once, as the pure-JAX interpolant's weakly typed constant is
        "inv_spacing": np.asarray(lattice.inv_spacing, np.float32),
        "periodic": np.asarray(lattice.periodic, np.int64),
        "position": np.asarray(lattice.position, np.int64),
    }


def _call(kind: str, table: Array, x: Array, lattice: Lattice) -> list[Array]:
    """The custom call on a flat batch: ``x (n, d)`` -> ``[value (n,)]`` or ``[value, grad (n, d)]``."""
    n, d = x.shape
    out = [jax.ShapeDtypeStruct((n,), jnp.float32)]
    if kind == "value_and_grad":
        out.append(jax.ShapeDtypeStruct((n, d), jnp.float32))
    return jax.ffi.ffi_call(_TARGETS[kind], tuple(out))(table, x, **_attributes(lattice))


def _batched(kind: str, lattice: Lattice, reference: Reference) -> Callable[[Array, Array], Array | tuple[Array, Array]]:
    """``f(table, x (..., d))`` on the kernel, with a vmap rule: batched states are one bigger
    batch; a batched table goes to ``reference``."""
    d = lattice.ndim

    def by_reference(table: Array, x: Array) -> Array | tuple[Array, Array]:
        out = reference(table, x)
        return out[0] if kind == "value" else out

    @jax.custom_batching.custom_vmap
    def f(table: Array, x: Array) -> Array | tuple[Array, Array]:
        batch = x.shape[:-1]
        out = _call(kind, table, x.reshape(-1, d), lattice)
        if kind == "value":
            return out[0].reshape(batch)
        return out[0].reshape(batch), out[1].reshape(batch + (d,))

    @f.def_vmap
    def rule(axis_size: int, in_batched: list[bool], table: Array, x: Array) -> tuple[object, object]:
        table_batched, x_batched = in_batched
        if table_batched:
            out = jax.vmap(by_reference, in_axes=(0, 0 if x_batched else None))(table, x)
        else:
            out = f(table, x if x_batched else jnp.broadcast_to(x, (axis_size,) + x.shape))
        return out, (True if kind == "value" else (True, True))

    return f


def _states(x: Array, lattice: Lattice) -> Array:
    x = jnp.asarray(x, jnp.float32)
    if x.shape[-1:] != (lattice.ndim,):
        raise ValueError(f"states must have shape (..., {lattice.ndim}), got {x.shape}")
    return x


def value(table: Array, x: Array, lattice: Lattice, reference: Reference) -> Array:
    """``V (...)`` at states ``x (..., d)`` (float32, in the lattice's units) by the kernel;
    differentiable in ``x``, with the kernel's gradient as the derivative (the table's tangent
    is not propagated: it is data)."""
    kernel_value = _batched("value", lattice, reference)
    kernel_value_and_grad = _batched("value_and_grad", lattice, reference)

    @jax.custom_jvp
    def v(table: Array, s: Array) -> Array:
        return kernel_value(table, s)

    @v.defjvp
    def v_jvp(primals: tuple[Array, Array], tangents: tuple[Array, Array]) -> tuple[Array, Array]:
        table, s = primals
        _, s_dot = tangents
        val, grad = kernel_value_and_grad(table, s)
        return val, jnp.sum(grad * s_dot, axis=-1)

    return v(table, _states(x, lattice))


def value_and_grad(table: Array, x: Array, lattice: Lattice, reference: Reference) -> tuple[Array, Array]:
    """``(V (...), ∂V/∂x (..., d))`` at states ``x (..., d)`` by the kernel (value units per
    state unit)."""
    return _batched("value_and_grad", lattice, reference)(table, _states(x, lattice))
