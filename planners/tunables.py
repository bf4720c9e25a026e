"""A planner's tunable parameters, derived from its factory's signature and config dataclasses.

Nothing here lists a parameter by hand. A factory's keyword parameters are read with their
type hints:

- a keyword whose type is a dataclass (``config: DiffusionConfig | None``,
  ``weights: CostWeights``) is a *group*: each of its fields is a parameter, and a field that
  is itself a dataclass (``NMPCConfig.weights``) a group within it;
- a keyword of a plain type (``k_alpha: float | None``) is a parameter of its own;
- any other keyword (value functions, callables) and the ``skip`` names (the options every
  planner shares, passed by the caller: the grid, the game) are not tunable.

Types a parameter may have: ``bool``, ``int``, ``float``, ``str``, one of them ``| None``,
fixed-length tuples of numbers (``q_diag``, MPPI's ``noise_std``) and tuples of numbers of any
length (``proposal_speeds``; empty text for ``()``). Other field types
(``ControlBox``) are left out.

**Names.** A parameter goes by its field name (``gamma``, ``temperature``) where that is
unique among the planner's parameters; a field name found in two places goes by its dotted
path from the factory keyword (``config.dt``, ``weights.dt``) in both. The dotted path is
accepted for every parameter (``weights.gamma`` = ``gamma``).

**Text.** Values are parsed from text by the field's type: ``int`` (``"3"``), ``float``
(``"0.1"``, ``"1e-3"``), ``bool`` (``true``/``false``, ``yes``/``no``, ``1``/``0``), ``str``
(as is), ``none`` for an optional field left at its default behaviour, and a tuple's entries
joined by ``:`` (``noise_std=0.3:0.5``). :meth:`Tunable.format` writes the canonical text that
:meth:`Tunable.parse` reads back to the same value (``"10"`` for a float reads ``10.0``).
"""

from __future__ import annotations

import dataclasses
import inspect
import numbers
import types
import typing
from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, field
from typing import Any

PLAIN_TYPES = (bool, int, float, str)
TUPLE_SEPARATOR = ":"
NONE_TEXT = "none"
_TRUE = {"true", "yes", "1"}
_FALSE = {"false", "no", "0"}


@dataclass(frozen=True)
class Tunable:
    """One tunable parameter of a planner.

    Attributes:
        path: where it lives: the factory keyword, then field names (``("weights", "gamma")``,
            ``("config", "weights", "gamma")`` for NMPC, ``("k_alpha",)``).
        type: its type hint, resolved (``float``, ``int | None``, ``tuple[float, float]``).
        default: the factory's default value.
        group: the default instance of the factory keyword's dataclass that the parameter is a
            field of (``None`` for a plain keyword): what :func:`factory_arguments` replaces in.
    """

    path: tuple[str, ...]
    type: Any
    default: Any
    group: Any = field(default=None, compare=False, repr=False)

    @property
    def dotted(self) -> str:
        return ".".join(self.path)

    def describe(self) -> str:
        """The type in words: ``float``, ``int or none``, ``float:float``."""
        inner, optional = _without_none(self.type)
        if _variadic(inner):
            text = f"{typing.get_args(inner)[0].__name__}{TUPLE_SEPARATOR}..."
        elif typing.get_origin(inner) is tuple:
            text = TUPLE_SEPARATOR.join(arg.__name__ for arg in typing.get_args(inner))
        else:
            text = inner.__name__
        return f"{text} or {NONE_TEXT}" if optional else text

    def parse(self, text: str) -> Any:
        """The value ``text`` stands for; ``ValueError`` (without the listing) if it does not fit."""
        inner, optional = _without_none(self.type)
        stripped = text.strip()
        if optional and stripped.lower() == NONE_TEXT:
            return None
        if _variadic(inner):
            if not stripped:
                return ()
            kind = typing.get_args(inner)[0]
            return tuple(_parse_plain(kind, part, self.describe(), text) for part in stripped.split(TUPLE_SEPARATOR))
        if typing.get_origin(inner) is tuple:
            kinds = typing.get_args(inner)
            parts = stripped.split(TUPLE_SEPARATOR)
            if len(parts) != len(kinds):
                raise ValueError(f"takes {self.describe()}, got {text!r}")
            return tuple(_parse_plain(kind, part, self.describe(), text) for kind, part in zip(kinds, parts))
        return _parse_plain(inner, stripped, self.describe(), text)

    def format(self, value: Any) -> str:
        """Canonical text of ``value``: ``parse(format(v)) == v``."""
        if value is None:
            return NONE_TEXT
        if isinstance(value, tuple):
            return TUPLE_SEPARATOR.join(_format_plain(item) for item in value)
        return _format_plain(value)


def tunables_of(factory: Callable[..., Any], skip: Collection[str] = ()) -> dict[str, Tunable]:
    """The tunable parameters of ``factory`` (a function or a class) by name (module docstring)."""
    target = factory.__init__ if inspect.isclass(factory) else factory
    hints = typing.get_type_hints(target)
    found: list[Tunable] = []
    for parameter in inspect.signature(factory).parameters.values():
        if parameter.kind in (parameter.VAR_POSITIONAL, parameter.VAR_KEYWORD) or parameter.name in skip:
            continue
        hint = hints.get(parameter.name)
        default = None if parameter.default is parameter.empty else parameter.default
        found.extend(_leaves((parameter.name,), hint, default))
    return _named(found)


def settings_tunables(settings: Any, skip: Collection[str] = ()) -> dict[str, Tunable]:
    """The tunable parameters of a settings dataclass instance (a preset, e.g.
    :data:`planners.dualshield.LANE`) by name, named as :func:`tunables_of` names them, each
    path starting at a field of ``settings``; a field whose value is a dataclass is a group,
    read by the class of that value (so a field typed ``A | B`` yields the fields of the one
    the preset holds); the ``skip`` fields are not tunable."""
    found: list[Tunable] = []
    hints = typing.get_type_hints(type(settings))
    for item in dataclasses.fields(settings):
        if item.name in skip:
            continue
        found.extend(_leaves((item.name,), hints[item.name], getattr(settings, item.name), settings))
    return _named(found)


def with_settings(settings: Any, changes: Mapping[str, Any], what: str, skip: Collection[str] = ()) -> Any:
    """``settings`` with ``changes`` (by the names of :func:`settings_tunables`, or their dotted
    paths) applied, through ``dataclasses.replace`` so that each dataclass checks its values.

    Raises:
        ValueError: one line naming what is not a setting of ``what`` and listing those it has.
    """
    known = settings_tunables(settings, skip)
    aliases = {tunable.dotted: name for name, tunable in known.items()}
    by_path: dict[tuple[str, ...], Any] = {}
    for given, value in changes.items():
        name = given if given in known else aliases.get(given)
        if name is None:
            raise ValueError(f"{given!r} is not a setting of {what}; its settings: {', '.join(known)}")
        by_path[known[name].path] = value
    return _replaced(settings, (), by_path)


def factory_arguments(tunables: Mapping[str, Tunable], values: Mapping[str, Any]) -> dict[str, Any]:
    """Factory keyword arguments that set ``values`` (by parameter name) and leave the rest at
    the factory's defaults: a group becomes its default instance with the fields replaced
    (``dataclasses.replace``, so the dataclass's own checks run: ``ValueError`` on a value it
    refuses); a plain keyword is passed as is."""
    by_path = {tunables[name].path: value for name, value in values.items()}
    groups = {t.path[0]: t.group for t in tunables.values() if len(t.path) > 1}
    arguments: dict[str, Any] = {}
    for keyword in dict.fromkeys(path[0] for path in by_path):
        if keyword in groups:
            arguments[keyword] = _replaced(groups[keyword], (keyword,), by_path)
        else:
            arguments[keyword] = by_path[(keyword,)]
    return arguments


# --- internals -----------------------------------------------------------------------------


def _named(found: list[Tunable]) -> dict[str, Tunable]:
    """``found`` by field name where it is unique, else by dotted path (module docstring)."""
    counts: dict[str, int] = {}
    for tunable in found:
        counts[tunable.path[-1]] = counts.get(tunable.path[-1], 0) + 1
    return {(t.path[-1] if counts[t.path[-1]] == 1 else t.dotted): t for t in found}


def _leaves(path: tuple[str, ...], hint: Any, default: Any, group: Any = None) -> list[Tunable]:
    """The tunables below factory keyword or field ``path`` of type ``hint`` and value ``default``."""
    inner, _ = _without_none(hint)
    if dataclasses.is_dataclass(default) and not inspect.isclass(default):
        inner = type(default)  # a preset's own choice among the types a field admits
    if inspect.isclass(inner) and dataclasses.is_dataclass(inner):
        instance = default if isinstance(default, inner) else inner()
        group = instance if group is None else group
        field_hints = typing.get_type_hints(inner)
        leaves: list[Tunable] = []
        for item in dataclasses.fields(inner):
            leaves.extend(_leaves((*path, item.name), field_hints[item.name], getattr(instance, item.name), group))
        return leaves
    return [Tunable(path, hint, default, group)] if _supported(hint) else []


def _replaced(instance: Any, path: tuple[str, ...], by_path: Mapping[tuple[str, ...], Any]) -> Any:
    """``instance`` (the dataclass at ``path``) with the fields that ``by_path`` sets below it."""
    changes: dict[str, Any] = {}
    for item in dataclasses.fields(instance):
        here = (*path, item.name)
        if here in by_path:
            changes[item.name] = by_path[here]
        elif any(key[: len(here)] == here for key in by_path):
            changes[item.name] = _replaced(getattr(instance, item.name), here, by_path)
    return dataclasses.replace(instance, **changes) if changes else instance


def _without_none(hint: Any) -> tuple[Any, bool]:
    """``(T, True)`` for ``T | None``, else ``(hint, False)``."""
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [arg for arg in typing.get_args(hint) if arg is not type(None)]
        if len(args) == 1 and len(typing.get_args(hint)) == 2:
            return args[0], True
    return hint, False


def _supported(hint: Any) -> bool:
    inner, _ = _without_none(hint)
    if inner in PLAIN_TYPES:
        return True
    args = typing.get_args(inner)
    if _variadic(inner):
        return args[0] in (int, float)
    return typing.get_origin(inner) is tuple and bool(args) and Ellipsis not in args and all(a in (int, float) for a in args)


def _variadic(hint: Any) -> bool:
    """Whether ``hint`` is ``tuple[T, ...]``."""
    args = typing.get_args(hint)
    return typing.get_origin(hint) is tuple and len(args) == 2 and args[1] is Ellipsis


def _parse_plain(kind: type, text: str, described: str, original: str) -> Any:
    wrong = ValueError(f"takes {described}, got {original!r}")
    if kind is bool:
        lowered = text.lower()
        if lowered in _TRUE or lowered in _FALSE:
            return lowered in _TRUE
        raise wrong
    if kind is str:
        if not text:
            raise wrong
        return text
    try:
        return kind(text)
    except ValueError:
        raise wrong from None


def _format_plain(value: Any) -> str:
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):  # numpy scalars too (a default may be one)
        return repr(float(value))
    return str(value)
