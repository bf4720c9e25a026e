"""Frames of rendered episodes and their GIF files.

:class:`FrameRecorder` is an ``on_step`` callback of :func:`dualshield.episode.run_episode`:
it draws each step's plan (nominal rollout, candidate rollouts) as overlays and keeps the
rendered frame. :func:`write_gif` writes the frames with imageio.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from highway_uturn.rendering import Polyline, ScalarField

NOMINAL_COLOR = (255, 255, 255)
CANDIDATE_COLOR = (0, 220, 255)
CANDIDATE_ALPHA = 0.25
MAX_CANDIDATES_DRAWN = 32


def write_gif(frames: Sequence[np.ndarray], path: str | Path, fps: float = 10.0) -> Path:
    """Write ``frames`` (each ``(H, W, 3)`` uint8, all the same shape) as a looping GIF.

    Returns the path written. ``ValueError`` when there are no frames, their shapes differ,
    or ``fps`` is not positive.
    """
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    if len(frames) == 0:
        raise ValueError("no frames to write")
    first = np.asarray(frames[0])
    if first.ndim != 3 or first.shape[2] != 3:
        raise ValueError(f"frames must be (H, W, 3) RGB arrays, got shape {first.shape}")
    for index, frame in enumerate(frames):
        if np.shape(frame) != first.shape:
            raise ValueError(f"frame {index} has shape {np.shape(frame)}, frame 0 has {first.shape}")
    import imageio.v3 as iio  # imported here: the env and the runner need not pay for it

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    stack = np.stack([np.asarray(frame, dtype=np.uint8) for frame in frames])
    iio.imwrite(path, stack, extension=".gif", duration=1000.0 / fps, loop=0)
    return path


class FrameRecorder:
    """Collects one rendered frame per step, with the step's plan drawn on it.

    Args:
        field_of: optional ``(env, observation) -> ScalarField | None`` for a contour overlay
            (e.g. the HJ value around the EV), called every step.
        max_candidates: how many candidate rollouts of a record to draw at most.
    """

    def __init__(
        self,
        field_of: Callable[[Any, Any], ScalarField | None] | None = None,
        max_candidates: int = MAX_CANDIDATES_DRAWN,
    ) -> None:
        self.frames: list[np.ndarray] = []
        self.field_of = field_of
        self.max_candidates = max_candidates

    def __call__(self, env: Any, observation: Any, record: Any) -> None:
        unwrapped = env.unwrapped
        polylines: list[Polyline] = []
        if record is not None:
            candidates = np.asarray(record.candidate_states)
            for states in candidates[: self.max_candidates]:
                polylines.append(Polyline(states[:, :2], CANDIDATE_COLOR, CANDIDATE_ALPHA, 1))
            nominal = np.asarray(record.nominal_states)
            if len(nominal) >= 2:
                polylines.append(Polyline(nominal[:, :2], NOMINAL_COLOR, 1.0, 2))
        field = self.field_of(env, observation) if self.field_of is not None else None
        unwrapped.set_overlays(polylines=polylines, scalar_field=field)
        self.frames.append(env.render())
