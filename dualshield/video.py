"""Frames of rendered episodes and their video files (GIF, MP4).

:class:`FrameRecorder` is an ``on_step`` callback of :func:`dualshield.episode.run_episode`:
it draws each step's plan (nominal rollout, candidate rollouts) as overlays and keeps the
rendered frame. :func:`write_gif` writes the frames with imageio; :func:`write_video` writes
the format a path's suffix names (``VIDEO_SUFFIXES``), and :func:`check_video_path` refuses,
before any frame is drawn and without writing anything, a path it could not write.
"""

from __future__ import annotations

import importlib.util
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from highway_uturn.rendering import Polyline, ScalarField

NOMINAL_COLOR = (255, 255, 255)
CANDIDATE_COLOR = (0, 220, 255)
CANDIDATE_ALPHA = 0.25
MAX_CANDIDATES_DRAWN = 32
INTERVENED_COLOR = (255, 60, 60)
INTERVENED_RING_M = 0.7  # radius of the ring around the EV on a step the shield stepped in
CONTOUR_LEVELS = (-0.5, 0.0, 0.5, 1.0)  # V (m); 0 is the safe set's edge
CONTOUR_COLORS = ((230, 120, 60), (0, 0, 0), (120, 200, 120), (60, 160, 230))
FIELD_SPACING_M = 0.1
VIDEO_SUFFIXES = (".gif", ".mp4")
MP4_INSTALL_HINT = "pip install imageio-ffmpeg (or av)"


def write_gif(frames: Sequence[np.ndarray], path: str | Path, fps: float = 10.0) -> Path:
    """Write ``frames`` (each ``(H, W, 3)`` uint8, all the same shape) as a looping GIF.

    Returns the path written. ``ValueError`` when there are no frames, their shapes differ,
    or ``fps`` is not positive.
    """
    stack = _frame_stack(frames, fps)
    import imageio.v3 as iio  # imported here: the env and the runner need not pay for it

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    iio.imwrite(path, stack, extension=".gif", duration=1000.0 / fps, loop=0)
    return path


def mp4_encoder() -> str | None:
    """The imageio plugin that can encode MP4 here: ``"FFMPEG"`` (imageio-ffmpeg, preferred)
    or ``"pyav"`` (PyAV); ``None`` when neither package is installed."""
    if importlib.util.find_spec("imageio_ffmpeg") is not None:
        return "FFMPEG"
    if importlib.util.find_spec("av") is not None:
        return "pyav"
    return None


def check_video_path(path: str | Path, flag: str = "--out") -> Path:
    """``path`` if :func:`write_video` can write it; else ``ValueError`` saying why.

    Refused: a suffix other than ``VIDEO_SUFFIXES`` (any case), ``.mp4`` without an encoder
    (see :func:`mp4_encoder`), a directory, a missing or unwritable parent directory, an
    existing file that cannot be overwritten. Nothing is created.
    """
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{flag} {path} is a directory; name a file ending in {' or '.join(VIDEO_SUFFIXES)}")
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        given = path.suffix or "(no suffix)"
        raise ValueError(f"{flag} {path}: unsupported format {given!r}; supported: {', '.join(VIDEO_SUFFIXES)}")
    if suffix == ".mp4" and mp4_encoder() is None:
        raise ValueError(f"{flag} {path}: writing .mp4 needs an ffmpeg encoder: {MP4_INSTALL_HINT}; or write a .gif")
    parent = path.absolute().parent
    if not parent.is_dir():
        what = "is not a directory" if parent.exists() else "does not exist"
        raise ValueError(f"{flag} {path} cannot be written: the directory {parent} {what}")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {path} cannot be written: no permission to write in {parent}")
    if path.exists() and not os.access(path, os.W_OK):
        raise ValueError(f"{flag} {path} cannot be written: the file exists and is not writable")
    return path


def write_video(frames: Sequence[np.ndarray], path: str | Path, fps: float = 10.0) -> Path:
    """Write ``frames`` in the format ``path``'s suffix names: ``.gif`` (:func:`write_gif`)
    or ``.mp4`` (H.264 through imageio-ffmpeg or PyAV). Returns the path written.

    ``ValueError`` for what :func:`check_video_path` refuses and for the frames
    :func:`write_gif` refuses.
    """
    path = check_video_path(path, "video path")
    if path.suffix.lower() == ".gif":
        return write_gif(frames, path, fps=fps)
    stack = _frame_stack(frames, fps)
    import imageio.v3 as iio

    plugin = mp4_encoder()
    if plugin == "FFMPEG":
        # macro_block_size=2: H.264 (yuv420p) needs even sides; 1040 × 200 needs no resizing.
        iio.imwrite(path, stack, plugin="FFMPEG", extension=".mp4", fps=fps, macro_block_size=2)
    else:
        iio.imwrite(
            path, stack, plugin="pyav", extension=".mp4", codec="h264", fps=float(fps), out_pixel_format="yuv420p"
        )
    return path


def _frame_stack(frames: Sequence[np.ndarray], fps: float) -> np.ndarray:
    """``frames`` as one ``(T, H, W, 3)`` uint8 array; ``ValueError`` for bad frames or fps."""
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
    return np.stack([np.asarray(frame, dtype=np.uint8) for frame in frames])


def value_field(value_functions: Any, x_range: tuple[float, float], y_range: tuple[float, float],
                spacing: float = FIELD_SPACING_M) -> Callable[[Any, Any], ScalarField | None]:
    """A ``field_of`` for :class:`FrameRecorder`: contours of the EV–HV value against the most
    threatening HV (the smallest over the observed HVs) at every EV position of a world grid
    over ``x_range × y_range`` (m), the EV's heading and speed held at the current ones; the
    zero level in black. ``None`` (no contours) without HVs."""
    xs = np.arange(x_range[0], x_range[1] + spacing / 2, spacing)
    ys = np.arange(y_range[0], y_range[1] + spacing / 2, spacing)

    def field(env: Any, observation: Any) -> ScalarField | None:
        values = value_slice(value_functions, observation["ego"], observation["hvs"], xs, ys)
        return None if values is None else ScalarField(xs, ys, values, levels=CONTOUR_LEVELS, colors=CONTOUR_COLORS)

    return field


def value_slice(value_functions: Any, ego: Any, hvs: Any, xs: np.ndarray, ys: np.ndarray) -> np.ndarray | None:
    """``(len(ys), len(xs))`` values of the EV–HV game against the most threatening HV (the
    smallest over ``hvs (M, 4)``) with the EV at each ``(x, y)`` (m) and the heading and speed
    of ``ego (4,)``; ``None`` without HVs. What :func:`value_field` draws."""
    hvs = np.asarray(hvs, dtype=np.float32).reshape(-1, 4)
    if len(hvs) == 0:
        return None
    ego = np.asarray(ego, dtype=np.float32)
    px, py = np.meshgrid(xs, ys)
    states = np.stack([px, py, np.full_like(px, ego[2]), np.full_like(px, ego[3])], axis=-1).astype(np.float32)
    return np.asarray(value_functions.hv.value_between(states[..., None, :], hvs)).min(axis=-1)


def ring(centre: Any, radius: float, color: tuple[int, int, int], points: int = 24) -> Polyline:
    """A closed circle of ``radius`` (m) about ``centre (2,)`` as a polyline."""
    angles = np.linspace(0.0, 2 * np.pi, points + 1)
    xy = np.asarray(centre, dtype=float)[:2] + radius * np.column_stack([np.cos(angles), np.sin(angles)])
    return Polyline(xy, color, 1.0, 2)


class FrameRecorder:
    """Collects one rendered frame per step, with the step's plan drawn on it.

    Args:
        field_of: optional ``(env, observation) -> ScalarField | None`` for a contour overlay
            (e.g. :func:`value_field`), called every step.
        max_candidates: how many candidate rollouts of a record to draw at most.
        legend: write a legend of what is drawn into the frame's corner.

    On a step where the planner's shield intervened (``record.shield.intervened``) a red ring
    marks the EV; :attr:`interventions` counts those steps.
    """

    def __init__(
        self,
        field_of: Callable[[Any, Any], ScalarField | None] | None = None,
        max_candidates: int = MAX_CANDIDATES_DRAWN,
        legend: bool = True,
    ) -> None:
        self.frames: list[np.ndarray] = []
        self.field_of = field_of
        self.max_candidates = max_candidates
        self.legend = legend
        self.interventions = 0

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
            if record.shield is not None and record.shield.intervened:
                self.interventions += 1
                polylines.append(ring(observation["ego"], INTERVENED_RING_M, INTERVENED_COLOR))
        field = self.field_of(env, observation) if self.field_of is not None else None
        unwrapped.set_overlays(polylines=polylines, scalar_field=field)
        frame = env.render()
        self.frames.append(self._with_legend(frame, field is not None) if self.legend else frame)

    @staticmethod
    def _with_legend(frame: np.ndarray, contours: bool) -> np.ndarray:
        """``frame`` with a legend of the overlays in its lower left corner."""
        from PIL import Image, ImageDraw  # pillow comes with matplotlib

        entries = [("plan", NOMINAL_COLOR), ("candidates", CANDIDATE_COLOR), ("shield stepped in", INTERVENED_COLOR)]
        if contours:
            entries.append(("V = 0 (most threatening HV)", (0, 0, 0)))
        image = Image.fromarray(np.asarray(frame, dtype=np.uint8))
        draw = ImageDraw.Draw(image)
        height = image.height
        line_h, x0 = 12, 6
        top = height - 6 - line_h * len(entries)
        draw.rectangle([x0 - 3, top - 3, x0 + 190, height - 4], fill=(40, 40, 40))
        for k, (label, color) in enumerate(entries):
            y = top + k * line_h + line_h // 2
            draw.line([x0, y, x0 + 18, y], fill=color, width=2)
            draw.text((x0 + 24, y - 6), label, fill=(235, 235, 235))
        return np.asarray(image)
