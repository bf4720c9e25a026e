"""A sampled-data (discrete-time) CBVF filter for the lane game: the condition is checked where
the state is at the end of, and inside, the 0.1 s zero-order hold, with the executed,
speed-clipped flow, for every disturbance of a finite set, instead of as the continuous-time
derivative at the start of the hold.

For a candidate control ``u`` held over ``dt`` and every lane-game disturbance
``d = [c, a_h]`` of :data:`shield.discrete.DISTURBANCES` the EV's and the HV's states inside
the hold are computed exactly (the simulator's held-control flow for the EV; the HV
progressing ``c ·`` its speed-clipped travel along its lane), and for every constraint ``i``
(each HV, each of the ``n_posts`` nearest posts)::

    h⁺_i(u) = min_d min( l(x(dt/2)), V(x(dt)) ) − δ_i   must satisfy   h⁺_i(u) ≥ need(h_i)

with ``h_i = V_i(x) − δ_i`` now and ``need`` of :meth:`SampledDataFilter.required` (at most a
share ``decay`` of ``h ≥ 0`` lost per hold; below the margin a recovery). Inside the hold the
exact failure ``l`` is checked (no contact by the footprint bound), at its end the value: the
very quantity the discrete lane game's one-hold programme (:mod:`shield.discrete`) maximises,
so that for its value function a candidate with ``h⁺ ≥ 0`` exists at every lattice node by
construction. (``mid="value"`` checks ``V`` inside the hold instead.) A post does not move: its
value is read at ``dt/2`` and ``dt``.

Among the candidates — a ``9 × 5`` lattice of the EV box (holding :data:`shield.discrete.CONTROLS`),
the clipped nominal and the continuous CBVF-QP's answer — the feasible one closest to the
nominal is returned; with none feasible, the one whose worst constraint falls shortest of its
requirement. Any lane value function works (the hj-solved or the discrete one); the game's
transform comes from :mod:`shield.games`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from highway_uturn.constants import DT, EV_CONTROL_BOX
from highway_uturn.geometry import nearest_posts
from highway_uturn.kinematics import held_control_flow
from shield.discrete import DISTURBANCES, control_set, hv_travel
from shield.games import hv_game
from shield.lane import lane_failure, lane_sign
from shield.relative import post_relative_state

MID_CHECKS = ("failure", "value")


@partial(jax.jit, static_argnames=("mid",))
def worst_next_values(vf: Any, ego: jax.Array, hv: jax.Array, controls: jax.Array, disturbances: jax.Array,
                      mid: str = "failure") -> jax.Array:
    """``(U,)``: ``min_d min(l or V at dt/2, V at dt)`` for each held control (world states
    ``ego (4,)``, ``hv (4,)``, the HV in its lane)."""
    game = hv_game(vf)
    times = jnp.asarray([DT / 2, DT], jnp.float32)
    ego_t = held_control_flow(ego[None, None, :], controls[:, None, :], times[None, :], DT, EV_CONTROL_BOX, jnp)
    travel, v_h = hv_travel(hv[3], disturbances[:, 1, None], times[None, :], DT, jnp)  # (D, T)
    hv_x = hv[0] + lane_sign(hv) * disturbances[:, 0, None] * travel
    hv_t = jnp.stack([hv_x, jnp.broadcast_to(hv[1], hv_x.shape), jnp.broadcast_to(hv[2], hv_x.shape), v_h], -1)
    x = game.state(ego_t[:, None, :, :], hv_t[None, :, :, :])  # (U, D, T, 5)
    end = vf.value(x[:, :, 1])
    inside = lane_failure(x[:, :, 0]) if mid == "failure" else vf.value(x[:, :, 0])
    return jnp.min(jnp.minimum(inside, end), axis=1)


@jax.jit
def next_post_values(post_vf: Any, ego: jax.Array, posts: jax.Array, controls: jax.Array) -> jax.Array:
    """``(U, P)``: ``min`` of the post values at ``dt/2`` and ``dt`` for each held control (world
    state ``ego (4,)``, posts ``(P, 2)``; posts do not move, so there is no disturbance)."""
    times = jnp.asarray([DT / 2, DT], jnp.float32)
    ego_t = held_control_flow(ego[None, None, :], controls[:, None, :], times[None, :], DT, EV_CONTROL_BOX, jnp)
    values = post_vf.value(post_relative_state(ego_t[:, :, None, :], posts[None, None, :, :]))  # (U, T, P)
    return jnp.min(values, axis=1)


@dataclass
class SampledDataFilter:
    """Wraps a :class:`shield.filter.SafetyFilter` (its ``α``, ``δ``, post count and its QP's
    answer as a candidate); call it like the filter: ``(ego, hvs, posts, u_nom) -> result``
    with ``.control``.

    Every HV and each of the ``base.n_posts`` nearest posts is one constraint ``i`` with its own
    ``h_i = V_i(x) − δ`` and requirement ``h⁺_i ≥ need(h_i)``. ``decay``: the share of ``h ≥ 0``
    one hold may lose, ``need(h) = max(0, (1 − decay) h)``; ``None`` takes ``dt · α(h) / h`` of
    the base filter's ``α``. ``decay = 1`` is the least restrictive sound condition of a
    discrete-time certificate (the next value ``≥ δ``): the one-hold programme guarantees no
    more, and a rate limit would veto manoeuvres that stay certified but approach the margin.
    ``post_row`` (:class:`shield.post_row.PostRow`, optional): the posts' certificate as one
    constraint, the row's value, instead of the ``n_posts`` nearest posts' values one by one
    (which are no certificate for a row: docs/value_functions.md); where the observed posts are
    not the row's, the filter warns once and checks the nearest posts.
    ``post_decay``: the same for the post constraints (``None``: as ``decay``). A post does
    not move, so its value falls only as fast as the EV closes in; a rate limit there slows
    every U-turn through the opening, and the post game's error is not the lane game's.
    """

    base: Any
    n_w: int = 9
    n_a: int = 5
    mid: str = "failure"
    decay: float | None = None
    post_decay: float | None = None
    post_row: Any = None
    _u: np.ndarray = field(init=False, repr=False)
    _d: jax.Array = field(init=False, repr=False)
    _warned: bool = field(default=False, init=False, repr=False)

    def __post_init__(self) -> None:
        if self.mid not in MID_CHECKS:
            raise ValueError(f"mid must be one of {MID_CHECKS}, got {self.mid!r}")
        for name in ("decay", "post_decay"):
            value = getattr(self, name)
            if value is not None and not 0.0 < value <= 1.0:
                raise ValueError(f"{name} must be in (0, 1] or None, got {value!r}")
        if hv_game(self.base.hv_vf).name != "lane":
            raise ValueError("the sampled-data filter checks the lane game only")
        self._u = control_set(EV_CONTROL_BOX, self.n_w, self.n_a).astype(np.float32)
        self._d = jnp.asarray(DISTURBANCES, jnp.float32)

    def required(self, h: Any, post: bool = False) -> np.ndarray:
        """``h⁺`` needed from ``h`` (elementwise) of an HV constraint (``post``: of a post
        constraint, at ``post_decay``). At or above the margin ``h − dt·α(h)`` (or
        ``(1 − decay) h``), and at least 0. Below it (``h < 0``, ``α(h) < 0``) always the base
        filter's recovery ``h − dt·α(h) > h``: ``decay`` says how fast ``V`` may approach the
        margin, not how fast it must return (asking for ``h⁺ ≥ 0`` at once is mostly
        infeasible and hands the EV to the most-recovering candidate, whatever the nominal)."""
        h = np.asarray(h, dtype=float)
        decay = self.decay if not post or self.post_decay is None else self.post_decay
        recovery = h - DT * np.asarray(self.base.alpha(h), dtype=float)
        approach = recovery if decay is None else (1.0 - decay) * h
        return np.where(h >= 0, np.maximum(approach, 0.0), recovery)

    def __call__(self, ego: Any, hvs: Any, posts: Any, u_nom: Any) -> "SampledResult":
        res = self.base(ego, hvs, posts, u_nom)
        clipped = np.clip(u_nom, EV_CONTROL_BOX.low, EV_CONTROL_BOX.high)
        candidates = np.vstack([clipped, res.control, self._u]).astype(np.float32)
        delta, post_delta = self.base.value_margin, self.base.post_value_margin
        ego32 = jnp.asarray(np.asarray(ego, np.float32))
        cand = jnp.asarray(candidates)
        h_now, h_next, is_post = [], [], []  # one entry per constraint: h (scalar), h⁺ (U,), a post?
        for hv in np.asarray(hvs, np.float32).reshape(-1, 4):
            h_now.append(float(self.base.hv_vf.value_between(ego32, jnp.asarray(hv))) - delta)
            h_next.append(np.asarray(worst_next_values(self.base.hv_vf, ego32, jnp.asarray(hv), cand, self._d, mid=self.mid)) - delta)
            is_post.append(False)
        posts = np.asarray(posts, np.float32).reshape(-1, 2)
        row = self.post_row is not None and len(posts) > 0 and self._row_usable(posts)
        if row:
            h_now.append(float(self.post_row.value(ego32)) - post_delta)
            h_next.append(np.asarray(self.post_row.next_values(ego32, cand)) - post_delta)
            is_post.append(True)
        elif self.base.n_posts > 0 and len(posts):
            near = jnp.asarray(posts[nearest_posts(np.asarray(ego, float), posts, self.base.n_posts)])
            now = np.asarray(self.base.post_vf.value(post_relative_state(ego32[None], near)))
            h_now.extend(now - post_delta)
            h_next.extend((np.asarray(next_post_values(self.base.post_vf, ego32, near, cand)) - post_delta).T)
            is_post.extend([True] * len(now))
        if not h_now:
            return SampledResult(clipped.astype(float), res, True, np.inf, np.inf, 0.0)
        h = np.asarray(h_now)
        is_post = np.asarray(is_post)
        need = np.where(is_post, self.required(h, post=True), self.required(h))
        short = np.stack(h_next, axis=1) - need[None, :]  # (U, constraints): ≥ 0 where met
        slack = np.min(short, axis=1)  # (U,): the worst constraint
        ok = slack >= 0
        if ok.any():
            cost = np.sum((candidates - clipped) ** 2, axis=1)
            i = int(np.argmin(np.where(ok, cost, np.inf)))
        else:
            i = int(np.argmax(slack))
        worst = int(np.argmin(short[i]))
        return SampledResult(candidates[i].astype(float), res, bool(ok.any()), float(h.min()),
                             float(h_next[worst][i]), float(need[worst]))

    def _row_usable(self, posts: np.ndarray) -> bool:
        usable = self.post_row.usable_for(posts, warn=not self._warned)
        self._warned = self._warned or not usable
        return usable


@dataclass
class SampledResult:
    """The chosen ``control``, the wrapped filter's result ``qp``, whether a candidate met every
    requirement, the smallest ``h`` now, and ``h⁺`` and the requirement ``need`` of the chosen
    candidate's tightest constraint."""

    control: np.ndarray
    qp: Any
    feasible: bool
    h: float
    h_plus: float
    need: float
