"""Planners by name: ``make_planner("dualshield", n_samples=200)``.

Each entry maps a name to a factory ``(**options) -> Planner``. Factories import their
dependencies lazily so that listing or building one planner does not load the others'.
Other modules add theirs with :func:`register`.
"""

from __future__ import annotations

import importlib
from typing import Any, Callable

from planners.base import Planner

# name -> "module:function"; resolved on first use.
_FACTORIES: dict[str, str | Callable[..., Planner]] = {
    "dualshield": "planners.diffusion_planner:make_dualshield",
    "mbd": "planners.diffusion_planner:make_mbd",
    "dualguard_mppi": "planners.dualguard_mppi:make_dualguard_mppi",
    "nmpc": "planners.nmpc:make_nmpc",
}


def register(name: str, factory: str | Callable[..., Planner]) -> None:
    """Add a planner: ``factory`` is a callable or a ``"module:function"`` path."""
    if not name or not isinstance(name, str):
        raise ValueError(f"planner name must be a non-empty string, got {name!r}")
    if name in _FACTORIES:
        raise ValueError(f"planner {name!r} is already registered")
    _FACTORIES[name] = factory


def planner_names() -> list[str]:
    """Registered planner names, sorted."""
    return sorted(_FACTORIES)


def _resolve(factory: str | Callable[..., Planner]) -> Callable[..., Planner]:
    if callable(factory):
        return factory
    module_name, _, attr = factory.partition(":")
    return getattr(importlib.import_module(module_name), attr)


def make_planner(name: str, **options: Any) -> Planner:
    """Build the planner ``name`` with ``options`` passed to its factory.

    Raises:
        ValueError: ``name`` is not registered.
    """
    if name not in _FACTORIES:
        raise ValueError(f"unknown planner {name!r}; known: {', '.join(planner_names())}")
    return _resolve(_FACTORIES[name])(**options)
