"""DualShield: model-based diffusion guided by the HJ values, a shield on the executed control.

Its settings are one frozen :class:`DualShieldSettings` per HJ game, the presets
:data:`PAPER` (the paper's: the relative 1 s game's values guide, the CBVF-QP shields) and
:data:`LANE` (ours, the default game: the lane game's values guide with proposals to wait or to
turn now, and the backup-verified shield certifies; docs/planners.md, "Behind the lane
certificate"). ``make_dualshield(game="lane", gamma=50.0)`` builds the preset of the game with
one setting changed; a setting the preset does not have is a ``ValueError`` naming those it has.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

from planners.commit import CommitSettings
from planners.costs import CostWeights, WorldValuesFn
from planners.diffusion import DiffusionConfig
from planners.diffusion_planner import DiffusionPlanner, PlannerOptions
from planners.tunables import settings_tunables, with_settings
from shield.values import games
from shield.filters.backup import MARGIN, SUBSTEPS, BackupShield
from shield.filters.cbvf import DEFAULT_K_ALPHA, DEFAULT_K_CUBIC, DEFAULT_N_POSTS, SafetyFilter


@dataclass(frozen=True)
class Guidance:
    """How the HJ guidance reads the world beyond the value functions.

    Attributes:
        post_field_spacing, post_field_headings: lattice of the world-frame post field that the
            guidance queries for all posts at once (:mod:`shield.values.post_field`; ours,
            docs/value_functions.md "Post field"): position spacing (m) and heading nodes.
        proposal_speeds: cruise speeds (m/s) of the scripted U-turns started now that every
            denoising step costs as fixed candidates, with braking to a stop
            (:func:`planners.scripted.uturn_proposals`); ``()`` none (the paper's). Ours: behind
            a sound certificate the EV must wait and then take a gap within a step or two, and
            a sampler around a turn-now or wait-now guess finds neither reliably.
        commit_lookahead, commit_stride: the turn commitment stage (:mod:`planners.commit`):
            the EV waits until the shield certifies every ``commit_stride``-th state of a
            proposal's first ``commit_lookahead`` steps (HVs at constant velocity), then takes
            that turn; 0: off (the diffusion's plan is executed; the paper's).
    """

    post_field_spacing: float = 0.2
    post_field_headings: int = 32
    proposal_speeds: tuple[float, ...] = ()
    commit_lookahead: int = 0
    commit_stride: int = 4

    def options(self) -> PlannerOptions:
        """The diffusion planner's options for this guidance (checked there)."""
        commit = CommitSettings(self.commit_lookahead, self.commit_stride) if self.commit_lookahead else None
        return PlannerOptions(post_field_spacing=self.post_field_spacing, post_field_headings=self.post_field_headings,
                              proposal_speeds=self.proposal_speeds, commit=commit)


@dataclass(frozen=True)
class CBVFSettings:
    """The paper's CBVF-QP shield (:class:`shield.filters.cbvf.SafetyFilter`, whose fields these are).

    Attributes:
        k_alpha, k_cubic: gains of ``α(h) = k_α h + k_cubic h³`` (1/s, 1/(s·V²)).
        value_margin, post_value_margin: ``δ`` of the HV and the post constraints (units of V);
            ``None``: the game's margin (:data:`shield.values.games.GAMES`), and the HV's for the posts.
        n_posts: how many nearest posts get a constraint (the paper's 3).
    """

    k_alpha: float = DEFAULT_K_ALPHA
    k_cubic: float = DEFAULT_K_CUBIC
    value_margin: float | None = None
    post_value_margin: float | None = None
    n_posts: int = DEFAULT_N_POSTS

    def build(self, value_functions: Any) -> SafetyFilter:
        return SafetyFilter.from_value_functions(value_functions, **vars(self))


@dataclass(frozen=True)
class BackupSettings:
    """The backup-verified shield (:class:`shield.filters.backup.BackupShield`, whose fields these are).

    Attributes:
        margin: clearance (m) every verified manoeuvre keeps from every reachable HV and post.
        substeps: sub-intervals per hold on which the clearance is checked.
    """

    margin: float = MARGIN
    substeps: int = SUBSTEPS

    def build(self, value_functions: Any) -> BackupShield:
        return BackupShield(margin=self.margin, substeps=self.substeps)


@dataclass(frozen=True)
class DualShieldSettings:
    """Everything DualShield is made of, for one HJ game.

    Attributes:
        game: the HJ game whose values guide the sampler (:data:`shield.values.games.GAMES`).
        diffusion: the diffusion core (``N_m``, ``N_d``, the warm start, ...).
        weights: the cost ``J``'s weights.
        guidance: how the guidance reads posts, and the proposals.
        shield: the shield on the executed control and its settings.
    """

    game: str
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    weights: CostWeights = field(default_factory=CostWeights)
    guidance: Guidance = field(default_factory=Guidance)
    shield: CBVFSettings | BackupSettings = field(default_factory=CBVFSettings)

    def __post_init__(self) -> None:
        games.check_game(self.game)

    def tunables(self) -> dict[str, Any]:
        """The settings one may change, by name (:func:`planners.tunables.settings_tunables`)."""
        return settings_tunables(self, skip=("game",))

    def with_(self, **changes: Any) -> "DualShieldSettings":
        """These settings with ``changes`` (by setting name, ``gamma=50.0``) applied.

        Raises:
            ValueError: a name that is not a setting of this preset (the message lists them),
                or a value its dataclass refuses.
        """
        return with_settings(self, changes, f"DualShield's {self.game!r} preset", skip=("game",))


PAPER = DualShieldSettings("paper")

# The lane certificate's guidance charges values below the game's margin δ (``s_0 = δ``) at a
# weight that outweighs the goal term, J_wait holds the EV against rolling west past the opening
# while it waits, and the two manoeuvres of a certified U-turn, waiting and turning now, are
# proposals (docs/planners.md, "Behind the lane certificate").
LANE = DualShieldSettings(
    "lane",
    weights=CostWeights(gamma=100.0, safety_threshold=games.GAMES["lane"].value_margin, gamma_opening=50.0,
                        gamma_edge=50.0),
    # The slow, tight turn last: taken only where the others are refused (an EV stopped too far west for them).
    guidance=Guidance(proposal_speeds=(0.5, 1.0, 2.0, 3.0, 0.4), commit_lookahead=20, commit_stride=2),
    shield=BackupSettings(),
)

PRESETS: dict[str, DualShieldSettings] = {"paper": PAPER, "lane": LANE}


def preset(game: str | None = None) -> DualShieldSettings:
    """The preset of HJ ``game`` (``None``: :data:`shield.values.games.DEFAULT_GAME`)."""
    return PRESETS[games.check_game(games.DEFAULT_GAME if game is None else game)]


def make_dualshield(
    value_functions: Any = None,
    shield: Callable[..., Any] | None = None,
    *,
    game: str | None = None,
    settings: DualShieldSettings | None = None,
    grid: str = "default",
    t_hj: float | None = None,
    solver: str | None = None,
    values_fn: WorldValuesFn | None = None,
    **changes: Any,
) -> DiffusionPlanner:
    """DualShield on ``settings`` (default: the preset of ``game``) with ``changes`` applied
    (:meth:`DualShieldSettings.with_`).

    ``value_functions`` default to ``shield.load_value_functions(preset=grid, game=...,
    t_hj=t_hj, solver=solver)`` (built and cached on first use); ``shield`` (a
    :class:`shield.filters.base.Shield`) defaults to the one the settings name. ``values_fn``: a stand-in
    for the batched world-value query (tests).

    Raises:
        ValueError: ``game`` and ``settings.game`` disagree, or a change the preset refuses.
    """
    if settings is None:
        settings = preset(game)
    elif game is not None and game != settings.game:
        raise ValueError(f"game {game!r} given with settings of game {settings.game!r}")
    settings = settings.with_(**changes) if changes else settings
    if value_functions is None:
        from shield import load_value_functions

        value_functions = load_value_functions(preset=grid, game=settings.game, t_hj=t_hj, solver=solver)
    return DiffusionPlanner(
        "dualshield",
        settings.diffusion,
        settings.weights,
        safety="hj",
        value_functions=value_functions,
        shield=settings.shield.build(value_functions) if shield is None else shield,
        options=settings.guidance.options(),
        values_fn=values_fn,
    )

