import os
from pathlib import Path

import pytest

# a real PostgreSQL server (the farm's tests, tests/farm/), started by the test process
from pg_server import farm_db, postgres  # noqa: F401

REPO = Path(__file__).resolve().parents[1]
# the test models ship with the repository (tests/models/README.md: sources, licences)
MODELS = REPO / "tests" / "models"


def model_path(name: str) -> Path:
    """A test model by its file name; a missing one fails the test that asks."""
    path = MODELS / name
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such test model (tests/models/README.md)")
    return path


@pytest.fixture
def models_dir() -> Path:
    return MODELS


os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def pytest_configure(config):
    config.addinivalue_line(
        "markers", "long(weight=1): a test of tens of seconds, started first, the heaviest "
                   "first (pytest_collection_modifyitems)")
    # numba compiles the optimizer's kernels on the first run after an install
    # (~25 s; cached next to the sources) and loads them in ~0.5 s afterwards.
    # Doing it here, in the first pytest process (before xdist starts its
    # workers), keeps the compiling out of the tests that time job children.
    from gcode.pipeline import load_kernels

    load_kernels()


def pytest_collection_modifyitems(session, config, items):
    """The tests marked ``long`` first, the rest in their order: xdist hands tests
    out in this order, so the longest are not the last to start and the two
    workers end together (the longest-first rule of scheduling)."""
    def weight(item) -> float:
        mark = item.get_closest_marker("long")
        return 0.0 if mark is None else float(mark.args[0] if mark.args else 1)

    items.sort(key=lambda item: -weight(item))
