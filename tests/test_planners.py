"""The receding-horizon diffusion planners (DualShield, MBD) and the planner registry."""

from __future__ import annotations

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from highway_uturn.constants import DT, EV_INITIAL_STATE, POSTS_XY
from highway_uturn.kinematics import unicycle_step
from planners.base import PlanRecord
from planners.costs import CostWeights, make_cost
from planners.diffusion import DiffusionConfig, cold_start, make_denoiser
from planners.diffusion_planner import DiffusionPlanner, PlannerOptions, unicycle_rollout
from planners.dualshield import LANE, PAPER, PRESETS, DualShieldSettings, make_dualshield
from planners.mbd import make_mbd
from planners.registry import PlannerEntry, make_planner, planner_names, register, uses_value_functions
from shield.filters.base import ShieldResult
from shield.values.games import DEFAULT_GAME

# Small settings shared by the tests (one compilation per cost kind).
SMALL = DiffusionConfig(n_samples=128, n_denoise=30, n_warm=3, n_record=6)
HVS = np.array([[-4.0, -0.75, 0.0, 1.0], [-9.0, -0.75, 0.0, 1.5]])


def dualshield(value_functions, shield=None, game="paper", diffusion=SMALL, **changes):
    """DualShield on ``game``'s preset with the small diffusion settings."""
    return make_dualshield(value_functions, shield, settings=replace(PRESETS[game], diffusion=diffusion), **changes)


def observation(ego=EV_INITIAL_STATE, hvs=HVS):
    return {"ego": np.array(ego, dtype=float), "hvs": np.array(hvs, dtype=float), "posts": POSTS_XY.copy()}


def test_unicycle_rollout_is_the_simulator_step():
    rng = np.random.default_rng(0)
    random = rng.uniform(-2, 2, size=(20, 2))  # beyond the box on both axes
    # 50 steps each: one run brakes to a standstill, the other accelerates to v_max, and both
    # hold the bound — the clip is what makes the speed sequential
    cases = [
        (np.array(EV_INITIAL_STATE), np.concatenate([random, np.tile([[0.3, -1.5]], (30, 1))]), 0.0),
        (np.array([1.0, -0.5, 3.0, 3.8]), np.concatenate([np.tile([[-0.2, 3.0]], (30, 1)), random]), 4.0),
    ]
    for x0, controls, bound in cases:
        states = np.asarray(unicycle_rollout(jnp.asarray(x0, jnp.float32), jnp.asarray(controls, jnp.float32)))
        x = x0.copy()
        np.testing.assert_allclose(states[0], x, atol=1e-6)
        for k, u in enumerate(controls):
            x = unicycle_step(x, u)
            np.testing.assert_allclose(states[k + 1, [0, 1, 3]], x[[0, 1, 3]], atol=1e-4)
            assert abs(np.angle(np.exp(1j * (states[k + 1, 2] - x[2])))) < 1e-4  # heading, wrapped
        assert np.sum(np.isclose(states[:, 3], bound, atol=1e-5)) >= 5


def test_mbd_scene_holds_the_nearest_posts_nearest_first():
    planner = make_mbd(config=SMALL, guidance_posts=3)
    got = np.asarray(planner.scene(np.array([2.0, 0.7, 0.0, 0.0]), HVS, POSTS_XY).posts)
    np.testing.assert_allclose(got[0], [3.0, 0.0])
    assert got.shape == (3, 2) and {tuple(p) for p in got[1:]} == {(0.0, 0.0), (4.0, 0.0)}


def test_mbd_penalty_keeps_a_safety_distance():
    """MBD charges a plan that passes within d_safe of an HV, not only one that penetrates it;
    DualShield keeps the paper's hinge at 0."""
    from planners.costs import CostWeights, safety_penalty

    mbd = make_mbd(config=SMALL)
    assert mbd.weights.safety_threshold == pytest.approx(0.3) and mbd.weights == replace(CostWeights(), safety_threshold=0.3)
    grazing = jnp.asarray([[0.5, 0.05, 0.5]])  # 5 cm of clearance at one step
    assert float(safety_penalty(grazing, mbd.weights)[0]) == pytest.approx(10.0 * (0.3 - 0.05), rel=1e-5)
    assert float(safety_penalty(grazing, CostWeights())[0]) == 0.0


def test_registry():
    assert {"dualshield", "mbd"} <= set(planner_names())
    planner = make_planner("mbd", config=SMALL)
    assert isinstance(planner, DiffusionPlanner) and planner.name == "mbd" and planner.shield is None
    with pytest.raises(ValueError, match="no-such-planner"):
        make_planner("no-such-planner")
    with pytest.raises(ValueError, match="already registered"):
        register("mbd", PlannerEntry(make_mbd, samples=True))
    # Shared options go only where they apply: MBD takes a sample count but no grid.
    assert make_planner("mbd", grid="tiny", t_hj=2.0, n_samples=8, config=SMALL).config.n_samples == 8
    assert uses_value_functions("dualshield") and not uses_value_functions("mbd")
    with pytest.raises(ValueError, match="no_such_option"):
        make_planner("mbd", no_such_option=1)


def test_a_small_sample_count_composes_with_the_defaults(tiny_value_functions):
    # The defaults bounded by n_samples and n_denoise follow them.
    mbd = make_planner("mbd", n_samples=16, n_denoise=3)
    assert mbd.config.record_count == 16 and mbd.config.warm_steps == 3
    dualshield = make_planner("dualshield", game="paper", value_functions=tiny_value_functions, n_samples=16)
    assert dualshield.config.n_samples == 16 and dualshield.config.record_count == 16
    # Also over a config built with the defaults.
    assert make_mbd(config=DiffusionConfig(), n_samples=16).config.record_count == 16
    mbd.reset(observation(), 0)
    _, record = mbd.act(observation())
    assert record.candidate_states.shape == (16, 51, 4) and record.info["denoising_steps"] == 3
    _, record = mbd.act(observation())
    assert record.info["denoising_steps"] == 3
    # An explicit value that conflicts still raises.
    with pytest.raises(ValueError, match="n_record must be in"):
        make_planner("mbd", n_samples=16, n_record=32)
    with pytest.raises(ValueError, match="n_warm must be in"):
        make_planner("mbd", n_denoise=3, n_warm=5)


def test_act_returns_a_record_and_warm_starts_from_the_previous_plan():
    planner = make_mbd(config=SMALL)
    obs = observation()
    with pytest.raises(ValueError):
        planner.act(obs)  # no reset
    planner.reset(obs, 0)
    action, record = planner.act(obs)
    assert isinstance(record, PlanRecord)
    assert action.shape == (2,) and np.all(np.isfinite(action))
    np.testing.assert_array_equal(action, record.executed_control)
    np.testing.assert_allclose(action, record.nominal_controls[0])
    assert record.nominal_controls.shape == (50, 2) and record.nominal_states.shape == (51, 4)
    assert record.candidate_states.shape == (6, 51, 4)
    assert record.info["denoising_steps"] == SMALL.n_denoise
    assert {"total", "diffusion", "shield"} <= set(record.timings)
    first = record.nominal_controls

    ego = unicycle_step(obs["ego"], action)
    _, second = planner.act(observation(ego=ego, hvs=HVS + [DT * 1.0, 0, 0, 0]))
    assert second.info["denoising_steps"] == SMALL.n_warm
    # The warm start refines the shifted previous plan: it stays close to it.
    shifted = np.concatenate([first[1:], first[-1:]])
    scale = np.array([1.047, 1.0])
    assert np.abs((second.nominal_controls - shifted) / scale).mean() < 0.15


def test_same_seed_same_plan_other_seed_other_plan():
    planner = make_mbd(config=SMALL)
    plans = []
    for seed in (7, 7, 8):
        planner.reset(observation(), seed)
        plans.append(planner.act(observation())[1].nominal_controls)
    np.testing.assert_array_equal(plans[0], plans[1])
    assert not np.array_equal(plans[0], plans[2])


def test_bad_observation_raises():
    planner = make_mbd(config=SMALL)
    with pytest.raises(ValueError):
        planner.reset({"ego": np.zeros(4)}, 0)
    with pytest.raises(ValueError):
        planner.reset({"ego": np.zeros(3), "hvs": HVS, "posts": POSTS_XY}, 0)
    with pytest.raises(ValueError):
        DiffusionPlanner("x", SMALL, safety="hj", value_functions=None)


class _RecordingShield:
    """A stand-in :class:`shield.filters.base.Shield`: brakes, and remembers its inputs and resets."""

    def __init__(self):
        self.calls, self.resets = [], 0

    def reset(self):
        self.resets += 1

    def __call__(self, ego, hvs, posts, u_nom, divider=None):
        self.calls.append((ego, hvs, posts, u_nom))
        return ShieldResult(np.array([0.0, -1.0]), np.asarray(u_nom), True, True, 0.0, "stand-in")


def test_dualshield_executes_the_shields_control(tiny_value_functions):
    shield = _RecordingShield()
    planner = dualshield(tiny_value_functions, shield)
    planner.reset(observation(), 0)
    assert shield.resets == 1
    action, record = planner.act(observation())
    np.testing.assert_array_equal(action, [0.0, -1.0])
    assert record.shield is not None and len(shield.calls) == 1
    ego, hvs, posts, u_nom = shield.calls[0]
    np.testing.assert_allclose(u_nom, record.nominal_controls[0])
    assert posts.shape == (20, 2) and hvs.shape == (2, 4)


def test_dualshield_with_the_real_filter(tiny_value_functions):
    planner = dualshield(tiny_value_functions)
    planner.reset(observation(), 0)
    action, record = planner.act(observation())
    assert isinstance(record.shield, ShieldResult) and record.shield.source in ("nominal", "qp", "fallback")
    np.testing.assert_allclose(action, record.shield.control)
    assert np.all(np.isfinite(action))


def test_dualshield_guidance_reads_all_posts_from_one_field(tiny_value_functions, monkeypatch):
    import shield.values.post_field
    from planners.costs import hj_margins
    from shield.values.value_function import world_values

    builds = []
    build = shield.values.post_field.build_post_field
    monkeypatch.setattr(shield.values.post_field, "build_post_field", lambda *a, **k: builds.append(a[1]) or build(*a, **k))
    planner = dualshield(tiny_value_functions, _RecordingShield())
    ego = np.array(EV_INITIAL_STATE)
    scene = planner.scene(ego, HVS, POSTS_XY)
    assert scene.posts.shape == (0, 2) and len(scene.value_functions.post_field.metadata["posts"]) == len(POSTS_XY)
    planner.scene(ego, HVS, POSTS_XY)
    assert len(builds) == 1  # once per set of posts
    planner.scene(ego, HVS, POSTS_XY[:5])
    assert len(builds) == 2 and len(builds[1]) == 5
    scene = planner.scene(ego, HVS, POSTS_XY)
    # The guidance margins against the exact minimum over every HV and every post.
    key = jax.random.PRNGKey(0)
    z = jax.random.uniform(key, (64, SMALL.horizon, 2), minval=-1, maxval=1)
    box = SMALL.control_box
    controls = (jnp.asarray(box.high) + jnp.asarray(box.low)) / 2 + (jnp.asarray(box.high) - jnp.asarray(box.low)) / 2 * z
    states = jax.vmap(unicycle_rollout, in_axes=(None, 0))(jnp.asarray(ego, jnp.float32), controls)
    got = hj_margins(states, scene, planner.values_fn)
    exact = world_values(tiny_value_functions, states[:, 1:], scene.hv_predictions, jnp.asarray(POSTS_XY, jnp.float32)).min
    error = np.abs(np.asarray(got - exact))
    assert error.mean() < 0.02 and np.quantile(error, 0.99) < 0.2


def test_hj_guidance_lowers_the_share_of_candidates_entering_unsafe_states(tiny_value_functions):
    """An HV comes up the target lane as the EV turns: without the HJ term (λ_s = 0) more of
    the denoising candidates enter V < 0, and the nominal plan enters it far deeper."""
    config = DiffusionConfig(n_samples=256, n_denoise=30)
    hvs = np.array([[0.0, -0.75, 0.0, 0.8]])
    planner = dualshield(tiny_value_functions, _RecordingShield(), diffusion=config)
    scene = planner.scene(np.array(EV_INITIAL_STATE), hvs, POSTS_XY)
    x0 = jnp.asarray(EV_INITIAL_STATE, jnp.float32)
    shares, nominal = {}, {}
    for lam in (0.0, 1.0):
        denoise = make_denoiser(config, unicycle_rollout, make_cost(CostWeights(lambda_s=lam), "hj", planner.values_fn))
        per_seed, margins = [], []
        for seed in range(3):
            k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
            result = denoise(cold_start(config, k1), x0, scene, k2, config.n_denoise)
            per_seed.append(np.asarray(result.step_unsafe_share).mean())
            margins.append(float(result.safety))
        shares[lam], nominal[lam] = float(np.mean(per_seed)), float(np.mean(margins))
    assert shares[0.0] > 0.5 and nominal[0.0] < -0.2  # the scene is dangerous: the test could fail
    assert shares[1.0] < shares[0.0] - 0.08
    assert nominal[1.0] > nominal[0.0] + 0.2


def _closed_loop(planner, seed):
    import gymnasium

    import highway_uturn  # noqa: F401
    from dualshield.episode import run_episode

    env = gymnasium.make("uturn-v0")
    try:
        return run_episode(planner, seed=seed, options={"hv_modes": ["cooperative", "cooperative"]}, env=env)
    finally:
        env.close()


@pytest.mark.slow
def test_closed_loop_dualshield_completes_the_uturn_against_cooperative_hvs():
    """Needs the ``default`` grid (cached after its first build, ~5 min here): the ``tiny``
    grid's ±5 m, 0.42 m lattice is so conservative that the shield steers the EV away."""
    from shield import load_value_functions

    planner = make_dualshield(load_value_functions("default", progress=False, game="paper"), game="paper", n_samples=500)
    log = _closed_loop(planner, seed=0)
    metrics = log.metrics()
    assert not log.collision
    assert metrics.success
    assert metrics.min_clearance_footprint > 0


def test_closed_loop_mbd_completes_the_uturn_against_cooperative_hvs():
    log = _closed_loop(make_mbd(config=DiffusionConfig(n_samples=256)), seed=1)
    assert not log.collision and log.metrics().success


def test_observations_are_checked_at_the_planner_boundary():
    from planners.base import read_observation

    good = observation()
    ego, hvs, posts = read_observation(good)
    assert ego.shape == (4,) and hvs.shape[1] == 4 and posts.shape[1] == 2
    with pytest.raises(ValueError, match="lacks"):
        read_observation({"ego": good["ego"], "hvs": good["hvs"]})
    with pytest.raises(ValueError, match="non-finite"):
        read_observation({**good, "ego": np.array([0.0, np.nan, 0.0, 1.0])})
    with pytest.raises(ValueError, match=r"shape \(4,\)"):
        read_observation({**good, "ego": np.zeros(3)})


def test_shared_options_reach_only_the_planners_they_apply_to(monkeypatch):
    from planners import registry

    monkeypatch.setitem(registry._REGISTRY, "probe_hj", PlannerEntry(lambda **kw: kw, uses_value_functions=True))
    monkeypatch.setitem(registry._REGISTRY, "probe_plain", PlannerEntry(lambda **kw: kw))
    assert make_planner("probe_hj", grid="tiny", t_hj=2.0, n_samples=8) == {"grid": "tiny", "t_hj": 2.0}
    assert make_planner("probe_plain", grid="tiny", t_hj=2.0, n_samples=8, other=1) == {"other": 1}


def test_each_game_has_its_preset_and_its_settings_only(tiny_value_functions, monkeypatch):
    """The game picks DualShield's preset; its tunable parameters carry that preset's values, a
    swept parameter leaves the others at the preset's; a setting the preset does not have is
    refused with a message naming those it has."""
    from planners import dualshield as module
    from planners import registry

    assert registry.tunables("dualshield", "lane")["gamma"].default == LANE.weights.gamma != CostWeights().gamma
    assert registry.tunables("dualshield", "paper")["gamma"].default == PAPER.weights.gamma == CostWeights().gamma
    assert registry.tunables("dualshield")["gamma"].default == registry.tunables("dualshield", DEFAULT_GAME)["gamma"].default
    lane, paper = set(registry.tunables("dualshield", "lane")), set(registry.tunables("dualshield", "paper"))
    assert {"margin", "substeps"} <= lane - paper and {"k_alpha", "value_margin", "n_posts"} <= paper - lane
    assert "game" not in lane | paper
    assert LANE.with_(gamma=30.0).weights == replace(LANE.weights, gamma=30.0)
    assert LANE.with_(**{"weights.gamma": 30.0}) == LANE.with_(gamma=30.0)
    with pytest.raises(ValueError, match=r"'value_margin' is not a setting of DualShield's 'lane' preset; its settings: .*margin"):
        make_planner("dualshield", game="lane", value_margin=0.3)
    with pytest.raises(ValueError, match="'value_margin' is not a setting"):
        make_planner("dualshield", value_margin=0.3)  # the default game's preset
    with pytest.raises(ValueError, match="substeps must be >= 1"):
        dualshield(tiny_value_functions, game="lane", substeps=0)
    with pytest.raises(ValueError, match="unknown game"):
        DualShieldSettings("nope")
    with pytest.raises(ValueError, match="game 'paper' given with settings of game 'lane'"):
        make_dualshield(tiny_value_functions, game="paper", settings=LANE)
    planner = dualshield(tiny_value_functions, value_margin=0.3, k_alpha=2.0)
    assert planner.shield.value_margin == 0.3 and planner.shield.k_alpha == 2.0
    built = []
    monkeypatch.setattr(module, "make_dualshield", lambda **kw: built.append(kw))
    make_planner("dualshield", grid="tiny", game="lane", n_samples=8, params={"gamma": 3.0})
    assert built == [{"grid": "tiny", "game": "lane", "n_samples": 8, "gamma": 3.0}]


def test_the_lane_dualshield_costs_its_proposals_and_certifies_by_a_backup_manoeuvre(tiny_lane_value_functions,
                                                                                     monkeypatch):
    """The proposals (braking, the U-turn now at each cruise speed) reach every denoising step
    as anchors, decoded back to the scripted sequences; the executed control is the backup
    shield's, certified; the planner resets the shield's stored manoeuvre with every episode."""
    from planners.diffusion import to_physical
    from planners.scripted import uturn_proposals
    from shield.filters.backup import BackupShield

    planner = dualshield(tiny_lane_value_functions, game="lane", proposal_speeds=(1.0, 2.0))
    assert isinstance(planner.shield, BackupShield)
    ego = np.asarray(EV_INITIAL_STATE, dtype=float)
    anchors = planner.anchors(ego)
    assert anchors.shape == (3, SMALL.horizon, 2)
    np.testing.assert_allclose(np.asarray(to_physical(anchors, SMALL.control_box)),
                               uturn_proposals(ego, SMALL.horizon, (1.0, 2.0)), atol=1e-5)
    seen = []
    denoise = planner._denoise
    monkeypatch.setattr(planner, "_denoise", lambda *args: seen.append(args[-1]) or denoise(*args))
    planner.reset(observation(), 0)
    action, record = planner.act(observation())
    assert len(seen) == 1 and seen[0].shape == (3, SMALL.horizon, 2)
    assert isinstance(record.shield, ShieldResult) and record.shield.certified
    np.testing.assert_allclose(action, record.shield.control)
    assert planner.shield._plan is not None
    planner.reset(observation(), 1)
    assert planner.shield._plan is None
    assert dualshield(tiny_lane_value_functions).anchors(ego) is None  # the paper's: no proposals
    with pytest.raises(ValueError, match="proposal_speeds"):
        PlannerOptions(proposal_speeds=(5.0,))


def test_the_divider_reaches_the_shield_and_the_guidance_where_the_world_has_it(tiny_value_functions):
    """With walls in the observation the shield is called with them and the guidance reads each
    wall as posts along it; without, the shield is called as before and the posts alone."""
    from highway_uturn.geometry import divider_segments
    from planners.base import WALL_POST_SPACING, posts_with_walls

    class Walls(_RecordingShield):
        def __call__(self, ego, hvs, posts, u_nom, **walls):
            self.walls = walls
            return super().__call__(ego, hvs, posts, u_nom)

    shield = Walls()
    planner = dualshield(tiny_value_functions, shield)
    walls = divider_segments(POSTS_XY)
    solid = {**observation(), "divider": walls}
    planner.reset(solid, 0)
    planner.act(solid)
    np.testing.assert_array_equal(shield.walls["divider"], walls)
    planner.act(observation())
    assert shield.walls == {}
    points = posts_with_walls(POSTS_XY, walls)
    assert len(points) > len(POSTS_XY) and np.all(np.abs(points[:, 1]) < 1e-12)
    west = np.sort(points[(points[:, 0] <= 0.0)][:, 0])
    assert np.diff(west).max() <= WALL_POST_SPACING + 1e-9 and west.min() == -9.0
    np.testing.assert_array_equal(posts_with_walls(POSTS_XY, np.zeros((0, 2, 2))), POSTS_XY)
