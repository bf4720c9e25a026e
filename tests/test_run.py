"""``dualshield run`` end to end: one episode written as a GIF (or an MP4)."""

from __future__ import annotations

import imageio.v3 as iio
import numpy as np
import pytest

from dualshield.cli import main
from dualshield.run import modes_for, parse_hv_modes, parse_trial
from dualshield.video import check_video_path, mp4_encoder, write_gif, write_video


def test_run_writes_a_gif_of_the_episode(tmp_path, capsys):
    out = tmp_path / "episode.gif"
    assert main(["run", "--planner", "scripted", "--seed", "3", "--hv-modes", "cooperative", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "cooperative, cooperative" in printed and "wrote" in printed
    frames = iio.imread(out, index=None)
    steps = int(printed.split("the episode ran ")[1].split()[0])
    assert frames.shape[0] == steps + 1 and frames.shape[-1] == 3
    assert not np.array_equal(frames[0], frames[-1])  # things moved


def test_hv_modes_flag_is_validated_for_the_traffic():
    assert modes_for(parse_hv_modes("adversarial"), "paper") == ["adversarial", "adversarial"]
    assert modes_for(parse_hv_modes("random,oblivious"), "paper") == ["random", "oblivious"]
    assert modes_for(parse_hv_modes("worst_case,random"), "paper") == ["worst_case", "random"]
    assert modes_for(parse_hv_modes("cooperative"), "dense") == ["cooperative"] * 8
    assert modes_for(None, "dense") is None
    with pytest.raises(Exception, match="unknown HV mode"):
        parse_hv_modes("polite")
    with pytest.raises(ValueError, match="--hv-modes needs 1 or 2 modes for --traffic paper, got 3"):
        modes_for(parse_hv_modes("random,random,random"), "paper")


def test_write_gif_rejects_bad_frames(tmp_path):
    with pytest.raises(ValueError, match="no frames"):
        write_gif([], tmp_path / "a.gif")
    with pytest.raises(ValueError, match="shape"):
        write_gif([np.zeros((4, 4, 3), np.uint8), np.zeros((4, 5, 3), np.uint8)], tmp_path / "a.gif")
    path = write_gif([np.zeros((4, 4, 3), np.uint8), np.full((4, 4, 3), 255, np.uint8)], tmp_path / "b.gif", fps=5)
    assert iio.imread(path, index=None).shape == (2, 4, 4, 3)


def test_video_path_refuses_what_it_could_not_write_and_creates_nothing(tmp_path, monkeypatch):
    assert check_video_path(tmp_path / "a.GIF") == tmp_path / "a.GIF"  # the suffix in any case
    with pytest.raises(ValueError, match=r"--out .*x\.webm: unsupported format '\.webm'; supported: \.gif, \.mp4"):
        check_video_path(tmp_path / "x.webm", "--out")
    with pytest.raises(ValueError, match="is a directory"):
        check_video_path(tmp_path)
    with pytest.raises(ValueError, match="does not exist"):
        write_video([np.zeros((4, 4, 3), np.uint8)], tmp_path / "missing" / "a.gif")
    existing = tmp_path / "old.gif"
    existing.write_bytes(b"old")
    monkeypatch.setattr("dualshield.video.os.access", lambda path, mode: False)  # as root, chmod would not do
    with pytest.raises(ValueError, match="no permission to write in"):
        check_video_path(tmp_path / "new.gif")
    monkeypatch.setattr("dualshield.video.os.access", lambda path, mode: path != existing)
    with pytest.raises(ValueError, match="the file exists and is not writable"):
        check_video_path(existing)
    assert sorted(tmp_path.iterdir()) == [existing] and existing.read_bytes() == b"old"


def test_write_video_writes_the_format_of_the_suffix(tmp_path):
    frames = [np.full((200, 1040, 3), value, np.uint8) for value in (0, 120, 255)]
    gif = write_video(frames, tmp_path / "a.gif", fps=5)
    assert iio.imread(gif, index=None).shape == (3, 200, 1040, 3)
    if mp4_encoder() is None:
        pytest.skip("no MP4 encoder installed (pip install imageio-ffmpeg)")
    mp4 = write_video(frames, tmp_path / "a.mp4", fps=5)
    assert mp4.read_bytes()[4:8] == b"ftyp"  # an MP4 container
    decoded = iio.imread(mp4, index=None, plugin="FFMPEG" if mp4_encoder() == "FFMPEG" else "pyav")
    assert decoded.shape == (3, 200, 1040, 3)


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


def test_until_success_ends_the_episode_at_the_success(tmp_path, capsys):
    out = tmp_path / "short.gif"
    argv = ["run", "--planner", "scripted", "--seed", "3", "--hv-modes", "cooperative", "--out", str(out)]
    assert main(argv + ["--until-success"]) == 0
    printed = capsys.readouterr().out
    steps = int(printed.split("the episode ran ")[1].split()[0])
    assert ": success;" in printed and steps < 100
    completion = float(printed.split("completion time ")[1].split()[0])
    from highway_uturn.constants import DT, SUCCESS_HOLD_STEPS

    # It ended on the step that completed the hold in the target state, which began at T_c.
    assert steps == round(completion / DT) + SUCCESS_HOLD_STEPS - 1
    assert iio.imread(out, index=None).shape[0] == steps + 1


def test_contours_draw_the_value_field_and_a_legend(tiny_value_functions, shield_cache_dir, tmp_path, capsys,
                                                   monkeypatch):
    monkeypatch.setenv("DUALSHIELD_CACHE_DIR", str(shield_cache_dir))
    plain, drawn = tmp_path / "plain.gif", tmp_path / "contours.gif"
    argv = ["run", "--planner", "scripted", "--seed", "3", "--hv-modes", "cooperative", "--grid", "tiny",
            "--game", "paper", "--until-success"]
    assert main(argv + ["--out", str(plain)]) == 0
    assert main(argv + ["--contours", "--out", str(drawn)]) == 0
    assert "stepped in at 0 of" in capsys.readouterr().out  # the scripted controller has no shield
    first_plain, first_drawn = iio.imread(plain, index=0), iio.imread(drawn, index=0)
    assert first_plain.shape == first_drawn.shape and not np.array_equal(first_plain, first_drawn)


def test_the_recorder_rings_the_ev_where_the_shield_stepped_in():
    import gymnasium

    import highway_uturn  # noqa: F401
    from dualshield.video import FrameRecorder
    from planners.base import PlanRecord
    from shield import ShieldResult

    def record(intervened):
        shield = ShieldResult(np.zeros(2), np.ones(2), intervened, True, 0.1, "backup")
        return PlanRecord(np.zeros((3, 2)), np.zeros((4, 4)), np.zeros((0, 4, 4)), np.zeros(2), shield)

    env = gymnasium.make("uturn-v0", render_mode="rgb_array")
    try:
        obs, _ = env.reset(seed=0)
        recorder = FrameRecorder(legend=False)
        recorder(env, obs, record(False))
        recorder(env, obs, record(True))
        assert recorder.interventions == 1 and not np.array_equal(recorder.frames[0], recorder.frames[1])
        with_legend = FrameRecorder()
        with_legend(env, obs, record(False))
        assert not np.array_equal(with_legend.frames[0], recorder.frames[0])
    finally:
        env.close()
