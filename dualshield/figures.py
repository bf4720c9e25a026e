"""Figures from a benchmark's results file (outcome bars, clearance and planning-time spreads)
and from a tuning sweep's (P_s and P_c per setting).

Each figure is written as PNG and PDF next to the results (or where the caller says), in
fonts for one paper column (:data:`PAPER_RC`). The figures are plain
``matplotlib.figure.Figure`` objects, outside pyplot: they need no display and leave
matplotlib's backend and pyplot's figure list as the caller has them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from dualshield.results import SIDECAR_FILE, ResultsFile, read_sidecar, sweep_groups


def behaviour_mix(hv_modes: str) -> str:
    """Order-free name of a trial's HV behaviours, e.g. ``"adversarial+cooperative"``."""
    return "+".join(sorted(hv_modes.split("|")))


# Fonts for figures printed one paper column (3.5 in) wide per panel group: nothing below 7 pt.
PAPER_RC = {"font.size": 8, "axes.titlesize": 8, "axes.labelsize": 8, "xtick.labelsize": 7,
            "ytick.labelsize": 7, "legend.fontsize": 7, "figure.titlesize": 9}


def results_rows(out: Path) -> tuple[list[dict[str, Any]], list[str]]:
    """The finished rows of the results in ``out`` and the planners that have any, in the
    sidecar's order; ``ValueError`` when there are none."""
    out = Path(out)
    rows = ResultsFile(out).read()
    if not rows or not (out / SIDECAR_FILE).is_file():
        raise ValueError(f"no finished trials in {out}")
    return rows, [p for p in read_sidecar(out)["settings"]["planners"] if any(r["planner"] == p for r in rows)]


def draw_figures(out: Path, into: Path | None = None) -> list[Path]:
    """Draw every figure for the results in ``out`` into ``into`` (default ``out``); returns the
    written paths. The clearance is the paper's definition, as Table I's (``table_row``)."""
    rows, planners = results_rows(out)
    into = Path(out if into is None else into)
    written = []
    with matplotlib.rc_context(PAPER_RC):
        for name, figure in (
            ("outcomes", _outcome_bars(rows, planners)),
            ("clearance", _distribution(rows, planners, "min_clearance_paper",
                                        "minimum clearance l_r,min (m)", "minimum clearance (paper's definition)")),
            ("planning_time", _distribution(rows, planners, "planning_time_mean",
                                            "mean planning time per step (s)", "planning time")),
        ):
            written += _save(figure, into, name)
    return written


def draw_sweep(out: Path) -> list[Path]:
    """Draw a tuning sweep's success and collision rates per setting (``sweep.png``/``.pdf`` in
    ``out``, :func:`dualshield.tune.sweep_groups`); returns the written paths."""
    settings, groups = sweep_groups(out)
    title = f"{settings['planner']}, suite {settings['suite']}, master seed {settings['master_seed']}"
    return _save(_sweep_rates(groups, title), Path(out), "sweep")


def _save(figure: Figure, out: Path, name: str) -> list[Path]:
    """Write ``figure`` as ``name.png`` (150 dpi) and ``name.pdf`` in ``out``."""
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
    figure = Figure(figsize=(7.0, 2.8), layout="constrained")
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
    # Outside the axes, to their right: a bar may reach 100 % anywhere.
    axes[1].legend(title="planner", loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)
    figure.suptitle("outcomes per HV behaviour mix")
    return figure


def _distribution(rows: list[dict[str, Any]], planners: list[str], column: str, label: str,
                  title: str = "") -> Figure:
    figure = Figure(figsize=(3.5, 2.6), layout="constrained")
    axis = figure.subplots()
    data = [[r[column] for r in rows if r["planner"] == p and np.isfinite(r[column])] for p in planners]
    axis.boxplot(data, showmeans=True)
    axis.set_xticks(range(1, len(planners) + 1), planners)
    axis.set_ylabel(label)
    axis.set_title(title or label)
    # boxplot's own styles: an orange median line, a green triangle for the mean.
    handles = [Line2D([], [], color="C1", label="median"), Line2D([], [], color="green", marker="^", ls="", label="mean")]
    if column.startswith("min_clearance"):
        handles.append(axis.axhline(0.0, color="red", lw=1, ls="--", label="contact (0 m)"))
    axis.legend(handles=handles, loc="best")
    return figure
