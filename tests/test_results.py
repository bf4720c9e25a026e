"""The results file: typed round trip, torn lines after a kill, refusing mixed settings, the lock."""

import math
import os

import pytest

from dualshield.metrics import TrialMetrics
from dualshield.results import LOCK_FILE, ResultsFile, ResultsLockedError, locked, read_sidecar, trial_row, write_sidecar
from dualshield.trials import Trial


def _row(trial_index: int, success: bool = True):
    trial = Trial("mbd", 0, trial_index, 1234 + trial_index, (1.0, 1.5), (-6.0, -9.0), "paper")
    metrics = TrialMetrics(
        success=success, completion_time=4.2 if success else math.nan, collision=not success,
        collided_with=None if success else "hv1", min_clearance_paper=0.25, min_clearance_footprint=0.1,
        jerk=2.5, planning_time_mean=0.05, planning_time_p95=0.07, steps=100,
    )
    return trial_row(trial, ("cooperative", "adversarial"), metrics, 12.5)


def test_round_trip_keeps_types(tmp_path):
    results = ResultsFile(tmp_path)
    results.append(_row(0))
    results.append(_row(1, success=False))
    rows = results.read()
    assert [r["trial"] for r in rows] == [0, 1]
    assert rows[0]["success"] is True and rows[1]["collision"] is True
    assert rows[0]["collided_with"] is None and rows[1]["collided_with"] == "hv1"
    assert math.isnan(rows[1]["completion_time"]) and rows[0]["completion_time"] == 4.2
    assert rows[0]["hv_modes"] == "cooperative|adversarial"
    assert results.finished_keys() == {("mbd", 0, 0), ("mbd", 0, 1)}


def test_a_torn_last_line_is_dropped_and_repaired(tmp_path):
    results = ResultsFile(tmp_path)
    results.append(_row(0))
    results.append(_row(1))
    data = results.path.read_bytes()
    results.path.write_bytes(data[:-20])  # killed in the middle of writing trial 1
    assert results.finished_keys() == {("mbd", 0, 0)}
    results.append(_row(2))
    assert [r["trial"] for r in results.read()] == [0, 2]


def test_a_damaged_middle_line_is_refused(tmp_path):
    results = ResultsFile(tmp_path)
    for i in range(3):
        results.append(_row(i))
    lines = results.path.read_text().splitlines(keepends=True)
    lines[2] = "mbd,0,1\n"
    results.path.write_text("".join(lines))
    with pytest.raises(ValueError, match="line 3"):
        results.read()


def test_sidecar_refuses_other_settings(tmp_path):
    write_sidecar(tmp_path, {"configs": 10, "planners": ["mbd"]}, {})
    write_sidecar(tmp_path, {"configs": 10, "planners": ["mbd"]}, {})  # same settings: resume
    with pytest.raises(ValueError, match="other settings"):
        write_sidecar(tmp_path, {"configs": 5, "planners": ["mbd"]}, {})


def test_sidecar_accepts_added_planners(tmp_path):
    write_sidecar(tmp_path, {"configs": 10, "planners": ["mbd"]}, {})
    merged = write_sidecar(tmp_path, {"configs": 10, "planners": ["nmpc", "mbd"]}, {})
    assert merged["planners"] == ["mbd", "nmpc"]
    assert read_sidecar(tmp_path)["settings"]["planners"] == ["mbd", "nmpc"]
    # Rerunning a subset keeps every planner already recorded.
    assert write_sidecar(tmp_path, {"configs": 10, "planners": ["nmpc"]}, {})["planners"] == ["mbd", "nmpc"]


def test_the_lock_admits_one_holder_at_a_time(tmp_path):
    out = tmp_path / "new" / "results"
    with locked(out):
        assert (out / LOCK_FILE).read_text() == f"{os.getpid()}\n"
        # flock locks belong to an open file, so a second open in this process conflicts too.
        with pytest.raises(ResultsLockedError, match=f"in use by another benchmark \\(pid {os.getpid()}\\)"):
            with locked(out):
                pass
    with locked(out):  # released when the block ends
        pass
