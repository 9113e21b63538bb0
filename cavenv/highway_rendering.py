"""Top-down frames drawn by highway-env's own graphics (its ``RoadGraphics`` and ``VehicleGraphics``).

:func:`render_highway_frame` has the signature of :func:`cavenv.rendering.render_frame`, so a
recorded episode (ours or one of :func:`cavenv.highway_bridge.run_highway`) can be drawn either way
(``cavftc run --plant highway --gif``).  The road is :func:`cavenv.highway_bridge.highway_network` of
the geometry, drawn lane by lane by highway-env; each vehicle is a highway-env ``Vehicle`` at the
recorded pose (x [m], y [m], heading [rad]) with our footprint, coloured as in ``render_frame``
(healthy blue, faulty orange, crashed red; waiting and exited vehicles are not drawn).
highway-env draws y downwards, road and vehicles alike; the picture is flipped so that north is up,
as in ours.  Drawing is offscreen (``SDL_VIDEODRIVER=dummy`` unless a video driver is already
chosen), one pygame surface per geometry and size, reused.  Needs the optional extra ``highway``
(highway-env, pygame-ce).
"""

from __future__ import annotations

import functools
import os

import numpy as np

from .geometry import Intersection
from .highway_bridge import MISSING_EXTRA, highway_network
from .rendering import frame_inputs
from .status import CRASHED, DRIVING

HEALTHY, FAULTY, CRASH = (100, 200, 255), (255, 150, 0), (230, 40, 40)  # RGB
TEXT = (255, 255, 255)


def _pygame():
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    try:
        import pygame
        from highway_env.road.graphics import RoadGraphics, WorldSurface
        from highway_env.road.road import Road
        from highway_env.vehicle.graphics import VehicleGraphics
        from highway_env.vehicle.kinematics import Vehicle
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise ImportError(MISSING_EXTRA) from exc
    return pygame, RoadGraphics, WorldSurface, Road, VehicleGraphics, Vehicle


@functools.lru_cache(maxsize=8)
def _scene(geometry, size: int, view: float):
    """The highway-env road of the intersection config ``geometry``, its drawn background and a surface to
    draw on: (surface, background, road)."""
    pygame, RoadGraphics, WorldSurface, Road, _, _ = _pygame()
    pygame.font.init()
    inter = Intersection(geometry)
    net, _ = highway_network(inter)
    road = Road(network=net, vehicles=[], record_history=False)
    surface = WorldSurface((size, size), 0, pygame.Surface((size, size)))
    surface.scaling = size / (2.0 * view)  # [px/m]
    surface.origin = np.array([-view, -view])  # world coordinates of the top-left pixel
    RoadGraphics.display(road, surface)
    return surface, surface.copy(), road


@functools.cache
def _vehicle_type(length: float, width: float) -> type:
    Vehicle = _pygame()[-1]
    return type("DrawnCAV", (Vehicle,), {"LENGTH": float(length), "WIDTH": float(width)})


def render_highway_frame(inter: Intersection, poses: np.ndarray, status: np.ndarray, faulty: np.ndarray | None = None,
                         t: float | None = None, vehicle_length: float = 5.0, vehicle_width: float = 1.8,
                         size: int = 640, view: float | None = None) -> np.ndarray:
    """Draw the intersection and its vehicles from above with highway-env's graphics.

    The arguments and the result are those of :func:`cavenv.rendering.render_frame`: ``poses`` (N, 3)
    (x [m], y [m], heading [rad] counter-clockwise from east), ``status`` (N,) codes (driving and
    crashed vehicles are drawn), ``faulty`` (N,) bools, ``t`` [s] written at the top-left, ``size`` [px]
    of the square image, ``view`` [m] its half-width about the origin (default
    :func:`cavenv.rendering.default_view`); returns an RGB (size, size, 3) uint8 array, north up.
    """
    pygame, _, _, _, VehicleGraphics, _ = _pygame()
    poses, status, faulty, size, view = frame_inputs(inter, poses, status, faulty, size, view)
    if faulty is None:
        faulty = np.zeros(status.shape, dtype=bool)
    surface, background, road = _scene(inter.cfg, size, view)
    surface.blit(background, (0, 0))
    kind = _vehicle_type(vehicle_length, vehicle_width)
    for i in np.flatnonzero((status == DRIVING) | (status == CRASHED)):
        # highway-env draws the whole scene y down (a mirror image), flipped back below
        v = kind(road, poses[i, :2].copy(), float(poses[i, 2]), 0.0)
        v.color = CRASH if status[i] == CRASHED else FAULTY if faulty[i] else HEALTHY
        VehicleGraphics.display(v, surface, offscreen=True)
    image = np.flipud(pygame.surfarray.array3d(surface).transpose(1, 0, 2))
    if t is not None:
        label = pygame.font.Font(None, max(12, size // 32)).render(f"t = {t:.1f} s", True, TEXT, (0, 0, 0))
        text = pygame.surfarray.array3d(label).transpose(1, 0, 2)
        h, w = min(text.shape[0], size - 4), min(text.shape[1], size - 4)
        image = image.copy()
        image[4:4 + h, 4:4 + w] = np.maximum(image[4:4 + h, 4:4 + w], text[:h, :w])
    return np.ascontiguousarray(image, dtype=np.uint8)
