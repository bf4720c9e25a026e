"""Figures from a benchmark's results file (outcome bars, clearance and planning-time spreads)
and from a tuning sweep's (P_s and P_c per setting).

Each figure is written as PNG and PDF next to the results. The figures are plain
``matplotlib.figure.Figure`` objects, outside pyplot: they need no display and leave
matplotlib's backend and pyplot's figure list as the caller has them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from dualshield.results import ResultsFile, read_sidecar, sweep_groups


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
        written += _save(figure, out, name)
    return written


def draw_sweep(out: Path) -> list[Path]:
    """Draw a tuning sweep's success and collision rates per setting (``sweep.png``/``.pdf`` in
    ``out``, :func:`dualshield.tune.sweep_groups`); returns the written paths."""
    settings, groups = sweep_groups(out)
    title = f"{settings['planner']}, suite {settings['suite']}, master seed {settings['master_seed']}"
    return _save(_sweep_rates(groups, title), Path(out), "sweep")


def _save(figure: Figure, out: Path, name: str) -> list[Path]:
    paths = [out / f"{name}.{suffix}" for suffix in ("png", "pdf")]
    for path in paths:
        figure.savefig(path, dpi=150, bbox_inches="tight")
    return paths


def _sweep_rates(groups: list[tuple[str, list[dict[str, Any]]]], title: str) -> Figure:
    figure = Figure(figsize=(max(5.0, 1.1 * len(groups) + 2.0), 3.8))
    axis = figure.subplots()
    positions = np.arange(len(groups))
    for column, style, label in (("success", "o-", "P_s"), ("collision", "s--", "P_c")):
        rates = [100.0 * np.mean([row[column] for row in rows]) for _, rows in groups]
        axis.plot(positions, rates, style, label=label)
    axis.set_xticks(positions, [f"{label}\n({len(rows)} trial{'s' * (len(rows) != 1)})" for label, rows in groups], rotation=30, ha="right")
    axis.set_ylim(-2, 105)
    axis.set_ylabel("%")
    axis.set_title(title)
    axis.legend()
    return figure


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
