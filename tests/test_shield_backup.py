"""The backup-verified shield (shield.filters.backup): the HV's reachable interval, the verification,
and the shield keeping a verified manoeuvre from step to step."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from highway_uturn.constants import (DT, EV_CONTROL_BOX, HV_CONTROL_BOX, LANE_WIDTH, LOWER_LANE_Y, POSTS_XY,
                                     VEHICLE_LENGTH, VEHICLE_WIDTH)
from highway_uturn.geometry import hv_clearance_footprint, post_clearance_footprint
from highway_uturn.kinematics import held_control_flow, unicycle_step
from shield.filters.backup import BackupLibrary, BackupShield, _fan_distance, braking_travel, throttle_travel
from shield.values.lane import DEFAULT_BAND, out_of_band

SMALL_LIBRARY = BackupLibrary.braking(holds=50, lead_holds=(0, 3, 8), n_yaw_rates=5)
NO_POSTS = np.zeros((0, 2))


def _in_lane_hv_run(hv: np.ndarray, steps: int, rng: np.random.Generator, substeps: int = 4,
                    target: np.ndarray | None = None) -> np.ndarray:
    """States ``(steps · substeps + 1, 4)`` of an HV that keeps its lane (the simulator's lane
    keeping) under random bang-bang accelerations, or, given EV states ``target (steps, 4)``,
    full throttle while the EV is ahead of it and full braking while it is behind."""
    states = [hv]
    for k in range(steps):
        lateral, heading = hv[1] - LOWER_LANE_Y, math.atan2(math.sin(hv[2]), math.cos(hv[2]))
        w = np.clip(2.0 * (-math.atan(lateral) - heading), HV_CONTROL_BOX.w_min, HV_CONTROL_BOX.w_max)
        if target is None:
            a = rng.choice([HV_CONTROL_BOX.a_min, 0.0, HV_CONTROL_BOX.a_max])
        else:
            a = HV_CONTROL_BOX.a_max if target[k, 0] > hv[0] else HV_CONTROL_BOX.a_min
        control = np.array([w, a])
        states += [held_control_flow(hv, control, DT * j / substeps, box=HV_CONTROL_BOX) for j in range(1, substeps + 1)]
        hv = states[-1]
    return np.array(states)


def test_the_library_and_bad_input():
    library = BackupLibrary.braking()
    assert library.controls.shape == (5 + 4 * 15 * 5, 60, 2) and library.holds == 60
    assert np.all(library.controls[:, -1, 1] == EV_CONTROL_BOX.a_min)  # every manoeuvre ends braking
    assert not library.controls.flags.writeable
    with pytest.raises(ValueError, match="shape"):
        BackupLibrary(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="lead_holds"):
        BackupLibrary.braking(holds=10, lead_holds=(0, 10))
    with pytest.raises(ValueError, match="margin"):
        BackupShield(margin=-0.1)
    with pytest.raises(ValueError, match="substeps"):
        BackupShield(substeps=0)
    with pytest.raises(ValueError, match="no verified manoeuvre"):
        BackupShield().fallback_manoeuvre(np.zeros(4), np.zeros(len(BackupLibrary.default().controls), bool),
                                          np.zeros((len(BackupLibrary.default().controls), 4)))


def test_an_in_lane_hv_stays_inside_its_reachable_interval():
    """The simulator's HV, wherever its accelerations take it, progresses between the braking
    bound (times the band's heading) and the full-throttle bound."""
    rng = np.random.default_rng(0)
    for v0 in (0.0, 0.7, 2.0, 3.9):
        run = _in_lane_hv_run(np.array([0.0, LOWER_LANE_Y + 0.1, 0.05, v0]), 40, rng)
        t = np.arange(len(run)) * DT / 4
        low = math.cos(DEFAULT_BAND.heading) * np.asarray(braking_travel(v0, t))
        high = np.asarray(throttle_travel(v0, t))
        assert np.all(run[:, 0] >= low - 1e-6) and np.all(run[:, 0] <= high + 1e-6)
        assert np.all(np.abs(run[:, 1] - LOWER_LANE_Y) <= DEFAULT_BAND.offset)
    np.testing.assert_allclose(braking_travel(2.0, np.array([1.0, 5.0])), [1.5, 2.0])
    np.testing.assert_allclose(throttle_travel(3.0, np.array([0.5, 3.0])), [1.625, 3.5 + 4.0 * 2.0])


def test_verified_where_the_ev_can_stop_out_of_the_lanes_and_not_in_front_of_a_fast_hv():
    shield = BackupShield(library=SMALL_LIBRARY)
    hv = np.array([[-3.0, LOWER_LANE_Y, 0.0, 2.0]])
    waiting = np.array([[5.0, 0.75, math.pi, 0.0]])  # stopped in its own lane, clear of the posts
    blocking = np.array([[0.5, LOWER_LANE_Y, 0.0, 0.0]])  # stopped in the HV's lane, 3.5 m ahead
    in_a_post = np.array([[4.0, 0.05, math.pi, 0.0]])
    assert shield.certified(waiting, hv[None], POSTS_XY).tolist() == [True]
    assert shield.certified(blocking, hv[None], POSTS_XY).tolist() == [False]
    assert shield.certified(in_a_post, np.zeros((1, 0, 4)), POSTS_XY).tolist() == [False]
    # Facing out of the lane at 1 m/s, it can drive out of it before an HV 20 m back arrives ...
    leaving = np.array([[-5.0, LOWER_LANE_Y, math.pi / 2, 1.0]])
    assert shield.certified(leaving, np.array([[[-25.0, LOWER_LANE_Y, 0.0, 1.0]]]), NO_POSTS).tolist() == [True]
    # ... but not before one 2 m back at 3 m/s; stopped in the lane, it never leaves it.
    assert shield.certified(leaving, np.array([[[-7.0, LOWER_LANE_Y, 0.0, 3.0]]]), NO_POSTS).tolist() == [False]
    far = np.array([[[-25.0, LOWER_LANE_Y, 0.0, 1.0]]])
    assert shield.certified(blocking, far, NO_POSTS).tolist() == [False]


def test_a_verified_manoeuvre_is_safe_against_in_lane_hvs():
    """From sampled states where a manoeuvre is verified with little slack to spare, that
    manoeuvre, executed by the simulator's step, keeps every dual-circle clearance above 0
    against in-lane HVs that chase the EV or drive at random."""
    rng = np.random.default_rng(1)
    shield = BackupShield(library=SMALL_LIBRARY)
    checked, tightest = 0, math.inf
    while checked < 16:
        hv = np.array([rng.uniform(-6, 2), LOWER_LANE_Y, 0.0, rng.uniform(0, 4)])
        ego = np.array([hv[0] + rng.uniform(-4, 10), rng.uniform(-1.4, 1.4), rng.uniform(-math.pi, math.pi),
                        rng.uniform(0, 4)])
        slack = shield.slack(ego, hv[None], POSTS_XY, SMALL_LIBRARY.controls)
        verified = np.flatnonzero((slack >= 0) & (slack < 0.1))  # near the certificate's edge
        if len(verified) == 0:
            continue
        checked += 1
        controls = SMALL_LIBRARY.controls[int(verified[0])]
        path = [ego]
        for control in controls:
            path.append(unicycle_step(path[-1], control))
        for chase in (True, False, False):
            run = _in_lane_hv_run(hv, SMALL_LIBRARY.holds, rng, target=np.array(path) if chase else None)
            state, worst = ego, math.inf
            for k, control in enumerate(controls):
                for j in range(1, 5):
                    inside = held_control_flow(state, control, DT * j / 4, box=EV_CONTROL_BOX)
                    worst = min(worst, float(hv_clearance_footprint(inside, run[4 * k + j])),
                                float(post_clearance_footprint(inside[None], POSTS_XY).min()))
                state = unicycle_step(state, control)
            assert worst >= 0.0, (ego, hv, worst)
            assert state[3] == 0.0
            tightest = min(tightest, worst)
    assert tightest < 0.3  # the check met states near its edge


def _brute_clearance(ego: np.ndarray, controls: np.ndarray, hv: np.ndarray) -> float:
    """The smallest dual-circle clearance (m) of the EV driven by ``controls`` to any HV pose of
    the band and the HV's reachable interval, at every quarter hold."""
    along = np.linspace(0.0, 1.0, 41)
    across = LOWER_LANE_Y + np.linspace(-DEFAULT_BAND.offset, DEFAULT_BAND.offset, 9)
    headings = np.array([-DEFAULT_BAND.heading, 0.0, DEFAULT_BAND.heading])
    state, brute = ego, math.inf
    for k, control in enumerate(controls):
        for j in range(4):
            t = DT * (k + j / 4)
            inside = held_control_flow(state, control, DT * j / 4, box=EV_CONTROL_BOX)
            low = math.cos(DEFAULT_BAND.heading) * float(braking_travel(hv[3], t))
            x = hv[0] + low + along * (float(throttle_travel(hv[3], t)) - low)
            poses = np.stack(np.broadcast_arrays(x[:, None, None], across[None, :, None], headings[None, None, :],
                                                 0.0), axis=-1).reshape(-1, 4)
            half = VEHICLE_LENGTH / 2 * np.abs(np.sin(poses[:, 2])) + VEHICLE_WIDTH / 2 * np.cos(poses[:, 2])
            poses = poses[np.abs(poses[:, 1] - LOWER_LANE_Y) + half <= LANE_WIDTH / 2]
            brute = min(brute, float(np.min(hv_clearance_footprint(inside[None], poses))))
        state = unicycle_step(state, control)
    return brute


def test_the_slack_is_a_lower_bound_on_the_clearance_to_every_reachable_hv():
    """Against a brute-force minimum over HV poses that fill the reachable interval and the band
    (positions along and across the lane, headings, the body inside the lane) at every quarter
    hold, the verified slack plus the margin is never larger: the rectangle bound is conservative."""
    rng = np.random.default_rng(2)
    shield = BackupShield(library=SMALL_LIBRARY)
    compared = 0
    while compared < 6:
        hv = np.array([0.0, LOWER_LANE_Y, 0.0, rng.uniform(0, 4)])
        ego = np.array([rng.uniform(-3, 8), rng.uniform(-1.4, 1.4), rng.uniform(-math.pi, math.pi), rng.uniform(0, 3)])
        slack = shield.slack(ego, hv[None], NO_POSTS, SMALL_LIBRARY.controls)
        if slack.max() < 0:
            continue
        compared += 1
        brute = _brute_clearance(ego, SMALL_LIBRARY.controls[int(np.argmax(slack))], hv)
        assert slack.max() + shield.margin <= brute + 1e-4, (ego, hv, slack.max(), brute)


def test_a_verified_manoeuvre_and_what_follows_it_stay_clear():
    """Beyond its holds a verified manoeuvre is continued as the shield continues it (at rest,
    or straight on at top speed): 15 s more of that keep the margin from every reachable HV pose,
    for the tightest verified braking and running manoeuvres from states in the HV's lane ahead
    of it and behind it; and a run ahead of a slower HV is verified where one from behind a
    faster one is not."""
    library = BackupLibrary.default(holds=50)
    shield = BackupShield(library=library)
    rng = np.random.default_rng(3)
    running = library.controls[:, -1, 1] > 0
    checked = {("run", "ahead"): 0, ("brake", "ahead"): 0, ("brake", "behind"): 0, ("run", "anywhere"): 0}
    while min(checked.values()) < 3:
        for (kind, where), count in checked.items():
            if count >= 3:
                continue
            hv = np.array([0.0, LOWER_LANE_Y, 0.0, rng.uniform(0.5, 4)])
            if where == "anywhere":
                ego = np.array([rng.uniform(-4, 10), rng.uniform(-1.4, 1.4), rng.uniform(-math.pi, math.pi),
                                rng.uniform(0, 4)])
            else:
                gap = rng.uniform(1.5, 9) if where == "ahead" else -rng.uniform(1.5, 6)
                ego = np.array([gap, LOWER_LANE_Y + rng.uniform(-0.3, 0.3), rng.uniform(-0.2, 0.2), rng.uniform(0.5, 4)])
            slack = shield.slack(ego, hv[None], NO_POSTS, library.controls)
            mask = (running if kind == "run" else ~running) & (slack >= 0)
            if not mask.any():
                continue
            checked[(kind, where)] += 1
            controls = library.controls[int(np.argmin(np.where(mask, slack, np.inf)))]  # the tightest
            tail = np.tile([0.0, controls[-1, 1]], (150, 1))
            brute = _brute_clearance(ego, np.concatenate([controls, tail]), hv)
            assert brute >= shield.margin - 1e-4, (kind, where, ego, hv, brute)
    ahead = np.array([[4.0, LOWER_LANE_Y, 0.0, 4.0]])
    assert shield.certified(ahead, np.array([[[-2.0, LOWER_LANE_Y, 0.0, 2.0]]]), NO_POSTS).tolist() == [True]
    assert shield.certified(ahead, np.array([[[-2.0, LOWER_LANE_Y, 0.0, 4.0]]]), NO_POSTS).tolist() == [True]
    slow = np.array([[1.0, LOWER_LANE_Y, 0.0, 1.0]])
    assert shield.certified(slow, np.array([[[-2.0, LOWER_LANE_Y, 0.0, 3.0]]]), NO_POSTS).tolist() == [False]


@pytest.mark.parametrize("case", ["run ahead, drifting out of the lane", "stopped behind"])
def test_the_ends_of_the_manoeuvres_are_verified_only_where_they_stay_clear(case):
    """Over a sweep of the EV's distance to the HV: wherever the verification passes, the
    brute-force clearance (manoeuvre and 15 s of its continuation) keeps the margin, and the
    verification passes wherever that clearance keeps it with 0.3 m to spare."""
    shield = BackupShield(library=SMALL_LIBRARY)
    if case.startswith("run"):  # two holds, then the straight run out of the band decides
        controls = np.tile([0.0, EV_CONTROL_BOX.a_max], (2, 1))
        hv, ego_at = np.array([0.0, LOWER_LANE_Y, 0.0, 4.0]), lambda d: np.array([d, -1.0, 0.35, 4.0])
    else:  # braking to a stop behind a braking HV
        controls = np.tile([0.0, EV_CONTROL_BOX.a_min], (25, 1))
        hv, ego_at = np.array([0.0, LOWER_LANE_Y, 0.0, 2.0]), lambda d: np.array([-d, LOWER_LANE_Y, 0.0, 2.0])
    passed = failed = 0
    for d in np.linspace(0.5, 6.0, 23):
        ego = ego_at(d)
        slack = float(shield.slack(ego, hv[None], NO_POSTS, controls[None])[0])
        brute = _brute_clearance(ego, np.concatenate([controls, np.tile([0.0, controls[-1, 1]], (150, 1))]), hv)
        if slack >= 0:
            passed += 1
            assert brute >= shield.margin - 1e-4, (case, d, slack, brute)
        else:
            failed += 1
            assert brute < shield.margin + 0.3, (case, d, slack, brute)
    assert passed and failed


def test_the_shield_lets_safe_proposals_through_and_keeps_its_manoeuvre():
    """A proposal with a verified manoeuvre after it is executed; a reckless one is replaced by a
    verified manoeuvre, step after step, and the EV never collides; where no library manoeuvre
    from now is verified, the stored one is followed; reset forgets it."""
    shield = BackupShield(library=SMALL_LIBRARY)
    ego = np.array([2.0, 0.7, math.pi, 0.5])
    hvs = np.array([[-2.0, LOWER_LANE_Y, 0.0, 2.0]])
    result = shield(ego, hvs, POSTS_XY, np.array([0.0, 0.0]))
    assert result.source == "proposed" and result.certified and result.slack >= 0
    np.testing.assert_allclose(result.control, [0.0, 0.0])
    reckless = np.array([EV_CONTROL_BOX.w_max, EV_CONTROL_BOX.a_max])  # turn into the HV's lane, full throttle
    sources = []
    for _ in range(30):
        result = shield(ego, hvs, POSTS_XY, reckless)
        assert result.certified
        sources.append(result.source)
        ego = unicycle_step(ego, result.control)
        hvs = np.array([unicycle_step(hvs[0], np.array([0.0, 1.0]), box=HV_CONTROL_BOX)])
        assert hv_clearance_footprint(ego, hvs[0]) > 0 and post_clearance_footprint(ego[None], POSTS_XY).min() > 0
    assert "backup" in sources and "proposed" in sources
    # With a library that never verifies (it ends neither at rest nor at top speed), only the
    # stored manoeuvre is left; without one, the proposal goes through unverified.
    coasting = BackupShield(library=BackupLibrary(np.zeros((1, SMALL_LIBRARY.holds, 2))))
    coasting._plan = shield._plan.copy()
    result = coasting(ego, hvs, POSTS_XY, reckless)
    assert result.source == "plan" and result.certified
    np.testing.assert_allclose(result.control, shield._plan[0])
    coasting.reset()
    result = coasting(ego, hvs, POSTS_XY, reckless)
    assert result.source == "unverified" and not result.certified
    np.testing.assert_allclose(result.control, reckless)
    shield.reset()
    assert shield._plan is None and shield._last is None


def test_the_result_says_whether_the_shield_intervened():
    """A proposal that goes through is not an intervention; one outside the box, clipped, is."""
    shield = BackupShield(library=SMALL_LIBRARY)
    ego, no_hvs = np.array([5.0, 0.75, math.pi, 0.5]), np.zeros((0, 4))
    result = shield(ego, no_hvs, POSTS_XY, np.array([0.0, -1.0]))
    assert result.source == "proposed" and not result.intervened and result.certified
    np.testing.assert_array_equal(result.nominal, [0.0, -1.0])
    shield.reset()
    result = shield(ego, no_hvs, POSTS_XY, np.array([0.0, -5.0]))
    assert result.source == "proposed" and result.intervened
    np.testing.assert_allclose(result.control, [0.0, -1.0])


def test_a_refused_ev_comes_to_rest_nearest_to_where_it_is():
    """The EV has begun its turn in front of a slow HV, and a full-throttle turn on is refused.
    The replacement is the verified braking manoeuvre that stops nearest; in the library's order
    the first verified one accelerates west first and stops a metre farther on. With no braking
    manoeuvre verified, the nearest-ending run is chosen."""
    ego = np.array([1.225, 0.467, -2.631, 0.435])
    hvs = np.array([[-1.983, LOWER_LANE_Y, 0.0, 0.501]])
    shield = BackupShield()
    library = shield.library
    slack, ends = shield.slack_and_ends(ego, hvs, POSTS_XY, library.controls)
    np.testing.assert_array_equal(slack, shield.slack(ego, hvs, POSTS_XY, library.controls))
    verified = slack >= 0
    simulated = np.broadcast_to(ego, (len(library.controls), 4))
    for k in range(library.holds):
        simulated = unicycle_step(simulated, library.controls[:, k].astype(float))
    np.testing.assert_allclose(ends[:, :2], simulated[:, :2], atol=1e-4)  # the simulator's motion
    distance = np.hypot(ends[:, 0] - ego[0], ends[:, 1] - ego[1])
    stopping = verified & library.stops
    chosen = shield.fallback_manoeuvre(ego, verified, ends)
    assert stopping[chosen] and distance[chosen] == distance[stopping].min()
    first = int(np.argmax(verified))  # the first verified in the library's order rolls on
    assert distance[first] > distance[chosen] + 0.5
    result = shield(ego, hvs, POSTS_XY, np.array([EV_CONTROL_BOX.w_max, EV_CONTROL_BOX.a_max]))
    assert result.source == "backup" and result.certified
    np.testing.assert_allclose(result.control, library.controls[chosen, 0])
    running = verified & ~library.stops
    assert running.any()
    only_running = shield.fallback_manoeuvre(ego, running, ends)
    assert running[only_running] and distance[only_running] == distance[running].min()


def test_accepts_tries_the_hint_first_and_says_when_nothing_is_verified():
    """``accepts`` names the hinted manoeuvre when it is verified after the control, else the
    first verified one in library order, and ``None`` with a negative slack when none is."""
    shield = BackupShield(library=SMALL_LIBRARY)
    ego = np.array([2.0, 0.7, math.pi, 0.5])
    hvs = np.array([[-2.0, LOWER_LANE_Y, 0.0, 2.0]])
    coast = np.array([0.0, 0.0])
    first, slack = shield.accepts(ego, hvs, POSTS_XY, coast)
    assert first is not None and slack >= 0
    controls = SMALL_LIBRARY.controls
    slacks = shield.slack(ego, hvs, POSTS_XY, np.concatenate(
        [np.broadcast_to(coast, (len(controls), 1, 2)), controls[:, :-1]], axis=1))
    assert first == int(np.argmax(slacks >= 0))
    later = int(np.flatnonzero(slacks >= 0)[-1])
    assert later != first and shield.accepts(ego, hvs, POSTS_XY, coast, hint=later)[0] == later
    refused = int(np.flatnonzero(slacks < 0)[0])
    assert shield.accepts(ego, hvs, POSTS_XY, coast, hint=refused)[0] == first
    coasting = BackupShield(library=BackupLibrary(np.zeros((1, SMALL_LIBRARY.holds, 2))))
    found, slack = coasting.accepts(ego, hvs, POSTS_XY, coast)
    assert found is None and slack < 0
    assert shield.last_manoeuvre is None
    shield(ego, hvs, POSTS_XY, coast)
    assert shield.last_manoeuvre == first


def test_accepts_a_sequence_as_its_controls_then_a_library_manoeuvre():
    """``accepts`` of ``(m, 2)`` controls checks them held one after another with each library
    manoeuvre after them (its last hold dropped); one control as ``(1, 2)`` is the step's check."""
    shield = BackupShield(library=SMALL_LIBRARY)
    ego = np.array([2.0, 0.7, math.pi, 0.5])
    hvs = np.array([[-2.0, LOWER_LANE_Y, 0.0, 2.0]])
    coast = np.array([0.0, 0.0])
    assert shield.accepts(ego, hvs, POSTS_XY, coast[None]) == shield.accepts(ego, hvs, POSTS_XY, coast)
    with pytest.raises(ValueError, match=r"\(2,\) or \(m, 2\)"):
        shield.accepts(ego, hvs, POSTS_XY, np.zeros(3))
    controls = SMALL_LIBRARY.controls
    for steps, verified in ((np.tile([0.0, EV_CONTROL_BOX.a_min], (4, 1)), True),
                            (np.tile([EV_CONTROL_BOX.w_max, EV_CONTROL_BOX.a_max], (15, 1)), False)):
        slacks = shield.slack(ego, hvs, POSTS_XY, np.concatenate(
            [np.broadcast_to(steps, (len(controls),) + steps.shape), controls[:, :-1]], axis=1))
        found, slack = shield.accepts(ego, hvs, POSTS_XY, steps)
        assert (found is not None) == verified == bool(slacks.max() >= 0)
        assert found == (int(np.argmax(slacks >= 0)) if verified else None)
        assert slack == pytest.approx(float(slacks[found] if verified else slacks.max()))


# --- the divider's walls -------------------------------------------------------------


def test_the_walls_of_the_divider_are_obstacles_to_the_backup_shield():
    """Between two posts (x = -1.5 m) the posts alone leave a gap the EV's turn fits through;
    with the solid divider a manoeuvre across it is refused, at the opening it is not, and the
    shield replaces a reckless turn into the wall by a verified stop clear of it."""
    from highway_uturn.geometry import divider_clearance_footprint, divider_segments

    walls = divider_segments(POSTS_XY)
    shield = BackupShield()
    south = np.tile([0.0, EV_CONTROL_BOX.a_min], (shield.library.holds, 1))[None]  # roll south, braking
    for x, blocked in ((-1.5, True), (1.5, False)):
        ego = np.array([x, 0.75, -math.pi / 2, 1.5])
        without = float(shield.slack(ego, np.zeros((0, 4)), POSTS_XY, south)[0])
        with_walls = float(shield.slack(ego, np.zeros((0, 4)), POSTS_XY, south, walls)[0])
        assert without >= 0  # it stops in the gap (x = -1.5) or the opening, clear of every post
        assert (with_walls < 0) == blocked, (x, with_walls)
    ego = np.array([-1.5, 1.1, -math.pi / 2, 0.5])
    shield.reset()
    for _ in range(15):
        result = shield(ego, np.zeros((0, 4)), POSTS_XY, np.array([0.0, EV_CONTROL_BOX.a_max]), divider=walls)
        assert result.certified
        ego = unicycle_step(ego, result.control)
        assert divider_clearance_footprint(ego, walls).min() > 0
    assert result.source != "proposed"


def test_a_straight_run_is_checked_against_the_walls_for_ever():
    """At top speed running on (the running manoeuvres' end), a ray across a wall is refused and
    one along the road beside it is not."""
    from highway_uturn.geometry import divider_segments
    from shield.filters.backup import _ray_wall_distance

    walls = jnp.asarray(divider_segments(POSTS_XY), jnp.float32)
    px, py = jnp.asarray([-4.0, -4.0, 20.0]), jnp.asarray([1.0, 1.0, 0.5])
    cos, sin = jnp.asarray([0.0, 1.0, -1.0]), jnp.asarray([-1.0, 0.0, 0.0])  # south; east; west
    got = np.asarray(_ray_wall_distance(px, py, cos, sin, walls))
    assert got[0] == 0.0  # south across the west wall
    assert got[1] == pytest.approx(1.0, abs=1e-6)  # east along it, 1 m off
    assert got[2] == pytest.approx(0.5, abs=1e-6)  # west from beyond the east wall's end: 0.5 m off


def test_out_of_band_names_the_hvs_outside_their_lane_band():
    """Centre, heading and body each take an HV out of its band; either lane, either direction."""
    edge = LOWER_LANE_Y + DEFAULT_BAND.offset
    hvs = np.array([
        [0.0, LOWER_LANE_Y, 0.0, 1.0],  # lane centre, eastbound: in
        [0.0, -LOWER_LANE_Y, math.pi, 1.0],  # the upper lane's centre, westbound: in
        [0.0, edge, 0.0, 1.0],  # on the band's edge: in
        [0.0, edge + 0.05, 0.0, 1.0],  # past it
        [0.0, LOWER_LANE_Y, DEFAULT_BAND.heading + 0.05, 1.0],  # turned too far
        [0.0, edge - 0.01, 0.2, 1.0],  # centre in, a circle across the centre line
        [0.0, 0.1, 0.0, 1.0],  # across the centre line, heading against the upper lane
    ])
    np.testing.assert_array_equal(out_of_band(hvs, DEFAULT_BAND, np), [False, False, False, True, True, True, True])
    np.testing.assert_array_equal(np.asarray(out_of_band(jnp.asarray(hvs, jnp.float32))),
                                  out_of_band(hvs, DEFAULT_BAND, np))


def test_every_place_an_hv_can_reach_lies_in_its_fan():
    """The out-of-band model: random bang-bang yaw rates and accelerations from the HV box keep
    the HV's centre inside the fan of :func:`_fan_distance` at every sampled time."""
    rng = np.random.default_rng(3)
    for v0 in (0.0, 1.5, 3.8):
        hv = np.array([1.0, -0.2, 0.4, v0])
        state, t = hv.copy(), 0.0
        for _ in range(30):
            control = np.array([rng.choice([HV_CONTROL_BOX.w_min, HV_CONTROL_BOX.w_max]),
                                rng.choice([HV_CONTROL_BOX.a_min, HV_CONTROL_BOX.a_max])])
            for j in range(1, 5):
                at = held_control_flow(state, control, DT * j / 4, box=HV_CONTROL_BOX)
                distance = _fan_distance(jnp.float32(at[0]), jnp.float32(at[1]), jnp.asarray(hv, jnp.float32),
                                         jnp.float32(t + DT * j / 4))
                assert float(distance) <= 1e-4
            state, t = at, t + DT
    # and it is a fan, not a disc: the place the HV left is out of it once it has moved on
    assert float(_fan_distance(jnp.float32(-1.0), jnp.float32(-0.2 - 2 * math.tan(0.4)),
                               jnp.asarray([1.0, -0.2, 0.4, 1.0], jnp.float32), jnp.float32(1.0))) > 0.5


def test_an_hv_out_of_its_band_is_flagged_and_verified_against_by_its_fan():
    """An HV that has left its lane and points at the waiting EV: the shield names it in
    ``out_of_model``, certifies nothing, and refuses the rest the in-lane model would accept."""
    shield = BackupShield(SMALL_LIBRARY)
    ego = np.array([0.0, 0.6, math.pi, 0.0])  # at rest in the upper lane, out of every in-lane HV's reach
    in_lane = np.array([[-3.0, LOWER_LANE_Y, 0.0, 2.0]])
    result = shield(ego, in_lane, NO_POSTS, [0.0, 0.0])
    assert result.certified and result.out_of_model == ()
    crossing = np.array([[-3.0, -0.1, 0.35, 2.0]])  # its body across the centre line, heading at the EV
    assert shield.out_of_model(crossing).tolist() == [True]
    rest = np.zeros((1, SMALL_LIBRARY.controls.shape[1], 2), np.float32)
    assert shield.slack(ego, crossing, NO_POSTS, rest, outside=[False])[0] >= 0  # the in-lane model would pass it
    assert shield.slack(ego, crossing, NO_POSTS, rest)[0] < 0
    shield.reset()
    flagged = shield(ego, crossing, NO_POSTS, [0.0, 0.0])
    assert flagged.out_of_model == (0,) and not flagged.certified
    assert not shield.certified(ego[None], crossing[None], NO_POSTS)[0]
    # Over the horizon alone the fan still refuses it, also batched beside a state without such an HV.
    assert not shield.certified(ego[None], crossing[None], NO_POSTS, for_ever=False)[0]
    batch = shield.certified(np.stack([ego, ego]), np.stack([in_lane, crossing]), NO_POSTS, for_ever=False)
    assert batch.tolist() == [True, False]


def test_the_slack_among_many_hvs_is_the_least_of_their_slacks_alone():
    """A dozen HVs over both lanes (8 eastbound below, 4 westbound above, two of them out of
    their bands): the slack among them all is, manoeuvre by manoeuvre, the minimum of the slacks
    with each HV alone (the HVs are reduced by a minimum, none dropped: each of them sets that
    minimum somewhere); no HV raises the slack against the posts and walls alone."""
    from highway_uturn.geometry import divider_segments

    rng = np.random.default_rng(7)
    lower = np.stack([np.linspace(-24.0, 18.0, 8), np.full(8, LOWER_LANE_Y), np.zeros(8), rng.uniform(0, 4, 8)], 1)
    upper = np.stack([np.array([-21.0, -9.0, 3.0, 15.0]), np.full(4, -LOWER_LANE_Y), np.full(4, math.pi),
                      rng.uniform(0, 4, 4)], 1)
    hvs = np.concatenate([lower, upper])
    hvs[2, 1], hvs[9, 2] = -0.05, math.pi - 0.6  # one across the centre line, one turned out of its band
    shield, walls = BackupShield(), divider_segments(POSTS_XY)
    assert shield.out_of_model(hvs).tolist() == [i in (2, 9) for i in range(12)]
    library = shield.library.controls
    binding = np.zeros(len(hvs), bool)
    for ego in (np.array([-6.0, LOWER_LANE_Y, 0.0, 2.5]), np.array([-16.0, -1.0, 0.0, 1.0]),
                np.array([13.0, LOWER_LANE_Y, math.pi, 0.5])):
        together = shield.slack(ego, hvs, POSTS_XY, library, walls)
        alone = np.stack([shield.slack(ego, hv[None], POSTS_XY, library, walls) for hv in hvs])  # (H, M)
        least = alone.min(axis=0)
        assert np.isfinite(least).all()
        np.testing.assert_allclose(together, least, atol=1e-5)
        binding |= [(np.delete(alone, i, axis=0).min(axis=0) > least + 1e-3).any() for i in range(len(hvs))]
        assert np.all(together <= shield.slack(ego, np.zeros((0, 4)), POSTS_XY, library, walls) + 1e-5)
    assert binding.all()  # so the check would see any one HV dropped
