"""Sliced jobs made once per test session by the pipeline.

``make_sliced_job(tmp_path_factory) -> Path``: ``slicerd slice`` of the shared xyz-cube at
0.1 mm (about 20,900 commands, 630 kB), a job of more than 20,000 lines.
``make_default_job(tmp_path_factory, model) -> Path``: a shared model's default G-code
(``slicerd slice MODEL -o``, the default pipeline). The files live beside the
session's temporary directories, so pytest-xdist's workers slice each once between
them (a file lock), not once each.
"""

from __future__ import annotations

import fcntl
import subprocess
import sys
from pathlib import Path


REPO = Path(__file__).resolve().parents[1]
MODEL = REPO / "tests" / "models" / "xyz-cube.stl"
LAYER_HEIGHT_MM = "0.1"
MIN_COMMANDS = 20_000


def _sliced_once(tmp_path_factory, name: str, model: Path, *options: str) -> Path:
    """``slicerd slice model options`` into the session's shared folder, once."""
    shared = tmp_path_factory.getbasetemp().parent
    out = shared / name
    with open(shared / "sliced-job.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not out.exists():
            part = out.with_suffix(".part")
            subprocess.run([sys.executable, "-m", "daemon.cli", "slice", str(model), *options,
                            "-o", str(part)], cwd=REPO, check=True, capture_output=True,
                           timeout=300)
            part.rename(out)
    return out


def make_sliced_job(tmp_path_factory) -> Path:
    return _sliced_once(tmp_path_factory, f"sliced-xyz-cube-{LAYER_HEIGHT_MM}.gcode", MODEL,
                        "--no-optimize", "--layer-height", LAYER_HEIGHT_MM)


def make_default_job(tmp_path_factory, model: str) -> Path:
    """The default G-code of ``tests/models/<model>.stl``."""
    return _sliced_once(tmp_path_factory, f"default-{model}.gcode",
                        REPO / "tests" / "models" / f"{model}.stl")


def job_commands(path: Path) -> list[str]:
    """The file's commands as a host sends them (comments and blanks dropped)."""
    commands = []
    for raw in path.read_text().splitlines():
        command = raw.split(";", 1)[0].strip()
        if command:
            commands.append(command)
    return commands
