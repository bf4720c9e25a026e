"""``dualshield explain``: every non-success of a results file gets one class."""

from __future__ import annotations

import csv

import pytest

from dualshield import explain
from dualshield.bench import run_benchmark
from dualshield.cli import main
from dualshield.explain import Explanation, explain_trial
from dualshield.results import EXPLAIN_FILE, RESULTS_FILE, read_explanations


def _results_with_failures(out):
    """A scripted benchmark of 3 trials, rewritten so that trial 1 stalled and trial 2 collided."""
    run_benchmark(["scripted"], configs=1, trials=3, workers=1, out=out, suite="cooperative", progress=False)
    path = out / RESULTS_FILE
    with path.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    rows[0].update(success="True")  # the classifier's fixture: one success, one stall, one collision
    rows[1].update(success="False")
    rows[2].update(success="False", collision="True", collided_with="hv0")
    assert rows[0]["collision"] == rows[1]["collision"] == "False"
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def test_each_non_success_is_classified_once_and_the_table_counts_them(tmp_path, monkeypatch, capsys):
    out = tmp_path / "bench"
    _results_with_failures(out)
    asked = []
    monkeypatch.setattr(explain, "explain_trial",
                        lambda seed, options, waits: asked.append(seed) or Explanation("missed_turn", 1.2, "start"))
    assert main(["explain", "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    rows = {row["trial"]: row for row in read_explanations(out)}
    assert set(rows) == {1, 2} and len(asked) == 1  # the collision needs no replay
    assert rows[1]["class"] == "missed_turn" and rows[1]["earliest_start_s"] == "1.2" and rows[1]["wait"] == "start"
    assert rows[2]["class"] == "collision" and rows[2]["reason"] == "hv0"
    footer = "Non-successes: 1 collision, 0 no certified turn, 1 missed turn, 0 other (dualshield explain)"
    assert footer in printed and footer in (out / "table.md").read_text()
    assert main(["bench", "--table-only", "--out", str(out)]) == 0 and footer in capsys.readouterr().out
    # A rerun resumes: nothing is replayed again, nothing written twice.
    assert main(["explain", "--out", str(out), "--no-progress"]) == 0
    assert len(asked) == 1 and len(read_explanations(out)) == 2
    assert (out / EXPLAIN_FILE).read_text().count("\n") == 3


def test_explain_needs_a_results_file(tmp_path, capsys):
    assert main(["explain", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("dualshield explain: error: ") and "no results file" in err and err.count("\n") == 1
    assert main(["explain", "--out", str(tmp_path), "--wait-x", "start,west"]) == 2
    assert "--wait-x" in capsys.readouterr().err


@pytest.mark.slow
def test_a_turn_certified_at_once_is_a_missed_turn():
    """Slow cooperative HVs far west of the opening: the scripted U-turn from the start is
    certified at every step, so a planner that stalled here missed it. (At 1 m/s from 5 m west
    the leader could still floor it into the turn: no turn is certified before it passes.)"""
    options = {"hv_modes": ["cooperative", "cooperative"], "hv_speeds": [0.5, 0.5], "hv_x": [-6.0, -9.0]}
    assert explain_trial(0, options, (None,)) == Explanation("missed_turn", 0.0, "start")
