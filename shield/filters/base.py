"""The one interface of a shield, and the one record of what it did.

A shield stands between a nominal controller and the EV: ``shield(ego, hvs, posts, u_nom,
divider=None)`` returns a :class:`ShieldResult` whose ``control`` is what the EV executes. ``reset()`` starts
an episode (a shield may keep a manoeuvre between steps). Two shields implement it: the
backup-verified shield (:class:`shield.filters.backup.BackupShield`, the default) and the paper's
CBVF-QP (:class:`shield.filters.cbvf.SafetyFilter`).

Coordinates: ``ego (4,)`` ``[px, py, θ, v]``, ``hvs (M, 4)``, ``posts (P, 2)``, the divider's
walls ``divider (W, 2, 2)`` (segments as thick as a post; ``None``: none); m, rad, m/s; controls
``[w, a]`` in rad/s and m/s².
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

INTERVENED_TOL = 1e-9  # rad/s or m/s²: an executed control this close to the nominal is the nominal


@dataclass(frozen=True)
class ShieldResult:
    """What one call of a shield returned.

    Attributes:
        control: ``(2,)`` the control to execute, inside the EV box; never NaN.
        nominal: ``(2,)`` the nominal control as given.
        intervened: whether ``control`` differs from ``nominal``.
        certified: whether the shield's certificate holds for ``control`` (the backup shield: a
            verified manoeuvre follows it and every HV is in its lane band; the CBVF-QP: every
            constraint holds without slack).
        slack: by how much it holds (negative: by how much it fails): the backup shield's
            clearance to spare in m, the CBVF-QP's smallest constraint margin in V/s.
        source: where ``control`` came from, in the shield's words (``"proposed"``,
            ``"backup"``, ``"plan"``, ``"unverified"`` for the backup shield; ``"nominal"``,
            ``"qp"``, ``"fallback"`` for the CBVF-QP).
        details: the shield's own diagnostics (the CBVF-QP's :class:`shield.filters.cbvf.FilterResult`),
            or ``None``.
        out_of_model: the indices (rows of ``hvs``) of the HVs outside the model the certificate
            assumes: the backup shield's HVs out of their lane bands
            (:func:`shield.values.lane.out_of_band`), against which the control is verified only
            over its manoeuvre's horizon, and then not ``certified``. The CBVF-QP leaves it
            empty: it does not check its game's assumption.
    """

    control: np.ndarray
    nominal: np.ndarray
    intervened: bool
    certified: bool
    slack: float
    source: str
    details: Any = None
    out_of_model: tuple[int, ...] = ()


def intervened(control: Any, nominal: Any) -> bool:
    """Whether ``control (2,)`` differs from ``nominal (2,)`` by more than :data:`INTERVENED_TOL`."""
    return bool(np.max(np.abs(np.asarray(control, float) - np.asarray(nominal, float))) > INTERVENED_TOL)


@runtime_checkable
class Shield(Protocol):
    """A safety shield on the EV's executed control (module docstring)."""

    def reset(self) -> None:
        """Start an episode: forget whatever the last one left behind."""

    def __call__(self, ego: Any, hvs: Any, posts: Any, u_nom: Any, divider: Any = None) -> ShieldResult:
        """The control to execute instead of ``u_nom (2,)`` at this state."""


def call_shield(shield: Shield, ego: Any, hvs: Any, posts: Any, u_nom: Any, divider: Any = None) -> ShieldResult:
    """``shield`` at this state, given the divider's walls only where there are some, so that a
    shield written without the keyword still serves the world of posts alone."""
    if divider is not None and np.size(divider):
        return shield(ego, hvs, posts, u_nom, divider=divider)
    return shield(ego, hvs, posts, u_nom)
