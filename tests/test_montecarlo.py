"""dualshield.montecarlo: chunked, journaled margin checks that resume after a kill."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dualshield.montecarlo import chunk_sizes, read_journal, run_chunked, summarise

CALLS: list[tuple[int, int]] = []
CRASH_AT: list[int] = []  # chunk indices that raise, as a kill would stop the run there


def fake_share(spec: dict, n: int, seed: tuple[int, int]) -> dict:
    """A check whose outcome depends only on its seed: one unsafe rollout in chunk ``spec["bad"]``."""
    CALLS.append(seed)
    if seed[1] in CRASH_AT:
        raise RuntimeError("killed")
    clearance = float(np.random.default_rng(seed).uniform(0.05, 1.0))
    unsafe = int(seed[1] == spec.get("bad"))
    return dict(rollouts=n, collisions=unsafe, unsafe=unsafe, drawn=2 * n, min_clearance=clearance - unsafe,
                worst=[seed[1]])


@pytest.fixture(autouse=True)
def _clear_calls():
    CALLS.clear()
    CRASH_AT.clear()


def test_chunk_sizes():
    assert chunk_sizes(10, 4) == [4, 4, 2]
    assert chunk_sizes(3, 5) == [3]
    with pytest.raises(ValueError, match="positive"):
        chunk_sizes(0, 5)
    with pytest.raises(ValueError, match="positive"):
        chunk_sizes(5, 0)


def test_totals_and_independent_chunk_seeds():
    results = run_chunked(fake_share, {"bad": 2}, 10, seed=7, chunk=3, report=None)
    assert [r["rollouts"] for r in results] == [3, 3, 3, 1]
    assert CALLS == [(7, 0), (7, 1), (7, 2), (7, 3)]
    total = summarise(results)
    assert total["rollouts"] == 10 and total["unsafe"] == 1 and total["collisions"] == 1 and total["drawn"] == 20
    assert total["min_clearance"] == results[2]["min_clearance"] < 0 and total["worst"] == [2]


def test_a_killed_check_resumes_without_repeating_a_chunk(tmp_path):
    journal = tmp_path / "check.jsonl"
    CRASH_AT.append(2)
    with pytest.raises(RuntimeError, match="killed"):
        run_chunked(fake_share, {}, 12, chunk=3, journal=journal, report=None)
    assert len(journal.read_text().splitlines()) == 3  # the header and chunks 0, 1
    CALLS.clear()
    CRASH_AT.clear()
    lines = []
    results = run_chunked(fake_share, {}, 12, chunk=3, journal=journal, report=lines.append)
    assert CALLS == [(0, 2), (0, 3)] and [r["chunk"] for r in results] == [0, 1, 2, 3]
    assert lines[0].startswith("resuming") and "12/12 done" in lines[-1]
    # A check with another description is another check: refused, not mixed in.
    with pytest.raises(ValueError, match="not the journal of this check"):
        run_chunked(fake_share, {"bad": 0}, 12, chunk=3, journal=journal, report=None)


def test_resume_runs_only_the_missing_chunks_and_matches_a_fresh_run(tmp_path):
    spec = {"bad": 1}
    fresh = run_chunked(fake_share, spec, 12, seed=3, chunk=3, report=None)
    journal = tmp_path / "check.jsonl"
    run_chunked(fake_share, spec, 12, seed=3, chunk=3, journal=journal, report=None)
    lines = journal.read_text().splitlines()
    # Keep chunks 0 and 2, and tear the line of chunk 3 as a kill mid-write would.
    journal.write_text("\n".join([lines[0], lines[1], lines[3], lines[4][:20]]) + "\n")
    CALLS.clear()
    resumed = run_chunked(fake_share, spec, 12, seed=3, chunk=3, journal=journal, report=None)
    assert sorted(CALLS) == [(3, 1), (3, 3)]
    assert resumed == fresh
    assert read_journal(journal, json.loads(lines[0])).keys() == {0, 1, 2, 3}


def test_a_journal_of_another_size_or_seed_is_refused(tmp_path):
    journal = tmp_path / "check.jsonl"
    run_chunked(fake_share, {}, 6, seed=0, chunk=3, journal=journal, report=None)
    for kwargs in ({"seed": 1}, {"chunk": 2}):
        with pytest.raises(ValueError, match="not the journal of this check"):
            run_chunked(fake_share, {}, 6, journal=journal, report=None, **{"seed": 0, "chunk": 3, **kwargs})
    with pytest.raises(ValueError, match="workers"):
        run_chunked(fake_share, {}, 6, workers=0, report=None)


def test_a_torn_header_starts_afresh(tmp_path):
    journal = tmp_path / "check.jsonl"
    journal.write_text('{"spec": {')
    results = run_chunked(fake_share, {}, 4, chunk=2, journal=journal, report=None)
    assert len(results) == 2 and len(journal.read_text().splitlines()) == 3


def test_run_check_reads_the_shared_flags_and_refuses_another_checks_journal(tmp_path, capsys):
    import argparse

    from dualshield.margin import violation_bound
    from dualshield.montecarlo import add_check_arguments, run_check

    parser = argparse.ArgumentParser(prog="check_fake.py")
    add_check_arguments(parser, str(tmp_path / "journal_seed{seed}.jsonl"))
    args = parser.parse_args(["--rollouts", "10", "--chunk", "4", "--workers", "1", "--seed", "3"])
    total, bound, seconds = run_check(parser, fake_share, {"bad": 1}, args)
    assert (tmp_path / "journal_seed3.jsonl").exists()
    assert (total["rollouts"], total["chunks"], total["unsafe"]) == (10, 3, 1) and seconds >= 0
    assert bound == violation_bound(1, 10)
    assert CALLS == [(3, 0), (3, 1), (3, 2)]
    with pytest.raises(SystemExit) as exit_info:
        run_check(parser, fake_share, {"bad": 2}, args)
    assert exit_info.value.code == 2
    error = capsys.readouterr().err
    assert error.startswith("check_fake.py: error: ") and "is not the journal of this check" in error


def test_the_default_journal_is_the_template_filled_with_the_flags():
    """A check's default journal is spelt once: the template its help shows, filled in."""
    import argparse

    from dualshield.montecarlo import add_check_arguments, journal_path

    parser = argparse.ArgumentParser()
    parser.add_argument("--delta", type=float, default=0.3)
    add_check_arguments(parser, "check_results/margin_delta{delta:g}_seed{seed}.jsonl")
    assert "check_results/margin_delta{delta:g}_seed{seed}.jsonl" in parser.format_help().replace("\n", "").replace(" ", "")
    assert journal_path(parser.parse_args(["--seed", "4"])) == "check_results/margin_delta0.3_seed4.jsonl"
    assert journal_path(parser.parse_args(["--journal", "mine.jsonl"])) == "mine.jsonl"
