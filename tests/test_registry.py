"""The one controller registry (cavftc.controllers.registry): every name builds, parameters are checked,
and a cell runs the controller with the parameters it names."""

from __future__ import annotations

import pytest

from cavenv.config import CAVConfig
from cavftc.controllers import registry
from cavftc.controllers.collaborative_ftc import CollaborativeFTC
from cavftc.eval.sweep_engine import Cell, simulate_cell

SHORT = CAVConfig.from_yaml("configs/reproduce.yaml").replace(horizon=8.0)


def test_parameters_reach_the_constructor():
    ftc = registry.make_controller("ftc", window=8.0, margin=2.0)
    assert isinstance(ftc, CollaborativeFTC) and ftc.name == "ftc"
    assert (ftc.window, ftc.margin) == (8.0, 2.0)
    paper = registry.make_controller("ftc_paper", window=6.0)
    assert paper.name == "ftc_paper" and paper.window == 6.0
    assert registry.make_controller("fixed_theta", theta=0.5).theta == 0.5
    assert "variant" not in registry.controller_parameters("ftc_paper")  # the factory fixes it
    assert "window" in registry.controller_parameters("oracle_ftc")
    assert registry.controller_parameters("learned") == [] and registry.controller_parameters("nominal") == []


@pytest.mark.parametrize(("name", "params", "said"), [
    ("oracle", {}, r"controller: 'oracle' is not one of \['cbf_qp', 'fixed_theta'"),
    ("ftc", {"windw": 8.0}, r"controller 'ftc': unknown parameter\(s\) windw; it takes variant, window, n_blocks"),
    ("learned", {"scale": 2}, r"controller 'learned': unknown parameter\(s\) scale; it takes none"),
    ("ftc_paper", {"variant": "constrained"}, r"unknown parameter\(s\) variant"),
    ("ftc", {"window": -1.0}, r"window, reopt_interval, .* must be > 0"),  # the constructor's own check
])
def test_a_bad_name_or_parameter_says_what_there_is(name, params, said):
    with pytest.raises(ValueError, match=said):
        registry.make_controller(name, **params)


def test_a_cell_runs_its_controllers_parameters():
    """A parameter changes what the cell gives and its key (theta scales the fixed-gain baseline's Delta r)."""
    small, large = (Cell(SHORT, "fixed_theta", 688, params={"theta": t}) for t in (0.01, 3.0))
    assert small.key != large.key != Cell(SHORT, "fixed_theta", 688).key
    assert simulate_cell(small)["J"] != simulate_cell(large)["J"]
