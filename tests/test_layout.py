"""Imports run one way: the faces (cli, http) -> run loop -> printer link / pipeline.

The command line may start the HTTP face (``slicerd run``, ``slicerd api-key``);
the HTTP face never imports the command line, and the run loop neither face.

Every ``import`` and ``from ... import`` in a module is read from its source (also
those inside functions), so a lazy import cannot hide a wrong direction.
"""

import ast

import pytest

from conftest import REPO


def imported_modules(path):
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module
            yield from (f"{node.module}.{alias.name}" for alias in node.names)


def ours(name):
    return name.split(".")[0] in ("daemon", "gcode")


def sources(folder):
    return sorted((REPO / folder).glob("*.py"))


def package_of(name):
    parts = name.split(".")
    if parts[0] == "gcode":
        return "gcode" if parts[1:2] not in (["errors"], ["settings"], ["compiled"]) \
            else "gcode.shared"
    if parts[1:2] in (["link"], ["cli"], ["http"]):
        return f"daemon.{parts[1]}"
    return "daemon"


# What each package may import of ours.
ALLOWED = {
    "gcode": {"gcode", "gcode.shared"},
    "daemon.link": {"daemon.link", "gcode.shared"},
    "daemon": {"daemon", "daemon.link", "gcode", "gcode.shared"},
    "daemon.http": {"daemon.http", "daemon", "daemon.link", "gcode", "gcode.shared"},
    "daemon.cli": {"daemon.cli", "daemon.http", "daemon", "daemon.link", "gcode",
                   "gcode.shared"},
}
FOLDERS = {"gcode": "gcode", "daemon.link": "daemon/link", "daemon": "daemon",
           "daemon.http": "daemon/http", "daemon.cli": "daemon/cli"}


@pytest.mark.parametrize("package", sorted(FOLDERS))
def test_imports_run_one_way(package):
    wrong = []
    for path in sources(FOLDERS[package]):
        for name in imported_modules(path):
            if not ours(name) or name in ("daemon", "gcode"):
                continue
            if package_of(name) not in ALLOWED[package]:
                wrong.append(f"{path.relative_to(REPO)} imports {name}")
    assert not wrong, wrong


def test_every_package_says_what_lives_there():
    for folder in FOLDERS.values():
        doc = ast.get_docstring(ast.parse((REPO / folder / "__init__.py").read_text()))
        assert doc and "import" in doc.lower(), f"{folder}/__init__.py needs a docstring saying what it may import"
