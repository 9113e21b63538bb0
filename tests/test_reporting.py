"""cavenv.reporting: the CSV, Markdown and figure helpers every report goes through."""

from __future__ import annotations

import csv
import io

import pytest

from cavenv.reporting import csv_text, markdown_table, pyplot


def test_csv_text_round_trips_with_a_header_and_newline_line_ends():
    rows = [{"a": 1, "b": 0.5}, {"a": 2, "b": "x, y"}]
    text = csv_text(rows)
    assert text == 'a,b\n1,0.5\n2,"x, y"\n'
    assert list(csv.DictReader(io.StringIO(text))) == [{"a": "1", "b": "0.5"}, {"a": "2", "b": "x, y"}]
    assert csv_text(rows, ["b", "a"]).splitlines()[0] == "b,a"
    assert csv_text([{"a": 1}], ["a", "b"]) == "a,b\n1,\n"  # a missing value is empty
    assert csv_text([]) == "" and csv_text([], ["a"]) == "a\n"


def test_csv_text_refuses_a_key_that_is_not_a_column():
    with pytest.raises(ValueError, match=r"rows\[1\]: key\(s\) \['c'\] are not columns; expected only \['a'\]"):
        csv_text([{"a": 1}, {"a": 2, "c": 3}], ["a"])


def test_markdown_table_known_answer_and_bad_rows():
    assert markdown_table(["x", "y"], [["1", "2"], ["3", "4"]]) == "| x | y |\n|---|---|\n| 1 | 2 |\n| 3 | 4 |"
    assert markdown_table(["x"], []) == "| x |\n|---|"
    with pytest.raises(ValueError, match=r"body\[0\]: 1 cells, expected 2"):
        markdown_table(["x", "y"], [["1"]])


def test_pyplot_draws_without_a_display(tmp_path):
    plt = pyplot()
    import matplotlib

    assert matplotlib.get_backend().lower() == "agg"
    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    fig.savefig(tmp_path / "f.png")
    plt.close(fig)
    assert (tmp_path / "f.png").stat().st_size > 0
