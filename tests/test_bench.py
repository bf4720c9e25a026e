"""``dualshield bench``: trial plan, end-to-end run in workers, resumption (after a real kill
too), one benchmark per results directory, the table redrawn."""

import contextlib
import csv
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from dualshield import jobs
from dualshield.bench import redraw_table, run_benchmark
from dualshield.cli import main
from dualshield.results import LOCK_FILE, RESULTS_FILE, ResultsFile, read_sidecar
from dualshield.trials import trial_plan

# The command line as a process of its own (what `dualshield` runs), and a small benchmark
# for it: the scripted planner needs no value functions; its 16 trials take about a second
# after the workers' start-up of a few.
COMMAND = [sys.executable, "-c", "import sys; from dualshield.cli import main; sys.exit(main())"]
SMALL = ["bench", "--planners", "scripted", "--configs", "2", "--trials", "8", "--workers", "2"]
SMALL_TRIALS = 16
TIMING_COLUMNS = {"wall_time_s", "planning_time_mean", "planning_time_p95"}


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


def test_dense_traffic_trials_hold_its_hvs_and_the_sidecar_says_so(tmp_path, capsys):
    plan = trial_plan(["scripted"], configs=2, trials=1, master_seed=0, traffic="dense")
    assert all(len(t.hv_speeds) == len(t.hv_x) == 8 for t in plan)
    assert plan[0].reset_options()["hv_count"] == 6 and plan[0].reset_options()["oncoming_count"] == 2
    paper = trial_plan(["scripted"], configs=2, trials=1, master_seed=0)
    assert [t.seed for t in plan] == [t.seed for t in paper] and "hv_count" not in paper[0].reset_options()
    with pytest.raises(ValueError, match="unknown traffic 'rush'"):
        trial_plan(["scripted"], 1, 1, 0, traffic="rush")
    out = tmp_path / "dense"
    argv = ["bench", "--planners", "scripted", "--configs", "1", "--trials", "2", "--workers", "1",
            "--traffic", "dense", "--hv-modes", "oblivious", "--out", str(out)]
    assert main(argv) == 0
    assert "traffic 'dense'" in capsys.readouterr().out
    rows = ResultsFile(out).read()
    assert len(rows) == 2 and all(r["hv_modes"] == "|".join(["oblivious"] * 8) for r in rows)
    assert read_sidecar(out)["settings"]["traffic"] == "dense"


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
    original = jobs._run_trial
    monkeypatch.setattr(jobs, "_run_trial", lambda trial: calls.append(trial.key) or original(trial))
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


def _rows_by_trial(out: Path) -> dict[tuple[str, str, str], dict[str, str]]:
    """The results file's rows as written (text), by trial, timings left out; each trial once."""
    with open(out / RESULTS_FILE, newline="", encoding="utf-8") as handle:
        rows = list(csv.DictReader(handle))
    keys = [(row["planner"], row["config"], row["trial"]) for row in rows]
    assert len(keys) == len(set(keys)), f"a trial appears twice in {out}"
    return {key: {k: v for k, v in row.items() if k not in TIMING_COLUMNS} for key, row in zip(keys, rows)}


def _wait_until(ready: Callable[[], bool], process: subprocess.Popen, timeout: float = 180.0) -> None:
    """Poll ``ready`` while ``process`` runs."""
    deadline = time.monotonic() + timeout
    while not ready():
        assert process.poll() is None, "the benchmark ended too early"
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.01)


@pytest.mark.slow
def test_a_killed_bench_resumes_to_the_rows_of_an_uninterrupted_run(tmp_path, capsys):
    killed, reference = tmp_path / "killed", tmp_path / "reference"
    command = [*COMMAND, *SMALL, "--out", str(killed)]
    # Its own session, so that the workers it leaves behind can be cleaned up as a group.
    first = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    lock, results = killed / LOCK_FILE, killed / RESULTS_FILE
    try:
        # While it runs (its workers starting), a second benchmark on the same directory is
        # refused, not interleaved.
        _wait_until(lambda: lock.exists() and lock.read_text().strip() == str(first.pid), first)
        assert main([*SMALL, "--out", str(killed)]) == 2
        assert f"in use by another benchmark (pid {first.pid})" in capsys.readouterr().err
        _wait_until(lambda: results.exists() and results.read_bytes().count(b"\n") >= 3, first)  # header, 2 rows
        workers = _children(first.pid)
        assert workers, "the benchmark runs its trials in worker processes"
        os.kill(first.pid, signal.SIGKILL)
        first.wait()
        # The orphaned workers notice and end themselves instead of finishing trials for no one.
        deadline = time.monotonic() + 20
        while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not any(_alive(pid) for pid in workers), "orphaned benchmark workers kept running"
        # Two workers finish trials out of the plan's order; make it certain here: the plan's
        # first trial goes, as if its worker were still running it when the kill came ...
        lines = results.read_text().splitlines(keepends=True)
        results.write_text("".join(line for line in lines if not line.startswith("scripted,0,0,")))
        finished = len(ResultsFile(killed).read())
        assert 0 < finished < SMALL_TRIALS - 1, "the kill must land mid-run"
        with open(results, "a", encoding="utf-8") as handle:
            handle.write("scripted,1,5,4242")  # ... and the kill tore a line
        # Resumed at once.
        resumed = subprocess.run(command, capture_output=True, text=True, timeout=300)
        assert resumed.returncode == 0, resumed.stderr
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(first.pid, signal.SIGKILL)
        first.wait()
    assert main([*SMALL, "--out", str(reference)]) == 0
    expected = _rows_by_trial(reference)
    assert len(expected) == SMALL_TRIALS
    assert _rows_by_trial(killed) == expected


def _children(pid: int) -> list[int]:
    """The pids of the live processes whose parent is ``pid`` (Linux ``/proc``)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError, IndexError, ValueError):
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if int(fields[1]) == pid:
                found.append(int(stat.parent.name))
    return found


def _alive(pid: int) -> bool:
    """Whether ``pid`` is a process that has not ended (a zombie counts as ended)."""
    with contextlib.suppress(OSError, IndexError):
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    return False


_HOLD_LOCK = """
import sys
from pathlib import Path
from dualshield.results import locked
with locked(Path(sys.argv[1])):
    print("held", flush=True)
    sys.stdin.read()
"""


def test_a_second_bench_on_the_same_out_is_refused_and_a_kill_leaves_no_stale_lock(tmp_path, capsys):
    out = tmp_path / "bench"
    argv = ["bench", "--planners", "scripted", "--configs", "1", "--trials", "1", "--workers", "1", "--out", str(out)]
    holder = subprocess.Popen([sys.executable, "-c", _HOLD_LOCK, str(out)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == "held\n"
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("dualshield bench: error: ")
        assert f"in use by another benchmark (pid {holder.pid})" in err
        assert [path.name for path in out.iterdir()] == [LOCK_FILE]  # nothing else written
    finally:
        holder.kill()
        holder.wait()
    assert main(argv) == 0
    assert len(ResultsFile(out).read()) == 1


def test_ray_runs_the_same_rows_as_the_process_pool(tmp_path):
    """A 2-trial sweep as Ray actors on a local ``ray.init(num_cpus=2)``: the rows of the
    process pool's, all but the timings."""
    ray = pytest.importorskip("ray")
    pooled = tmp_path / "process"
    run_benchmark(["scripted"], configs=1, trials=2, workers=2, out=pooled, progress=False)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        actors = tmp_path / "ray"
        run_benchmark(["scripted"], configs=1, trials=2, workers=2, out=actors, progress=False, backend="ray")
        assert ray.is_initialized()  # a Ray the caller started is the caller's to shut down
    finally:
        ray.shutdown()

    def rows(out):
        return sorted(tuple((k, repr(v)) for k, v in row.items() if k not in TIMING_COLUMNS)  # repr: nan == nan
                      for row in ResultsFile(out).read())

    assert len(rows(actors)) == 2 and rows(actors) == rows(pooled)


def test_bad_backends_are_refused_before_anything_is_written(tmp_path, capsys, monkeypatch):
    out = tmp_path / "x"
    with pytest.raises(ValueError, match="backend"):
        run_benchmark(["scripted"], configs=1, trials=1, workers=1, out=out, progress=False, backend="dask")
    with pytest.raises(ValueError, match="address"):
        run_benchmark(["scripted"], configs=1, trials=1, workers=1, out=out, progress=False, address="auto")
    monkeypatch.setitem(sys.modules, "ray", None)  # Ray not installed
    assert main(["bench", "--planners", "scripted", "--configs", "1", "--trials", "1", "--backend", "ray",
                 "--out", str(out)]) == 2
    assert 'pip install -e ".[ray]"' in capsys.readouterr().err
    assert not (out / RESULTS_FILE).exists()


def test_an_unreachable_ray_cluster_is_one_line_and_no_rows(tmp_path, capsys):
    pytest.importorskip("ray")
    out = tmp_path / "x"
    assert main(["bench", "--planners", "scripted", "--configs", "1", "--trials", "1", "--backend", "ray",
                 "--address", "127.0.0.1:1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "cannot start Ray at 127.0.0.1:1" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_the_value_functions_files_are_the_ones_loading_reads(tiny_value_functions, shield_cache_dir, tmp_path,
                                                              monkeypatch):
    """What Ray ships to its actors: the cache files ``load_value_functions`` reads, installed
    into a node's empty cache and loaded there without a solve."""
    from shield import load_value_functions
    from shield.values.cache import value_function_files
    from shield.values.paths import ENV_VAR

    paths = value_function_files("tiny", "paper", cache_dir=shield_cache_dir)
    assert [p.name.split("-")[0] for p in paths] == ["hv", "post"] and all(p.exists() for p in paths)
    node = tmp_path / "node-cache"
    monkeypatch.setenv(ENV_VAR, str(node))
    jobs._install_cache_files({p.name: p.read_bytes() for p in paths})
    assert sorted(p.name for p in node.iterdir()) == sorted(p.name for p in paths)
    monkeypatch.setattr("shield.values.precompute.solve", lambda *a, **k: pytest.fail("solved again"))
    loaded = load_value_functions("tiny", "footprint", progress=False, game="paper")
    assert loaded.hv.metadata["path"] == str(node / paths[0].name)
    assert loaded.hv.metadata["created"] == tiny_value_functions.hv.metadata["created"]  # the same solve
