"""Why a trial did not succeed: every non-success of a results file, classified.

``dualshield explain --out DIR`` reads ``DIR/trials.csv`` and gives each trial that did not
succeed one class:

- ``collision``: the episode ended in a collision (``collided_with`` says with what);
- ``no_certified_turn``: with hindsight of the HVs no U-turn through the opening is certified:
  the EV waits (at its start, or first rolling west to each of :data:`WAIT_POINTS`) while the
  HVs drive as they did, and no scripted U-turn (:data:`CRUISE_SPEEDS`) from any later step
  passes the backup-verified shield at every step of the wait and of the turn before the
  episode ends. The freezing a sound certificate forces on these HVs;
- ``missed_turn``: such a turn existed and the planner did not take it (the earliest start is
  recorded): what a more decisive planner could win;
- ``other``: the trial could not be replayed (the reason is recorded).

The HVs do not react to a waiting EV in their lane, so the hindsight motion is what they did.
The classes go to ``DIR/explain.csv`` (one row per non-success, written as each is explained,
so a rerun resumes) and their counts under the table in ``DIR/table.md``.
"""

from __future__ import annotations

import argparse
import csv
import io
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from dualshield.results import EXPLAIN_COLUMNS, EXPLAIN_FILE, count_classes, read_explanations

WAIT_POINTS: tuple[float | None, ...] = (None, 1.5, 1.0)  # None: brake at the start; else x (m) to roll west to
CRUISE_SPEEDS = (0.5, 1.0, 1.5, 2.0, 3.0)  # m/s after the turn: the goal's 0.5 and faster
LEGACY_DIVIDER = "posts"  # the world of a results file that does not record its divider (before issue 32)


@dataclass(frozen=True)
class Explanation:
    """The class of one non-success, the earliest certified start (s) and the wait it came
    from (``"start"`` or ``"x = 1.5"``) for a missed turn, and a reason for ``other``."""

    kind: str
    earliest_start_s: float | None = None
    wait: str = ""
    reason: str = ""


def waiting_run(seed: int, options: Mapping[str, Any], wait_x: float | None = None
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """EV states ``(T+1, 4)`` while it brakes and waits, the HV states ``(T+1, M, 4)``, the
    EV's controls ``(T, 2)`` and the world's divider walls ``(W, 2, 2)`` (none with posts alone). ``wait_x`` (m): first roll west at the start speed and brake so
    as to stop near it (the braking law stops ``v / SPEED_GAIN`` further on); ``None``: brake
    at once."""
    import gymnasium

    import highway_uturn  # noqa: F401  (registers uturn-v0)
    from planners.scripted import SPEED_GAIN, UTurnFeedbackController

    def control(ego: np.ndarray) -> np.ndarray:
        if wait_x is not None and ego[0] - ego[3] / SPEED_GAIN > wait_x:
            return np.array([0.0, 0.0])  # roll on, heading and speed held
        return UTurnFeedbackController.brake(ego)

    env = gymnasium.make("uturn-v0")
    try:
        observation, _ = env.reset(seed=seed, options=dict(options))
        evs, hvs, controls = [observation["ego"]], [observation["hvs"]], []
        terminated = truncated = False
        while not (terminated or truncated):
            controls.append(control(observation["ego"]))
            observation, _, terminated, truncated, _ = env.step(controls[-1])
            evs.append(observation["ego"])
            hvs.append(observation["hvs"])
    finally:
        env.close()
    return np.array(evs), np.array(hvs), np.array(controls), np.array(observation["divider"])


def earliest_backup_start(evs: np.ndarray, hvs: np.ndarray, waits: np.ndarray, posts: np.ndarray,
                          divider: np.ndarray | None = None) -> int | None:
    """The first step of the wait ``evs (T+1, 4)`` (controls ``waits (T, 2)``, HVs ``hvs (T+1,
    M, 4)``) from which a scripted U-turn at one of :data:`CRUISE_SPEEDS` reaches and holds the
    target state before the episode ends, on the road, with every control of the wait before it and of the
    turn accepted by the backup-verified shield (among ``posts (P, 2)`` and the ``divider``'s
    walls ``(W, 2, 2)``); ``None`` when there is none."""
    from highway_uturn.constants import SUCCESS_HOLD_STEPS
    from highway_uturn.task import in_target_state, off_road
    from planners.scripted import UTurnFeedbackController
    from shield.filters.backup import BackupShield

    waiting, turning = BackupShield(), BackupShield()
    last = len(evs) - 1
    for t0 in range(last):
        for cruise in CRUISE_SPEEDS:
            controls, states = UTurnFeedbackController(cruise_speed=cruise).track_rollout(evs[t0], last - t0)
            held = np.convolve(in_target_state(states).astype(int), np.ones(SUCCESS_HOLD_STEPS, int), "valid")
            if not (held == SUCCESS_HOLD_STEPS).any():
                continue
            end = t0 + int(np.argmax(held == SUCCESS_HOLD_STEPS)) + SUCCESS_HOLD_STEPS  # success reached
            if off_road(states[: end - t0 + 1]).any():
                continue  # a run that leaves the road is no success
            turning.reset()
            if all(turning(states[k], hvs[t0 + k], posts, controls[k], divider).source == "proposed"
                   for k in range(end - t0)):
                return t0
        if waiting(evs[t0], hvs[t0], posts, waits[t0], divider).source != "proposed":
            return None  # the wait itself is refused from here on
    return None


def explain_trial(seed: int, options: Mapping[str, Any], wait_points: Sequence[float | None] = WAIT_POINTS
                  ) -> Explanation:
    """``missed_turn`` (with the earliest certified start) or ``no_certified_turn`` for the
    scenario of ``seed`` and ``options`` (module docstring)."""
    from highway_uturn.constants import DT, POSTS_XY

    for wait_x in wait_points:
        evs, hvs, waits, divider = waiting_run(seed, options, wait_x)
        step = earliest_backup_start(evs, hvs, waits, POSTS_XY, divider)
        if step is not None:
            return Explanation("missed_turn", round(step * DT, 3), "start" if wait_x is None else f"x = {wait_x:g}")
    return Explanation("no_certified_turn")


def explain_results(out: Path, grid: str = "default", wait_points: Sequence[float | None] = WAIT_POINTS,
                    progress: bool = True) -> dict[str, int]:
    """Classify every non-success of the results in ``out`` into ``out/explain.csv`` (resuming
    one left unfinished) and return the counts per class."""
    from dualshield.results import ResultsFile, read_sidecar
    from dualshield.trials import PAPER_TRAFFIC, trial_plan, with_env_config

    out = Path(out)
    rows = ResultsFile(out).read()
    if not rows:
        raise ValueError(f"no finished trials in {out}")
    settings = read_sidecar(out)["settings"]
    failures = [row for row in rows if not row["success"]]
    plan = {(t.config, t.trial): t for t in trial_plan(["replay"], settings["configs"], settings["trials"],
                                                       settings["master_seed"], settings["suite"],
                                                       settings.get("traffic", PAPER_TRAFFIC))}
    done = {_key(row): row for row in read_explanations(out)}
    from tqdm.auto import tqdm

    for row in tqdm(failures, desc="non-successes", disable=not progress):
        if _key(row) in done:
            continue
        if row["collision"]:
            found = Explanation("collision", reason=str(row["collided_with"] or ""))
        elif (row["config"], row["trial"]) not in plan or plan[(row["config"], row["trial"])].seed != row["seed"]:
            found = Explanation("other", reason="the trial is not in the sidecar's plan (another master seed?)")
        else:
            trial = plan[(row["config"], row["trial"])]
            options = trial.reset_options(grid)
            # The world the benchmark ran in; results without the key predate the solid default.
            options = with_env_config(options, divider=settings.get("divider", LEGACY_DIVIDER))
            found = explain_trial(trial.seed, options, wait_points)
        record = {"planner": row["planner"], "config": row["config"], "trial": row["trial"], "seed": row["seed"],
                  "class": found.kind, "earliest_start_s": "" if found.earliest_start_s is None else found.earliest_start_s,
                  "wait": found.wait, "reason": found.reason}
        _append(out / EXPLAIN_FILE, record)
        done[_key(record)] = record
    return count_classes(done.values())


def _key(row: Mapping[str, Any]) -> tuple[str, int, int]:
    return (str(row["planner"]), int(row["config"]), int(row["trial"]))


def _append(path: Path, record: Mapping[str, Any]) -> None:
    """Append one row (the header first in a new file), flushed to disk before returning."""
    new = not path.exists() or path.stat().st_size == 0
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=EXPLAIN_COLUMNS, lineterminator="\n")
    if new:
        writer.writeheader()
    writer.writerow(record)
    with path.open("a", newline="") as handle:
        handle.write(text.getvalue())
        handle.flush()


def parse_wait_points(text: str) -> tuple[float | None, ...]:
    """``"start,1.5,1.0"`` -> ``(None, 1.5, 1.0)``."""
    try:
        return tuple(None if item == "start" else float(item) for item in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--wait-x takes 'start' or x positions (m), comma-separated, got {text!r}") from None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from shield.values.grids import PRESET_NAMES

    parser.add_argument("--out", type=Path, required=True, help="the results directory of a dualshield bench")
    parser.add_argument("--grid", choices=PRESET_NAMES, default="default", help="HJ grid of the trials' scenarios")
    parser.add_argument("--wait-x", type=parse_wait_points, default=WAIT_POINTS,
                        help="where the EV waits in hindsight: 'start' or x (m) it rolls west to first (default start,1.5,1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from dualshield.bench import redraw_table
    from dualshield.jobs import TABLE_FILE

    if not (args.out / "trials.csv").exists():
        raise ValueError(f"{args.out} holds no results file (trials.csv); run dualshield bench first")
    explain_results(args.out, args.grid, args.wait_x, progress=not args.no_progress)
    table = redraw_table(args.out)  # with the counts under it
    (args.out / TABLE_FILE).write_text(table + "\n")
    print(table)
    return 0
