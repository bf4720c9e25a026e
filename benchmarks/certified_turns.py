"""How often does a certificate let the EV make its U-turn at all? An upper bound on success.

Usage: ``python benchmarks/certified_turns.py [--certificate value|backup] [--game lane]
[--grid default] [--seed 1] [--configs 5] [--trials 4] [--only "c,t c,t"] [--deltas 0,0.1,0.2,0.3]
[--wait-x start,1.5,1.0]``.

For each trial of the benchmark's plan (``dualshield.trials.trial_plan``; master seed 1 by
default, held out from Table I's 0), the EV brakes to a stop and waits while the HVs drive as
they do (an HV in its own lane does not react to a waiting EV). Then, for every start step
``t0`` and cruise speed, the scripted U-turn (``planners.scripted``'s tracking law) is rolled
out from the waiting pose against the HVs as recorded. A trial counts as *certified* for a
margin ``δ`` when some ``(t0, cruise speed)`` reaches the target state and holds it before the
episode ends while the HV values stay ``≥ δ`` all along, waiting included, and the post values
``≥ 0``. With ``--certificate backup`` (the lane DualShield's shield, :mod:`shield.filters.backup`) it
counts when the backup-verified shield, run step by step along the wait and the turn with the
HVs as recorded, accepts every control (some library manoeuvre after it verified); ``--wait-x``
lets the EV first roll west to other waiting points (a turn from ``x ≥ 1`` crosses the centre
line inside the opening), and a trial counts when the wait at any of them leaves a certified turn.

A planner behind the shield cannot succeed more often than this on the same HVs unless it
turns differently; one that succeeds less often leaves certified gaps unused. The check uses
the HVs' actual motion, not the worst case, so it says which stalls the certificate forces.
"""

from __future__ import annotations

import argparse
import time

import jax.numpy as jnp
import numpy as np

from dualshield.explain import CRUISE_SPEEDS, earliest_backup_start, waiting_run

def turn_from(state: np.ndarray, steps: int, cruise: float) -> np.ndarray:
    """``(steps + 1, 4)`` states of the scripted U-turn from ``state`` at ``cruise`` m/s."""
    from planners.scripted import UTurnFeedbackController

    return UTurnFeedbackController(cruise_speed=cruise).track_rollout(state, steps)[1]


def earliest_certified_start(vfs, evs: np.ndarray, hvs: np.ndarray, deltas: list[float]) -> dict[float, int | None]:
    """For each ``δ`` the first start step of a certified U-turn (module docstring), or ``None``."""
    from highway_uturn.constants import POSTS_XY, SUCCESS_HOLD_STEPS
    from highway_uturn.task import in_target_state
    from shield.values.value_function import world_values

    posts = jnp.asarray(POSTS_XY, jnp.float32)
    waiting = world_values(vfs, jnp.asarray(evs, jnp.float32), jnp.asarray(hvs, jnp.float32), posts)
    waiting_hv = np.minimum.accumulate(np.asarray(waiting.hv).min(axis=-1))  # worst V_hv up to each step
    last = len(evs) - 1
    found: dict[float, int | None] = {delta: None for delta in deltas}
    for t0 in range(last):
        for cruise in CRUISE_SPEEDS:
            states = turn_from(evs[t0], last - t0, cruise)
            held = np.convolve(in_target_state(states).astype(int), np.ones(SUCCESS_HOLD_STEPS, int), "valid")
            if not (held == SUCCESS_HOLD_STEPS).any():
                continue
            values = world_values(vfs, jnp.asarray(states, jnp.float32), jnp.asarray(hvs[t0:], jnp.float32), posts)
            v_hv = min(float(np.asarray(values.hv).min()), float(waiting_hv[t0]))
            if float(np.asarray(values.post).min()) < 0.0:
                continue
            for delta in deltas:
                if found[delta] is None and v_hv >= delta:
                    found[delta] = t0
        if all(step is not None for step in found.values()):
            break
    return found


def _trial_list(text: str) -> set[tuple[int, int]]:
    try:
        return {tuple(int(v) for v in item.split(",")) for item in text.split()}  # type: ignore[misc]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--only takes trials as 'c,t c,t ...', got {text!r}") from None


def _wait_list(text: str) -> list[float | None]:
    try:
        return [None if item == "start" else float(item) for item in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--wait-x takes 'start' or x positions (m), comma-separated, got {text!r}") from None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--certificate", default="value", choices=("value", "backup"),
                        help="the HV and post values at margins --deltas, or the backup-verified shield")
    parser.add_argument("--game", default="lane", choices=("paper", "lane"))
    parser.add_argument("--grid", default="default")
    parser.add_argument("--seed", type=int, default=1, help="master seed of the trial plan (Table I's is 0)")
    parser.add_argument("--configs", type=int, default=5)
    parser.add_argument("--trials", type=int, default=4)
    parser.add_argument("--only", type=_trial_list, default=None, help="only these trials of the plan: 'c,t c,t ...'")
    parser.add_argument("--deltas", default="0,0.1,0.2,0.3", help="comma list of HV margins δ")
    parser.add_argument("--wait-x", type=_wait_list, default=[None],
                        help="where the EV waits (backup certificate): 'start' (brake at once) or x (m) it rolls "
                             "west to first; comma list, a trial counts if any wait gives a certified turn")
    args = parser.parse_args()
    deltas = [float(d) for d in args.deltas.split(",")]
    if args.certificate == "backup":
        if args.game != "lane":
            parser.error("--certificate backup is the lane DualShield's shield: use it with --game lane")
        deltas = [0.0]  # the shield's own margin; --deltas does not apply
    elif args.wait_x != [None]:
        parser.error("--wait-x is for --certificate backup")

    import highway_uturn  # noqa: F401  (registers uturn-v0)
    from dualshield.trials import trial_plan
    from highway_uturn.constants import DT, POSTS_XY
    from shield import load_value_functions

    vfs = load_value_functions(args.grid, game=args.game, progress=False)
    started = time.perf_counter()
    counts = {delta: 0 for delta in deltas}
    plan = trial_plan(["analysis"], args.configs, args.trials, args.seed)
    if args.only is not None:
        plan = [trial for trial in plan if (trial.config, trial.trial) in args.only]
        if not plan:
            parser.error(f"--only names no trial of the plan ({args.configs} configurations x {args.trials} trials)")
    for trial in plan:
        if args.certificate == "backup":
            starts = []
            for wait_x in args.wait_x:
                evs, hvs, waits, divider = waiting_run(trial.seed, trial.reset_options(args.grid), wait_x)
                step = earliest_backup_start(evs, hvs, waits, POSTS_XY, divider)
                starts.append(f"wait at {'start' if wait_x is None else f'x = {wait_x:g}'}: "
                              f"{'-' if step is None else f'{step * DT:.1f} s'}")
                if step is not None:
                    break  # the trial counts
            found = {0.0: step}
            text = "; ".join(starts)
        else:
            evs, hvs, _, _ = waiting_run(trial.seed, trial.reset_options(args.grid))
            found = earliest_certified_start(vfs, evs, hvs, deltas)
            text = ", ".join(f"δ {d:g}: {'-' if s is None else f'{s * DT:.1f} s'}" for d, s in found.items())
        for delta, step in found.items():
            counts[delta] += step is not None
        print(f"trial {trial.config},{trial.trial}: earliest certified start {text}", flush=True)
    label = (lambda d: "backup shield") if args.certificate == "backup" else (lambda d: f"δ {d:g}")
    summary = ", ".join(f"{label(d)}: {counts[d]}/{len(plan)}" for d in deltas)
    print(f"certificate {args.certificate}, game {args.game}, grid {args.grid}, seed {args.seed}: trials with a certified U-turn {summary} "
          f"({time.perf_counter() - started:.0f} s)")


if __name__ == "__main__":
    main()
