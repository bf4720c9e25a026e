"""Offscreen rendering of ``uturn-v0``: a fixed camera on the whole scene, to scale, with overlays.

Drawing is done on plain ``pygame.Surface`` objects, never on a display, so it works on a
headless machine under any ``SDL_VIDEODRIVER`` (highway-env's ``EnvViewer`` disables itself
under ``dummy`` and returns black frames; it is not used). The picture is north up (world
``+y`` up, unlike highway-env's screen convention), and every size is in metres of the 1:4
world: vehicles are their 1.0 m × 0.4 m rectangles, posts their 0.1 m circles, and the lane
markings are highway-env's French-standard stripes scaled by 1/4.

Overlays come from the caller (see ``UTurnEnv.set_overlays``): :class:`Polyline` for planned
and candidate trajectories, :class:`ScalarField` for a field drawn as contour lines (the HJ
value function, say).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pygame
from highway_env.envs.common.abstract import AbstractEnv  # a highway_uturn.env.UTurnEnv
from highway_env.road.lane import LineType

from highway_uturn.constants import DT

RGB = tuple[int, int, int]

# highway-env's LaneGraphics stripes (4.33 m period, 3 m long, 0.3 m wide) at 1:4.
STRIPE_SPACING = 4.33 / 4
STRIPE_LENGTH = 3.0 / 4
STRIPE_WIDTH = 0.3 / 4

GRASS: RGB = (96, 140, 84)
ASPHALT: RGB = (100, 100, 100)
MARKING: RGB = (240, 240, 240)
POST: RGB = (255, 140, 0)
POST_EDGE: RGB = (40, 40, 40)
EV_COLOR: RGB = (50, 200, 0)
CRASH_EDGE: RGB = (255, 0, 0)
HV_COLORS: Mapping[str, RGB] = {
    "cooperative": (100, 200, 255),
    "oblivious": (200, 200, 0),
    "adversarial": (255, 100, 100),
    "random": (200, 0, 150),
}
CUSTOM_HV_COLOR: RGB = (170, 170, 170)


def _rgb(color: Any, what: str) -> RGB:
    values = tuple(int(c) for c in color)
    if len(values) != 3 or any(not 0 <= c <= 255 for c in values):
        raise ValueError(f"{what} must be an RGB tuple of 3 ints in [0, 255], got {color!r}")
    return values  # type: ignore[return-value]


@dataclass(frozen=True)
class Polyline:
    """A line through world points.

    Attributes:
        xy: ``(K, 2)`` points (m), ``K ≥ 2``; non-finite points are an error.
        color: RGB, each 0–255.
        alpha: opacity in ``[0, 1]``.
        width_px: line width in pixels (≥ 1).
    """

    xy: np.ndarray
    color: RGB = (255, 255, 255)
    alpha: float = 1.0
    width_px: int = 2

    def __post_init__(self) -> None:
        xy = np.array(self.xy, dtype=float)
        if xy.ndim != 2 or xy.shape[1] != 2 or xy.shape[0] < 2:
            raise ValueError(f"Polyline.xy must have shape (K >= 2, 2), got {xy.shape}")
        if not np.all(np.isfinite(xy)):
            raise ValueError("Polyline.xy must be finite")
        if not 0.0 <= float(self.alpha) <= 1.0:
            raise ValueError(f"Polyline.alpha must lie in [0, 1], got {self.alpha}")
        if int(self.width_px) < 1:
            raise ValueError(f"Polyline.width_px must be >= 1, got {self.width_px}")
        xy.setflags(write=False)
        object.__setattr__(self, "xy", xy)
        object.__setattr__(self, "color", _rgb(self.color, "Polyline.color"))
        object.__setattr__(self, "alpha", float(self.alpha))
        object.__setattr__(self, "width_px", int(self.width_px))


@dataclass(frozen=True)
class ScalarField:
    """A scalar field on a world grid, drawn as contour lines.

    Attributes:
        x: ``(nx,)`` increasing grid x (m).
        y: ``(ny,)`` increasing grid y (m).
        values: ``(ny, nx)``, ``values[j, i]`` at ``(x[i], y[j])``; NaN marks no data.
        levels: the values to draw contours of.
        colors: one RGB per level; default a blue-to-red ramp over the levels.
        width_px: line width in pixels; a level equal to 0 is drawn one pixel wider.
    """

    x: np.ndarray
    y: np.ndarray
    values: np.ndarray
    levels: Sequence[float]
    colors: Sequence[RGB] | None = None
    width_px: int = 1
    _colors: tuple[RGB, ...] = field(init=False, repr=False, compare=False, default=())

    def __post_init__(self) -> None:
        x, y = np.array(self.x, dtype=float), np.array(self.y, dtype=float)
        values = np.array(self.values, dtype=float)
        levels = tuple(float(level) for level in self.levels)
        if x.ndim != 1 or y.ndim != 1 or x.size < 2 or y.size < 2:
            raise ValueError(f"ScalarField.x and .y must be 1-D with >= 2 points, got {x.shape} and {y.shape}")
        if np.any(np.diff(x) <= 0) or np.any(np.diff(y) <= 0):
            raise ValueError("ScalarField.x and .y must be strictly increasing")
        if values.shape != (y.size, x.size):
            raise ValueError(f"ScalarField.values must have shape (ny, nx) = {(y.size, x.size)}, got {values.shape}")
        if not levels or not np.all(np.isfinite(levels)):
            raise ValueError(f"ScalarField.levels must be a non-empty sequence of finite numbers, got {self.levels!r}")
        if self.colors is not None:
            colors = tuple(_rgb(c, "ScalarField.colors[i]") for c in self.colors)
            if len(colors) != len(levels):
                raise ValueError(f"ScalarField.colors needs one colour per level ({len(levels)}), got {len(colors)}")
        else:
            ramp = np.linspace(0.0, 1.0, len(levels)) if len(levels) > 1 else np.array([1.0])
            colors = tuple((int(255 * t), 60, int(255 * (1 - t))) for t in ramp)
        if int(self.width_px) < 1:
            raise ValueError(f"ScalarField.width_px must be >= 1, got {self.width_px}")
        for name, array in (("x", x), ("y", y), ("values", values)):
            array.setflags(write=False)
            object.__setattr__(self, name, array)
        object.__setattr__(self, "levels", levels)
        object.__setattr__(self, "_colors", colors)

    def contour_lines(self) -> list[tuple[float, RGB, list[np.ndarray]]]:
        """``(level, colour, [(n, 2) world polylines])`` per level (marching squares, contourpy)."""
        import contourpy  # matplotlib's contouring engine; imported only when a field is drawn

        generator = contourpy.contour_generator(self.x, self.y, np.ma.masked_invalid(self.values))
        return [(level, color, list(generator.lines(level))) for level, color in zip(self.levels, self._colors)]


@dataclass(frozen=True)
class Camera:
    """Fixed world-to-pixel map: ``center`` (m) at the frame's centre, ``scaling`` px/m, north up."""

    center: tuple[float, float]
    scaling: float
    width: int
    height: int

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> "Camera":
        """The camera of a ``uturn-v0`` config (``camera_center``, ``scaling``, the frame size)."""
        return cls(center=(float(config["camera_center"][0]), float(config["camera_center"][1])),
                   scaling=float(config["scaling"]), width=int(config["screen_width"]),
                   height=int(config["screen_height"]))

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """The frame's world extent ``(x_min, x_max, y_min, y_max)`` (m), as matplotlib's
        ``imshow(extent=...)`` takes it."""
        half_width, half_height = self.width / 2 / self.scaling, self.height / 2 / self.scaling
        cx, cy = self.center
        return cx - half_width, cx + half_width, cy - half_height, cy + half_height

    def to_px(self, xy: np.ndarray) -> np.ndarray:
        """``(..., 2)`` world points (m) to float pixel coordinates (x right, y down)."""
        xy = np.asarray(xy, dtype=float)
        px = (xy[..., 0] - self.center[0]) * self.scaling + self.width / 2
        py = self.height / 2 - (xy[..., 1] - self.center[1]) * self.scaling
        return np.stack([px, py], axis=-1)

    def to_int_px(self, xy: np.ndarray) -> list[tuple[int, int]]:
        return [(int(round(p[0])), int(round(p[1]))) for p in self.to_px(xy).reshape(-1, 2)]

    def pix(self, length: float) -> int:
        return max(1, int(round(length * self.scaling)))


class UTurnRenderer:
    """Draws a :class:`~highway_uturn.env.UTurnEnv` and overlays into an RGB array."""

    def __init__(self, camera: Camera, show_hud: bool = True) -> None:
        if camera.width < 1 or camera.height < 1 or camera.scaling <= 0:
            raise ValueError(f"invalid camera {camera}")
        self.camera = camera
        self.show_hud = show_hud
        self._surface = pygame.Surface((camera.width, camera.height))
        self._layer = pygame.Surface((camera.width, camera.height), pygame.SRCALPHA)
        self._background: pygame.Surface | None = None
        self._font: Any = None

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> UTurnRenderer:
        return cls(Camera.from_config(config), show_hud=bool(config.get("show_hud", True)))

    # --- the frame ---------------------------------------------------------------------
    def render(
        self, env: AbstractEnv, polylines: Sequence[Polyline] = (), scalar_field: ScalarField | None = None
    ) -> np.ndarray:
        """``(height, width, 3)`` uint8 RGB frame of the env's current state."""
        if self._background is None:
            self._background = self._draw_background(env)
        surface = self._surface
        surface.blit(self._background, (0, 0))
        if scalar_field is not None:
            self._draw_field(surface, scalar_field)
        for line in polylines:
            self._draw_polyline(surface, line)
        for hv in env.hvs:
            self._draw_vehicle(surface, hv, HV_COLORS.get(hv.mode, CUSTOM_HV_COLOR))
        self._draw_vehicle(surface, env.vehicle, EV_COLOR)
        if self.show_hud:
            self._draw_hud(surface, env)
        raw = pygame.image.tobytes(surface, "RGB")  # row-major H×W×3, faster than surfarray
        return np.frombuffer(raw, dtype=np.uint8).reshape(self.camera.height, self.camera.width, 3).copy()

    # --- static scene ------------------------------------------------------------------
    def _draw_background(self, env: AbstractEnv) -> pygame.Surface:
        cam = self.camera
        background = pygame.Surface((cam.width, cam.height))
        background.fill(GRASS)
        lanes = [lane for to_dict in env.road.network.graph.values() for ls in to_dict.values() for lane in ls]
        for lane in lanes:
            half = lane.width / 2
            corners = [lane.position(0, -half), lane.position(lane.length, -half),
                       lane.position(lane.length, half), lane.position(0, half)]  # fmt: skip
            pygame.draw.polygon(background, ASPHALT, cam.to_int_px(np.array(corners)))
        for lane in lanes:
            for side, line_type in enumerate(lane.line_types):
                lateral = (side - 0.5) * lane.width
                if line_type in (LineType.CONTINUOUS, LineType.CONTINUOUS_LINE):
                    self._draw_marking(background, lane, 0.0, lane.length, lateral)
                elif line_type == LineType.STRIPED:
                    for start in np.arange(0.0, lane.length, STRIPE_SPACING):
                        self._draw_marking(background, lane, start, min(start + STRIPE_LENGTH, lane.length), lateral)
        # The walls first, so that the posts they join stay drawn as posts.
        for thing in sorted(env.road.objects, key=lambda thing: not hasattr(thing, "segment")):
            if hasattr(thing, "segment"):  # a wall of the divider: its rectangle
                corners = cam.to_int_px(thing.polygon()[:-1])
                pygame.draw.polygon(background, POST, corners)
                pygame.draw.polygon(background, POST_EDGE, corners, width=1)
                continue
            centre = cam.to_int_px(thing.position)[0]
            radius = cam.pix(thing.RADIUS)
            pygame.draw.circle(background, POST, centre, radius)
            pygame.draw.circle(background, POST_EDGE, centre, radius, width=1)
        return background

    def _draw_marking(self, surface: pygame.Surface, lane: Any, start: float, end: float, lateral: float) -> None:
        half = STRIPE_WIDTH / 2
        corners = np.array([lane.position(start, lateral - half), lane.position(end, lateral - half),
                            lane.position(end, lateral + half), lane.position(start, lateral + half)])  # fmt: skip
        pygame.draw.polygon(surface, MARKING, self.camera.to_int_px(corners))

    # --- moving things -----------------------------------------------------------------
    def _draw_vehicle(self, surface: pygame.Surface, vehicle: Any, color: RGB) -> None:
        cam = self.camera
        pygame.draw.polygon(surface, color, cam.to_int_px(vehicle.polygon()[:-1]))
        # A dark wedge at the front shows the heading.
        c, s = np.cos(vehicle.heading), np.sin(vehicle.heading)
        forward, left = np.array([c, s]), np.array([-s, c])
        length, width = vehicle.LENGTH, vehicle.WIDTH
        tip = vehicle.position + forward * (length / 2)
        base = vehicle.position + forward * (length / 4)
        wedge = np.array([tip, base + left * width / 2.5, base - left * width / 2.5])
        pygame.draw.polygon(surface, tuple(int(0.45 * v) for v in color), cam.to_int_px(wedge))
        edge, edge_width = (CRASH_EDGE, 2) if vehicle.crashed else ((30, 30, 30), 1)
        pygame.draw.polygon(surface, edge, cam.to_int_px(vehicle.polygon()[:-1]), width=edge_width)

    def _draw_polyline(self, surface: pygame.Surface, line: Polyline) -> None:
        points = self.camera.to_int_px(line.xy)
        if line.alpha >= 1.0:
            pygame.draw.lines(surface, line.color, False, points, line.width_px)
            return
        # Per-line opacity: draw opaque on a transparent layer, blend only the touched box.
        layer = self._layer
        rect = pygame.draw.lines(layer, line.color + (255,), False, points, line.width_px)
        rect = rect.clip(layer.get_rect())
        if rect.width and rect.height:
            patch = layer.subsurface(rect).copy()
            patch.set_alpha(int(round(255 * line.alpha)))
            surface.blit(patch, rect.topleft)
        layer.fill((0, 0, 0, 0), rect)

    def _draw_field(self, surface: pygame.Surface, scalar_field: ScalarField) -> None:
        for level, color, lines in scalar_field.contour_lines():
            width = scalar_field.width_px + (1 if level == 0.0 else 0)
            for xy in lines:
                if len(xy) >= 2:
                    pygame.draw.lines(surface, color, False, self.camera.to_int_px(xy), width)

    def _draw_hud(self, surface: pygame.Surface, env: AbstractEnv) -> None:
        if self._font is None:
            pygame.font.init()
            self._font = pygame.font.Font(None, 18)
        modes = ", ".join(f"{hv.name} {hv.mode}" for hv in env.hvs)
        text = f"t = {env.step_count * DT:4.1f} s   {modes}"
        if env.collided_with is not None:
            text += f"   COLLISION with {env.collided_with}"
        elif env.success:
            text += "   SUCCESS"
        surface.blit(self._font.render(text, True, (255, 255, 255)), (6, 4))
