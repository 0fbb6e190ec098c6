"""CarRacing (thesis 2.5.1): Gymnasium's `CarRacing-v3`, drawing the same frames in a third of the time.

Gymnasium's environment draws each frame by turning every polygon of the field (the background,
400 grass patches and about 600 road tiles) one point at a time with pygame's `Vector2`, testing
each against the screen in Python, and drawing the few dozen in view; that test is about two
thirds of a step. `CarRacing` here overrides only that part, `_render_road`: the points of all the
polygons are turned and placed at once with NumPy, in the same double-precision operations in the
same order as `Vector2.rotate_rad` (the angle reduced to [0, 2 pi), `cos a x - sin a y` and `sin a
x + cos a y`, with libm's `cos` and `sin`) and the same screen test, and the polygons in view are
drawn with the same pygame calls in the same order, so every frame is the same, pixel for pixel
(tests/test_envs.py compares whole episodes with Gymnasium's). An angle within `Vector2`'s
epsilon of a right angle, where `Vector2` rotates exactly by swapping coordinates, is drawn by
Gymnasium's own code. The first frame a process draws is drawn both ways and compared: with a
pygame or Gymnasium whose drawing differs from the tested ones, the process warns once and draws
every frame with Gymnasium's code.

The score in the corner is written with one font for the whole episode and each text rendered
once (`FontCache`), where Gymnasium opens the font and renders the text anew every frame; the
pixels are the same.

The physics, rewards, termination and everything else are Gymnasium's. `python
bench/bench_rollouts.py --game CarRacing` times both.
"""

from __future__ import annotations

import math
import os
import warnings
from contextlib import contextmanager

import numpy as np

os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")  # before pygame's first import, as make_env
import pygame  # noqa: E402
from gymnasium.envs.box2d import car_racing as gym_car_racing  # noqa: E402
from pygame import gfxdraw  # noqa: E402

WINDOW_W, WINDOW_H = gym_car_racing.WINDOW_W, gym_car_racing.WINDOW_H
MARGIN = gym_car_racing.MAX_SHAPE_DIM  # a polygon with a point this near the screen is drawn
VECTOR_EPSILON = 1e-6  # pygame's Vector2.epsilon: within it of a right angle, it rotates exactly


def grass_patches() -> np.ndarray:
    """The grass patches' corners in world coordinates, (400, 4, 2), in the order Gymnasium draws them."""
    d = gym_car_racing.GRASS_DIM
    xs, ys = np.meshgrid(np.arange(-20, 20, 2), np.arange(-20, 20, 2), indexing="ij")
    x, y = d * xs.ravel().astype(np.float64), d * ys.ravel().astype(np.float64)
    return np.stack([np.stack([x + d, y + 0], -1), np.stack([x + 0, y + 0], -1),
                     np.stack([x + 0, y + d], -1), np.stack([x + d, y + d], -1)], axis=1)


def field() -> np.ndarray:
    """The background's corners, (1, 4, 2)."""
    b = gym_car_racing.PLAYFIELD
    return np.array([[(b, b), (b, -b), (-b, -b), (-b, b)]], np.float64)


def rotation(angle: float) -> tuple[float, float] | None:
    """`(cos a, sin a)` of the angle as `Vector2.rotate_rad` reduces it, or None within its epsilon
    of a right angle (where it swaps coordinates instead)."""
    a = math.fmod(angle, 2 * math.pi)
    if a < 0:
        a += 2 * math.pi
    if math.fmod(a + VECTOR_EPSILON, math.pi / 2) < 2 * VECTOR_EPSILON:
        return None
    return math.cos(a), math.sin(a)


def placed(points: np.ndarray, cos_sin: tuple[float, float], zoom: float,
           translation: tuple[float, float]) -> np.ndarray:
    """Screen coordinates of world `points` (..., 2): turned, scaled by `zoom` and moved by
    `translation`, each coordinate by the operations `_draw_colored_polygon` applies to it."""
    c, s = cos_sin
    x, y = points[..., 0], points[..., 1]
    turned_x, turned_y = c * x - s * y, s * x + c * y
    return np.stack([turned_x * zoom + translation[0], turned_y * zoom + translation[1]], -1)


def in_view(screen: np.ndarray) -> np.ndarray:
    """Whether each polygon `screen` (P, K, 2) has a point within `MARGIN` of the screen, (P,)."""
    x, y = screen[..., 0], screen[..., 1]
    near = (-MARGIN <= x) & (x <= WINDOW_W + MARGIN) & (-MARGIN <= y) & (y <= WINDOW_H + MARGIN)
    return near.any(-1)


class FontCache:
    """Stands in for `pygame.font.Font` while a frame is drawn (`standing_in`): `FontCache()(name,
    size)` opens the font once, and its `render` keeps the last text it rendered (the score changes
    every few frames, so one is enough)."""

    def __init__(self):
        self._font = None  # ((name, size), pygame.font.Font)
        self._last = None  # (the arguments of render, the surface)

    def __call__(self, name, size):
        if self._font is None or self._font[0] != (name, size):
            self._font, self._last = ((name, size), self.open(name, size)), None
        return self

    open = staticmethod(pygame.font.Font)

    def render(self, text, antialias, color, background=None):
        key = (text, antialias, tuple(color), None if background is None else tuple(background))
        if self._last is None or self._last[0] != key:
            self._last = key, self._font[1].render(text, antialias, color, background)
        return self._last[1]

    @contextmanager
    def standing_in(self):
        """`pygame.font.Font` is this cache inside the block."""
        original = pygame.font.Font
        pygame.font.Font = self
        try:
            yield
        finally:
            pygame.font.Font = original


class CarRacing(gym_car_racing.CarRacing):
    """Gymnasium's `CarRacing` with its field and road drawn by NumPy and its score's text kept (see
    the module docstring)."""

    _GRASS = grass_patches()
    _FIELD = field()

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._fonts = FontCache()
        self._road_key, self._road = None, None

    def _render(self, mode: str):
        with self._fonts.standing_in():
            return super()._render(mode)

    def _road_points(self) -> np.ndarray:
        """The road tiles' corners (T, 4, 2), kept while the track is the same."""
        key = (id(self.road_poly), len(self.road_poly))
        if self._road_key != key:
            self._road = np.array([poly for poly, _ in self.road_poly], np.float64).reshape(-1, 4, 2)
            self._road_key = key
        return self._road

    verified: bool | None = None
    """Whether this process's first frame, drawn both ways, came out the same (None: not yet). Where it
    did not (another pygame or Gymnasium than the tested ones), every frame is Gymnasium's."""

    def _render_road(self, zoom, translation, angle):
        cos_sin = rotation(angle)
        if cos_sin is not None and CarRacing.verified is None:
            CarRacing.verified = self._same_as_gymnasium(zoom, translation, angle, cos_sin)
            if not CarRacing.verified:
                warnings.warn("envs.car_racing: the fast drawing differs from Gymnasium's with these pygame and "
                              "Gymnasium versions; drawing with Gymnasium's code (slower, the same frames)",
                              stacklevel=2)
        if cos_sin is None or not CarRacing.verified:
            return super()._render_road(zoom, translation, angle)
        self._draw_road(zoom, translation, cos_sin)

    def _same_as_gymnasium(self, zoom, translation, angle, cos_sin) -> bool:
        """Draw this frame's field and road both ways on copies of the surface and compare the pixels."""
        surface = self.surf
        try:
            self.surf = ours = surface.copy()
            self._draw_road(zoom, translation, cos_sin)
            self.surf = theirs = surface.copy()
            super()._render_road(zoom, translation, angle)
            return bool(np.array_equal(pygame.surfarray.array3d(ours), pygame.surfarray.array3d(theirs)))
        finally:
            self.surf = surface

    def _draw_road(self, zoom, translation, cos_sin) -> None:
        translation = (translation[0], translation[1])
        self._fill(placed(self._FIELD, cos_sin, zoom, translation)[0], self.bg_color)
        grass = placed(self._GRASS, cos_sin, zoom, translation)
        for index in np.flatnonzero(in_view(grass)):
            self._fill(grass[index], self.grass_color)
        road = placed(self._road_points(), cos_sin, zoom, translation)
        for index in np.flatnonzero(in_view(road)):
            self._fill(road[index], [int(c) for c in self.road_poly[index][1]])  # a visited tile's colour changes

    def _fill(self, screen: np.ndarray, color) -> None:
        """Draw one polygon (K, 2) as `_draw_colored_polygon` does: its outline anti-aliased, then filled."""
        poly = [tuple(point) for point in screen.tolist()]
        gfxdraw.aapolygon(self.surf, poly, color)
        gfxdraw.filled_polygon(self.surf, poly, color)
