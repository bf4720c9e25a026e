"""Figures from a benchmark's results file: outcome bars, clearance and planning-time spreads.

Each figure is written as PNG and PDF next to the results. The figures are plain
``matplotlib.figure.Figure`` objects, outside pyplot: they need no display and leave
matplotlib's backend and pyplot's figure list as the caller has them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from dualshield.results import ResultsFile, read_sidecar


def behaviour_mix(hv_modes: str) -> str:
    """Order-free name of a trial's HV behaviours, e.g. ``"adversarial+cooperative"``."""
    return "+".join(sorted(hv_modes.split("|")))


def draw_figures(out: Path) -> list[Path]:
    """Draw every figure for the results in ``out``; returns the written paths."""
    out = Path(out)
    rows = ResultsFile(out).read()
    if not rows:
        raise ValueError(f"no finished trials in {out}")
    planners = [p for p in read_sidecar(out)["settings"]["planners"] if any(r["planner"] == p for r in rows)]
    written = []
    for name, figure in (
        ("outcomes", _outcome_bars(rows, planners)),
        ("clearance", _distribution(rows, planners, "min_clearance_footprint", "minimum clearance, footprint (m)")),
        ("planning_time", _distribution(rows, planners, "planning_time_mean", "mean planning time per step (s)")),
    ):
        for suffix in ("png", "pdf"):
            path = out / f"{name}.{suffix}"
            figure.savefig(path, dpi=150, bbox_inches="tight")
            written.append(path)
    return written


def _outcome_bars(rows: list[dict[str, Any]], planners: list[str]) -> Figure:
    mixes = sorted({behaviour_mix(r["hv_modes"]) for r in rows})
    figure = Figure(figsize=(11, 3.8))
    axes = figure.subplots(1, 2, sharey=True)
    width = 0.8 / len(planners)
    for axis, column, title in ((axes[0], "success", "success rate"), (axes[1], "collision", "collision rate")):
        for i, planner in enumerate(planners):
            rates = []
            for mix in mixes:
                chosen = [r[column] for r in rows if r["planner"] == planner and behaviour_mix(r["hv_modes"]) == mix]
                rates.append(100.0 * np.mean(chosen) if chosen else np.nan)
            axis.bar(np.arange(len(mixes)) + i * width, rates, width, label=planner)
        axis.set_xticks(np.arange(len(mixes)) + 0.4 - width / 2, mixes, rotation=30, ha="right")
        axis.set_title(title)
        axis.set_ylim(0, 105)
    axes[0].set_ylabel("%")
    axes[1].legend()
    return figure


def _distribution(rows: list[dict[str, Any]], planners: list[str], column: str, label: str) -> Figure:
    figure = Figure(figsize=(5.5, 3.8))
    axis = figure.subplots()
    data = [[r[column] for r in rows if r["planner"] == p and np.isfinite(r[column])] for p in planners]
    axis.boxplot(data, showmeans=True)
    axis.set_xticks(range(1, len(planners) + 1), planners)
    axis.set_ylabel(label)
    if column.startswith("min_clearance"):
        axis.axhline(0.0, color="red", lw=1, ls="--")
    return figure
