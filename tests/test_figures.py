"""dualshield.figures: the plotted rates and spreads are the results file's, per planner and mix."""

from __future__ import annotations

import math

import matplotlib
import numpy as np
import pytest
from matplotlib._pylab_helpers import Gcf
from matplotlib.axes import Axes

from _cli_helpers import one_line_error
from dualshield import figures
from dualshield.figures import _distribution, _outcome_bars, behaviour_mix, draw_figures
from dualshield.metrics import TrialMetrics
from dualshield.results import ResultsFile, trial_row, write_sidecar
from dualshield.trials import Trial


def _row(planner, index, modes, success, clearance, time_mean):
    trial = Trial(planner, 0, index, 100 + index, (1.0, 1.5), (-3.0, -7.0), "paper")
    metrics = TrialMetrics(
        success=success, completion_time=4.0 if success else math.nan, collision=not success,
        collided_with=None if success else "hv0", min_clearance_paper=clearance + 0.1,
        min_clearance_footprint=clearance, jerk=1.0, planning_time_mean=time_mean, planning_time_p95=time_mean,
        steps=100,
    )
    return trial_row(trial, modes, metrics, 1.0)


# mbd: mix A (cooperative+oblivious, written in both orders) 2 of 3 succeed; mix B 0 of 1.
# dualshield: mix A 1 of 1; no trial of mix B. "nmpc" is in the sidecar but has no rows.
ROWS = [
    _row("mbd", 0, ("cooperative", "oblivious"), True, 0.20, 0.05),
    _row("mbd", 1, ("oblivious", "cooperative"), True, 0.30, 0.06),
    _row("mbd", 2, ("cooperative", "oblivious"), False, -0.10, 0.07),
    _row("mbd", 3, ("adversarial", "adversarial"), False, math.nan, 0.08),
    _row("dualshield", 0, ("oblivious", "cooperative"), True, 0.40, 0.20),
]


def _results(tmp_path, rows=ROWS):
    write_sidecar(tmp_path, {"planners": ["mbd", "nmpc", "dualshield"]}, {})
    results = ResultsFile(tmp_path)
    for row in rows:
        results.append(row)
    return tmp_path


def test_behaviour_mix_ignores_the_order():
    assert behaviour_mix("oblivious|cooperative") == behaviour_mix("cooperative|oblivious") == "cooperative+oblivious"
    assert behaviour_mix("adversarial") == "adversarial"


def test_outcome_bars_are_the_rates_per_planner_and_mix(tmp_path):
    rows = ResultsFile(_results(tmp_path)).read()
    figure = _outcome_bars(rows, ["dualshield", "mbd"])
    success, collision = figure.axes
    labels = [t.get_text() for t in success.get_xticklabels()]
    assert labels == ["adversarial+adversarial", "cooperative+oblivious"]
    heights = {axis: [[bar.get_height() for bar in c] for c in axis.containers] for axis in (success, collision)}
    # containers: one per planner, bars in the mixes' order; NaN where a planner has no trial.
    np.testing.assert_allclose(heights[success], [[np.nan, 100.0], [0.0, 200 / 3]])
    np.testing.assert_allclose(heights[collision], [[np.nan, 0.0], [100.0, 100 / 3]])
    assert [t.get_text() for t in collision.get_legend().get_texts()] == ["dualshield", "mbd"]


def test_distributions_leave_out_non_finite_values(tmp_path, monkeypatch):
    rows = ResultsFile(_results(tmp_path)).read()
    drawn = []
    boxplot = Axes.boxplot
    monkeypatch.setattr(Axes, "boxplot", lambda self, data, **kw: drawn.append(data) or boxplot(self, data, **kw))
    figure = _distribution(rows, ["dualshield", "mbd"], "min_clearance_footprint", "clearance (m)")
    assert drawn == [[[0.4], [0.2, 0.3, -0.1]]]  # mbd's NaN clearance is left out
    axis = figure.axes[0]
    assert [t.get_text() for t in axis.get_xticklabels()] == ["dualshield", "mbd"]
    assert axis.get_ylabel() == "clearance (m)"
    assert any(np.allclose(line.get_ydata(), 0.0) and line.get_linestyle() == "--" for line in axis.lines)
    # No zero line for a planning-time spread.
    figure = _distribution(rows, ["dualshield", "mbd"], "planning_time_mean", "time (s)")
    assert drawn[1] == [[0.2], [0.05, 0.06, 0.07, 0.08]]
    assert not any(line.get_linestyle() == "--" for line in figure.axes[0].lines)


def test_draw_figures_writes_every_figure_and_leaves_pyplot_alone(tmp_path, monkeypatch):
    backend = matplotlib.get_backend()
    out = _results(tmp_path)
    seen = []
    outcome_bars = figures._outcome_bars
    monkeypatch.setattr(figures, "_outcome_bars", lambda rows, planners: seen.append(planners) or outcome_bars(rows, planners))
    written = draw_figures(out)
    assert seen == [["mbd", "dualshield"]]  # the sidecar's order; nmpc has no rows
    names = sorted(p.name for p in written)
    assert names == sorted(f"{n}.{s}" for n in ("outcomes", "clearance", "planning_time") for s in ("png", "pdf"))
    for path in written:
        head = path.read_bytes()[:8]
        assert head.startswith(b"\x89PNG" if path.suffix == ".png" else b"%PDF")
    assert matplotlib.get_backend() == backend
    assert Gcf.get_all_fig_managers() == []  # nothing registered with pyplot


def test_no_rows_is_an_error(tmp_path):
    write_sidecar(tmp_path, {"planners": ["mbd"]}, {})
    with pytest.raises(ValueError, match="no finished trials"):
        draw_figures(tmp_path)


def _sweep(tmp_path):
    """A gamma sweep of MBD: 10.0 succeeds in 1 of 2 (the other collides), 30.0 in 1 of 1,
    100.0 has no finished trial yet."""
    parameters = {"gamma": ["10.0", "30.0", "100.0"]}
    write_sidecar(tmp_path, {"command": "tune", "planner": "mbd", "parameters": parameters, "configs": 1,
                             "trials": 2, "suite": "oblivious", "master_seed": 1}, {})
    results = ResultsFile(tmp_path, list(parameters))
    for index, (gamma, success) in enumerate((("10.0", True), ("30.0", True), ("10.0", False))):
        results.append({**_row("mbd", index, ("oblivious", "oblivious"), success, 0.2, 0.05), "param.gamma": gamma})
    return tmp_path


def test_sweep_figure_plots_each_settings_rates_in_sweep_order(tmp_path):
    from dualshield.figures import _sweep_rates
    from dualshield.results import sweep_groups

    settings, groups = sweep_groups(_sweep(tmp_path))
    assert [label for label, _ in groups] == ["gamma=10.0", "gamma=30.0"]
    figure = _sweep_rates(groups, "title")
    success, collision = figure.axes[0].get_lines()
    assert list(success.get_ydata()) == [50.0, 100.0] and list(collision.get_ydata()) == [50.0, 0.0]
    assert [t.get_text() for t in figure.axes[0].get_xticklabels()] == ["gamma=10.0\n(2 trials)", "gamma=30.0\n(1 trial)"]


def test_draw_sweep_writes_the_figure_and_refuses_a_benchmark(tmp_path):
    from dualshield.figures import draw_sweep

    written = draw_sweep(_sweep(tmp_path / "sweep"))
    assert sorted(p.name for p in written) == ["sweep.pdf", "sweep.png"] and all(p.stat().st_size > 0 for p in written)
    with pytest.raises(ValueError, match="not a tuning sweep"):
        draw_sweep(_results(tmp_path))


def test_tune_command_draws_the_sweep_figure_with_the_table(tmp_path, capsys):
    from dualshield.cli import main

    out = _sweep(tmp_path)
    assert main(["tune", "--planner", "mbd", "--table-only", "--figures", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "gamma=10.0" in printed and f"wrote {out / 'sweep.png'}" in printed
    assert (out / "sweep.png").stat().st_size > 0


# --- the outcome figures' fixes -------------------------------------------------------


def test_outcome_legend_covers_no_bar(tmp_path):
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    rows = ResultsFile(_results(tmp_path)).read()
    figure = _outcome_bars(rows, ["dualshield", "mbd"])
    renderer = FigureCanvasAgg(figure).get_renderer()
    legend = figure.axes[1].get_legend().get_window_extent(renderer)
    bars = [bar.get_window_extent(renderer) for axis in figure.axes for c in axis.containers for bar in c]
    assert not any(legend.overlaps(bar) for bar in bars if bar.height > 0)


def test_draw_figures_draws_the_tables_clearance_into_another_directory(tmp_path, monkeypatch):
    out = _results(tmp_path / "results")
    columns = []
    distribution = figures._distribution
    monkeypatch.setattr(figures, "_distribution", lambda rows, planners, column, *a: columns.append(column)
                        or distribution(rows, planners, column, *a))
    written = draw_figures(out, into=tmp_path)
    assert columns == ["min_clearance_paper", "planning_time_mean"]  # the paper's, as table_row's default
    assert {p.parent for p in written} == {tmp_path} and not (out / "outcomes.png").exists()


# --- the denoiser's trace (planners.diffusion, planners.diffusion_planner) ------------


def _tiny_diffusion():
    import jax
    import jax.numpy as jnp

    from planners.costs import CostWeights, Scene, make_cost, predict_constant_velocity
    from planners.diffusion import DiffusionConfig
    from planners.diffusion_planner import unicycle_rollout

    config = DiffusionConfig(horizon=10, n_samples=16, n_denoise=6)
    cost = make_cost(CostWeights(), "distance", None)
    scene = Scene(hv_predictions=predict_constant_velocity(jnp.asarray([[-3.0, -0.75, 0.0, 1.0]]), 10, config.dt),
                  posts=jnp.zeros((2, 2), jnp.float32), value_functions=None)
    args = (jnp.zeros((10, 2)), jnp.asarray([2.0, 0.7, np.pi, 0.5]), scene, jax.random.PRNGKey(3))
    return config, unicycle_rollout, cost, args


@pytest.mark.parametrize("n_steps", [6, 4])
def test_a_traced_denoiser_returns_the_same_plan_and_every_steps_candidates(n_steps):
    from planners.diffusion import make_denoiser

    config, rollout, cost, args = _tiny_diffusion()
    plain = make_denoiser(config, rollout, cost)(*args, n_steps)
    traced, trace = make_denoiser(config, rollout, cost, trace=5)(*args, n_steps)
    for a, b in zip(plain, traced):  # bit for bit
        assert np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)
    assert list(trace.level) == [*range(n_steps, 0, -1), *[-1] * (config.n_denoise - n_steps)]
    assert trace.candidate_states.shape == (config.n_denoise, 5, 11, 4) and trace.candidate_cost.shape == (6, 5)
    assert np.isfinite(trace.candidate_cost[:n_steps]).all() and np.isnan(trace.candidate_cost[n_steps:]).all()
    # Row j's first candidate is the step's noiseless centre, rolled out from x0.
    np.testing.assert_allclose(trace.candidate_states[:n_steps, :, 0], np.broadcast_to(args[1], (n_steps, 5, 4)), atol=1e-6)
    # The last step's weighted mean is the plan (level 0: z = z̄).
    np.testing.assert_allclose(trace.mean_states[n_steps - 1], traced.states, atol=1e-5)
    with pytest.raises(ValueError, match="trace must be in"):
        make_denoiser(config, rollout, cost, trace=17)(*args, n_steps)


def test_a_planners_denoising_trace_is_its_next_plan_and_leaves_it_as_it_was():
    import gymnasium

    from planners.costs import CostWeights
    from planners.diffusion import DiffusionConfig
    from planners.diffusion_planner import DiffusionPlanner

    def planner():
        return DiffusionPlanner("mbd", DiffusionConfig(horizon=10, n_samples=16, n_denoise=6), CostWeights(), safety="distance")

    env = gymnasium.make("uturn-v0")
    observation, _ = env.reset(seed=1)
    traced, plain = planner(), planner()
    for p in (traced, plain):
        p.reset(observation, 7)
    for _ in range(2):  # a cold start, then a warm one
        result, trace = traced.denoising_trace(observation, candidates=4)
        _, expected = plain.act(observation)
        _, record = traced.act(observation)
        np.testing.assert_array_equal(np.asarray(result.controls), expected.nominal_controls)
        np.testing.assert_array_equal(record.nominal_controls, expected.nominal_controls)
        assert int(trace.level[0]) == record.info["denoising_steps"]
        observation, *_ = env.step(record.executed_control)
    env.close()


# --- dualshield figures ---------------------------------------------------------------


def test_snapshot_steps_and_denoising_levels():
    from dualshield.figure_panels import denoising_levels, snapshot_steps

    assert snapshot_steps(66) == [0, 16, 32, 49, 65]
    assert snapshot_steps(66, include=37) == [0, 16, 37, 49, 65]
    assert snapshot_steps(3) == [0, 1, 2]
    assert denoising_levels(100) == [0, 20, 40, 59, 79, 99] and denoising_levels(5) == [0, 1, 2, 3, 4]


@pytest.mark.parametrize("argv, message", [
    (["--game", "nope"], "argument --game: invalid choice: 'nope'"),
    (["--grid", "huge"], "argument --grid: invalid choice: 'huge'"),
    (["--seed", "-1"], "argument --seed: must be >= 0"),
])
def test_figures_command_refuses_bad_flags_in_one_line(tmp_path, capsys, argv, message):
    from dualshield.cli import main

    assert main(["figures", "--out", str(tmp_path), *argv]) == 2
    assert one_line_error(capsys, "dualshield figures").startswith(message)


def test_figures_command_refuses_an_unwritable_out_and_results_without_results(tmp_path, capsys, monkeypatch):
    from dualshield import paper_figures
    from dualshield.cli import main

    monkeypatch.setattr(paper_figures, "make_figures", lambda *a, **k: pytest.fail("ran episodes"))
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert main(["figures", "--out", str(blocker / "figs")]) == 2
    assert one_line_error(capsys, "dualshield figures").startswith(f"--out {blocker / 'figs'} cannot be written")
    empty = tmp_path / "empty"
    empty.mkdir()
    for results in (empty, tmp_path / "missing"):
        assert main(["figures", "--out", str(tmp_path / "figs"), "--results", str(results)]) == 2
        assert one_line_error(capsys, "dualshield figures") == f"no finished trials in {results}"


FIGURE_NAMES = ("closed_loop_comparison", "snapshots", "behaviour_mixes", "denoising", "shield_activity")


@pytest.mark.slow
def test_figures_command_on_the_tiny_grid_writes_every_figure(tmp_path, capsys, monkeypatch, shield_cache_dir,
                                                             tiny_lane_value_functions):
    """``dualshield figures --out DIR --grid tiny --samples 256``: the lane game's post game is
    the fixture's; its EV–HV game on the default (discrete) solver is built here on first use
    (about 15 s on 2 cores) unless tests/test_shield_discrete.py built it first."""
    from matplotlib.image import imread

    from dualshield.cli import main

    monkeypatch.setenv("DUALSHIELD_CACHE_DIR", str(shield_cache_dir))
    out = tmp_path / "figures"
    assert main(["figures", "--out", str(out), "--grid", "tiny", "--samples", "256"]) == 0
    printed = capsys.readouterr().out
    for name in FIGURE_NAMES:
        png, pdf = out / f"{name}.png", out / f"{name}.pdf"
        assert f"wrote {png}" in printed and f"wrote {pdf}" in printed
        assert np.var(imread(png)[..., :3]) > 0, name
        assert pdf.read_bytes().startswith(b"%PDF") and pdf.stat().st_size > 1000
    assert sorted(p.name for p in out.iterdir()) == sorted(f"{n}.{s}" for n in FIGURE_NAMES for s in ("png", "pdf"))
