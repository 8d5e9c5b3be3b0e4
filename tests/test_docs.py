"""The documentation that is generated from the code is current, and the README guides a newcomer."""

from __future__ import annotations

from pathlib import Path

from ycable.tools.param_docs import DOC, render, tables

REPO = Path(__file__).resolve().parents[1]


def test_the_parameter_tables_of_the_ground_station_doc_are_generated_from_the_code() -> None:
    text = DOC.read_text(encoding="utf-8")
    assert render(text) == text, "docs/ground-station.md is out of date: run python -m ycable.tools.param_docs"
    for name, table in tables().items():
        assert table in text, name
        assert table.count("\n| `") >= 7, name  # the tables are not empty


def test_the_readme_shows_the_quick_start_the_diagram_and_the_test_tiers_on_its_first_screen() -> None:
    first_screen = "\n".join((REPO / "README.md").read_text(encoding="utf-8").splitlines()[:60])
    for needle in ("make run", "make test", "make test-fast", "HIL_ACTUATOR_CONTROLS", "ycable offboard",
                   "## Test tiers"):  # fmt: skip
        assert needle in first_screen, needle


def test_every_doc_the_readme_links_exists() -> None:
    readme = (REPO / "README.md").read_text(encoding="utf-8")
    links = [part.split(")")[0] for part in readme.split("](")[1:]]
    assert links, "the README links its docs"
    for link in links:
        assert (REPO / link).is_file(), link
