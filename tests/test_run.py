"""``dualshield run`` end to end: one episode written as a GIF."""

from __future__ import annotations

import imageio.v3 as iio
import numpy as np
import pytest

from dualshield.cli import main
from dualshield.run import parse_hv_modes, parse_trial
from dualshield.video import write_gif


def test_run_writes_a_gif_of_the_episode(tmp_path, capsys):
    out = tmp_path / "episode.gif"
    assert main(["run", "--planner", "scripted", "--seed", "3", "--hv-modes", "cooperative", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "cooperative, cooperative" in printed and "wrote" in printed
    frames = iio.imread(out, index=None)
    steps = int(printed.split("the episode ran ")[1].split()[0])
    assert frames.shape[0] == steps + 1 and frames.shape[-1] == 3
    assert not np.array_equal(frames[0], frames[-1])  # things moved


def test_hv_modes_flag_is_validated():
    assert parse_hv_modes("adversarial") == ["adversarial", "adversarial"]
    assert parse_hv_modes("random,oblivious") == ["random", "oblivious"]
    assert parse_hv_modes("worst_case,random") == ["worst_case", "random"]
    with pytest.raises(Exception, match="unknown HV mode"):
        parse_hv_modes("polite")
    with pytest.raises(Exception, match="modes"):
        parse_hv_modes("random,random,random")


def test_write_gif_rejects_bad_frames(tmp_path):
    with pytest.raises(ValueError, match="no frames"):
        write_gif([], tmp_path / "a.gif")
    with pytest.raises(ValueError, match="shape"):
        write_gif([np.zeros((4, 4, 3), np.uint8), np.zeros((4, 5, 3), np.uint8)], tmp_path / "a.gif")
    path = write_gif([np.zeros((4, 4, 3), np.uint8), np.full((4, 4, 3), 255, np.uint8)], tmp_path / "b.gif", fps=5)
    assert iio.imread(path, index=None).shape == (2, 4, 4, 3)


def test_run_with_a_diffusion_planner_prints_the_episode_metrics(tmp_path, capsys):
    out = tmp_path / "mbd.gif"
    argv = ["run", "--planner", "mbd", "--samples", "64", "--hv-modes", "cooperative", "--out", str(out)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert printed.startswith("mbd, seed 0") and "jerk" in printed and "mean planning time" in printed
    assert out.exists()


def test_trial_flag_replays_the_benchmark_row(tmp_path, capsys):
    from dualshield.trials import trial_plan

    assert parse_trial("2,7") == (2, 7)
    for bad in ("2", "a,b", "-1,0"):
        with pytest.raises(Exception, match="--trial"):
            parse_trial(bad)
    expected = next(t for t in trial_plan(["scripted"], 2, 3, 0) if (t.config, t.trial) == (1, 2))
    out = tmp_path / "replay.gif"
    assert main(["run", "--planner", "scripted", "--trial", "1,2", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert printed.startswith(f"scripted, trial 1,2 (seed {expected.seed})")
    # --trial fixes the seed: a --seed next to it is refused (tests/test_cli.py checks the message).
    assert main(["run", "--planner", "scripted", "--trial", "1,2", "--seed", "4", "--out", str(out)]) == 2
