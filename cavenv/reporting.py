"""The one place reports are formatted: CSV text, Markdown tables and a headless pyplot.

Every command that writes a table or a figure (``cavftc reproduce``, ``run``, ``uncertainty``,
``safety``, ``eval``, ``train``) goes through these three functions, so the files look the same
wherever they come from: CSV with a header row and ``\\n`` line ends, Markdown pipe tables, and
figures drawn on matplotlib's ``Agg`` backend (no display needed).  Writing the text to disk is
:mod:`cavenv.atomic_io`'s job.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Iterable, Mapping, Sequence


def csv_text(rows: Sequence[Mapping], fieldnames: Sequence[str] | None = None) -> str:
    """CSV of ``rows`` (mappings) with a header row: the columns ``fieldnames``, or the keys of the
    first row; an empty string for no rows and no field names.

    :raises ValueError: when a row has a key that is not a column (naming it).
    """
    names = list(fieldnames) if fieldnames is not None else (list(rows[0]) if rows else [])
    if not names:
        return ""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=names, lineterminator="\n")
    writer.writeheader()
    for k, row in enumerate(rows):
        extra = sorted(set(row) - set(names))
        if extra:
            raise ValueError(f"rows[{k}]: key(s) {extra} are not columns; expected only {names}")
        writer.writerow(row)
    return buf.getvalue()


def markdown_table(header: Sequence[str], body: Iterable[Sequence[str]]) -> str:
    """A Markdown pipe table of ``header`` and the rows of ``body`` (cells already formatted as text).

    :raises ValueError: when a row has another number of cells than the header.
    """
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for k, cells in enumerate(body):
        if len(cells) != len(header):
            raise ValueError(f"body[{k}]: {len(cells)} cells, expected {len(header)} (one per header column)")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def pyplot():
    """``matplotlib.pyplot`` on the headless ``Agg`` backend (matplotlib is imported on first use)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


__all__ = ["csv_text", "markdown_table", "pyplot"]
