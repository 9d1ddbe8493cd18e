"""docs/benchmarks.md and docs/scale.md's figure tables are generated from the saved bench results
(`python -m bench.tables`, from docs/results/*.json): fail when a table and its JSON disagree,
when a result is quoted by no table, or when the markers are broken."""

from __future__ import annotations

import json
import shutil

import pytest

from bench import tables
from bench.results import RESULTS_DIR, load_all


def test_every_generated_table_matches_its_saved_results():
    found = tables.load_results()
    for page in tables.PAGES:
        text = page.read_text()
        assert tables.blocks(text), f"{page.name} has no generated block"
        assert tables.render_page(text, found) == text, (
            f"{page.name}: a generated table differs from docs/results/: run `python -m bench.tables` "
            "(and never edit a figure in a generated block by hand)"
        )


def test_a_changed_figure_in_a_json_makes_its_table_stale(tmp_path):
    """The check is not vacuous: one figure changed in a copy of the results changes the page."""
    copy = tmp_path / "results"
    shutil.copytree(RESULTS_DIR, copy)
    name = "schema_codec.json"
    data = json.loads((copy / name).read_text())
    data["figures"]["msgpack"]["bytes"] += 1000
    (copy / name).write_text(json.dumps(data))
    page = tables.DOCS / "benchmarks.md"
    text = page.read_text()
    assert tables.render_page(text, tables.load_results(copy)) != text


def test_a_missing_result_is_said_not_kept(tmp_path):
    (tmp_path / "empty").mkdir()
    rendered = tables.render_page((tables.DOCS / "benchmarks.md").read_text(), tables.load_results(tmp_path / "empty"))
    generated = rendered.split("<!-- bench.tables begin headline -->")[1].split("<!-- bench.tables end headline -->")[0]
    rows = [line for line in generated.splitlines() if line.startswith("| ") and not line.startswith("| what")]
    assert rows and all(tables.NOT_RE_MEASURED in row for row in rows)


def test_every_saved_result_is_quoted_by_a_table():
    quoted = tables.quoted_sources()
    for result in load_all():
        name = f"{result.bench}-{result.variant}.json" if result.variant else f"{result.bench}.json"
        assert name in quoted, f"docs/results/{name} is quoted by no table in bench/tables.py"


def test_the_generator_check_mode_agrees():
    assert tables.main(["--check"]) == 0


@pytest.mark.parametrize(
    "text",
    [
        "<!-- bench.tables begin headline -->\nno end\n",
        "<!-- bench.tables end headline -->\n",
        "<!-- bench.tables begin nosuch -->\n<!-- bench.tables end nosuch -->\n",
    ],
)
def test_broken_or_unknown_markers_are_an_error(text):
    with pytest.raises(tables.TableError):
        tables.blocks(text)
