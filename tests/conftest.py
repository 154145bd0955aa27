import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_MODELS = REPO.parent / "shared" / "models"


def model_path(name: str) -> Path:
    path = SHARED_MODELS / name
    if not path.exists():
        pytest.skip(f"{path} not present (../shared/models beside the repo)")
    return path


@pytest.fixture
def models_dir() -> Path:
    if not SHARED_MODELS.is_dir():
        pytest.skip("../shared/models not present")
    return SHARED_MODELS


os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def pytest_configure(config):
    # numba compiles the optimizer's kernels on the first run after an install
    # (~25 s; cached next to the sources) and loads them in ~0.5 s afterwards.
    # Doing it here, in the first pytest process (before xdist starts its
    # workers), keeps the compiling out of the tests that time job children.
    from gcode.pipeline import load_kernels

    load_kernels()
