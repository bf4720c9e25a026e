"""The ``dualshield`` command line reports bad input in one line, exit status 2, having written nothing."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from _cli_helpers import one_line_error

from dualshield.bench import parse_planners
from dualshield.cli import main


@pytest.mark.parametrize(
    ("flags", "says"),
    [
        (["--planners", "nope"], "unknown planner(s) 'nope'; choose from dualguard_mppi, dualshield, mbd, nmpc, scripted"),
        (["--planners", " , "], "no planners given"),
        (["--configs", "0"], "--configs: must be >= 1, got 0"),
        (["--trials", "-3"], "--trials: must be >= 1, got -3"),
        (["--workers", "two"], "--workers: expected an integer, got 'two'"),
        (["--samples", "1"], "--samples: must be >= 2, got 1"),
        (["--t-hj", "0"], "--t-hj: must be a finite number > 0, got 0"),
        (["--t-hj", "nan"], "--t-hj: must be a finite number > 0"),
        (["--seed", "-1"], "--seed: must be >= 0, got -1"),
        (["--grid", "huge"], "invalid choice: 'huge' (choose from 'tiny', 'default', 'paper')"),
        (["--hv-modes", "polite"], "invalid choice: 'polite'"),
        (["--table-only"], "no finished trials in"),  # a ValueError of the subcommand itself
    ],
)
def test_bench_refuses_bad_input_in_one_line(tmp_path, capsys, flags, says):
    out = tmp_path / "results"
    out.mkdir()
    assert main(["bench", "--planners", "scripted", "--out", str(out), *flags]) == 2
    assert says in one_line_error(capsys, "dualshield bench")
    assert list(out.iterdir()) == []


def test_bench_refuses_an_out_below_a_file(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    assert main(["bench", "--planners", "scripted", "--configs", "1", "--trials", "1", "--out", str(blocker / "r")]) == 2
    assert "is not a writable directory" in one_line_error(capsys, "dualshield bench")
    assert sorted(tmp_path.iterdir()) == [blocker] and blocker.read_text() == "not a directory"


@pytest.mark.parametrize(
    ("flags", "says"),
    [
        (["--planner", "nope"], "invalid choice: 'nope' (choose from 'dualguard_mppi', 'dualshield', 'mbd', 'nmpc', 'scripted')"),
        (["--samples", "0"], "--samples: must be >= 2, got 0"),
        (["--t-hj", "-1"], "--t-hj: must be a finite number > 0, got -1"),
        (["--fps", "0"], "--fps: must be a finite number > 0, got 0"),
        (["--seed", "-2"], "--seed: must be >= 0, got -2"),
        (["--hv-modes", "polite"], "unknown HV mode 'polite'; choose from cooperative, oblivious, adversarial, random, worst_case"),
        (["--hv-modes", "random,random,random"], "needs 1 or 2 modes for --traffic paper, got 3"),
        (["--trial", "1"], "--trial wants CONFIG,TRIAL"),
        (["--grid", "huge"], "invalid choice: 'huge'"),
        (["--trial", "1,2", "--seed", "3"], "--trial fixes the seed and the HV behaviours"),  # the subcommand's own check
    ],
)
def test_run_refuses_bad_input_in_one_line(tmp_path, capsys, flags, says):
    gif = tmp_path / "episode.gif"
    assert main(["run", "--planner", "scripted", "--out", str(gif), *flags]) == 2
    assert says in one_line_error(capsys, "dualshield run")
    assert list(tmp_path.iterdir()) == []


def test_run_refuses_an_out_that_is_a_directory(tmp_path, capsys):
    assert main(["run", "--planner", "scripted", "--out", str(tmp_path)]) == 2
    assert "is a directory" in one_line_error(capsys, "dualshield run")
    assert list(tmp_path.iterdir()) == []


@pytest.fixture
def no_episode(monkeypatch):
    """``dualshield run`` with building a planner or running an episode an error: a refusal
    that comes from here was not found before the episode work."""

    def refused(*args, **kwargs):
        raise AssertionError("episode work started")

    monkeypatch.setattr("planners.registry.make_planner", refused)
    monkeypatch.setattr("dualshield.episode.run_episode", refused)


@pytest.mark.parametrize(
    ("name", "says"),
    [
        ("episode.png", "unsupported format '.png'; supported: .gif, .mp4"),
        ("episode", "unsupported format '(no suffix)'; supported: .gif, .mp4"),
        ("missing/episode.gif", "cannot be written: the directory {tmp}/missing does not exist"),
        ("blocker/episode.gif", "cannot be written: the directory {tmp}/blocker is not a directory"),
    ],
)
def test_run_refuses_an_out_it_cannot_write_before_the_episode(tmp_path, capsys, no_episode, name, says):
    blocker = tmp_path / "blocker"
    blocker.write_text("x")
    assert main(["run", "--planner", "scripted", "--out", str(tmp_path / name)]) == 2
    assert says.format(tmp=tmp_path) in one_line_error(capsys, "dualshield run")
    assert sorted(tmp_path.iterdir()) == [blocker] and blocker.read_text() == "x"


def test_run_refuses_mp4_up_front_when_no_encoder_is_installed(tmp_path, capsys, no_episode, monkeypatch):
    monkeypatch.setattr("dualshield.video.mp4_encoder", lambda: None)
    assert main(["run", "--planner", "scripted", "--out", str(tmp_path / "episode.mp4")]) == 2
    says = "writing .mp4 needs an ffmpeg encoder: pip install imageio-ffmpeg"
    assert says in one_line_error(capsys, "dualshield run")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("flags", "says"),
    [
        (["--grid", "huge"], "invalid choice: 'huge' (choose from 'tiny', 'default', 'paper')"),
        (["--t-hj", "0"], "--t-hj: must be a finite number > 0, got 0"),
        (["--failure", "nope"], "invalid choice: 'nope'"),
    ],
)
def test_precompute_refuses_bad_input_in_one_line(tmp_path, capsys, flags, says):
    cache = tmp_path / "cache"
    cache.mkdir()
    assert main(["precompute", "--grid", "tiny", "--no-progress", "--cache-dir", str(cache), *flags]) == 2
    assert says in one_line_error(capsys, "dualshield precompute")
    assert list(cache.iterdir()) == []


def test_precompute_refuses_an_unwritable_cache_before_solving(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["precompute", "--grid", "tiny", "--no-progress", "--cache-dir", str(blocker / "cache")]) == 2
    assert f"{blocker} is not a writable directory" in one_line_error(capsys, "dualshield precompute")
    assert sorted(tmp_path.iterdir()) == [blocker]


def test_a_missing_or_unknown_subcommand_is_one_line(capsys):
    assert main([]) == 2
    assert "required: command" in one_line_error(capsys, "dualshield")
    assert main(["frobnicate"]) == 2
    assert "invalid choice: 'frobnicate'" in one_line_error(capsys, "dualshield")


@pytest.mark.parametrize("where", ["before", "after"])
def test_debug_shows_the_traceback(tmp_path, where):
    command = ["bench", "--table-only", "--out", str(tmp_path)]
    argv = ["--debug", *command] if where == "before" else [*command, "--debug"]
    with pytest.raises(ValueError, match="no finished trials"):
        main(argv)


def test_planner_list_keeps_order_and_drops_repeats():
    assert parse_planners("mbd, scripted,mbd") == ["mbd", "scripted"]


def test_the_installed_command_prints_one_line_and_exits_2(tmp_path):
    # The acceptance check of issue 18, through a real process and its exit status.
    command = [sys.executable, "-c", "import sys; from dualshield.cli import main; sys.exit(main())"]
    done = subprocess.run([*command, "bench", "--planners", "nope"], cwd=tmp_path, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 2
    assert done.stdout == "" and len(done.stderr.splitlines()) == 1
    assert done.stderr.startswith("dualshield bench: error: argument --planners: unknown planner(s) 'nope'")
    assert list(Path(tmp_path).iterdir()) == []


def test_precompute_of_the_lane_game_builds_its_two_files(shield_cache_dir, capsys):
    """``precompute --game lane`` builds (or validates) the lane game and the post game, and says
    where each went."""
    args = ["precompute", "--grid", "tiny", "--game", "lane", "--no-progress", "--cache-dir", str(shield_cache_dir)]
    assert main(args) == 0
    lines = capsys.readouterr().out.splitlines()
    assert [line.split(":")[0] for line in lines] == ["lane", "post"]
    assert all(Path(line.split(": ", 1)[1].split()[0]).is_file() for line in lines)
