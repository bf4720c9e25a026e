"""The paper's MBD baseline: the same receding-horizon diffusion as DualShield, a distance
penalty instead of the HJ guidance, and no shield."""

from __future__ import annotations

from dataclasses import fields, replace
from typing import Any

from planners.costs import CostWeights
from planners.diffusion import DiffusionConfig
from planners.diffusion_planner import DiffusionPlanner, PlannerOptions

# MBD's clearance penalty charges γ max(d_safe − l, 0) with d_safe = 0.3 m (ours; the paper's
# form is d_safe = 0, which charges only penetration, so a plan grazing an HV at 1 cm costs
# nothing): chosen by `dualshield tune` on held-out master seeds 1 and 2 (docs/results.md, "Tuning").
MBD_WEIGHTS = CostWeights(safety_threshold=0.3)


def make_mbd(
    *,
    config: DiffusionConfig | None = None,
    weights: CostWeights = MBD_WEIGHTS,
    guidance_posts: int = PlannerOptions.guidance_posts,
    **config_overrides: Any,
) -> DiffusionPlanner:
    """MBD on ``config`` (default ``DiffusionConfig()``) with ``config_overrides`` (e.g.
    ``n_samples=200``) replacing its fields, the penalty of ``weights`` on the
    ``guidance_posts`` posts nearest to the EV.

    Raises:
        ValueError: an unknown option, or a value a dataclass refuses.
    """
    config = config or DiffusionConfig()
    unknown = sorted(set(config_overrides) - {f.name for f in fields(DiffusionConfig)})
    if unknown:
        raise ValueError(f"unknown MBD option(s) {unknown}; the diffusion's: {', '.join(f.name for f in fields(DiffusionConfig))}")
    config = replace(config, **config_overrides) if config_overrides else config
    return DiffusionPlanner("mbd", config, weights, safety="distance",
                            options=PlannerOptions(guidance_posts=guidance_posts))
