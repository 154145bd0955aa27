"""The README stays current: its test command is CI's, and every key and command is documented
(in the README or in docs/; the keys by the generated configuration reference)."""

import re
from dataclasses import fields, is_dataclass

from conftest import REPO
from daemon.cli import build_parser
from daemon.config import Config
from daemon.settings import PrinterEntry

README = (REPO / "README.md").read_text(encoding="utf-8")
DOCS = {path: path.read_text(encoding="utf-8") for path in sorted((REPO / "docs").glob("*.md"))}
REFERENCE = (REPO / "docs" / "configuration.md").read_text(encoding="utf-8")


def quick_start_commands():
    section = README.split("## Quick start", 1)[1]
    block = re.search(r"```sh\n(.*?)```", section, re.S).group(1)
    return [line.split("#")[0].strip() for line in block.strip().splitlines()]


def test_quick_start_is_two_commands_and_ci_runs_the_second():
    commands = quick_start_commands()
    assert len(commands) == 2
    ci = [line.strip() for line in (REPO / ".ci" / "run").read_text().splitlines()
          if line.strip() and not line.strip().startswith("#")]
    assert ci[-1] == commands[1]
    assert "slicerd run" in commands[0]


def test_every_config_key_is_in_the_reference():
    config = Config()
    sections = [name for name, value in vars(config).items() if is_dataclass(value)]
    assert {"printer", "optimizer", "serial", "daemon"} <= set(sections)
    keys = [(name, f.name) for name in sections for f in fields(getattr(config, name))]
    keys += [("printers", f.name) for f in fields(PrinterEntry)]
    for name, key in keys:
        heading = f"## `{name}:`"
        assert heading in REFERENCE, f"docs/configuration.md lacks the section {name}"
        # each section's table runs from its heading to the next one
        table = REFERENCE.split(heading, 1)[1].split("\n## ", 1)[0]
        assert f"| `{key}` |" in table, f"docs/configuration.md lacks {name}.{key}"


def test_the_readme_links_the_reference():
    assert "(docs/configuration.md)" in README


def commands():
    parser = build_parser()
    return next(a for a in parser._actions if a.dest == "command").choices


def test_every_command_is_in_the_readme_or_docs():
    text = "\n".join([README, *DOCS.values()])
    missing = [c for c in commands() if f"slicerd {c}" not in text]
    assert not missing, f"README and docs/ lack commands: {missing}"


def test_the_readme_is_a_front_door():
    assert len(README.splitlines()) <= 250
    table = README.split("## Commands", 1)[1].split("\n## ", 1)[0]
    missing = [c for c in commands() if f"`slicerd {c}" not in table]
    assert not missing, f"the README's commands table lacks: {missing}"


def test_the_map_names_every_module():
    section = README.split("## Map of the code", 1)[1].split("\n## ", 1)[0]
    missing = []
    for folder in ("gcode", "gcode/toolpaths", "daemon", "daemon/link", "daemon/http", "daemon/cli",
                   "daemon/testing"):
        for path in sorted((REPO / folder).glob("*.py")):
            if path.name == "__init__.py" and folder != "daemon/cli":
                continue
            names = (f"`{path.name}`", f"`{path.stem}`", f"`{folder}/{path.name}`")
            if not any(name in section for name in names):
                missing.append(str(path.relative_to(REPO)))
    assert not missing, f"the README's map of the code lacks {missing}"
