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
