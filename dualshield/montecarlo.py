"""Run a Monte-Carlo margin check in chunks, in parallel, journaled to disk so a killed run
resumes where it stopped.

The checks of :mod:`dualshield.margin` take tens of minutes at the 14 000 rollouts the issue
asks for, so the rollouts are cut into chunks of ``chunk``; chunk ``i`` draws its states from
its own seed ``(seed, i)`` (``numpy.random.SeedSequence`` entropy), so the samples are
independent and the outcome does not depend on the number of workers or on a resume. Every
finished chunk is appended to the journal (JSON lines: a header with the check's description,
then one line per chunk) and flushed to disk; a rerun with the same journal skips the chunks it
holds. A torn or unreadable line (a kill mid-write) is dropped and its chunk rerun; a journal of
another check is refused rather than mixed in.

A *share* is a picklable top-level function ``share(spec, n, seed) -> dict`` that runs ``n``
rollouts of the check described by ``spec`` (a JSON-able dict) with ``seed`` and returns at
least ``rollouts``, ``unsafe``, ``drawn``, ``min_clearance`` and ``worst`` (JSON-able); other
keys (``collisions``) are summed when they are numbers.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

Share = Callable[[dict, int, tuple[int, int]], dict]
REQUIRED = ("rollouts", "unsafe", "drawn", "min_clearance", "worst")


def chunk_sizes(rollouts: int, chunk: int) -> list[int]:
    """Sizes of the chunks that make up ``rollouts`` (all ``chunk`` but the last)."""
    if rollouts < 1 or chunk < 1:
        raise ValueError(f"rollouts and chunk must be positive, got rollouts={rollouts}, chunk={chunk}")
    return [min(chunk, rollouts - start) for start in range(0, rollouts, chunk)]


def _header(spec: dict, rollouts: int, chunk: int, seed: int) -> dict:
    return {"spec": spec, "rollouts": rollouts, "chunk": chunk, "seed": seed}


def read_journal(path: Path, header: dict) -> dict[int, dict] | None:
    """The finished chunks ``{index: result}`` of the journal at ``path``, or ``None`` when
    there is none to resume (no file, or only a torn header). Raises ``ValueError`` when the
    journal belongs to another check."""
    if not path.exists():
        return None
    lines = path.read_text().splitlines()
    records = []
    for line in lines:
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            records.append(None)  # a torn line: its chunk is run again
    if not records or (records[0] is None and len(records) == 1):
        return None
    if records[0] != json.loads(json.dumps(header)):
        raise ValueError(f"{path} is not the journal of this check (its header: {lines[0][:200]}); "
                         f"use another journal or delete it")
    return {r["chunk"]: r for r in records[1:]
            if isinstance(r, dict) and isinstance(r.get("chunk"), int) and all(k in r for k in REQUIRED)}


def _append(path: Path, record: dict) -> None:
    with path.open("a") as f:
        f.write(json.dumps(record) + "\n")
        f.flush()
        os.fsync(f.fileno())


def _run_chunk(job: tuple[Share, dict, int, int, int]) -> dict:
    share, spec, index, n, seed = job
    result = share(spec, n, (seed, index))
    missing = [k for k in REQUIRED if k not in result]
    if missing:
        raise KeyError(f"the share {share.__name__} returned no {missing}")
    return {"chunk": index, **result}


def run_chunked(share: Share, spec: dict, rollouts: int, seed: int = 0, workers: int = 1, chunk: int = 250,
                journal: Path | str | None = None, report: Callable[[str], None] | None = print) -> list[dict]:
    """Run ``rollouts`` of the check ``share(spec, ...)`` in chunks of ``chunk`` over ``workers``
    processes, resuming from and appending to ``journal`` when given; returns every chunk's
    result, in chunk order. ``report`` gets one line per finished chunk."""
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    sizes = chunk_sizes(rollouts, chunk)
    header = _header(spec, rollouts, chunk, seed)
    path = Path(journal) if journal is not None else None
    done: dict[int, dict] = {}
    if path is not None:
        resumed = read_journal(path, header)
        if resumed is None:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(header) + "\n")
        done = resumed or {}
        if done and report:
            report(f"resuming from {path}: {len(done)} of {len(sizes)} chunks done")
    jobs = [(share, spec, i, n, seed) for i, n in enumerate(sizes) if i not in done]
    started = time.perf_counter()

    def finished(results: Iterable[dict]) -> None:
        for record in results:
            done[record["chunk"]] = record
            if path is not None:
                _append(path, record)
            if report:
                total = summarise(done.values())
                report(f"chunk {record['chunk']}: {record['rollouts']} rollouts, {record['unsafe']} unsafe, "
                       f"min clearance {record['min_clearance']:.3f} m; {total['rollouts']}/{rollouts} done, "
                       f"{total['unsafe']} unsafe ({time.perf_counter() - started:.0f} s)")

    if workers == 1 or len(jobs) <= 1:
        finished(_run_chunk(job) for job in jobs)
    else:
        with multiprocessing.get_context("spawn").Pool(min(workers, len(jobs))) as pool:
            finished(pool.imap_unordered(_run_chunk, jobs))
    return [done[i] for i in range(len(sizes))]


def summarise(results: Iterable[dict]) -> dict[str, Any]:
    """Totals over chunk results: every numeric key summed, ``min_clearance`` the minimum and
    ``worst`` the start that reached it."""
    results = list(results)
    total: dict[str, Any] = {"chunks": len(results), "min_clearance": math.inf, "worst": None}
    for record in results:
        for key, value in record.items():
            if key in ("chunk", "min_clearance", "worst") or isinstance(value, bool) or not isinstance(value, (int, float)):
                continue
            total[key] = total.get(key, 0) + value
        if record["min_clearance"] < total["min_clearance"]:
            total["min_clearance"], total["worst"] = record["min_clearance"], record["worst"]
    total.setdefault("rollouts", 0)
    total.setdefault("unsafe", 0)
    return total


def add_check_arguments(parser: argparse.ArgumentParser, journal_template: str) -> None:
    """Add the flags every chunked check script shares (``--rollouts``, ``--workers``,
    ``--seed``, ``--chunk``, ``--journal``, ``--horizon``). Without ``--journal`` the journal is
    ``journal_template`` formatted with the parsed flags (:func:`journal_path`), e.g.
    ``"check_results/margin_{game}_delta{delta:g}_seed{seed}.jsonl"``."""
    parser.add_argument("--rollouts", type=int, default=14_000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--chunk", type=int, default=250, help="rollouts per journaled chunk")
    parser.add_argument("--journal", default=None, help="JSON-lines file the finished chunks go to; a rerun "
                        f"resumes from it (default: {journal_template})")
    parser.add_argument("--horizon", type=float, default=5.0, help="seconds per rollout")
    parser.set_defaults(journal_template=journal_template)


def journal_path(args: argparse.Namespace) -> str:
    """The journal of a check parsed with :func:`add_check_arguments`: ``--journal`` if given,
    else its template filled in with the flags."""
    return args.journal or args.journal_template.format(**vars(args))


def run_check(parser: argparse.ArgumentParser, share: Share, spec: dict,
              args: argparse.Namespace) -> tuple[dict[str, Any], float, float]:
    """:func:`run_chunked` with the flags of :func:`add_check_arguments`, journaled at
    :func:`journal_path`; a journal of another check or a bad count is the parser's one-line
    error. Returns the totals (:func:`summarise`), the bound on the violation rate at
    ``1 − 1e-6`` confidence (:func:`dualshield.margin.violation_bound`) and the wall time in s."""
    from dualshield.margin import violation_bound

    started = time.perf_counter()
    try:
        results = run_chunked(share, spec, args.rollouts, seed=args.seed, workers=args.workers, chunk=args.chunk,
                              journal=journal_path(args))
    except ValueError as error:
        parser.exit(2, f"{parser.prog}: error: {error}\n")
    total = summarise(results)
    return total, violation_bound(total["unsafe"], total["rollouts"]), time.perf_counter() - started
