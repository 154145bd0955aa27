"""Imports run one way: the faces (cli, http) -> run loop -> printer link / pipeline.

The command line may start the HTTP face (``slicerd run``, ``slicerd api-key``);
the HTTP face never imports the command line, and the run loop neither face. In the
pipeline, the geometry the stages share (``gcode/geometry.py``) imports no stage, only the
shared vocabulary (errors, settings, tolerances, the compiled loops' cache), and no stage
imports a later one.

Every ``import`` and ``from ... import`` in a module is read from its source (also
those inside functions), so a lazy import cannot hide a wrong direction.

The HTTP face reads and changes the run loop only through the request API
(``daemon/commands.py``'s public names, ``daemon/api.py``'s records): no attribute of the
service or of its parts, no import of them.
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
           "daemon": "daemon", "daemon.http": "daemon/http", "daemon.cli": "daemon/cli",
           "daemon.testing": "daemon/testing"}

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


# -- the HTTP face reads the run loop only through the request API ---------------------

# what of the run loop the HTTP face may import: the request API's records, the job record
# and its states, the typed settings, and the inbox's and the sidecar's vocabulary; never
# the service, a part of it, the store or the outcome folders
HTTP_MAY_IMPORT = {"daemon.api", "daemon.job_store", "daemon.intake", "daemon.settings",
                   "daemon.sidecar", "daemon.watcher"}
HTTP_MAY_NOT_IMPORT = {"daemon.job_store.JobStore", "daemon.intake.Intake",
                       "daemon.watcher.Inbox", "daemon.watcher.InboxWatcher"}
# the service's and its parts' attributes (the face's own ``printers`` handler aside)
AROUND_THE_API = {"service", "store", "outcomes", "paths", "intake", "slicing", "delivery",
                  "commands", "handle_request"}


def request_api():
    """The public names of :class:`daemon.commands.Commands`: its methods and properties,
    and the attributes its ``__init__`` sets without a leading underscore."""
    tree = ast.parse((REPO / "daemon" / "commands.py").read_text(encoding="utf-8"))
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Commands")
    names = {n.name for n in cls.body if isinstance(n, ast.FunctionDef)}
    init = next(n for n in cls.body if isinstance(n, ast.FunctionDef) and n.name == "__init__")
    names |= {t.attr for n in ast.walk(init) if isinstance(n, ast.Assign) for t in n.targets
              if isinstance(t, ast.Attribute) and isinstance(t.value, ast.Name)
              and t.value.id == "self"}
    return {name for name in names if not name.startswith("_")}


def api_uses(tree):
    """``(line, name)`` for every ``self.api.NAME`` and ``api.NAME`` in a module."""
    for node in ast.walk(tree):
        if not isinstance(node, ast.Attribute):
            continue
        holder = node.value
        if (isinstance(holder, ast.Attribute) and holder.attr == "api"
                and isinstance(holder.value, ast.Name) and holder.value.id == "self") or (
                isinstance(holder, ast.Name) and holder.id == "api"):
            yield node.lineno, node.attr


def test_the_http_face_uses_only_the_request_api():
    api = request_api()
    assert {"handle", "status", "job", "take", "settings"} <= api      # the check sees it
    wrong = []
    used = set()
    for path in sources("daemon/http"):
        where = path.relative_to(REPO)
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for line, name in api_uses(tree):
            used.add(name)
            if name not in api:
                wrong.append(f"{where}:{line}: api.{name} is not the request API's")
        for node in ast.walk(tree):     # the service, or a part of it, by another name
            if (isinstance(node, ast.Attribute) and node.attr in AROUND_THE_API) or (
                    isinstance(node, ast.Name) and node.id == "service"):
                wrong.append(f"{where}:{node.lineno}: reaches around the request API")
        for name in imported_modules(path):
            if not name.startswith("daemon.") or package_of(name) != "daemon":
                continue
            module = ".".join(name.split(".")[:2])
            if module not in HTTP_MAY_IMPORT or name in HTTP_MAY_NOT_IMPORT:
                wrong.append(f"{where} imports {name}")
    assert not wrong, wrong
    assert used, "the HTTP face was expected to call the request API"
