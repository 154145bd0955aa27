"""docs/ stays current: the configuration reference is the generator's output, no other page
copies a table of config keys, and every relative link between the pages lands."""

import importlib.util
import re
from dataclasses import fields, is_dataclass

import pytest

from conftest import REPO
from daemon.config import Config
from daemon.settings import PrinterEntry

SCRIPT = REPO / "docs" / "make_config_reference.py"
PAGES = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]


def load_script():
    spec = importlib.util.spec_from_file_location("make_config_reference", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def outside_code(text):
    """The lines of a Markdown page that are not inside a fenced code block."""
    fenced = False
    for line in text.splitlines():
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced:
            yield line


def test_the_configuration_reference_is_current():
    script = load_script()
    assert script.PAGE.read_text(encoding="utf-8") == script.render(), (
        "docs/configuration.md is stale: run python docs/make_config_reference.py")


def test_check_fails_on_a_stale_page_and_the_script_rewrites_it(tmp_path, monkeypatch):
    script = load_script()
    page = tmp_path / "configuration.md"
    page.write_text("# stale\n", encoding="utf-8")
    monkeypatch.setattr(script, "PAGE", page)
    monkeypatch.setattr(script, "REPO", tmp_path)
    assert script.main(["--check"]) == 1
    assert script.main([]) == 0
    assert script.main(["--check"]) == 0
    assert page.read_text(encoding="utf-8") == script.render()


def test_the_reference_states_bounds_choices_and_multi_line_defaults():
    reference = load_script().render()
    assert "| `bed_x_mm` | `220.0` | a number > 0 <= 2000 | printable bed width (X) |" in reference
    assert "| `wall_order` | `\"inner_first\"` | one of 'inner_first', 'outer_first' |" in reference
    assert "Default `start_gcode`:" in reference and "G28 ; home all axes" in reference


def config_keys():
    config = Config()
    keys = {f.name for value in vars(config).values() if is_dataclass(value)
            for f in fields(value)}
    return keys | {f.name for f in fields(PrinterEntry)}


@pytest.mark.parametrize("page", [p for p in PAGES if p.name != "configuration.md"],
                         ids=lambda p: str(p.relative_to(REPO)))
def test_no_page_but_the_reference_has_a_table_of_config_keys(page):
    keys = config_keys()
    rows = [line for line in outside_code(page.read_text(encoding="utf-8"))
            if line.startswith("|")]
    copied = []
    for row in rows:
        first = row.strip("|").split("|")[0].strip().strip("`")
        names = {name.strip().strip("`").split(".")[-1] for name in first.split(",")}
        copied += sorted(names & keys)
    assert not copied, (f"{page.relative_to(REPO)} documents config keys by hand {copied}; "
                        f"link docs/configuration.md instead")


def slug(heading):
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces as hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(page):
    return {slug(line.lstrip("#")) for line in outside_code(page.read_text(encoding="utf-8"))
            if line.startswith("#")}


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(REPO)))
def test_relative_links_resolve(page):
    broken = []
    for line in outside_code(page.read_text(encoding="utf-8")):
        for target in re.findall(r"\]\(([^)\s]+)\)", line):
            if re.match(r"[a-z]+:", target):
                continue
            path, _, anchor = target.partition("#")
            goal = (page.parent / path).resolve() if path else page
            if not goal.exists():
                broken.append(target)
            elif anchor and goal.suffix == ".md" and anchor not in anchors(goal):
                broken.append(target)
    assert not broken, f"{page.relative_to(REPO)}: broken links {broken}"


def test_the_index_lists_every_page():
    index = (REPO / "docs" / "README.md").read_text(encoding="utf-8")
    missing = [p.name for p in PAGES if p.parent.name == "docs" and p.name != "README.md"
               and f"]({p.name})" not in index]
    assert not missing, f"docs/README.md does not list {missing}"
