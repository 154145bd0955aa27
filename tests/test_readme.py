"""The README stays current: its test command is CI's, and it names every key and command."""

import re
from dataclasses import fields, is_dataclass

from conftest import REPO
from daemon.cli import build_parser
from daemon.config import Config

README = (REPO / "README.md").read_text(encoding="utf-8")
# the user documentation moves into docs/: a key documented on one of its pages counts
DOCS = README + "".join(p.read_text(encoding="utf-8") for p in sorted((REPO / "docs").glob("*.md")))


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


def test_every_config_key_is_in_the_readme():
    config = Config()
    sections = [name for name, value in vars(config).items() if is_dataclass(value)]
    assert {"printer", "optimizer", "serial", "daemon"} <= set(sections)
    missing = [f"{name}.{f.name}" for name in sections
               for f in fields(getattr(config, name)) if f"`{f.name}`" not in DOCS]
    assert not missing, f"README lacks config keys: {missing}"


def test_every_command_is_in_the_readme():
    parser = build_parser()
    commands = next(a for a in parser._actions if a.dest == "command").choices
    missing = [c for c in commands if f"slicerd {c}" not in README]
    assert not missing, f"README lacks commands: {missing}"
