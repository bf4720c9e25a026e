"""``dualshield bench``: trial plan, end-to-end run in workers, resumption, the table redrawn."""

import pytest

from dualshield import bench
from dualshield.bench import redraw_table, run_benchmark
from dualshield.cli import main
from dualshield.results import ResultsFile
from dualshield.trials import trial_plan


def test_the_plan_is_deterministic_and_shared_by_planners():
    plan = trial_plan(["mbd", "nmpc"], configs=2, trials=3, master_seed=7)
    assert plan == trial_plan(["mbd", "nmpc"], configs=2, trials=3, master_seed=7)
    assert len(plan) == 12 and len({t.seed for t in plan}) == 6
    by_planner = {p: [(t.config, t.trial, t.seed, t.hv_speeds, t.hv_x) for t in plan if t.planner == p] for p in ("mbd", "nmpc")}
    assert by_planner["mbd"] == by_planner["nmpc"]
    speeds = {t.config: t.hv_speeds for t in plan}
    assert speeds[0] != speeds[1] and all(0.5 <= v <= 2.0 for v in speeds[0])
    assert trial_plan(["mbd"], 2, 3, master_seed=8)[0].seed != plan[0].seed
    with pytest.raises(ValueError, match="suite"):
        trial_plan(["mbd"], 1, 1, 0, suite="polite")


def test_two_trial_bench_end_to_end_in_worker_processes(tmp_path, capsys):
    out = tmp_path / "bench"
    argv = ["bench", "--planners", "scripted,mbd", "--configs", "1", "--trials", "2", "--workers", "2",
            "--samples", "32", "--out", str(out), "--hv-modes", "cooperative", "--figures"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    rows = ResultsFile(out).read()
    assert sorted((r["planner"], r["trial"]) for r in rows) == [("mbd", 0), ("mbd", 1), ("scripted", 0), ("scripted", 1)]
    assert all(r["hv_modes"] == "cooperative|cooperative" and r["steps"] >= 1 for r in rows)
    assert "| mbd |" in printed and "| scripted |" in printed
    assert (out / "table.md").read_text() in printed
    assert (out / "outcomes.png").exists() and (out / "clearance.pdf").exists()
    # The table comes back from the results file alone.
    assert main(["bench", "--table-only", "--out", str(out)]) == 0
    assert "| mbd |" in capsys.readouterr().out


def test_an_interrupted_bench_resumes_and_skips_finished_trials(tmp_path, monkeypatch):
    out = tmp_path / "bench"
    calls = []
    original = bench._run_trial
    monkeypatch.setattr(bench, "_run_trial", lambda trial: calls.append(trial.key) or original(trial))
    run_benchmark(["scripted"], configs=1, trials=3, workers=1, out=out, progress=False)
    assert len(calls) == 3
    results = ResultsFile(out)
    # Killed while writing the last row: it is torn.
    results.path.write_bytes(results.path.read_bytes()[:-15])
    finished = results.finished_keys()
    assert len(finished) == 2
    calls.clear()
    run_benchmark(["scripted"], configs=1, trials=3, workers=1, out=out, progress=False)
    assert calls == [key for key in [("scripted", 0, 0), ("scripted", 0, 1), ("scripted", 0, 2)] if key not in finished]
    assert len(results.read()) == 3
    table = redraw_table(out)
    assert "| scripted |" in table and "| 3 |" in table


def test_a_rerun_with_other_settings_is_refused(tmp_path):
    out = tmp_path / "bench"
    run_benchmark(["scripted"], configs=1, trials=1, workers=1, out=out, progress=False)
    with pytest.raises(ValueError, match="other settings"):
        run_benchmark(["scripted"], configs=2, trials=1, workers=1, out=out, progress=False)
    with pytest.raises(ValueError, match="unknown planner"):
        run_benchmark(["nope"], configs=1, trials=1, workers=1, out=tmp_path / "x", progress=False)
