"""Imports run one way: the faces (cli, http) -> run loop -> printer link / pipeline.

The command line may start the HTTP face (``slicerd run``, ``slicerd api-key``);
the HTTP face never imports the command line, and the run loop neither face. In the
pipeline, the geometry the stages share (``gcode/geometry.py``) imports no stage, only the
shared vocabulary (errors, settings, tolerances, the compiled loops' cache), and no stage
imports a later one.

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


def module_of(path):
    """``gcode/toolpaths/walls.py`` -> ``gcode.toolpaths.walls`` (a package's ``__init__``:
    the package)."""
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


SHARED = (["errors"], ["settings"], ["compiled"], ["tolerances"])


def package_of(name):
    parts = name.split(".")
    if parts[0] == "gcode":
        if parts[1:2] in SHARED:
            return "gcode.shared"
        return "gcode.geometry" if parts[1:2] == ["geometry"] else "gcode"
    if parts[1:2] in (["link"], ["cli"], ["http"]):
        return f"daemon.{parts[1]}"
    return "daemon"


# What each package may import of ours.
ALLOWED = {
    "gcode.shared": {"gcode.shared"},
    "gcode.geometry": {"gcode.shared"},
    "gcode": {"gcode", "gcode.geometry", "gcode.shared"},
    "daemon.link": {"daemon.link", "gcode.shared"},
    "daemon": {"daemon", "daemon.link", "gcode", "gcode.geometry", "gcode.shared"},
    "daemon.http": {"daemon.http", "daemon", "daemon.link", "gcode", "gcode.geometry",
                    "gcode.shared"},
    "daemon.cli": {"daemon.cli", "daemon.http", "daemon", "daemon.link", "gcode",
                   "gcode.geometry", "gcode.shared"},
}
FOLDERS = {"gcode": "gcode", "gcode.toolpaths": "gcode/toolpaths", "daemon.link": "daemon/link",
           "daemon": "daemon", "daemon.http": "daemon/http", "daemon.cli": "daemon/cli"}

# The pipeline's stages in the order they run (gcode/__init__.py): a stage may use the
# records and helpers of an earlier one, never a later one's.
STAGES = ["gcode.mesh", "gcode.objective", "gcode.optimizer", "gcode.slicer", "gcode.supports",
          "gcode.toolpaths", "gcode.writer"]


def stage_of(name):
    """The index in STAGES of the stage module ``name`` belongs to (None: no stage)."""
    return next((i for i, stage in enumerate(STAGES)
                 if name == stage or name.startswith(stage + ".")), None)


@pytest.mark.parametrize("folder", sorted(FOLDERS))
def test_imports_run_one_way(folder):
    wrong = []
    for path in sources(FOLDERS[folder]):
        package = package_of(module_of(path))
        for name in imported_modules(path):
            if not ours(name) or name in ("daemon", "gcode"):
                continue
            if package_of(name) not in ALLOWED[package]:
                wrong.append(f"{path.relative_to(REPO)} imports {name}")
    assert not wrong, wrong


@pytest.mark.parametrize("folder", ["gcode", "gcode/toolpaths"])
def test_no_stage_reaches_back(folder):
    wrong = []
    for path in sources(folder):
        here = stage_of(module_of(path))
        if here is None:
            continue
        for name in imported_modules(path):
            there = stage_of(name)
            if there is not None and there > here:
                wrong.append(f"{path.relative_to(REPO)} imports {name}, a later stage")
    assert not wrong, wrong


def test_the_layering_names_every_module_of_the_pipeline():
    # the test above sees a package's modules only if its folder is in FOLDERS
    packages = {p.parent for p in (REPO / "gcode").rglob("__init__.py")}
    assert {str(p.relative_to(REPO)) for p in packages} <= set(FOLDERS.values())


def test_every_package_says_what_lives_there():
    for folder in FOLDERS.values():
        doc = ast.get_docstring(ast.parse((REPO / folder / "__init__.py").read_text()))
        assert doc and "import" in doc.lower(), f"{folder}/__init__.py needs a docstring saying what it may import"
