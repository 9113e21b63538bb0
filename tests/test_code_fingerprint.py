"""The code fingerprint of every cell key (cavftc.eval.code_fingerprint): a changed default recomputes the
cells; comments, docstrings and formatting do not."""

from __future__ import annotations

import shutil
from pathlib import Path

from conftest import CountingSimulateCell

from cavenv.config import CAVConfig
from cavftc.eval import code_fingerprint as cf
from cavftc.eval import sweep_engine
from cavftc.eval.sweep_engine import Cell, run_cells

ROOT = Path(__file__).resolve().parent.parent
SHORT = CAVConfig.from_yaml("configs/reproduce.yaml").replace(horizon=6.0)
FTC_DEFAULT = 'variant: str = "constrained", window: float = 10.0'


def _copy_of_the_controllers(tmp_path: Path) -> Path:
    copy = tmp_path / "controllers"
    shutil.copytree(ROOT / "controllers", copy, ignore=shutil.ignore_patterns("__pycache__"))
    return copy


def test_a_changed_default_changes_the_fingerprint_and_a_comment_does_not(tmp_path):
    copy = _copy_of_the_controllers(tmp_path)
    before = cf.folder_digest(copy)
    assert before == cf.folder_digest(ROOT / "controllers")
    ftc = copy / "collaborative_ftc.py"
    text = ftc.read_text()
    assert FTC_DEFAULT in text
    # a comment, a docstring, blank lines and line breaks: the same code
    ftc.write_text(text.replace('"""', '"""Reworded. ', 1).replace("\nclass ", "\n# a comment\n\n\nclass ", 1))
    assert cf.folder_digest(copy) == before
    ftc.write_text(text.replace(FTC_DEFAULT, FTC_DEFAULT.replace("10.0", "12.0")))
    changed = cf.folder_digest(copy)
    assert changed != before
    (copy / "policies" / "cloned_default.npz").write_bytes(b"retrained")
    assert cf.folder_digest(copy) != changed  # a policy file counts too


def test_the_fingerprint_covers_every_package_and_the_numerical_libraries():
    assert set(cf.PACKAGES) == {"cavenv", "cavftc", "cavftc.controllers", "cavftc.training", "cavftc.eval"}
    assert {"numpy", "scipy", "numba", "osqp"} <= set(cf.DISTRIBUTIONS)
    assert len(cf.code_fingerprint()) == 64 and cf.code_fingerprint() == cf.code_fingerprint()


def test_a_changed_default_recomputes_the_cell(tmp_path, monkeypatch):
    """Cells stored by the code of today are reused; after a default changes (the fingerprint of a copy of the
    controllers with the FTC's window changed) the same cell is computed again."""
    cell = Cell(SHORT, "ftc", 688)
    counter = CountingSimulateCell()
    monkeypatch.setattr(sweep_engine, "simulate_cell", counter)
    first = run_cells([cell], tmp_path / "out")
    run_cells([cell], tmp_path / "out")
    assert counter.calls == 1  # reused
    copy = _copy_of_the_controllers(tmp_path)
    ftc = copy / "collaborative_ftc.py"
    ftc.write_text(ftc.read_text().replace(FTC_DEFAULT, FTC_DEFAULT.replace("10.0", "12.0")))
    monkeypatch.setattr(sweep_engine, "code_fingerprint", lambda: cf.folder_digest(copy))
    again = run_cells([cell], tmp_path / "out")
    assert counter.calls == 2 and len(list((tmp_path / "out" / "cells").glob("*.json"))) == 2
    assert again[0].keys() == first[0].keys()
