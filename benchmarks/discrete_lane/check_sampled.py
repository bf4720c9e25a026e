"""The margin check (dualshield.margin: same sampling, same rollouts) with the sampled-data filter
(shield.sampled) over a lane value function of either solver; counts rectangle collisions and
rollouts whose dual-circle clearance went below 0.

Usage: ``python benchmarks/discrete_lane/check_sampled.py --solver discrete --delta 0.3
--rollouts 2000 [--seed 0] [--workers 1] [--mid failure] [--filter sampled|qp] [--decay 1]`` (``qp``: the
CBVF-QP shield alone, as :func:`dualshield.margin.check_margin` runs it).
"""
import argparse
import multiprocessing
import time

import numpy as np


def _share(job):
    solver, grid, delta, n, seed, mid, kind, decay = job
    from dualshield.margin import rollout, sample_states
    from shield import load_value_functions
    from shield.adversary import WorstCaseHVPolicy
    from shield.filter import SafetyFilter
    from shield.sampled import SampledDataFilter

    vfs = load_value_functions(grid, game="lane", solver=solver, progress=False)
    base = SafetyFilter.from_value_functions(vfs, value_margin=delta)
    inner = SampledDataFilter(base, mid=mid, decay=decay) if kind == "sampled" else None
    stats = dict(steps=0, infeasible=0)

    def shield(ego, hvs, posts, u_nom):
        if inner is None:  # the CBVF-QP shield itself (dualshield.margin's check)
            stats["steps"] += 1
            return base(ego, hvs, posts, u_nom)
        r = inner(ego, hvs, posts, u_nom)
        stats["steps"] += 1
        stats["infeasible"] += not r.feasible
        return r

    policy = WorstCaseHVPolicy(vfs.hv)
    rng = np.random.default_rng(seed)
    egos, hvs, drawn = sample_states(vfs.hv, n, delta, rng)
    collisions, clearances, hits = 0, [], []
    for i, (ego, hv) in enumerate(zip(egos, hvs)):
        collided, clearance = rollout(shield, policy, ego, hv, 50, rng)
        collisions += collided
        clearances.append(clearance)
        if collided or clearance < 0:
            v0 = float(vfs.hv.value_between(ego.astype(np.float32), hv.astype(np.float32)))
            hits.append((i, bool(collided), round(clearance, 3), round(v0, 3), np.round(ego, 3).tolist(), np.round(hv, 3).tolist()))
            print("  HIT", hits[-1], flush=True)
        if (i + 1) % 250 == 0:
            print(f"  seed {seed}: {i + 1} done, {collisions} collisions, {sum(c < 0 for c in clearances)} with clearance < 0, "
                  f"{stats}", flush=True)
    clearances = np.array(clearances)
    return dict(n=n, collisions=collisions, negative=int((clearances < 0).sum()), min_clearance=float(clearances.min()),
                drawn=drawn, hits=hits, **stats)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--solver", default="discrete", choices=("hj", "discrete"))
    parser.add_argument("--grid", default="default")
    parser.add_argument("--delta", type=float, default=0.3)
    parser.add_argument("--rollouts", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--mid", default="failure", choices=("failure", "value"))
    parser.add_argument("--decay", type=float, default=None,
                        help="the sampled filter's decay (1: the next worst value >= delta; default: the QP's alpha)")
    parser.add_argument("--filter", default="sampled", choices=("sampled", "qp"),
                        help="the sampled-data filter (shield.sampled) or the CBVF-QP shield alone")
    args = parser.parse_args()
    shares = np.array_split(np.arange(args.rollouts), args.workers)
    jobs = [(args.solver, args.grid, args.delta, len(s), args.seed + i, args.mid, args.filter, args.decay)
            for i, s in enumerate(shares)]
    started = time.perf_counter()
    if args.workers == 1:
        results = [_share(jobs[0])]
    else:
        with multiprocessing.get_context("spawn").Pool(args.workers) as pool:
            results = pool.map(_share, jobs)
    for i, r in enumerate(results):
        print(f"worker {i} (seed {args.seed + i}): {r['n']} rollouts, {r['collisions']} collisions, {r['negative']} with "
              f"clearance < 0, min clearance {r['min_clearance']:.3f} m, {r['drawn']} drawn, "
              f"{r['infeasible']}/{r['steps']} steps with no feasible candidate")
        for hit in r["hits"]:
            print("   ", hit)
    n = sum(r["n"] for r in results)
    print(f"solver {args.solver}, filter {args.filter}, decay {args.decay}, grid {args.grid}, delta {args.delta}, mid {args.mid}: {n} rollouts, "
          f"{sum(r['collisions'] for r in results)} collisions, {sum(r['negative'] for r in results)} with clearance < 0, "
          f"min clearance {min(r['min_clearance'] for r in results):.3f} m ({time.perf_counter() - started:.0f} s)")


if __name__ == "__main__":
    main()
