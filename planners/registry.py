"""Planners by name: ``make_planner("dualshield", grid="default", n_samples=200)``.

Each entry names a factory ``(**options) -> Planner`` and what the planner is made of, so
that callers (``dualshield run``, ``dualshield bench``) can pass the options every planner
shares without knowing each planner:

- ``grid``, ``game`` and ``t_hj``: the HJ grid preset, the game (``"paper"`` or ``"lane"``) and
  the paper game's horizon (s), forwarded only to planners that use the value functions;
- ``n_samples``: the sample count ``N_m``, forwarded only to sampling-based planners.

Every other option goes to the factory as is (an unknown one raises ``ValueError`` there).
Factories are ``"module:function"`` paths imported on first use, so building one planner
does not load the others' dependencies (CasADi, the value functions).

A planner's *tunable parameters* (:func:`tunable_parameters`) are, for a planner with presets
(DualShield: one :class:`planners.dualshield.DualShieldSettings` per game), the fields of the
game's preset; for the others they are read off the factory: the fields of the config
dataclasses it takes (``DiffusionConfig``, ``MPPIConfig``, ``NMPCConfig``, ``CostWeights``, ...)
and its plain keywords, by the rules and names of :mod:`planners.tunables`; the shared options
above are not among them.
``make_planner(name, params={"gamma": 5.0})`` builds the planner with those values and every
other at its default; :func:`parse_parameters` reads them from text (``dualshield tune``).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Mapping

from planners.base import Planner
from planners.tunables import Tunable, factory_arguments, settings_tunables, tunables_of

SHARED_OPTIONS = ("grid", "game", "t_hj", "n_samples")  # passed by make_planner where they apply


@dataclass(frozen=True)
class PlannerEntry:
    """How to build a planner and which shared options apply to it.

    ``presets``: for a planner whose settings are one preset per HJ game, ``"module:function"``
    (or the function) ``game -> settings``; its factory takes ``game`` and the settings' fields
    by name (:func:`planners.dualshield.make_dualshield`).
    """

    factory: str | Callable[..., Planner]
    uses_value_functions: bool = False
    samples: bool = False
    presets: str | Callable[[str | None], Any] | None = None


_REGISTRY: dict[str, PlannerEntry] = {
    "dualshield": PlannerEntry("planners.dualshield:make_dualshield", uses_value_functions=True, samples=True,
                               presets="planners.dualshield:preset"),
    "mbd": PlannerEntry("planners.mbd:make_mbd", samples=True),
    "dualguard_mppi": PlannerEntry(
        "planners.dualguard_mppi:make_dualguard_mppi", uses_value_functions=True, samples=True
    ),
    "nmpc": PlannerEntry("planners.nmpc:make_nmpc"),
    "scripted": PlannerEntry("planners.scripted:UTurnFeedbackController"),
}


def register(name: str, entry: PlannerEntry) -> None:
    """Add a planner under ``name``."""
    if not name or not isinstance(name, str):
        raise ValueError(f"planner name must be a non-empty string, got {name!r}")
    if name in _REGISTRY:
        raise ValueError(f"planner {name!r} is already registered")
    _REGISTRY[name] = entry


def planner_names() -> list[str]:
    """Registered planner names, sorted."""
    return sorted(_REGISTRY)


def check_planner_names(names: Iterable[str]) -> None:
    """Raise ``ValueError`` naming every unknown planner in ``names``."""
    unknown = [name for name in names if name not in _REGISTRY]
    if unknown:
        raise ValueError(f"unknown planner(s) {', '.join(map(repr, unknown))}; known: {', '.join(planner_names())}")


def uses_value_functions(name: str) -> bool:
    """Whether planner ``name`` reads the HJ value functions (so they must be built first)."""
    check_planner_names([name])
    return _REGISTRY[name].uses_value_functions


def tunables(name: str, game: str | None = None) -> dict[str, Tunable]:
    """The tunable parameters of planner ``name`` (built for HJ ``game``; ``None``: the default
    game) by name, sorted (:mod:`planners.tunables`), with the defaults that game's planner has."""
    check_planner_names([name])
    entry = _REGISTRY[name]
    if entry.presets is not None:
        found = settings_tunables(_imported(entry.presets)(game), skip=("game",))
    else:
        found = tunables_of(_imported(entry.factory), skip=SHARED_OPTIONS)
    return dict(sorted(found.items()))


def tunable_parameters(name: str, game: str | None = None) -> dict[str, Any]:
    """``{parameter: type}`` of planner ``name`` (``{"gamma": float, "n_warm": int | None, ...}``)."""
    return {key: tunable.type for key, tunable in tunables(name, game).items()}


def describe_tunables(name: str, game: str | None = None) -> str:
    """One line listing the tunable parameters of ``name`` with their types."""
    listing = ", ".join(f"{key} ({tunable.describe()})" for key, tunable in tunables(name, game).items())
    return f"tunable parameters of {name}: {listing or 'none'}"


def parse_parameters(name: str, texts: Mapping[str, str], game: str | None = None) -> dict[str, Any]:
    """``{parameter: value}`` from ``{parameter or its dotted path: text}``, keyed by the
    parameter names of :func:`tunables`, values parsed by each field's type.

    Raises:
        ValueError: one line naming an unknown parameter or a value of the wrong type, and
            listing the tunable parameters of ``name`` (:func:`describe_tunables`).
    """
    known = tunables(name, game)
    aliases = {tunable.dotted: key for key, tunable in known.items()}
    values: dict[str, Any] = {}
    for given, text in texts.items():
        key = given if given in known else aliases.get(given)
        if key is None:
            raise ValueError(f"unknown parameter {given!r} of planner {name!r}; {describe_tunables(name, game)}")
        if key in values:
            raise ValueError(f"parameter {key!r} of planner {name!r} given twice; {describe_tunables(name, game)}")
        try:
            values[key] = known[key].parse(text)
        except ValueError as wrong:
            raise ValueError(f"parameter {given!r} of planner {name!r} {wrong}; {describe_tunables(name, game)}") from None
    return values


def planner_arguments(name: str, params: Mapping[str, Any], game: str | None = None) -> dict[str, Any]:
    """The factory keyword arguments of planner ``name`` that set ``params`` (parameter names of
    :func:`tunables`, typed values), everything else at the factory's defaults.

    Raises:
        ValueError: an unknown parameter, or a value the planner's dataclasses refuse.
    """
    known = tunables(name, game)
    unknown = [key for key in params if key not in known]
    if unknown:
        raise ValueError(f"unknown parameter(s) {', '.join(map(repr, unknown))} of planner {name!r}; {describe_tunables(name, game)}")
    if _REGISTRY[name].presets is not None:
        return dict(params)  # the factory takes the preset's settings by name
    return factory_arguments(known, params)


def make_planner(
    name: str,
    *,
    grid: str | None = None,
    game: str | None = None,
    t_hj: float | None = None,
    n_samples: int | None = None,
    params: Mapping[str, Any] | None = None,
    **options: Any,
) -> Planner:
    """Build planner ``name``; ``grid``, ``game``, ``t_hj`` and ``n_samples`` go where they apply
    (module docstring); ``params`` sets tunable parameters (:func:`planner_arguments`).

    Raises:
        ValueError: ``name`` is not registered, the factory refuses an option, or ``params``
            holds an unknown parameter or a refused value.
    """
    check_planner_names([name])
    entry = _REGISTRY[name]
    if params:
        arguments = planner_arguments(name, params, game)
        clash = sorted(set(arguments) & set(options))
        if clash:
            raise ValueError(f"options {clash} of planner {name!r} given both as options and as parameters")
        if n_samples is not None and "n_samples" in params:
            raise ValueError(f"n_samples of planner {name!r} given both as a shared option and as a parameter")
        options.update(arguments)
    if grid is not None and entry.uses_value_functions:
        options["grid"] = grid
    if game is not None and entry.uses_value_functions:
        options["game"] = game
    if t_hj is not None and entry.uses_value_functions:
        options["t_hj"] = t_hj
    if n_samples is not None and entry.samples:
        options["n_samples"] = n_samples
    return _imported(entry.factory)(**options)


def _imported(target: str | Callable[..., Any]) -> Callable[..., Any]:
    """``target`` itself, or the function a ``"module:function"`` path names, imported on first use."""
    if callable(target):
        return target
    module_name, _, attribute = target.partition(":")
    return getattr(importlib.import_module(module_name), attribute)
