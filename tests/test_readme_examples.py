"""The README's Python example runs, from an empty folder, and prints the table the README shows."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_the_readme_example_prints_the_table_it_shows(tmp_path, monkeypatch):
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", readme, flags=re.S)
    assert len(blocks) == 1, "the README has one Python example; the rest is in docs/"
    shown = re.search(r"```python\n.*?```\n\nprints[^\n]*\n\n(\|.*?)\n\n", readme, flags=re.S).group(1)
    monkeypatch.chdir(tmp_path)  # it needs no file of the checkout
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(blocks[0], "README.md", "exec"), {"__name__": "__readme__"})
    assert out.getvalue().strip() == shown.strip()
