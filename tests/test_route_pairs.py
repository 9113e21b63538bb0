"""The shared route-pair geometry (cavenv.route_pairs): the footprint cover, which routes meet, and
the box conflicts of the signal plan derived from it."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cavenv import CAVConfig
from cavenv.config import IntersectionConfig
from cavenv.geometry import C_LTOT, Intersection
from cavenv.route_pairs import circle_cover, conflict_lanes, footprint_lanes, routes_meet
from cavenv.signal_plan import plan_phases, route_conflicts


def test_circle_cover_known_answer():
    offsets, rho = circle_cover(5.0, 1.8, 3)
    np.testing.assert_array_equal(offsets, [-5.0 / 3.0, 0.0, 5.0 / 3.0])
    assert rho == pytest.approx(np.hypot(5.0 / 6.0, 0.9))
    offsets, rho = circle_cover(4.0, 2.0, 1)
    np.testing.assert_array_equal(offsets, [0.0])
    assert rho == pytest.approx(np.hypot(2.0, 1.0))


def test_routes_meet_known_answer_on_the_default_intersection():
    cfg = CAVConfig()
    inter = Intersection(cfg.intersection)
    meet = routes_meet(cfg)
    assert (meet == meet.T).all() and meet.diagonal().all() and not meet.flags.writeable
    ns, ss = inter.route_index("N", "straight"), inter.route_index("S", "straight")
    es = inter.route_index("E", "straight")
    assert meet[ns, es]  # crossing straights
    assert not meet[ns, ss]  # opposite lanes 3.5 m apart never touch
    # every pair in the box's conflicts meets; the shared geometry is computed once (cached)
    assert not (route_conflicts(cfg, inter) & ~meet).any()
    assert conflict_lanes(cfg) is footprint_lanes(cfg)[0]


def _centre_lines_within(inter: Intersection, clearance: float, step: float = 1.0) -> np.ndarray:
    pts = []
    for r in range(len(inter.routes)):
        p = np.arange(0.0, inter.table[r, C_LTOT] + step, step)
        pts.append(inter.poses(np.full(p.shape, r), p)[:, :2])
    R = len(pts)
    out = np.zeros((R, R), dtype=bool)
    for a in range(R):
        for b in range(R):
            out[a, b] = np.sqrt(((pts[a][:, None] - pts[b][None]) ** 2).sum(-1)).min() < clearance
    return out


@settings(max_examples=6, deadline=None)
@given(lane_width=st.floats(3.0, 4.5), corner_radius=st.floats(0.0, 12.0), lanes=st.integers(1, 2))
def test_cars_whose_centre_lines_come_within_a_car_width_always_meet(lane_width, corner_radius, lanes):
    """The cover is conservative: centre lines within W + 0.5 m (the middle circles then closer than
    2 rho + 0.5 m) always count as meeting, whatever the geometry."""
    cfg = CAVConfig().replace(intersection=IntersectionConfig(lanes=lanes, lane_width=lane_width,
                                                              corner_radius=corner_radius))
    close = _centre_lines_within(Intersection(cfg.intersection), cfg.vehicle.width + 0.5)
    assert not (close & ~routes_meet(cfg)).any()


def test_the_wide_cover_makes_adjacent_lane_turns_conflict_on_narrow_lanes():
    """Stated conservatism: each covering circle reaches 0.33 m past the car's side, so on 3 m lanes
    a straight and the opposite approach's right turn count as conflicting, and the protected
    plan, which serves both in one phase, is refused with the alternative named."""
    cfg = CAVConfig().replace(scheduler={"kind": "fixed_time", "phase_plan": "protected"},
                              demand={"mode": "poisson", "rate": 0.1})
    plan_phases(cfg, Intersection(cfg.intersection))  # the default 3.5 m lanes: fine
    narrow = cfg.replace(intersection={"lane_width": 3.0})
    with pytest.raises(ValueError, match=r"^scheduler.phase_plan: 'protected' puts conflicting movements.*"
                                         r"N straight lane 0 and S right lane 0.*'approach'"):
        plan_phases(narrow, Intersection(narrow.intersection))
