"""The native CPU kernel of the value-function queries: build, cache, load and call.

``shield/multilinear.cc`` is the interpolant of :class:`~shield.value_function.ValueFunction`
for its fully packed layout, written as an XLA FFI custom call: one pass per query over a
contiguous row of ``2^d`` corners, value and gradient folded together. It is several times
faster on a CPU than what XLA makes of the same interpolant in ``jax.numpy``
(docs/value_functions.md, "Native kernel").

It is compiled on first use with the system's C++ compiler (``$CXX``, else ``c++``, ``g++``
or ``clang++``) against the FFI headers that ship with jaxlib, into the value-function cache
directory (:func:`shield.cache.cache_directory`), keyed by the source, the jaxlib version, the
compiler flags and the CPU's feature flags; the write is atomic, and a cached library that does
not load is built again. If there is no compiler, the build fails, or
``$DUALSHIELD_NATIVE=0``, :func:`available` is ``False`` with a warning (once) that says why,
and every query uses the pure-JAX interpolant: the results agree to float32 rounding.

Queries (:func:`value`, :func:`value_and_grad`) take relative states of any batch shape, work
under ``jit`` and ``vmap`` (a vmapped table falls back to the pure-JAX path for that call), and
:func:`value` is differentiable in ``x`` (its derivative is the kernel's exact gradient);
:func:`relative_value` takes EV–HV pairs of world states and transforms them in the kernel.

The library also has two plain C functions for the safety filter's control loop, called
through ctypes so that a call costs no XLA dispatch: :class:`FilterTerms` (the filter's
constraint terms on the kernel's interpolant) and :class:`SmallQP` (``shield/small_qp.cc``, the
exact small-QP step of :mod:`shield.small_qp`).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax import Array

if TYPE_CHECKING:  # the value-function module imports this one
    from shield.value_function import ValueFunction

# the interpolant and the filter's terms; the filter's exact small-QP step
SOURCES = (Path(__file__).with_name("multilinear.cc"), Path(__file__).with_name("small_qp.cc"))
# -march=native: the kernel's block loops are vectorised for this CPU; the library's cache
# key carries the CPU's feature flags, so a cache shared between machines keeps one per CPU.
FLAGS = ("-O3", "-march=native", "-std=c++17", "-shared", "-fPIC", "-pthread")
_TARGETS = {
    "value": "dualshield_multilinear_value",
    "value_and_grad": "dualshield_multilinear_value_and_grad",
    "relative_value": "dualshield_multilinear_relative_value",
}
_SYMBOLS = {
    "value": "MultilinearValue",
    "value_and_grad": "MultilinearValueAndGrad",
    "relative_value": "MultilinearRelativeValue",
}
ENV_SWITCH = "DUALSHIELD_NATIVE"  # "0" turns the kernel off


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
    from shield.cache import cache_directory  # lazy: the cache module pulls in the games' constants
    import jaxlib

    digest = hashlib.sha256(
        b"".join(source.read_bytes() for source in SOURCES) + jaxlib.__version__.encode() + " ".join(FLAGS).encode() + _cpu_signature().encode()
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
    command = [compiler, *FLAGS, "-isystem", jax.ffi.include_dir(), *map(str, SOURCES), "-o", tmp]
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
    corrupt file) is deleted and built again.

    Raises:
        NativeKernelUnavailable: it cannot be built, or the fresh build does not load either.
    """
    path = build(cache_dir)
    try:
        return ctypes.CDLL(str(path))
    except OSError:
        path.unlink(missing_ok=True)
    try:
        return ctypes.CDLL(str(build(cache_dir)))
    except OSError as error:
        raise NativeKernelUnavailable(f"the freshly built {path} does not load: {error}") from error


@functools.lru_cache(maxsize=1)
def _load() -> tuple[ctypes.CDLL | None, str | None]:
    """Build, load and register the kernel once per process: ``(library, None)`` if it works,
    else ``(None, why not)``."""
    if os.environ.get(ENV_SWITCH, "1") == "0":
        return None, f"${ENV_SWITCH}=0"
    try:
        library = open_library()
        for kind, target in _TARGETS.items():
            jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(getattr(library, _SYMBOLS[kind])), platform="cpu")
    except (NativeKernelUnavailable, OSError, AttributeError) as error:
        return None, str(error)
    return library, None


def available() -> bool:
    """Whether the native kernel is built and registered (builds it on the first call)."""
    reason = _load()[1]
    if reason is not None:
        _warn_once(reason)
    return reason is None


def unavailable_reason() -> str | None:
    """Why the native kernel is off (``None`` if it is available)."""
    return _load()[1]


def _c_function(name: str, argtypes: list[Any], restype: Any) -> Any:
    """The plain C function ``name`` of the process's loaded library, typed for ctypes.

    Raises:
        NativeKernelUnavailable: the library is off (see :func:`unavailable_reason`).
    """
    library, reason = _load()
    if library is None:
        raise NativeKernelUnavailable(f"the native library is off: {reason}")
    function = getattr(library, name)
    function.argtypes, function.restype = argtypes, restype
    return function


@functools.lru_cache(maxsize=1)
def _warn_once(reason: str) -> None:
    warnings.warn(
        f"the native value-function kernel is off ({reason}); queries use the pure-JAX interpolant",
        RuntimeWarning,
        stacklevel=3,
    )


def supports(vf: "ValueFunction") -> bool:
    """Whether the kernel handles ``vf``'s layout (fully packed, float32, at most 6 axes)."""
    return vf.packed_axes == vf.ndim and 1 <= vf.ndim <= 6 and vf.table.dtype == jnp.float32


def _attributes(vf: "ValueFunction") -> dict[str, np.ndarray]:
    from shield.value_function import POSITION_AXES

    return {
        "shape": np.asarray(vf.shape, np.int64),
        "lo": np.asarray(vf.lo, np.float32),
        # 1/spacing rounded to float32 once, as the pure-JAX path's constant
        "inv_spacing": np.asarray([1.0 / s for s in vf.spacing], np.float32),
        "periodic": np.asarray(vf.periodic, np.int64),
        "position": np.asarray([i in POSITION_AXES for i in range(vf.ndim)], np.int64),
    }


def _call(kind: str, vf: "ValueFunction", table: Array, x: Array) -> Any:
    """The custom call on a flat batch: ``x (n, d)`` -> ``value (n,)`` [and ``grad (n, d)``]."""
    n, d = x.shape
    out = [jax.ShapeDtypeStruct((n,), jnp.float32)]
    if kind == "value_and_grad":
        out.append(jax.ShapeDtypeStruct((n, d), jnp.float32))
    call = jax.ffi.ffi_call(_TARGETS[kind], tuple(out))
    return call(table, x, **_attributes(vf))


def _batched(kind: str, vf: "ValueFunction") -> Callable[[Array, Array], Any]:
    """``f(table, x (..., d))`` on the kernel, with a vmap rule: batched states are one bigger
    batch; a batched table (one per vmapped element) takes ``vf``'s pure-JAX path."""

    def by_jax(table: Array, x: Array) -> Any:
        same_layout = vf.replace_table(table)
        return same_layout._value_by_jax(x) if kind == "value" else same_layout._value_and_grad_by_jax(x)

    @jax.custom_batching.custom_vmap
    def f(table: Array, x: Array) -> Any:
        batch = x.shape[:-1]
        out = _call(kind, vf, table, x.reshape(-1, vf.ndim))
        if kind == "value":
            return out[0].reshape(batch)
        return out[0].reshape(batch), out[1].reshape(batch + (vf.ndim,))

    @f.def_vmap
    def rule(axis_size: int, in_batched: list[bool], table: Array, x: Array) -> tuple[Any, Any]:
        table_batched, x_batched = in_batched
        if table_batched:
            out = jax.vmap(by_jax, in_axes=(0, 0 if x_batched else None))(table, x)
        else:
            out = f(table, x if x_batched else jnp.broadcast_to(x, (axis_size,) + x.shape))
        batched = True if kind == "value" else (True, True)
        return out, batched

    return f


def value(vf: "ValueFunction", x: Array) -> Array:
    """``V (...)`` at ``x (..., d)`` by the kernel (differentiable in ``x``)."""
    kernel_value, kernel_value_and_grad = _batched("value", vf), _batched("value_and_grad", vf)

    @jax.custom_jvp
    def v(table: Array, s: Array) -> Array:
        return kernel_value(table, s)

    @v.defjvp
    def v_jvp(primals: tuple[Array, Array], tangents: tuple[Array, Array]) -> tuple[Array, Array]:
        table, s = primals
        _, s_dot = tangents
        val, grad = kernel_value_and_grad(table, s)
        # the table is data, not a parameter: its tangent is not propagated
        return val, jnp.sum(grad * s_dot, axis=-1)

    return v(vf.table, jnp.asarray(x, jnp.float32))


def value_and_grad(vf: "ValueFunction", x: Array) -> tuple[Array, Array]:
    """``(V (...), ∂V/∂x (..., d))`` at ``x (..., d)`` by the kernel."""
    return _batched("value_and_grad", vf)(vf.table, jnp.asarray(x, jnp.float32))


def relative_value(vf: "ValueFunction", ego: Array, other: Array) -> Array:
    """``V (B)`` of the EV–HV relative state of ``other`` seen from ``ego``, by the kernel: the
    same as ``vf.value(relative_state(ego, other)[..., :d])`` for the 4D (fixed HV speed) or 5D
    EV–HV game, with the transform done in the kernel instead of an XLA array of relative states.

    ``ego (B, 4)``; ``other`` broadcasts against it, and is passed as it is when its batch shape
    is a suffix of ``B`` (the planner's HVs, one state per time step, against every sample's
    states at those steps), else broadcast to ``B`` first. Differentiable (by the pure-JAX path).
    """
    from shield.relative import relative_state

    ego, other = jnp.asarray(ego, jnp.float32), jnp.asarray(other, jnp.float32)
    batch = jnp.broadcast_shapes(ego.shape[:-1], other.shape[:-1])
    ego = jnp.broadcast_to(ego, batch + (4,))
    suffix = other.shape[:-1]
    if other.ndim - 1 > len(batch) or batch[len(batch) - len(suffix):] != suffix:
        other = jnp.broadcast_to(other, batch + (4,))

    def by_jax(table: Array, e: Array, o: Array) -> Array:
        return vf.replace_table(table)._value_by_jax(relative_state(e, o)[..., : vf.ndim])

    @jax.custom_batching.custom_vmap
    def kernel(table: Array, e: Array, o: Array) -> Array:
        heading = e[..., 2].reshape(-1)
        trig = jnp.stack([jnp.cos(heading), jnp.sin(heading)], axis=-1)
        call = jax.ffi.ffi_call(_TARGETS["relative_value"], jax.ShapeDtypeStruct((heading.shape[0],), jnp.float32))
        return call(table, e.reshape(-1, 4), trig, o.reshape(-1, 4), **_attributes(vf)).reshape(e.shape[:-1])

    @kernel.def_vmap
    def rule(axis_size: int, in_batched: list[bool], table: Array, e: Array, o: Array) -> tuple[Array, bool]:
        table_batched, e_batched, o_batched = in_batched
        if table_batched or o_batched:
            axes = (0 if table_batched else None, 0 if e_batched else None, 0 if o_batched else None)
            return jax.vmap(by_jax, in_axes=axes)(table, e, o), True
        return kernel(table, e, o), True  # a vmapped ego is a bigger batch; o stays its suffix

    @jax.custom_jvp
    def v(table: Array, e: Array, o: Array) -> Array:
        return kernel(table, e, o)

    @v.defjvp
    def v_jvp(primals: tuple[Array, Array, Array], tangents: tuple[Array, Array, Array]) -> tuple[Array, Array]:
        table, e, o = primals
        _, e_dot, o_dot = tangents
        return v(table, e, o), jax.jvp(lambda e_, o_: by_jax(table, e_, o_), (e, o), (e_dot, o_dot))[1]

    return v(vf.table, ego, other)


# -- the shield's constraint terms, called without XLA ---------------------------------------


class _CLattice(ctypes.Structure):
    """``DualshieldLattice`` of multilinear.cc: one value function's table and lattice."""

    _fields_ = [
        ("table", ctypes.c_void_p),
        ("rows", ctypes.c_int64),
        ("cols", ctypes.c_int64),
        ("dims", ctypes.c_int64),
        ("shape", ctypes.c_int64 * 6),
        ("lo", ctypes.c_float * 6),
        ("inv_spacing", ctypes.c_float * 6),
        ("periodic", ctypes.c_int64 * 6),
        ("position", ctypes.c_int64 * 6),
    ]


def _c_lattice(vf: "ValueFunction") -> tuple[_CLattice, np.ndarray]:
    """The ctypes lattice of ``vf`` and the host array it points into (keep it alive)."""
    table = np.asarray(vf.table)  # a view of the CPU buffer, not a copy
    if table.dtype != np.float32 or not table.flags.c_contiguous:
        table = np.ascontiguousarray(table, dtype=np.float32)
    attributes = _attributes(vf)
    lattice = _CLattice(table.ctypes.data, table.shape[0], table.shape[1], vf.ndim)
    for name, values in attributes.items():
        getattr(lattice, name)[: vf.ndim] = values.tolist()
    return lattice, table


class FilterTerms:
    """The safety filter's constraint terms on the kernel, called from Python without XLA.

    ``terms(ego (4,), hvs (M, 4), posts (P, 2), n_nearest) -> (M + n_nearest, 5)``: float64
    rows ``[V, L_GA V (2), L_f0 V + min_{u_h} L_GB V · u_h, index]``, HVs first, then the
    ``n_nearest`` posts nearest the EV, as :func:`shield.filter._constraint_terms` computes
    them in JAX (they agree to float32 rounding). Build with :func:`filter_terms`.

    One XLA dispatch costs more than the whole computation for a handful of constraints, so a
    control loop's call goes to the C function directly (ctypes). Its inputs and output pass
    through buffers allocated once; a lock makes concurrent calls safe.
    """

    def __init__(self, hv_vf: "ValueFunction", post_vf: "ValueFunction", hv_low: Any, hv_high: Any) -> None:
        pointer = ctypes.c_void_p
        self._function = _c_function(
            "dualshield_filter_terms",
            [pointer, pointer, pointer, pointer, pointer, ctypes.c_int64, pointer, ctypes.c_int64, ctypes.c_int64, pointer],
            ctypes.c_char_p,
        )
        # the lattices point into the tables and the box: they live as long as this object
        (self._hv, self._hv_table), (self._post, self._post_table) = _c_lattice(hv_vf), _c_lattice(post_vf)
        self._box = np.concatenate([np.asarray(hv_low, float), np.asarray(hv_high, float)])
        self._constants = (ctypes.addressof(self._hv), ctypes.addressof(self._post), self._box.ctypes.data)
        self._lock = threading.Lock()
        self._grow(4 + 4 * 8 + 2 * 64, 16)  # room for 8 HVs and 64 posts; grown on demand

    def _grow(self, size: int, rows: int) -> None:
        self._in, self._out = np.empty(size), np.empty((rows, 5))
        # taking an array's address costs microseconds: once per buffer, not per call
        self._in_at, self._out_at = self._in.ctypes.data, self._out.ctypes.data

    def __call__(self, ego: np.ndarray, hvs: np.ndarray, posts: np.ndarray, n_nearest: int) -> np.ndarray:
        n_hv, n_posts = hvs.shape[0], posts.shape[0]
        hvs_at, posts_at = 4, 4 + 4 * n_hv
        size, rows = posts_at + 2 * n_posts, n_hv + n_nearest
        with self._lock:
            if size > self._in.size or rows > self._out.shape[0]:
                self._grow(2 * size, 2 * rows)
            self._in[:4] = ego
            self._in[hvs_at:posts_at] = hvs.reshape(-1)
            self._in[posts_at:size] = posts.reshape(-1)
            base = self._in_at
            error = self._function(*self._constants, base, base + 8 * hvs_at, n_hv, base + 8 * posts_at,
                                   n_posts, n_nearest, self._out_at)
            if error is not None:
                raise ValueError(error.decode())
            return self._out[:rows].copy()


def filter_terms(hv_vf: "ValueFunction", post_vf: "ValueFunction", hv_low: Any,
                 hv_high: Any) -> FilterTerms | None:
    """The filter's :class:`FilterTerms` for the 5D EV–HV and 3D EV–post games and the HV control
    box ``hv_low``/``hv_high`` (2,), or ``None`` when the kernel is off or does not cover either
    value function (the filter then uses its jitted JAX function)."""
    if not (hv_vf._native() and post_vf._native()) or (hv_vf.ndim, post_vf.ndim) != (5, 3):
        return None
    return FilterTerms(hv_vf, post_vf, hv_low, hv_high)


class SmallQP:
    """The exact minimiser of ``min ½ zᵀ diag(h) z + qᵀ z`` s.t. ``A z ≥ b`` (n ≤ 4, m ≤ 32) by
    active sets in C (``shield/small_qp.cc``, the twin of :mod:`shield.small_qp`): the hint
    first, then every set of at most ``n`` rows. Build with :func:`small_qp_solver`.

    ``solver(h (n,), q (n,), a (m, n), b (m,), hint) -> (z (n,), how)`` with ``how`` ``"kkt"``
    (the hint was the active set) or ``"enumeration"``, or ``None`` if no set passes the KKT
    check. Its buffers are allocated once; a lock makes concurrent calls safe.
    """

    MAX_VARS, MAX_ROWS = 4, 32

    def __init__(self) -> None:
        pointer = ctypes.c_void_p
        self._function = _c_function(
            "dualshield_small_qp",
            [ctypes.c_int, ctypes.c_int, pointer, pointer, pointer, pointer, pointer, ctypes.c_int, pointer],
            ctypes.c_int,
        )
        n, m = self.MAX_VARS, self.MAX_ROWS
        self._h, self._q, self._z = np.zeros(n), np.zeros(n), np.zeros(n)
        self._a, self._b = np.zeros(m * n), np.zeros(m)  # a: row-major (m, n)
        self._hint = np.zeros(n, np.int32)
        # taking an array's address costs microseconds: once per buffer, not per call
        self._at = {name: getattr(self, f"_{name}").ctypes.data for name in ("h", "q", "z", "a", "b", "hint")}
        self._lock = threading.Lock()

    def __call__(self, h: np.ndarray, q: np.ndarray, a: np.ndarray, b: np.ndarray,
                 hint: Sequence[int] = ()) -> tuple[np.ndarray, str] | None:
        m, n = a.shape
        if not (1 <= n <= self.MAX_VARS and m <= self.MAX_ROWS):
            raise ValueError(f"the native small QP takes n <= {self.MAX_VARS} and m <= {self.MAX_ROWS}, got {(m, n)}")
        at = self._at
        with self._lock:
            self._h[:n], self._q[:n], self._a[: m * n], self._b[:m] = h, q, a.reshape(-1), b
            usable = len(hint) <= n  # a longer hint cannot be an active set: skip to the enumeration
            if usable:
                self._hint[: len(hint)] = hint
            found = self._function(n, m, at["h"], at["q"], at["a"], at["b"], at["hint"],
                                   len(hint) if usable else n + 1, at["z"])
            if found <= 0:
                return None
            return self._z[:n].copy(), ("kkt" if found == 1 else "enumeration")


@functools.lru_cache(maxsize=1)
def small_qp_solver() -> SmallQP | None:
    """The process's :class:`SmallQP`, or ``None`` when the native library is off."""
    return SmallQP() if available() else None
