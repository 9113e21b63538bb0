"""docs/design.md is the design document the docstrings cite: every cited note exists there."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DESIGN = ROOT / "docs" / "design.md"


def test_every_cited_design_note_exists():
    notes = {int(n) for n in re.findall(r"^\s*(\d+)\. \*\*", DESIGN.read_text(), flags=re.M)}
    assert notes == set(range(1, max(notes) + 1)), notes  # numbered 1..n, none missing
    cited = []
    for path in [*ROOT.glob("*/**/*.py"), ROOT / "README.md", *ROOT.glob("docs/*.md")]:
        if path.parts[len(ROOT.parts)] in (".venv", ".venv-rllib", "out", "build", "site"):
            continue
        text = re.sub(r"\s+", " ", path.read_text())  # a citation may break across lines
        cited += [(path.relative_to(ROOT).as_posix(), int(n)) for n in re.findall(r"docs/design\.md, note (\d+)", text)]
    assert len(cited) >= 10
    assert [c for c in cited if c[1] not in notes] == []
    old = "DESIGN" + ".md"  # the old name, of a document the project does not ship
    assert [p.name for p in ROOT.glob("*/*.py") if old in p.read_text()] == []
