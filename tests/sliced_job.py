"""A sliced job of more than 20,000 lines, made once per test session by the pipeline.

``sliced_job(tmp_path_factory) -> Path``: ``slicerd slice`` of the shared xyz-cube at
0.1 mm (about 20,900 commands, 630 kB). The file lives beside the session's
temporary directories, so pytest-xdist's workers slice it once between them
(a file lock), not once each.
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


def make_sliced_job(tmp_path_factory) -> Path:
    shared = tmp_path_factory.getbasetemp().parent
    out = shared / f"sliced-xyz-cube-{LAYER_HEIGHT_MM}.gcode"
    with open(shared / "sliced-job.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not out.exists():
            part = out.with_suffix(".part")
            subprocess.run([sys.executable, "-m", "daemon.cli", "slice", str(MODEL),
                            "--no-optimize", "--layer-height", LAYER_HEIGHT_MM,
                            "-o", str(part)], cwd=REPO, check=True, capture_output=True,
                           timeout=300)
            part.rename(out)
    return out


def job_commands(path: Path) -> list[str]:
    """The file's commands as a host sends them (comments and blanks dropped)."""
    commands = []
    for raw in path.read_text().splitlines():
        command = raw.split(";", 1)[0].strip()
        if command:
            commands.append(command)
    return commands
