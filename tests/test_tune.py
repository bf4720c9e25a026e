"""``dualshield tune`` (issue 17, item 1): seed discipline, one-line errors that list the tunable
parameters, a sweep's rows and table, resumption, and the tunable parameters derived from each
planner's config dataclasses."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import pytest
from _cli_helpers import one_line_error

from dualshield import bench, jobs, tune
from dualshield.cli import main
from dualshield.results import ResultsFile, parameter_column
from dualshield.trials import TABLE_I_CONFIGS, TABLE_I_SEED, TABLE_I_TRIALS, plan_seeds
from planners.costs import CostWeights
from planners.diffusion import DiffusionConfig
from planners.dualguard_mppi import MPPIConfig
from planners.nmpc_problem import NMPCConfig
from planners.registry import make_planner, parse_parameters, planner_arguments, tunable_parameters
from planners.tunables import Tunable, factory_arguments, tunables_of

# The scripted planner needs no value functions and runs an episode in ~0.2 s: a sweep of a
# few trials takes seconds. ``preview_steps`` only changes the drawn rollout, so its settings
# share outcomes; what reaches the planner is checked by the registry tests below.
SWEEP = ["tune", "--planner", "scripted", "--configs", "1", "--trials", "2", "--workers", "1", "--hv-modes", "cooperative"]


def _one_line_error(capsys: pytest.CaptureFixture[str], prog: str = "dualshield tune") -> str:
    return one_line_error(capsys, prog)


def _table_i_seeds() -> set[int]:
    return {s for config, trials in plan_seeds(TABLE_I_SEED, TABLE_I_CONFIGS, TABLE_I_TRIALS) for s in (config, *trials)}


# --- seed discipline -------------------------------------------------------------------------


def test_seed_zero_is_refused_and_says_why(tmp_path, capsys):
    out = tmp_path / "sweep"
    assert main([*SWEEP, "--seed", "0", "--out", str(out)]) == 2
    message = _one_line_error(capsys)
    assert "Table I's trials are drawn from master seed 0" in message
    assert "leak into the reported results" in message and "--force" in message
    assert not out.exists()


def test_force_tunes_on_seed_zero_with_a_warning(tmp_path, capsys):
    out = tmp_path / "sweep"
    assert main([*SWEEP, "--trials", "1", "--seed", "0", "--force", "--out", str(out)]) == 0
    assert "warning: tuning on Table I's trials" in capsys.readouterr().err
    rows = ResultsFile(out).read()
    assert len(rows) == 1 and rows[0]["seed"] in _table_i_seeds()


def test_a_seed_that_shares_a_trial_seed_with_table_i_is_refused(monkeypatch):
    # No small seed is known to collide, so the plan's seeds are stood in for.
    monkeypatch.setattr(tune, "plan_seeds", lambda master, configs, trials: [(100 + master, [7, 8 + master])])
    with pytest.raises(ValueError, match="1 seed\\(s\\) that Table I's trials"):
        tune.check_tuning_seed(3, 1, 2)
    tune.check_tuning_seed(3, 1, 2, force=True)


def test_the_default_tuning_trials_are_disjoint_from_table_i():
    tune.check_tuning_seed(tune.TUNING_SEED, 5, 4)
    tuning = {s for c, trials in plan_seeds(tune.TUNING_SEED, 5, 4) for s in (c, *trials)}
    assert len(tuning) == 5 * 5 and not tuning & _table_i_seeds()


# --- bad input: one line, listing the tunable parameters -------------------------------------


@pytest.mark.parametrize(
    ("planner", "param", "says"),
    [
        ("mbd", "gama=1", "unknown parameter 'gama' of planner 'mbd'"),
        ("mbd", "gamma=abc", "parameter 'gamma' of planner 'mbd' takes float, got 'abc'"),
        ("mbd", "n_denoise=1.5", "parameter 'n_denoise' of planner 'mbd' takes int, got '1.5'"),
        ("mbd", "n_warm=few", "takes int or none, got 'few'"),
        ("dualguard_mppi", "noise_std=0.3", "parameter 'noise_std' of planner 'dualguard_mppi' takes float:float, got '0.3'"),
        ("nmpc", "warm_multipliers=maybe", "parameter 'warm_multipliers' of planner 'nmpc' takes bool, got 'maybe'"),
        ("nmpc", "hv_margin=0.1,wide", "takes float, got 'wide'"),
    ],
)
def test_an_unknown_parameter_or_a_wrong_type_is_one_line_listing_the_tunables(tmp_path, capsys, planner, param, says):
    out = tmp_path / "sweep"
    assert main(["tune", "--planner", planner, "--param", param, "--out", str(out)]) == 2
    message = _one_line_error(capsys)
    assert says in message
    listing = message.split(f"tunable parameters of {planner}: ")[1]
    assert set(listing.split(", ")) == {f"{name} ({t.describe()})" for name, t in _tunables(planner).items()}
    assert not out.exists()


def _tunables(planner):
    from planners.registry import tunables

    return tunables(planner)


@pytest.mark.parametrize(
    ("params", "says"),
    [
        (["gamma"], "argument --param: expected KEY=VALUE[,VALUE...], got 'gamma'"),
        (["gamma=1,"], "argument --param: expected KEY=VALUE[,VALUE...]"),
        (["gamma="], "parameter 'gamma' of planner 'mbd' takes float, got ''"),
        (["gamma=1", "weights.gamma=2"], "parameter 'gamma' given twice"),
        (["temperature=0.1,-1"], "setting temperature=-1.0 of mbd: dt, temperature and std_floor must be positive"),
    ],
)
def test_other_bad_sweeps_are_one_line(tmp_path, capsys, params, says):
    out = tmp_path / "sweep"
    flags = [flag for param in params for flag in ("--param", param)]
    assert main(["tune", "--planner", "mbd", *flags, "--out", str(out)]) == 2
    assert says in _one_line_error(capsys)
    assert not out.exists()


# --- a sweep: rows, table, resumption --------------------------------------------------------


def test_a_two_setting_sweep_writes_a_row_per_setting_and_trial_and_prints_the_table(tmp_path, capsys):
    out = tmp_path / "sweep"
    assert main([*SWEEP, "--param", "preview_steps=10,20", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    rows = ResultsFile(out, ["preview_steps"]).read()
    column = parameter_column("preview_steps")
    assert sorted((r[column], r["trial"]) for r in rows) == [("10", 0), ("10", 1), ("20", 0), ("20", 1)]
    # Both settings met the same two trials, none of them Table I's.
    seeds = {setting: sorted(r["seed"] for r in rows if r[column] == setting) for setting in ("10", "20")}
    assert seeds["10"] == seeds["20"] and len(set(seeds["10"])) == 2
    assert not set(seeds["10"]) & _table_i_seeds()
    assert all(r["planner"] == "scripted" and r["hv_modes"] == "cooperative|cooperative" for r in rows)
    header, separator, *body = printed.splitlines()[2:]
    assert header.startswith("| setting | P_s | P_c |") and "T_m (s)" in header and header.endswith("| trials |")
    assert [line.split(" | ")[0] for line in body] == ["| preview_steps=10", "| preview_steps=20"]
    assert all(line.endswith("| 2 |") for line in body)
    assert (out / "table.md").read_text() in printed
    assert main(["tune", "--planner", "scripted", "--table-only", "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip() == (out / "table.md").read_text().strip()
    assert main(["bench", "--table-only", "--out", str(out)]) == 2
    assert "holds a tuning sweep, not a benchmark" in _one_line_error(capsys, "dualshield bench")


def test_a_killed_sweep_resumes_without_repeating_rows(tmp_path, monkeypatch):
    out = tmp_path / "sweep"
    names, settings = tune.sweep_settings("scripted", [("preview_steps", ["10", "20"])])
    calls = []
    original = jobs._run_trial
    monkeypatch.setattr(jobs, "_run_trial", lambda job: calls.append(job.key) or original(job))

    def sweep():
        return tune.run_sweep("scripted", names, settings, configs=1, trials=2, workers=1, out=out,
                              suite="cooperative", progress=False)

    sweep()
    assert len(calls) == 4 and len(set(calls)) == 4
    results = ResultsFile(out, names)
    results.path.write_bytes(results.path.read_bytes()[:-15])  # killed while writing the last row
    finished = results.finished_keys()
    assert len(finished) == 3
    calls.clear()
    sweep()
    assert len(calls) == 1 and calls[0] not in finished
    assert sorted(results.finished_keys()) == sorted(finished | set(calls)) and len(results.read()) == 4
    calls.clear()
    sweep()
    assert calls == []
    # Another sweep into the same directory is refused, not mixed in.
    _, other = tune.sweep_settings("scripted", [("preview_steps", ["30"])])
    with pytest.raises(ValueError, match="other settings"):
        tune.run_sweep("scripted", names, other, configs=1, trials=2, workers=1, out=out, suite="cooperative",
                       progress=False)


def test_table_only_refuses_a_benchmark_directory(tmp_path, capsys):
    bench.run_benchmark(["scripted"], configs=1, trials=1, workers=1, out=tmp_path, suite="cooperative",
                        progress=False)
    assert main(["tune", "--table-only", "--out", str(tmp_path)]) == 2
    assert "holds a benchmark, not a tuning sweep" in _one_line_error(capsys)


def test_list_prints_every_tunable_with_its_default(capsys):
    assert main(["tune", "--planner", "dualguard_mppi", "--list"]) == 0
    printed = capsys.readouterr().out
    assert "noise_std" in printed and "0.5:0.5" in printed and "(config.noise_std)" in printed
    assert len(printed.splitlines()) == 1 + len(tunable_parameters("dualguard_mppi"))


# --- the tunable parameters: derived from the planners' dataclasses --------------------------


def _plain_fields(cls) -> set[str]:
    return {f.name for f in dataclasses.fields(cls) if f.name not in ("control_box", "weights")}


def test_every_planner_reaches_the_issues_knobs():
    named = {
        "dualshield": {"gamma", "safety_threshold", "temperature", "k_alpha", "gamma_opening", "gamma_edge"},
        "mbd": {"gamma", "safety_threshold", "temperature", "gamma_opening", "gamma_edge"},
        "dualguard_mppi": {"gamma", "safety_threshold", "temperature", "noise_std", "threshold"},
        "nmpc": {"hv_margin", "post_margin", "gamma_b", "gamma_opening", "gamma_edge"},
    }
    for planner, knobs in named.items():  # the paper's games: DualShield's CBVF-QP has k_alpha
        assert knobs <= set(tunable_parameters(planner, "paper")), planner
    # The default game's DualShield: its own settings and the backup shield's, no QP rate.
    lane = set(tunable_parameters("dualshield"))
    assert {"gamma", "safety_threshold", "temperature", "gamma_opening", "gamma_edge", "margin", "substeps"} <= lane
    assert "k_alpha" not in lane
    # Derived, not listed: every plain field of the dataclasses each planner is made of.
    weights = _plain_fields(CostWeights)
    assert _plain_fields(DiffusionConfig) | weights <= set(tunable_parameters("mbd"))
    assert _plain_fields(DiffusionConfig) | weights | {"k_alpha"} <= set(tunable_parameters("dualshield", "paper"))
    assert _plain_fields(MPPIConfig) | weights <= set(tunable_parameters("dualguard_mppi"))
    assert _plain_fields(NMPCConfig) | weights <= set(tunable_parameters("nmpc"))
    # The shared options are the caller's, not tunables.
    assert not {"grid", "game", "t_hj", "value_functions"} & set(tunable_parameters("dualshield"))
    types = tunable_parameters("dualguard_mppi")
    assert types["gamma"] is float and types["n_samples"] is int and types["noise_std"] == tuple[float, float]
    assert tunable_parameters("dualshield", "paper")["k_alpha"] is float
    assert tunable_parameters("nmpc")["warm_multipliers"] is bool


def test_parameters_reach_the_planners_dataclasses():
    from planners.dualshield import PAPER

    values = parse_parameters("dualshield", {"gamma": "5", "safety_threshold": "0.2", "temperature": "0.3",
                                             "k_alpha": "2", "n_posts": "2"}, "paper")
    arguments = planner_arguments("dualshield", values, "paper")  # the preset's settings by name
    settings = PAPER.with_(**arguments)
    assert settings.weights == dataclasses.replace(CostWeights(), gamma=5.0, safety_threshold=0.2)
    assert settings.diffusion == dataclasses.replace(DiffusionConfig(), temperature=0.3)
    assert settings.shield.k_alpha == 2.0 and settings.shield.n_posts == 2
    mppi = planner_arguments("dualguard_mppi", parse_parameters("dualguard_mppi", {"noise_std": "0.3:0.4", "threshold": "0.1"}))
    assert mppi["config"].noise_std == (0.3, 0.4) and mppi["config"].threshold == 0.1 and set(mppi) == {"config"}
    nmpc = planner_arguments("nmpc", {"hv_margin": 0.1, "post_margin": 0.02, "gamma_b": 3.0})
    assert set(nmpc) == {"config"}
    assert (nmpc["config"].hv_margin, nmpc["config"].post_margin, nmpc["config"].weights.gamma_b) == (0.1, 0.02, 3.0)
    assert nmpc["config"].weights == dataclasses.replace(NMPCConfig().weights, gamma_b=3.0)
    planner = make_planner("mbd", n_samples=8, params={"gamma": 4.0, "n_denoise": 3, "safety_threshold": 0.1})
    assert planner.weights.gamma == 4.0 and planner.weights.safety_threshold == 0.1
    assert planner.config.n_denoise == 3 and planner.config.n_samples == 8
    assert make_planner("scripted", params={"preview_steps": 7}).preview_steps == 7
    with pytest.raises(ValueError, match="given both"):
        make_planner("mbd", n_samples=8, params={"n_samples": 16})


# A factory whose config and weights share a field name: both go by their dotted paths.
@dataclass(frozen=True)
class _Config:
    gamma: float = 1.0
    steps: int = 3
    label: object = None  # not a supported type: left out


def _clashing_factory(config: _Config | None = None, weights: CostWeights = CostWeights(), grid: str = "default",
                      scale: float | None = None, **overrides: object) -> dict:
    return {"config": config, "weights": weights, "scale": scale}


def test_a_name_in_two_dataclasses_goes_by_its_dotted_path():
    found = tunables_of(_clashing_factory, skip=("grid",))
    assert {"config.gamma", "weights.gamma", "steps", "scale", "w_goal"} <= set(found) and "gamma" not in found
    assert "label" not in found and "grid" not in found and "overrides" not in found
    arguments = factory_arguments(found, {"config.gamma": 2.0, "weights.gamma": 3.0, "scale": 0.5})
    assert arguments == {"config": _Config(gamma=2.0), "weights": dataclasses.replace(CostWeights(), gamma=3.0),
                         "scale": 0.5}


@pytest.mark.parametrize(
    ("kind", "text", "value", "canonical"),
    [
        (float, "10", 10.0, "10.0"),
        (float, "1e-3", 0.001, "0.001"),
        (int, " 4 ", 4, "4"),
        (bool, "Yes", True, "True"),
        (bool, "0", False, "False"),
        (int | None, "None", None, "none"),
        (tuple[float, float], "0.3:1", (0.3, 1.0), "0.3:1.0"),
        (tuple[float, ...], "0.5:1:3", (0.5, 1.0, 3.0), "0.5:1.0:3.0"),
        (tuple[float, ...], "2", (2.0,), "2.0"),
        (tuple[float, ...], "", (), ""),
        (str, "footprint", "footprint", "footprint"),
    ],
)
def test_values_parse_by_type_and_format_back(kind, text, value, canonical):
    tunable = Tunable(("x",), kind, None)
    assert tunable.parse(text) == value and type(tunable.parse(text)) is type(value)
    assert tunable.format(value) == canonical and tunable.parse(canonical) == value
