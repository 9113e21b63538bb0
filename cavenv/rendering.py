"""Top-down raster rendering of the intersection and its vehicles (Pillow only).

:func:`render_frame` draws one frame as an ``(size, size, 3)`` uint8 RGB array and
:func:`save_gif` writes a list of frames as an animated GIF.  The view is a square of
half-width ``view`` [m] centred at the centre of the crossing box, x east (right), y north
(up); everything outside it is clipped.

What is drawn, bottom to top:

* grass background (green);
* the two roads along the axes (asphalt grey), over the full map extent, each
  ``2 * lanes * lane_width`` wide, with solid white edge lines;
* the crossing box ``|x|, |y| <= H`` (slightly darker asphalt), its corners rounded by the
  kerb radius (``H - lanes * lane_width``);
* on every road arm outside the box: a dashed yellow centre line between the two
  directions, dashed white lines between lanes of one direction, and a solid white stop
  line across the incoming lanes at the box edge;
* every vehicle with status DRIVING (1) or CRASHED (3) as an oriented rectangle
  ``vehicle_length x vehicle_width`` [m] centred at its pose, with a darker triangle at the
  front and, when the vehicles are at least ~14 px long, its index as white text with a
  black outline just up-right of the body.  Vehicles with
  status WAITING (0) or EXITED (2) are not drawn;
* the label ``t = 12.3 s`` at the top-left when a time is given.

Colour key of the vehicles:

* normal vehicle: a fixed palette colour per vehicle index (``PALETTE[i % len(PALETTE)]``;
  blues, greens, purples, browns, pinks, never red or orange);
* faulty vehicle: orange fill (``FAULTY_COLOR``) with a black outline and an orange ring
  around it;
* crashed vehicle: red fill (``CRASHED_COLOR``) with a black outline and a black X across
  it (a crashed faulty vehicle keeps the orange ring).

The static background depends only on the geometry, ``size`` and ``view``; it is drawn once
(2x supersampled for smooth lines), cached, and copied for each frame, so a frame costs about
one image copy plus a few polygons.
"""

from __future__ import annotations

import math
import os
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .atomic_io import atomic_write
from .simulator import CRASHED, DRIVING

if TYPE_CHECKING:
    from .geometry import Intersection

GRASS_COLOR = (106, 153, 78)
ROAD_COLOR = (96, 96, 100)
BOX_COLOR = (84, 84, 88)
WHITE = (240, 240, 240)
YELLOW = (235, 190, 40)
FAULTY_COLOR = (255, 140, 0)
CRASHED_COLOR = (220, 20, 30)
OUTLINE_COLOR = (0, 0, 0)
# A fixed palette per vehicle index: no red or orange, which mark crashed and faulty vehicles.
PALETTE = (
    (31, 119, 180),   # blue
    (44, 160, 44),    # green
    (148, 103, 189),  # purple
    (140, 86, 75),    # brown
    (227, 119, 194),  # pink
    (188, 189, 34),   # olive
    (23, 190, 207),   # cyan
    (57, 59, 121),    # navy
    (0, 100, 60),     # dark green
    (230, 230, 250),  # lavender
)

_SUPERSAMPLE = 2
_DASH, _GAP = 3.0, 6.0  # [m] dashed-line pattern
_LINE_WIDTH = 0.15  # [m] lane markings
_STOP_WIDTH = 0.4  # [m] stop lines
_MIN_LABEL_PX = 14.0  # label vehicles at least this many pixels long


def _pil() -> Any:
    """Import Pillow, or raise an ImportError saying how to install it."""
    try:
        from PIL import Image, ImageDraw, ImageFont
    except ImportError as e:  # pragma: no cover - Pillow is a dependency of the package
        raise ImportError("cavenv.rendering needs Pillow: pip install 'pillow>=10'") from e
    return Image, ImageDraw, ImageFont


def default_view(inter: Intersection) -> float:
    """Default half-width [m] of the square view: the box half-size ``H`` plus 60 m."""
    return float(inter.half_size) + 60.0


def world_to_pixel(x: Any, y: Any, size: int, view: float) -> tuple[np.ndarray, np.ndarray]:
    """Map plane coordinates to continuous pixel coordinates.

    Parameters
    ----------
    x, y : float or array_like
        Position [m], x east, y north, origin at the centre of the crossing box.
    size : int
        Side of the square image [px].
    view : float
        Half-width [m] of the square shown, centred at the origin.

    Returns
    -------
    col, row : ndarray
        Continuous pixel coordinates [px]: column to the right, row down.  Pixel
        ``(int(row), int(col))`` of the image contains the point; ``(0, 0)`` is the top-left
        corner of the image.
    """
    s = size / (2.0 * view)
    return (np.asarray(x, dtype=np.float64) + view) * s, (view - np.asarray(y, dtype=np.float64)) * s


# ---------------------------------------------------------------------------- background
def _geometry_key(inter: Intersection) -> tuple:
    c = inter.cfg
    return (float(inter.half_size), int(c.lanes), float(c.lane_width), float(c.approach_length),
            float(c.exit_length), float(inter.extent))


def frame_inputs(inter: Intersection, poses: Any, status: Any, faulty: Any, size: Any, view: Any) -> tuple:
    """The checked arguments of a frame renderer (:func:`render_frame`): (poses (N, 3) float, status (N,),
    faulty (N,) bool or None, size [px] int, view [m] float, default :func:`default_view`); ``ValueError``
    naming the argument otherwise."""
    size = int(size)
    if size < 8:
        raise ValueError(f"size: {size} px; expected at least 8")
    view = default_view(inter) if view is None else float(view)
    if not view > 0:
        raise ValueError(f"view: {view} m; expected a positive half-width")
    poses = np.asarray(poses, dtype=np.float64)
    status = np.asarray(status)
    if poses.ndim != 2 or poses.shape[1] != 3:
        raise ValueError(f"poses: shape {poses.shape}; expected (N, 3) = (x, y, heading)")
    n = poses.shape[0]
    if status.shape != (n,):
        raise ValueError(f"status: shape {status.shape}; expected ({n},) to match poses")
    if faulty is not None:
        faulty = np.asarray(faulty, dtype=bool)
        if faulty.shape != (n,):
            raise ValueError(f"faulty: shape {faulty.shape}; expected ({n},) to match poses")
    return poses, status, faulty, size, view


@lru_cache(maxsize=16)
def _background(geom: tuple, size: int, view: float) -> Any:
    """The static layer (grass, roads, box, markings) as a PIL RGB image; cached, never mutate."""
    Image, ImageDraw, _ = _pil()
    H, lanes, w, _l_in, _l_out, extent = geom
    ss = size * _SUPERSAMPLE
    scale = ss / (2.0 * view)  # [px/m] on the supersampled canvas

    def px(x: float, y: float) -> tuple[float, float]:
        return (x + view) * scale, (view - y) * scale

    def rect(x0: float, y0: float, x1: float, y1: float, fill: tuple) -> None:
        (c0, r0), (c1, r1) = px(min(x0, x1), max(y0, y1)), px(max(x0, x1), min(y0, y1))
        draw.rectangle((c0, r0, c1, r1), fill=fill)

    def line(x0: float, y0: float, x1: float, y1: float, width_m: float, fill: tuple) -> None:
        draw.line((px(x0, y0), px(x1, y1)), fill=fill, width=max(1, round(width_m * scale)))

    def dashed(x0: float, y0: float, x1: float, y1: float, fill: tuple) -> None:
        """Dashed line from (x0, y0) to (x1, y1), pattern starting at (x0, y0)."""
        length = math.hypot(x1 - x0, y1 - y0)
        ux, uy = (x1 - x0) / length, (y1 - y0) / length
        s = 0.0
        while s < length:
            e = min(s + _DASH, length)
            line(x0 + s * ux, y0 + s * uy, x0 + e * ux, y0 + e * uy, _LINE_WIDTH, fill)
            s += _DASH + _GAP

    img = Image.new("RGB", (ss, ss), GRASS_COLOR)
    draw = ImageDraw.Draw(img)
    half_road = lanes * w
    far = extent
    # roads
    rect(-far, -half_road, far, half_road, ROAD_COLOR)
    rect(-half_road, -far, half_road, far, ROAD_COLOR)
    # edge lines of the arms (outside the box)
    for sgn in (-1.0, 1.0):
        e = sgn * (half_road - _LINE_WIDTH)
        for a, b in ((-far, -H), (H, far)):
            line(a, e, b, e, _LINE_WIDTH, WHITE)
            line(e, a, e, b, _LINE_WIDTH, WHITE)
    # crossing box with kerb-rounded corners
    rect(-H, -H, H, H, BOX_COLOR)
    r = H - half_road
    if r > 0:
        for cx in (-H, H):
            for cy in (-H, H):
                (c0, r0), (c1, r1) = px(cx - r, cy + r), px(cx + r, cy - r)
                draw.ellipse((c0, r0, c1, r1), fill=GRASS_COLOR)
    # centre and lane lines on the four arms
    for sgn in (-1.0, 1.0):
        a, b = sgn * H, sgn * far  # dashes start at the box edge
        dashed(a, 0.0, b, 0.0, YELLOW)
        dashed(0.0, a, 0.0, b, YELLOW)
        for k in range(1, lanes):
            for off in (-k * w, k * w):
                dashed(a, off, b, off, WHITE)
                dashed(off, a, off, b, WHITE)
    # stop lines across the incoming lanes (right-hand traffic), just outside the box
    sw = _STOP_WIDTH
    rect(-half_road, H, 0.0, H + sw, WHITE)      # from N, heading south: west half
    rect(0.0, -H, half_road, -H - sw, WHITE)     # from S, heading north: east half
    rect(H, 0.0, H + sw, half_road, WHITE)       # from E, heading west: north half
    rect(-H, -half_road, -H - sw, 0.0, WHITE)    # from W, heading east: south half
    return img.resize((size, size), Image.Resampling.BOX)


@lru_cache(maxsize=8)
def _font(px: int) -> Any:
    _, _, ImageFont = _pil()
    try:
        return ImageFont.load_default(size=px)
    except (TypeError, ImportError, OSError):  # no FreeType: fixed-size bitmap font
        return ImageFont.load_default()


def _darker(c: tuple, f: float = 0.55) -> tuple:
    return tuple(int(v * f) for v in c)


# ---------------------------------------------------------------------------- frames
def render_frame(inter: Intersection, poses: np.ndarray, status: np.ndarray, faulty: np.ndarray | None = None,
                 t: float | None = None, vehicle_length: float = 5.0, vehicle_width: float = 1.8,
                 size: int = 640, view: float | None = None) -> np.ndarray:
    """Draw the intersection and its vehicles from above.

    Parameters
    ----------
    inter : Intersection
        The geometry; its roads, box and markings are drawn (and cached per geometry,
        ``size`` and ``view``).
    poses : ndarray, shape (N, 3)
        ``(x [m], y [m], heading [rad])`` of each vehicle; heading counter-clockwise from east.
    status : ndarray, shape (N,)
        Status codes: 0 waiting and 2 exited are not drawn; 1 driving and 3 crashed are.
    faulty : ndarray of bool, shape (N,), optional
        Vehicles with a fault, drawn orange with a ring.
    t : float, optional
        Simulation time [s]; when given, ``t = 12.3 s`` is written at the top-left.
    vehicle_length, vehicle_width : float
        Body size [m] of every vehicle.
    size : int
        Side of the square image [px].
    view : float, optional
        Half-width [m] of the square shown, centred at the origin; default ``H + 60``
        (:func:`default_view`).

    Returns
    -------
    ndarray, shape (size, size, 3), dtype uint8
        The RGB image, row 0 at the top (north).
    """
    _, ImageDraw, _ = _pil()
    poses, status, faulty, size, view = frame_inputs(inter, poses, status, faulty, size, view)
    img = _background(_geometry_key(inter), size, view).copy()
    draw = ImageDraw.Draw(img)
    scale = size / (2.0 * view)  # [px/m]
    hl, hw = 0.5 * vehicle_length, 0.5 * vehicle_width
    # body corners and front triangle in the vehicle frame (x forward, y left) [m]
    body = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    nose = np.array([[hl, 0.0], [hl - 0.35 * vehicle_length, 0.75 * hw], [hl - 0.35 * vehicle_length, -0.75 * hw]])
    length_px = vehicle_length * scale
    label = length_px >= _MIN_LABEL_PX
    font = _font(max(9, min(int(0.5 * length_px), 16))) if label else None
    outline_w = max(1, round(0.12 * scale))
    ring_r = (0.5 * math.hypot(vehicle_length, vehicle_width) + 1.0) * scale
    label_off = 0.4 * math.hypot(vehicle_length, vehicle_width) * scale  # [px]
    margin = ring_r + 2.0  # [px] a vehicle centred farther outside the image is skipped

    labels: list[tuple[float, float, str]] = []
    drawn = (status == DRIVING) | (status == CRASHED)
    for i in np.flatnonzero(drawn & np.all(np.isfinite(poses), axis=1)):
        x, y, th = poses[i]
        cx, cy = (x + view) * scale, (view - y) * scale
        if not (-margin < cx < size + margin and -margin < cy < size + margin):
            continue  # entirely outside the view
        c, s = math.cos(th), math.sin(th)
        # row vector (forward, left) [m] @ rot = (column, row) offset [px]; rows grow southwards
        rot = np.array([[c, -s], [-s, -c]]) * scale
        crashed = status[i] == CRASHED
        is_faulty = faulty is not None and bool(faulty[i])
        colour = CRASHED_COLOR if crashed else FAULTY_COLOR if is_faulty else PALETTE[i % len(PALETTE)]
        pts = body @ rot + (cx, cy)
        poly = [tuple(p) for p in pts]
        if is_faulty:
            draw.ellipse((cx - ring_r, cy - ring_r, cx + ring_r, cy + ring_r), outline=FAULTY_COLOR,
                         width=max(1, round(0.3 * scale)))
        draw.polygon(poly, fill=colour)
        draw.polygon([tuple(p) for p in nose @ rot + (cx, cy)], fill=_darker(colour))
        if crashed or is_faulty:
            draw.polygon(poly, outline=OUTLINE_COLOR, width=outline_w)
        if crashed:
            draw.line((poly[0], poly[2]), fill=OUTLINE_COLOR, width=outline_w)
            draw.line((poly[1], poly[3]), fill=OUTLINE_COLOR, width=outline_w)
        if label:
            labels.append((cx + label_off, cy - label_off, str(i)))
    for lx, ly, text in labels:  # after all bodies, beside each (up-right) so the body and front stay visible
        draw.text((lx, ly), text, fill=(255, 255, 255), font=font, anchor="lb", stroke_width=1, stroke_fill=(0, 0, 0))
    if t is not None:
        font_t = _font(max(10, size // 32))
        text = f"t = {t:.1f} s"
        pad = max(2, size // 160)
        x0, y0, x1, y1 = draw.textbbox((2 * pad, 2 * pad), text, font=font_t)
        draw.rectangle((x0 - pad, y0 - pad, x1 + pad, y1 + pad), fill=(255, 255, 255))
        draw.text((2 * pad, 2 * pad), text, fill=(0, 0, 0), font=font_t)
    return np.array(img, dtype=np.uint8)


def save_gif(frames: Any, path: str | os.PathLike, fps: float = 10) -> Path:
    """Write frames as a looping animated GIF, atomically.

    The GIF is written to a temporary file in the target directory and moved into place with
    :func:`os.replace`, so a reader never sees a half-written file.  Parent directories are
    created.  Consecutive identical frames are merged by Pillow into one frame of summed
    duration (the timing is kept); GIF stores durations in 10 ms steps.

    Parameters
    ----------
    frames : sequence of ndarray, each shape (H, W, 3), dtype uint8
        RGB frames, e.g. from :func:`render_frame`; all of one shape.
    path : str or PathLike
        Output file.
    fps : float
        Frames per second [1/s].

    Returns
    -------
    Path
        The path written.

    Raises
    ------
    ValueError
        If ``frames`` is empty, a frame is not an (H, W, 3) uint8 array, the frames differ in
        shape, or ``fps`` is not positive.
    """
    Image, _, _ = _pil()
    arrays = [np.asarray(f) for f in frames]
    if not arrays:
        raise ValueError("save_gif: frames is empty; need at least one (H, W, 3) uint8 frame")
    if not fps > 0:
        raise ValueError(f"save_gif: fps = {fps}; expected a positive frame rate")
    shape = arrays[0].shape
    for k, a in enumerate(arrays):
        if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8:
            raise ValueError(f"save_gif: frame {k} has shape {a.shape} and dtype {a.dtype}; "
                             "expected an (H, W, 3) uint8 RGB array")
        if a.shape != shape:
            raise ValueError(f"save_gif: frame {k} has shape {a.shape} but frame 0 has {shape}; "
                             "all frames must have the same shape")
    path = Path(path)
    images = [Image.fromarray(a) for a in arrays]
    atomic_write(path, lambda fh: images[0].save(fh, format="GIF", save_all=True, append_images=images[1:],
                                                 duration=max(10, round(1000.0 / fps)), loop=0))
    return path
