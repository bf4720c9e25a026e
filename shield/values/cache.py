"""On-disk cache of precomputed value lattices: metadata, checksum, validation, atomic writes.

Directory: :func:`shield.values.paths.cache_directory` (the ``cache_dir`` argument, else
``$DUALSHIELD_CACHE_DIR``, else ``$XDG_CACHE_HOME/dualshield``, else ``~/.cache/dualshield``).

One ``.npz`` file per (game, preset, failure set, control boxes, …). It holds the lattice
``values`` (float32), the ``metadata`` as JSON (format version, game, grid shape and bounds,
periodic axes, failure set, ``T_HJ``, both control boxes, solver accuracy — the *key* — plus
informational fields such as the compute time) and a SHA-256 ``checksum`` over both. Loading
validates everything against the expected key; a truncated, corrupted or mismatched file
raises :class:`CacheError` naming the file and the reason (:func:`load_or_compute` then
recomputes it, or re-raises with ``on_corrupt="raise"``). Writes go to a temporary file in the
same directory, are fsync-ed and renamed over the target, so an interrupted write never leaves
a half file under the final name.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import io
import json
import os
import tempfile
import warnings
import zipfile
from pathlib import Path
from typing import Any, Callable

import numpy as np

from highway_uturn.constants import EV_CONTROL_BOX, HV_CONTROL_BOX, ControlBox
from shield.values.failure import FAILURE_SETS
from shield.values.games import DEFAULT_GAME, GAMES, check_game
from shield.values.grids import GameGrid, GridPreset
from shield.values.lane import DEFAULT_BAND
from shield.values.paths import cache_directory
from shield.values.value_function import SafetyValueFunctions, ValueFunction

FORMAT_VERSION = 2  # bump whenever the file layout or the solve itself changes (2: speed-limited games)
# Above this size the 5D corner table packs fewer axes (docs/value_functions.md).
TABLE_BUDGET_BYTES = 2 * 1024**3


class CacheError(RuntimeError):
    """A cache file that must not be used (missing, truncated, corrupted or mismatched)."""


def cache_key(
    game: str,
    grid: GameGrid,
    failure: str,
    t_hj: float | None,
    ev_box: ControlBox = EV_CONTROL_BOX,
    hv_box: ControlBox = HV_CONTROL_BOX,
    solver: str = "hj",
) -> dict[str, Any]:
    """The metadata that must match for a cached lattice to be used (``t_hj=None``: solved to
    convergence, whose tolerance and, for the lane game, lane band join the key).

    ``solver="discrete"`` (the lane game, converged, only): the one-hold dynamic programme of
    :mod:`shield.values.discrete`, whose control and disturbance sets, hold ``DT`` and tolerance join
    the key as ``"solver"`` (the hj solver's keys have no such entry, so their files stay valid).
    """
    from shield.values.precompute import CONVERGENCE_TOL, CONVERGENCE_WINDOW_S, GAMES

    if game not in GAMES:
        raise ValueError(f"unknown game {game!r}; choose one of {GAMES}")
    check_solver(game, solver, t_hj)
    if failure not in FAILURE_SETS:
        raise ValueError(f"unknown failure set {failure!r}; choose one of {FAILURE_SETS}")
    key = {
        "format_version": FORMAT_VERSION,
        "game": game,
        "grid": grid.to_dict(),
        "failure": failure,
        "t_hj": None if t_hj is None else float(t_hj),
        "ev_box": [float(b) for b in ev_box],
        "hv_box": [float(b) for b in hv_box] if game != "post" else None,
        "accuracy": grid.accuracy,
        "dtype": "float32",
    }
    if solver == "discrete":
        from shield.values.discrete import key_fields

        key["solver"] = key_fields()
    elif t_hj is None:
        key["convergence"] = {"tolerance": CONVERGENCE_TOL, "window_s": CONVERGENCE_WINDOW_S}
    if game == "lane":
        key["lane_band"] = {"offset": DEFAULT_BAND.offset, "heading": DEFAULT_BAND.heading,
                            "circle_reach": DEFAULT_BAND.circle_reach}
    return key


def check_solver(game: str, solver: str, t_hj: float | None = None) -> None:
    """``ValueError`` unless ``solver`` is one of :data:`shield.values.precompute.SOLVERS` and, for
    ``"discrete"``, the game is the (converged, horizon-free) lane game."""
    from shield.values.precompute import SOLVERS

    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; choose one of {SOLVERS}")
    if solver == "discrete" and (game != "lane" or t_hj is not None):
        raise ValueError(f"the discrete solver solves the converged lane game only; got game {game!r}, t_hj {t_hj!r}")


def _canonical(data: Any) -> str:
    return json.dumps(data, sort_keys=True, separators=(",", ":"))


def _checksum(metadata_json: str, values: np.ndarray) -> str:
    digest = hashlib.sha256(metadata_json.encode())
    digest.update(np.ascontiguousarray(values).tobytes())
    return digest.hexdigest()


def cache_path(key: dict[str, Any], name: str, cache_dir: str | os.PathLike | None = None) -> Path:
    """File of ``key``: ``<dir>/<game>-<name>-<failure>-<hash of key>.npz``."""
    digest = hashlib.sha256(_canonical(key).encode()).hexdigest()[:16]
    return cache_directory(cache_dir) / f"{key['game']}-{name}-{key['failure']}-{digest}.npz"


def save(path: str | os.PathLike, values: np.ndarray, key: dict[str, Any], info: dict[str, Any]) -> Path:
    """Write ``values`` with ``key`` and ``info`` metadata to ``path`` atomically."""
    path = Path(path)
    values = np.ascontiguousarray(values, dtype=np.float32)
    metadata_json = _canonical({"key": key, "info": info})
    buffer = io.BytesIO()
    np.savez(buffer, values=values, metadata=np.array(metadata_json), checksum=np.array(_checksum(metadata_json, values)))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(buffer.getbuffer())
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes it private; a cache is shareable
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def load(path: str | os.PathLike, key: dict[str, Any]) -> tuple[np.ndarray, dict[str, Any]]:
    """Read and validate a cache file against ``key``; returns ``(values, metadata)``.

    Raises:
        CacheError: the file is missing, unreadable, truncated, corrupted or for other settings.
    """
    path = Path(path)
    if not path.is_file():
        raise CacheError(f"cache file {path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as archive:
            names = set(archive.files)
            if names != {"values", "metadata", "checksum"}:
                raise CacheError(f"cache file {path} has entries {sorted(names)}, not values/metadata/checksum")
            values = archive["values"]
            metadata_json = str(archive["metadata"][()])
            checksum = str(archive["checksum"][()])
    except CacheError:
        raise
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as error:
        raise CacheError(f"cache file {path} is unreadable (truncated or corrupted?): {error}") from error
    if _checksum(metadata_json, values) != checksum:
        raise CacheError(f"cache file {path} fails its checksum: corrupted")
    try:
        metadata = json.loads(metadata_json)
        stored_key = metadata["key"]
    except (ValueError, KeyError, TypeError) as error:
        raise CacheError(f"cache file {path} has malformed metadata: {error}") from error
    if stored_key != json.loads(_canonical(key)):
        differ = sorted(k for k in set(stored_key) | set(key) if stored_key.get(k) != json.loads(_canonical(key)).get(k))
        raise CacheError(f"cache file {path} was computed for other settings (differ: {differ})")
    shape = tuple(key["grid"]["shape"])
    if values.dtype != np.float32 or values.shape != shape:
        raise CacheError(f"cache file {path} holds {values.dtype} {values.shape}, expected float32 {shape}")
    if not np.all(np.isfinite(values)):
        raise CacheError(f"cache file {path} holds non-finite values")
    return values, metadata


def default_packed_axes(grid: GameGrid, budget_bytes: int = TABLE_BUDGET_BYTES) -> int:
    """``grid.ndim`` (one row of all corners per query) if that table (``2^d`` × the lattice,
    float32) fits ``budget_bytes``, else 0 (the lattice itself, one fused gather): partial
    packings measured slower than both (docs/value_functions.md)."""
    return grid.ndim if grid.size * 4 * 2**grid.ndim <= budget_bytes else 0


def load_or_compute(
    game: str,
    preset: str | GridPreset = "default",
    failure: str = "footprint",
    cache_dir: str | os.PathLike | None = None,
    progress: bool = True,
    ev_box: ControlBox = EV_CONTROL_BOX,
    hv_box: ControlBox = HV_CONTROL_BOX,
    on_corrupt: str = "recompute",
    force: bool = False,
    packed_axes: int | None = None,
    t_hj: float | None = None,
    converged: bool = False,
    solver: str = "hj",
) -> ValueFunction:
    """The :class:`~shield.values.value_function.ValueFunction` of ``game`` (``"hv"``, ``"post"`` or
    ``"lane"``) on ``preset``.

    Loaded from the cache when a valid file exists (unless ``force``); otherwise solved with
    hj-reachability and written to the cache first. ``on_corrupt``: ``"recompute"`` (warn and
    recompute) or ``"raise"`` (raise :class:`CacheError`). ``t_hj``: the game's horizon in s
    (default: the paper's ``T_HJ = 1``); ``converged``: solve to convergence instead (no
    horizon; the lane game always is). ``solver``: ``"hj"`` (hj-reachability) or, for the lane
    game, ``"discrete"`` (:mod:`shield.values.discrete`, the one-hold dynamic programme). Each setting
    is cached on its own; nothing is cached unless a converged solve converged.
    """
    from shield.values.precompute import GAMES, T_HJ, check_horizon, solve  # lazy: pulls in hj-reachability

    if game not in GAMES:
        raise ValueError(f"unknown game {game!r}; choose one of {GAMES}")
    converged = converged or game == "lane"
    if converged and t_hj is not None:
        raise ValueError(f"a converged {game!r} game has no horizon; got t_hj={t_hj!r}")
    t_hj = None if converged else (T_HJ if t_hj is None else check_horizon(t_hj))
    check_solver(game, solver, t_hj)

    if on_corrupt not in ("recompute", "raise"):
        raise ValueError(f"on_corrupt must be 'recompute' or 'raise', got {on_corrupt!r}")
    preset = GridPreset.from_name(preset) if isinstance(preset, str) else preset
    grid = getattr(preset, game)
    key = _key(game, grid, failure, t_hj, ev_box, hv_box, solver)

    def compute() -> tuple[np.ndarray, dict[str, Any]]:
        if solver == "discrete":
            from shield.values import discrete

            result = discrete.solve(grid, progress=progress)  # raises NotConvergedError: nothing cached
            return result.values, discrete_info(result, preset.name)
        result = solve(game, grid, failure, ev_box, hv_box, t_hj, progress=progress)
        info = _info(result.seconds, preset.name)
        if converged:
            info.update(converged_after_s=result.game_seconds, residual=result.residual)
        return result.values, info

    values, metadata = load_or_solve(cache_path(key, preset.name, cache_dir), key, compute, force, on_corrupt)
    k = default_packed_axes(grid) if packed_axes is None else packed_axes
    return ValueFunction.from_lattice(values, grid, metadata, packed_axes=k)


def _key(game: str, grid: GameGrid, failure: str, t_hj: float | None, ev_box: ControlBox, hv_box: ControlBox,
         solver: str) -> dict[str, Any]:
    if solver == "discrete" and (tuple(ev_box) != tuple(EV_CONTROL_BOX) or tuple(hv_box) != tuple(HV_CONTROL_BOX)):
        raise ValueError("the discrete lane game is built for the scenario's control boxes only")
    if solver == "discrete" and failure != "footprint":
        raise ValueError(f"the lane game has the footprint failure set only, got {failure!r}")
    return cache_key(game, grid, failure, t_hj, ev_box, hv_box, solver)


def value_function_files(preset: str = "default", game: str = DEFAULT_GAME, t_hj: float | None = None,
                         failure: str = "footprint", cache_dir: str | os.PathLike | None = None) -> list[Path]:
    """The cache files that :func:`load_value_functions` with these arguments reads (the EV–HV
    game's, then the post game's), whether or not they exist yet: what to copy to a machine
    that should not solve them again."""
    from shield.values.precompute import T_HJ, check_horizon

    check_setting(game, t_hj)
    grids = GridPreset.from_name(preset)
    paths = []
    for name, solver, converged in ((GAMES[game].hv, GAMES[game].solver, GAMES[game].converged),
                                    ("post", "hj", GAMES[game].converged)):
        converged = converged or name == "lane"
        horizon = None if converged else (T_HJ if t_hj is None else check_horizon(t_hj))
        key = _key(name, getattr(grids, name), failure, horizon, EV_CONTROL_BOX, HV_CONTROL_BOX, solver)
        paths.append(cache_path(key, grids.name, cache_dir))
    return paths


def load_or_solve(path: Path, key: dict[str, Any], compute: Callable[[], tuple[np.ndarray, dict[str, Any]]],
                  force: bool = False, on_corrupt: str = "recompute") -> tuple[np.ndarray, dict[str, Any]]:
    """``(values, metadata)`` of the cache file ``path`` if it holds a valid lattice for ``key``
    (unless ``force``); else ``compute() -> (values, info)``, written to ``path`` first (nothing
    is written if it raises). A corrupt or mismatched file is reported with a warning and
    computed again (``on_corrupt="raise"``: :class:`CacheError`). ``metadata`` is the key and
    the info in one flat dict, with the file's ``path``."""
    values = metadata = None
    if path.exists() and not force:
        try:
            values, metadata = load(path, key)
        except CacheError as error:
            if on_corrupt == "raise":
                raise
            warnings.warn(f"{error}; recomputing it", RuntimeWarning, stacklevel=3)
    if values is None:
        values, info = compute()
        save(path, values, key, info)
        metadata = {"key": key, "info": info}
    return values, dict(metadata["key"], **metadata["info"], path=str(path))


def discrete_info(result: Any, preset_name: str) -> dict[str, Any]:
    """The cache file's info of a :func:`shield.values.discrete.solve` result on ``preset_name``."""
    info = _info(result.seconds, preset_name)
    info.update(converged_after_s=round(result.game_seconds, 3), iterations=result.iterations, residual=result.residual)
    return info


def check_setting(game: str, t_hj: float | None) -> None:
    """``ValueError`` unless ``game`` is one of :data:`shield.values.games.GAMES` and ``t_hj`` (the paper
    game's horizon) is not given for a converged game, which has none."""
    check_game(game)
    if GAMES[game].converged and t_hj is not None:
        raise ValueError(f"the {game} game is solved to convergence and has no horizon (t_hj, --t-hj); got {t_hj!r} "
                         "(the paper's game has one: game='paper', --game paper)")


def load_value_functions(
    preset: str | GridPreset = "default",
    failure: str = "footprint",
    cache_dir: str | os.PathLike | None = None,
    progress: bool = True,
    t_hj: float | None = None,
    game: str = DEFAULT_GAME,
    solver: str | None = None,
) -> SafetyValueFunctions:
    """Load both value functions of ``preset`` (a name or a :class:`GridPreset`) from the cache,
    computing and caching them first if absent (a corrupt or mismatched file is reported with a
    warning and recomputed, never used).

    Args:
        preset: grid preset.
        failure: ``"footprint"`` or ``"point"`` (the paper's games only).
        cache_dir: cache directory (default: :func:`shield.values.paths.cache_directory`).
        progress: show the solver's progress bars.
        t_hj: the paper games' horizon in s (default: the paper's 1 s); not for ``"lane"``.
        game: a game of :data:`shield.values.games.GAMES` (``"paper"``, ``"lane"``).
        solver: how the EV–HV game is solved: ``"hj"`` (hj-reachability) or, for ``"lane"``,
            ``"discrete"`` (:mod:`shield.values.discrete`); ``None``: the game's default
            (:attr:`shield.values.games.Game.solver`). The post game is always hj's.
    """
    check_setting(game, t_hj)
    solver = GAMES[game].solver if solver is None else solver
    hv, converged = GAMES[game].hv, GAMES[game].converged
    check_solver(hv, solver, None if converged else t_hj)
    options = dict(cache_dir=cache_dir, progress=progress, t_hj=t_hj, converged=converged)
    return SafetyValueFunctions(
        hv=load_or_compute(hv, preset, failure, solver=solver, **options),
        post=load_or_compute("post", preset, failure, **options),
    )


def _info(seconds: float, preset_name: str) -> dict[str, Any]:
    import hj_reachability
    import jax

    return {
        "preset": preset_name,
        "compute_seconds": round(float(seconds), 2),
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "hj_reachability": getattr(hj_reachability, "__version__", "unknown"),
        "jax": jax.__version__,
    }
