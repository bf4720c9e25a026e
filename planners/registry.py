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
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any, Callable, Iterable

from planners.base import Planner


@dataclass(frozen=True)
class PlannerEntry:
    """How to build a planner and which shared options apply to it."""

    factory: str | Callable[..., Planner]
    uses_value_functions: bool = False
    samples: bool = False


_REGISTRY: dict[str, PlannerEntry] = {
    "dualshield": PlannerEntry("planners.diffusion_planner:make_dualshield", uses_value_functions=True, samples=True),
    "mbd": PlannerEntry("planners.diffusion_planner:make_mbd", samples=True),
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


def make_planner(
    name: str,
    *,
    grid: str | None = None,
    game: str | None = None,
    t_hj: float | None = None,
    n_samples: int | None = None,
    **options: Any,
) -> Planner:
    """Build planner ``name``; ``grid``, ``game``, ``t_hj`` and ``n_samples`` go where they apply
    (module docstring).

    Raises:
        ValueError: ``name`` is not registered, or the factory refuses an option.
    """
    check_planner_names([name])
    entry = _REGISTRY[name]
    if grid is not None and entry.uses_value_functions:
        options["grid"] = grid
    if game is not None and entry.uses_value_functions:
        options["game"] = game
    if t_hj is not None and entry.uses_value_functions:
        options["t_hj"] = t_hj
    if n_samples is not None and entry.samples:
        options["n_samples"] = n_samples
    factory = entry.factory
    if not callable(factory):
        module_name, _, attribute = factory.partition(":")
        factory = getattr(importlib.import_module(module_name), attribute)
    return factory(**options)
