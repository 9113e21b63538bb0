"""Tests of cavenv.geometry: the route table and the (route, p, q) -> plane pose map."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cavenv.config import IntersectionConfig
from cavenv.geometry import (
    APPROACHES,
    C_EX,
    C_EY,
    C_HX,
    C_HY,
    C_KIND,
    C_LBOX,
    C_LIN,
    C_LOUT,
    C_LTOT,
    N_COLS,
    Intersection,
    route_pose,
)

HEADING = {"N": -math.pi / 2, "E": math.pi, "S": math.pi / 2, "W": 0.0}  # direction of travel
TURN_ANGLE = {"straight": 0.0, "left": math.pi / 2, "right": -math.pi / 2}
EXIT_ROAD = {("S", "straight"): "N", ("S", "left"): "W", ("S", "right"): "E",
             ("N", "straight"): "S", ("N", "left"): "E", ("N", "right"): "W",
             ("E", "straight"): "W", ("E", "left"): "S", ("E", "right"): "N",
             ("W", "straight"): "E", ("W", "left"): "N", ("W", "right"): "S"}


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@pytest.fixture(scope="module", params=[1, 2, 3])
def inter(request) -> Intersection:
    return Intersection(IntersectionConfig(lanes=request.param, corner_radius=6.0, approach_length=80.0,
                                           exit_length=40.0))


def unit(theta):
    return np.array([math.cos(theta), math.sin(theta)])


# ---------------------------------------------------------------------- the route table
def test_one_lane_has_twelve_routes():
    it = Intersection(IntersectionConfig())
    assert len(it.routes) == 12
    assert it.table.shape == (12, N_COLS)
    assert sorted((r.approach, r.turn) for r in it.routes) == sorted(EXIT_ROAD)


@pytest.mark.parametrize("lanes", [1, 2, 3, 4])
def test_route_count_formula(lanes):
    it = Intersection(IntersectionConfig(lanes=lanes))
    # straight from every lane, one left (lane 0) and one right (outermost lane) per approach
    assert len(it.routes) == 4 * (lanes + 2)
    for a in APPROACHES:
        rs = [r for r in it.routes if r.approach == a]
        assert sorted(r.lane for r in rs if r.turn == "straight") == list(range(lanes))
        assert [r.lane for r in rs if r.turn == "left"] == [0]
        assert [r.lane for r in rs if r.turn == "right"] == [lanes - 1]
        for r in rs:
            assert r.exit_road == EXIT_ROAD[(a, r.turn)]
            assert r.exit_lane == r.lane
            assert r.entry_lane_id == APPROACHES.index(a) * lanes + r.lane
    assert [r.index for r in it.routes] == list(range(len(it.routes)))


def test_table_is_read_only(inter):
    with pytest.raises(ValueError):
        inter.table[0, 0] = 1.0


def test_route_lengths(inter):
    c = inter.cfg
    H = c.lanes * c.lane_width + c.corner_radius
    assert inter.half_size == pytest.approx(H)
    for r in inter.routes:
        row = inter.table[r.index]
        o = (r.lane + 0.5) * c.lane_width
        box = {"straight": 2 * H, "left": (H + o) * math.pi / 2, "right": (H - o) * math.pi / 2}[r.turn]
        assert row[C_LIN] == pytest.approx(c.approach_length)
        assert row[C_LOUT] == pytest.approx(c.exit_length)
        assert row[C_LBOX] == pytest.approx(box, rel=1e-12)
        assert row[C_LTOT] == pytest.approx(c.approach_length + box + c.exit_length, rel=1e-12)


# ---------------------------------------------------------------------- poses along routes
def test_pose_continuity_step_equals_arclength(inter):
    ds = 0.01
    for r in inter.routes:
        L = inter.table[r.index, C_LTOT]
        p = np.arange(0.0, L, ds)
        pose = inter.poses(np.full(p.shape, r.index), p)
        steps = np.hypot(np.diff(pose[:, 0]), np.diff(pose[:, 1]))
        # a chord of an arc of radius >= 0.5 lane widths differs from the arc by < ds^3 / (24 R^2)
        np.testing.assert_allclose(steps, ds, rtol=1e-5, err_msg=f"route {r}")
        dth = np.abs(wrap(np.diff(pose[:, 2])))
        assert dth.max() <= ds / (0.5 * inter.cfg.lane_width) + 1e-9


def test_headings_at_start_and_end(inter):
    for r in inter.routes:
        L = inter.table[r.index, C_LTOT]
        start = inter.poses(r.index, 0.0)
        end = inter.poses(r.index, L)
        h0 = HEADING[r.approach]
        assert abs(wrap(start[2] - h0)) < 1e-12
        assert abs(wrap(end[2] - (h0 + TURN_ANGLE[r.turn]))) < 1e-12, r


def test_straight_parts_have_exactly_the_heading_of_their_direction(inter):
    """The tabulated headings of the straight parts (read instead of an arctan2 per call) are bit for bit
    the arctan2 of their direction, the value the pose had when it was computed on every call."""
    for r in inter.routes:
        row = inter.table[r.index]
        straight_box = [row[C_LIN] + 0.5 * row[C_LBOX]] if row[C_KIND] == 0.0 else []
        for p in [0.0, 0.5 * row[C_LIN], row[C_LIN], *straight_box]:
            assert route_pose(inter.table, r.index, p, 0.3)[2] == np.arctan2(row[C_HY], row[C_HX]), (r, p)
        for p in [row[C_LIN] + row[C_LBOX] + 1e-9, row[C_LTOT]]:
            assert route_pose(inter.table, r.index, p, -0.3)[2] == np.arctan2(row[C_EY], row[C_EX]), (r, p)


def test_heading_matches_direction_of_motion(inter):
    for r in inter.routes:
        L = inter.table[r.index, C_LTOT]
        p = np.linspace(0.5, L - 0.5, 200)
        a = inter.poses(r.index, p - 1e-4)
        b = inter.poses(r.index, p + 1e-4)
        direction = np.arctan2(b[:, 1] - a[:, 1], b[:, 0] - a[:, 0])
        np.testing.assert_allclose(wrap(direction - inter.poses(r.index, p)[:, 2]), 0.0, atol=1e-6)


def test_right_hand_traffic(inter):
    w = inter.cfg.lane_width
    for r in inter.routes:
        x, y, _ = inter.poses(r.index, 0.0)
        o = (r.lane + 0.5) * w
        expected = {"S": (x, o), "N": (x, -o), "E": (y, o), "W": (y, -o)}[r.approach]
        assert expected[0] == pytest.approx(expected[1], abs=1e-12), r
    # the simplest statement: a vehicle from S heading north drives at x > 0
    s = inter.routes[inter.route_index("S", "straight")]
    assert inter.poses(s.index, 10.0)[0] > 0


def test_start_point_is_at_the_far_end_of_the_approach(inter):
    H, Lin = inter.half_size, inter.cfg.approach_length
    for r in inter.routes:
        pos = inter.poses(r.index, 0.0)[:2]
        h = unit(HEADING[r.approach])
        assert pos @ h == pytest.approx(-(H + Lin), abs=1e-9)
        entry = inter.poses(r.index, Lin)[:2]
        assert entry @ h == pytest.approx(-H, abs=1e-9)  # box entry on the box boundary


def test_exit_point_lies_on_the_exit_road_lane(inter):
    H, w = inter.half_size, inter.cfg.lane_width
    for r in inter.routes:
        row = inter.table[r.index]
        h = unit(HEADING[r.approach] + TURN_ANGLE[r.turn])
        right = np.array([h[1], -h[0]])
        for u in (0.0, 1.0, 0.5 * row[C_LOUT], row[C_LOUT]):
            pos = inter.poses(r.index, row[C_LIN] + row[C_LBOX] + u)[:2]
            assert pos @ h == pytest.approx(H + u, abs=1e-9), r
            assert pos @ right == pytest.approx((r.exit_lane + 0.5) * w, abs=1e-9), r
        # the exit road is named by where it leads
        far = inter.poses(r.index, row[C_LTOT])[:2]
        assert far @ unit(HEADING[r.exit_road] + math.pi) > H


def test_box_section_stays_inside_the_box(inter):
    H = inter.half_size
    for r in inter.routes:
        row = inter.table[r.index]
        p = np.linspace(row[C_LIN], row[C_LIN] + row[C_LBOX], 101)
        pos = inter.poses(r.index, p)
        assert np.all(np.abs(pos[:, :2]) <= H + 1e-9)


def test_turn_arcs_have_constant_radius():
    it = Intersection(IntersectionConfig())
    H, w = it.half_size, it.cfg.lane_width
    o = 0.5 * w
    for turn, centre, radius in (("left", (-H, -H), H + o), ("right", (H, -H), H - o)):
        r = it.route_index("S", turn)
        row = it.table[r]
        p = np.linspace(row[C_LIN], row[C_LIN] + row[C_LBOX], 50)
        pos = it.poses(r, p)
        np.testing.assert_allclose(np.hypot(pos[:, 0] - centre[0], pos[:, 1] - centre[1]), radius, rtol=1e-12)


def test_lateral_offset_is_to_the_left(inter):
    for r in inter.routes:
        L = inter.table[r.index, C_LTOT]
        p = np.linspace(0.0, L, 57)
        base = inter.poses(r.index, p)
        for q in (0.7, -1.3):
            off = inter.poses(r.index, p, np.full_like(p, q))
            left = np.stack([-np.sin(base[:, 2]), np.cos(base[:, 2])], axis=1)
            np.testing.assert_allclose(off[:, :2] - base[:, :2], q * left, atol=1e-9)
            np.testing.assert_allclose(off[:, 2], base[:, 2], atol=1e-12)  # heading unchanged


def test_left_of_northbound_is_west():
    it = Intersection(IntersectionConfig())
    r = it.route_index("S", "straight")
    x0, y0, _ = it.poses(r, 30.0)
    x1, y1, _ = it.poses(r, 30.0, 1.0)
    assert x1 == pytest.approx(x0 - 1.0) and y1 == pytest.approx(y0)


def test_poses_matches_scalar_kernel_and_broadcasts(inter):
    rng = np.random.default_rng(0)
    n = len(inter.routes)
    routes = rng.integers(0, n, size=(3, 5))
    p = rng.uniform(0.0, inter.table[:, C_LTOT].min(), size=(3, 5))
    q = rng.uniform(-2.0, 2.0, size=(3, 5))
    out = inter.poses(routes, p, q)
    assert out.shape == (3, 5, 3)
    for idx in np.ndindex(3, 5):
        np.testing.assert_allclose(out[idx], route_pose(inter.table, routes[idx], p[idx], q[idx]), atol=0)
    # broadcast one route against many p
    row = inter.poses(0, p[0])
    assert row.shape == (5, 3)
    np.testing.assert_allclose(row, inter.poses(np.zeros(5, dtype=int), p[0]))


def test_straight_routes_cross_at_lane_centres():
    it = Intersection(IntersectionConfig())
    o = 0.5 * it.cfg.lane_width
    H, Lin = it.half_size, it.cfg.approach_length
    # S (northbound, x = o) meets E (westbound, y = o) at (o, o)
    s = it.route_index("S", "straight")
    e = it.route_index("E", "straight")
    ps = Lin + H + o
    pe = Lin + H - o
    np.testing.assert_allclose(it.poses(s, ps)[:2], (o, o), atol=1e-12)
    np.testing.assert_allclose(it.poses(e, pe)[:2], (o, o), atol=1e-12)


def test_route_lookup():
    it = Intersection(IntersectionConfig(lanes=2))
    r = it.routes[it.route_index("W", "straight", lane=1)]
    assert (r.approach, r.turn, r.lane) == ("W", "straight", 1)
    assert it.routes[it.route_index("W", "right")].lane == 1
    assert len(it.routes_for("N", "straight")) == 2
    with pytest.raises(ValueError, match="approach"):
        it.route_index("X", "straight")
    with pytest.raises(ValueError):
        it.route_index("N", "left", lane=1)  # left turns only from lane 0


def test_network_data():
    it = Intersection(IntersectionConfig(lanes=2))
    net = it.network()
    assert set(net["nodes"]) == {"C", "N", "E", "S", "W"}
    assert len(net["edges"]) == 8
    assert all(e["lanes"] == 2 for e in net["edges"])
    assert len(net["routes"]) == len(it.routes)
    far = it.half_size + it.cfg.approach_length
    assert net["nodes"]["N"] == pytest.approx((0.0, far))
    edge_ids = {e["id"] for e in net["edges"]}
    for r in net["routes"]:
        assert set(r["edges"]) <= edge_ids
    assert it.extent == pytest.approx(it.half_size + max(it.cfg.approach_length, it.cfg.exit_length))
