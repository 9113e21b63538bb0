"""Tests of cavenv.rendering: frame layout, vehicle drawing and colours, GIF writing."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

from cavenv import rendering
from cavenv.config import IntersectionConfig
from cavenv.geometry import Intersection
from cavenv.rendering import (
    CRASHED_COLOR,
    FAULTY_COLOR,
    GRASS_COLOR,
    PALETTE,
    ROAD_COLOR,
    render_frame,
    save_gif,
    world_to_pixel,
)

SIZE = 640


@pytest.fixture(scope="module")
def inter() -> Intersection:
    return Intersection(IntersectionConfig())


def pixel(img: np.ndarray, x: float, y: float, view: float) -> tuple:
    """Colour of the pixel holding world point (x, y) [m], from the mapping written out here."""
    size = img.shape[0]
    scale = size / (2 * view)
    col, row = int((x + view) * scale), int((view - y) * scale)
    return tuple(int(v) for v in img[row, col])


def body_point(pose: tuple, forward: float, left: float = 0.0) -> tuple[float, float]:
    """World point [m] at (forward, left) [m] in the frame of a vehicle at pose (x, y, heading)."""
    x, y, th = pose
    return (x + forward * math.cos(th) - left * math.sin(th), y + forward * math.sin(th) + left * math.cos(th))


def empty(inter: Intersection, **kw) -> np.ndarray:
    return render_frame(inter, np.zeros((0, 3)), np.zeros(0, np.int8), **kw)


def one(inter: Intersection, pose: tuple, status: int = 1, faulty: bool | None = None, **kw) -> np.ndarray:
    f = None if faulty is None else np.array([faulty])
    return render_frame(inter, np.array([pose], dtype=float), np.array([status], np.int8), f, **kw)


def north_pose(inter: Intersection) -> tuple:
    """A vehicle on the southbound lane of the north arm, 30 m before the box, heading south."""
    return (-0.5 * inter.cfg.lane_width, inter.half_size + 30.0, -math.pi / 2)


def test_shape_dtype_and_default_view(inter):
    img = empty(inter)
    assert img.shape == (SIZE, SIZE, 3)
    assert img.dtype == np.uint8
    small = empty(inter, size=101, t=3.0)
    assert small.shape == (101, 101, 3)
    assert rendering.default_view(inter) == pytest.approx(inter.half_size + 60.0)


def test_world_to_pixel_mapping():
    col, row = world_to_pixel(0.0, 0.0, 640, 50.0)
    assert (float(col), float(row)) == (320.0, 320.0)
    col, row = world_to_pixel([-50.0, 50.0], [50.0, -50.0], 640, 50.0)
    np.testing.assert_allclose(col, [0.0, 640.0])
    np.testing.assert_allclose(row, [0.0, 640.0])  # north is up


def test_background_roads_box_and_grass(inter):
    view = rendering.default_view(inter)
    img = empty(inter)
    H, w = inter.half_size, inter.cfg.lane_width
    assert pixel(img, -0.5 * w, H + 30.0, view) == ROAD_COLOR  # a lane of the north arm
    assert pixel(img, H + 30.0, -0.5 * w, view) == ROAD_COLOR  # a lane of the east arm
    assert pixel(img, H + 30.0, H + 30.0, view) == GRASS_COLOR  # between two arms
    assert pixel(img, 0.0, 0.0, view) == rendering.BOX_COLOR
    assert pixel(img, H + 0.5 * rendering._STOP_WIDTH, 0.5 * w, view) == rendering.WHITE  # stop line of E


def test_driving_vehicle_drawn_at_its_pose_and_oriented(inter):
    view = rendering.default_view(inter)
    base = empty(inter)
    pose = north_pose(inter)
    img = one(inter, pose)
    centre = body_point(pose, 0.0)
    assert pixel(base, *centre, view) == ROAD_COLOR
    assert pixel(img, *centre, view) != pixel(base, *centre, view)
    assert pixel(img, *centre, view) == PALETTE[0]
    # the darker front triangle is ahead of the centre (south), the plain body behind it
    ahead, behind = body_point(pose, 1.8), body_point(pose, -1.8)
    assert pixel(img, *behind, view) == PALETTE[0]
    front = pixel(img, *ahead, view)
    assert front != PALETTE[0] and sum(front) < sum(PALETTE[0])
    # 2 m to the side of a 1.8 m wide vehicle is road again
    side = body_point(pose, 0.0, 2.0)
    assert pixel(img, *side, view) == pixel(base, *side, view)
    # nothing drawn far from the vehicle
    assert np.array_equal(img[SIZE // 2:], base[SIZE // 2:])


def test_heading_east_vehicle_is_horizontal(inter):
    view = 30.0
    base = empty(inter, view=view, size=300)
    pose = (-20.0, -0.5 * inter.cfg.lane_width, 0.0)
    img = one(inter, pose, view=view, size=300)
    assert pixel(img, *body_point(pose, -2.0), view) == PALETTE[0]  # along the length: body
    assert pixel(img, *body_point(pose, 0.0, 1.5), view) == pixel(base, *body_point(pose, 0.0, 1.5), view)


def test_palette_by_index(inter):
    view = rendering.default_view(inter)
    pose = north_pose(inter)
    poses = np.array([pose, (pose[0], pose[1] + 20.0, pose[2])])
    img = render_frame(inter, poses, np.array([1, 1], np.int8))
    assert pixel(img, pose[0], pose[1], view) == PALETTE[0]
    assert pixel(img, pose[0], pose[1] + 20.0, view) == PALETTE[1]


@pytest.mark.parametrize("status", [0, 2])
def test_waiting_and_exited_not_drawn(inter, status):
    assert np.array_equal(one(inter, north_pose(inter), status=status), empty(inter))


def test_crashed_vehicle_drawn_red(inter):
    view = rendering.default_view(inter)
    pose = north_pose(inter)
    img = one(inter, pose, status=3)
    assert not np.array_equal(img, empty(inter))
    assert pixel(img, *body_point(pose, -1.5), view) == CRASHED_COLOR
    assert pixel(img, *body_point(pose, 0.0), view) == rendering.OUTLINE_COLOR  # the X crosses at the centre


def test_faulty_vehicle_has_distinct_colour(inter):
    view = rendering.default_view(inter)
    pose = north_pose(inter)
    normal = one(inter, pose, faulty=False)
    faulty = one(inter, pose, faulty=True)
    c = body_point(pose, -1.0)
    assert pixel(faulty, *c, view) != pixel(normal, *c, view)
    assert pixel(faulty, *c, view) == FAULTY_COLOR
    assert np.array_equal(normal, one(inter, pose))  # faulty=False is the same as no faulty array
    assert (np.abs(faulty.astype(int) - normal.astype(int)).sum(axis=2) > 0).sum() > 40  # ring too


def test_vehicle_outside_view_is_clipped(inter):
    far = (inter.extent + 500.0, 0.0, 0.0)
    assert np.array_equal(one(inter, far), empty(inter))
    view = rendering.default_view(inter)
    edge = one(inter, (view - 1.0, -1.75, 0.0))  # half outside: drawn partly, no error
    assert not np.array_equal(edge, empty(inter))


def test_time_label(inter):
    base = empty(inter)
    img = empty(inter, t=12.34)
    corner = (slice(0, SIZE // 10), slice(0, SIZE // 4))
    assert not np.array_equal(img[corner], base[corner])
    assert np.array_equal(img[SIZE // 2:], base[SIZE // 2:])
    assert not np.array_equal(empty(inter, t=1.0)[corner], img[corner])


def test_cached_background_not_mutated(inter):
    before = empty(inter)
    one(inter, north_pose(inter), status=3, faulty=True, t=5.0)
    assert np.array_equal(empty(inter), before)


def test_background_depends_on_geometry():
    a = empty(Intersection(IntersectionConfig(lanes=1)))
    b = empty(Intersection(IntersectionConfig(lanes=2)))
    assert not np.array_equal(a, b)


def test_bad_inputs_raise(inter):
    with pytest.raises(ValueError, match="poses"):
        render_frame(inter, np.zeros((2, 2)), np.ones(2, np.int8))
    with pytest.raises(ValueError, match="status"):
        render_frame(inter, np.zeros((2, 3)), np.ones(3, np.int8))
    with pytest.raises(ValueError, match="faulty"):
        render_frame(inter, np.zeros((2, 3)), np.ones(2, np.int8), np.zeros(3, bool))
    with pytest.raises(ValueError, match="view"):
        empty(inter, view=0.0)


def test_save_gif_round_trip(inter, tmp_path):
    from PIL import Image

    pose = north_pose(inter)
    frames = [one(inter, (pose[0], pose[1] - 5.0 * k, pose[2]), size=128, t=0.1 * k) for k in range(4)]
    path = tmp_path / "sub" / "dir" / "ep.gif"
    out = save_gif(frames, path, fps=10)
    assert out == path and path.is_file()
    assert os.listdir(path.parent) == ["ep.gif"]  # no temporary file left behind
    with Image.open(path) as im:
        assert im.format == "GIF"
        assert im.n_frames == 4
        assert im.size == (128, 128)
        assert im.info["duration"] == 100
        im.seek(2)
        got = np.asarray(im.convert("RGB"))
    assert got.shape == (128, 128, 3)
    assert np.abs(got.astype(int) - frames[2].astype(int)).mean() < 8.0  # palette quantisation only
    save_gif(frames[:1], path)  # overwrite in place
    with Image.open(path) as im:
        assert im.n_frames == 1


def test_save_gif_rejects_bad_frames(tmp_path):
    path = tmp_path / "x.gif"
    with pytest.raises(ValueError, match="empty"):
        save_gif([], path)
    with pytest.raises(ValueError, match="same shape"):
        save_gif([np.zeros((8, 8, 3), np.uint8), np.zeros((8, 9, 3), np.uint8)], path)
    with pytest.raises(ValueError, match="uint8"):
        save_gif([np.zeros((8, 8, 3), np.float64)], path)
    with pytest.raises(ValueError, match="fps"):
        save_gif([np.zeros((8, 8, 3), np.uint8)], path, fps=0)
    assert not path.exists()
    assert os.listdir(tmp_path) == []
