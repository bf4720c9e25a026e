"""The benchmark's results on disk: one CSV row per finished trial plus a JSON sidecar.

A tuning sweep (``dualshield tune``) writes the same file with one more column per tuned
parameter, ``param.<name>``, holding the setting's value as canonical text
(:meth:`planners.tunables.Tunable.format`); its rows are keyed by
``(planner, config, trial, *parameter values)``.

Rows are appended by one writer, one whole line per ``write`` followed by ``fsync``, so an
interrupted run loses at most the trials that were running; a torn last line is dropped when
the file is read back. Rows arrive in the order trials finish, so readers key them by
``(planner, config, trial)``, never by position. One writer per directory is enforced by
:func:`locked`. The sidecar records versions and settings; a rerun into the same
directory with different settings is refused instead of mixing two experiments (adding a
planner to an experiment is allowed).
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import io
import itertools
import json
import os
import platform
import tempfile
from collections.abc import Iterator
from importlib import metadata
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from dualshield.metrics import TrialMetrics
from dualshield.trials import Trial

RESULTS_FILE = "trials.csv"
SIDECAR_FILE = "run.json"
LOCK_FILE = ".lock"
TRIAL_COLUMNS = ("planner", "config", "trial", "seed", "suite", "hv_modes", "hv_speeds", "hv_x")
METRIC_COLUMNS = tuple(TrialMetrics.__dataclass_fields__)
COLUMNS = TRIAL_COLUMNS + METRIC_COLUMNS + ("wall_time_s",)
_BOOLEAN = {"success", "collision"}
_INTEGER = {"config", "trial", "seed", "steps"}
_TEXT = {"planner", "suite", "hv_modes", "hv_speeds", "hv_x", "collided_with"}
PARAMETER_PREFIX = "param."  # columns of tuned parameters: text, read back as written


# dualshield explain's classes of a non-success (dualshield.explain), one row each in EXPLAIN_FILE
CLASSES = ("collision", "no_certified_turn", "missed_turn", "other")
EXPLAIN_FILE = "explain.csv"
EXPLAIN_COLUMNS = ("planner", "config", "trial", "seed", "class", "earliest_start_s", "wait", "reason")


def parameter_column(name: str) -> str:
    """The results-file column of tuned parameter ``name``."""
    return f"{PARAMETER_PREFIX}{name}"


class ResultsLockedError(OSError):
    """Another process holds the results directory's lock."""


@contextlib.contextmanager
def locked(directory: Path) -> Iterator[None]:
    """Hold the lock of results ``directory`` (created if missing) for the ``with`` block.

    ``flock`` on ``directory/.lock``, kept open for the block: the kernel releases it when the
    file is closed or the process dies, however it dies, so a killed run leaves no stale lock
    (the file itself stays; it holds the holder's pid, for the message). Benchmark workers do
    not inherit it, Python's files being close-on-exec, so orphaned workers do not hold it.

    Raises:
        ResultsLockedError: another process holds the lock.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    with open(directory / LOCK_FILE, "a+", encoding="utf-8") as handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "unknown"
            raise ResultsLockedError(
                f"{directory} is in use by another benchmark (pid {holder}); wait for it to end or use another --out"
            ) from None
        handle.truncate(0)
        handle.write(f"{os.getpid()}\n")
        handle.flush()
        yield


def package_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in ("dualshield-uturn", "highway-env", "gymnasium", "jax", "hj-reachability", "piqp", "casadi", "numpy"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def write_sidecar(directory: Path, settings: Mapping[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    """Write the sidecar and return the settings it now holds.

    A rerun into a directory with other settings is refused, with one exception: planners
    may be added to an experiment, because every planner's trials are the same and
    independent of the others (``dualshield.trials``). The recorded planner list is then the
    union, in the order the planners were first run.
    """
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / SIDECAR_FILE
    settings = json.loads(json.dumps(dict(settings)))
    if path.exists():
        previous = json.loads(path.read_text()).get("settings", {})
        if _without_planners(previous) != _without_planners(settings):
            raise ValueError(
                f"{directory} holds results of a run with other settings "
                f"({previous}); use another --out or the same settings"
            )
        if "planners" in settings:
            known = list(previous.get("planners", []))
            settings["planners"] = known + [name for name in settings["planners"] if name not in known]
    _atomic_write_text(path, json.dumps({"settings": settings, "versions": package_versions(), **extra}, indent=2))
    return settings


def _without_planners(settings: Mapping[str, Any]) -> dict[str, Any]:
    return {key: value for key, value in settings.items() if key != "planners"}


def read_sidecar(directory: Path) -> dict[str, Any]:
    return json.loads((Path(directory) / SIDECAR_FILE).read_text())


def trial_row(trial: Trial, hv_modes: Iterable[str], metrics: TrialMetrics, wall_time_s: float) -> dict[str, Any]:
    return {
        "planner": trial.planner,
        "config": trial.config,
        "trial": trial.trial,
        "seed": trial.seed,
        "suite": trial.suite,
        "hv_modes": "|".join(hv_modes),
        "hv_speeds": "|".join(f"{v:.6g}" for v in trial.hv_speeds),
        "hv_x": "|".join(f"{x:.6g}" for x in trial.hv_x),
        **metrics.as_dict(),
        "wall_time_s": wall_time_s,
    }


class ResultsFile:
    """Append-only CSV of finished trials in ``directory``; ``parameters`` names the tuned
    parameters whose columns follow the benchmark's (none for ``dualshield bench``)."""

    def __init__(self, directory: Path, parameters: Sequence[str] = ()) -> None:
        self.path = Path(directory) / RESULTS_FILE
        self.parameter_columns = tuple(parameter_column(name) for name in parameters)
        self.columns = COLUMNS + self.parameter_columns

    def read(self) -> list[dict[str, Any]]:
        """Every complete row, typed; a torn last line (an interrupted write) is dropped."""
        if not self.path.exists():
            return []
        text = self.path.read_text()
        lines = text.splitlines(keepends=True)
        if lines and not lines[-1].endswith("\n"):
            lines = lines[:-1]
        reader = csv.DictReader(io.StringIO("".join(lines)))
        if reader.fieldnames is not None and tuple(reader.fieldnames) != self.columns:
            raise ValueError(f"{self.path} has columns {reader.fieldnames}, expected {list(self.columns)}")
        rows = []
        for number, raw in enumerate(reader, start=2):
            if None in raw or any(value is None for value in raw.values()):
                raise ValueError(f"{self.path}, line {number}: wrong number of fields")
            rows.append({key: _parse(key, value) for key, value in raw.items()})
        return rows

    def finished_keys(self) -> set[tuple[Any, ...]]:
        """``(planner, config, trial, *parameter values)`` of every finished row."""
        keys = ("planner", "config", "trial", *self.parameter_columns)
        return {tuple(row[key] for key in keys) for row in self.read()}

    def append(self, row: Mapping[str, Any]) -> None:
        self._drop_torn_tail()
        new_file = not self.path.exists() or self.path.stat().st_size == 0
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=self.columns, lineterminator="\n")
        if new_file:
            writer.writeheader()
        writer.writerow({key: _format(row[key]) for key in self.columns})
        with open(self.path, "a", encoding="utf-8") as handle:
            handle.write(buffer.getvalue())
            handle.flush()
            os.fsync(handle.fileno())

    def _drop_torn_tail(self) -> None:
        if not self.path.exists():
            return
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            _atomic_write_text(self.path, data[: data.rfind(b"\n") + 1].decode("utf-8"))


def _format(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)
    return str(value)


def _parse(key: str, value: str) -> Any:
    if key.startswith(PARAMETER_PREFIX):
        return value
    if key in _TEXT:
        return (value or None) if key == "collided_with" else value
    if key in _BOOLEAN:
        if value not in ("True", "False"):
            raise ValueError(f"column {key!r} holds {value!r}, expected True or False")
        return value == "True"
    if key in _INTEGER:
        return int(value)
    return float(value)


def _atomic_write_text(path: Path, text: str) -> None:
    path = Path(path)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, "w", encoding="utf-8") as stream:
            stream.write(text)
            stream.flush()
            os.fsync(stream.fileno())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


Setting = tuple[tuple[str, str], ...]  # a tuning setting: (parameter, canonical text) pairs


def setting_label(setting: Setting) -> str:
    """``"gamma=5.0 temperature=0.1"``; ``"defaults"`` for the empty setting."""
    return " ".join(f"{name}={text}" for name, text in setting) or "defaults"


def sweep_groups(out: Path) -> tuple[dict[str, Any], list[tuple[str, list[dict[str, Any]]]]]:
    """A sweep's recorded settings and its finished rows per setting, in the sweep's order:
    ``(settings, [(setting label, rows), ...])``, from the results file and sidecar in ``out``."""
    out = Path(out)
    try:
        settings = read_sidecar(out)["settings"]
    except FileNotFoundError:
        raise ValueError(f"no tuning results in {out}") from None
    if settings.get("command") != "tune":
        raise ValueError(f"{out} holds a benchmark, not a tuning sweep (dualshield bench --table-only)")
    parameters: dict[str, list[str]] = settings["parameters"]
    rows = ResultsFile(out, list(parameters)).read()
    if not rows:
        raise ValueError(f"no finished trials in {out}")
    grouped: dict[tuple[str, ...], list[dict[str, Any]]] = {}
    for row in rows:
        grouped.setdefault(tuple(row[parameter_column(name)] for name in parameters), []).append(row)
    order = itertools.product(*parameters.values())
    return settings, [(setting_label(tuple(zip(parameters, key))), grouped[key]) for key in order if key in grouped]


def read_explanations(out: Path) -> list[dict[str, Any]]:
    """The rows of ``out/explain.csv`` (none if absent)."""
    path = Path(out) / EXPLAIN_FILE
    if not path.exists():
        return []
    with path.open(newline="") as handle:
        return [row | {"config": int(row["config"]), "trial": int(row["trial"]), "seed": int(row["seed"])}
                for row in csv.DictReader(handle) if row.get("class")]


def count_classes(explanations: Any) -> dict[str, int]:
    """``{class: count}`` over explanation rows, every class of :data:`CLASSES` present."""
    counts = dict.fromkeys(CLASSES, 0)
    for row in explanations:
        counts[row["class"]] += 1
    return counts


def explanation_summary(counts: Mapping[str, int]) -> str:
    """One line of the counts, for the table."""
    return ("Non-successes: " + ", ".join(f"{counts[c]} {c.replace('_', ' ')}" for c in CLASSES)
            + " (dualshield explain)")
