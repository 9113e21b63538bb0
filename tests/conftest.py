"""Shared helpers for the cavenv tests: small configs, single-vehicle scenarios and an
independent (numpy) evaluation of the planned speed profiles."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest

from cavenv.config import CAVConfig
from cavenv.geometry import Intersection
from cavenv.schedule import build_scenario

M_PAPER = 30 * 0.44704  # 30 mph in m/s
#: ``configs/eval/compare.yaml``'s ``loss_of_effectiveness`` row: vehicle 2 loses 90 % of its actuator at 5 s
COMPARE_LOE = CAVConfig().replace(horizon=40.0, max_delta_r=1000.0, faults=[
    {"vehicle": 2, "onset": 5.0, "kind": "loss_of_effectiveness", "magnitude": 0.9}])


def planned_s(phases: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Planned position s(t) [m] of one phase table (P, 4), written out with numpy.

    Phase k holds from t_k on: s = s_k + v_k (t - t_k) + a_k (t - t_k)^2 / 2.  This is an
    independent reimplementation used as the oracle for ``schedule.profile_eval``.
    """
    t = np.asarray(t, dtype=float)
    starts = phases[:, 0]
    k = np.searchsorted(starts, t, side="right") - 1
    k = np.clip(k, 0, len(starts) - 1)
    d = t - starts[k]
    return phases[k, 1] + phases[k, 2] * d + 0.5 * phases[k, 3] * d * d


def planned_v(phases: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Planned speed [m/s] of one phase table at times t."""
    t = np.asarray(t, dtype=float)
    starts = phases[:, 0]
    k = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(starts) - 1)
    return phases[k, 2] + phases[k, 3] * (t - starts[k])


def single_vehicle(cfg: CAVConfig, approach: str = "S", turn: str = "straight", t0: float = 0.0,
                   s0: float = 0.0):
    """(Intersection, Scenario) with one vehicle alone on the given route."""
    inter = Intersection(cfg.intersection)
    r = inter.route_index(approach, turn)
    return inter, build_scenario(cfg, inter, np.random.default_rng(0), vehicles=[(r, t0, s0)])


@pytest.fixture(scope="session")
def alone_cfg() -> CAVConfig:
    """One vehicle slot, 30 s: enough for a straight route (323 m at M) to be driven."""
    return CAVConfig.from_dict({"demand": {"n_min": 1, "n_max": 1}, "horizon": 30.0})


@pytest.fixture(scope="session")
def short_roads() -> dict:
    """A mapping of a fast-exit intersection (vehicles leave after ~ 6 s)."""
    return {"intersection": {"approach_length": 50.0, "exit_length": 10.0}}


def same_values(a, b) -> bool:
    """Bit-identical, recursively through dicts, tuples and lists (NaN equal to NaN, dtypes equal)."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same_values(a[k], b[k]) for k in a)
    if isinstance(a, (tuple, list)):
        return len(a) == len(b) and all(same_values(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)
    return type(a) is type(b) and (a == b or (a != a and b != b))


class CountingSimulateCell:
    """A stand-in for ``cavftc.eval.sweep_engine.simulate_cell`` that counts its calls (monkeypatch it in)."""

    def __init__(self):
        from cavftc.eval import sweep_engine

        self.calls, self.real = 0, sweep_engine.simulate_cell

    def __call__(self, cell) -> dict:
        self.calls += 1
        return self.real(cell)


# Warnings the libraries' checkers give on this project's envs, each for a known reason (pattern -> reason).
CHECKER_WARNINGS = {
    "recommend using a symmetric and normalized space": "Gymnasium's advice: the centralised view's action is "
                                                        "Delta r [m] (a normalised view exists: normalize_actions)",
    r"reset options \['options'\] ignored": "PettingZoo's api_test resets with an unknown option; the env says so",
    "Observation numpy array is all zeros": "the fixed-agent view's observation of a slot whose vehicle has not "
                                            "entered yet",
    "demand: only": "a 5 s horizon cannot schedule the whole batch (UnmetDemandWarning)",
}


@contextlib.contextmanager
def known_warnings(*patterns: str):
    """Record every warning of the block and fail on any that matches none of ``patterns`` (keys of
    :data:`CHECKER_WARNINGS`), so a checker's new complaint is seen instead of silenced."""
    import re
    import warnings

    unexplained = [p for p in patterns if p not in CHECKER_WARNINGS]
    assert unexplained == [], f"say why in CHECKER_WARNINGS: {unexplained}"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        yield caught
    unknown = sorted({str(w.message) for w in caught if not any(re.search(p, str(w.message)) for p in patterns)})
    assert unknown == [], unknown
