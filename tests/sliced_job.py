"""Sliced jobs made once per test session by the pipeline.

``make_sliced_job(tmp_path_factory) -> Path``: ``slicerd slice`` of the shared xyz-cube at
0.1 mm (about 20,900 commands, 630 kB), a job of more than 20,000 lines.
``make_default_job(tmp_path_factory, model) -> Path``: a shared model's default G-code
(``slicerd slice MODEL -o``, the default pipeline).
``make_quality_job(tmp_path_factory, model) -> Path``: a shared model as given, at
:data:`QUALITY_OVERRIDES` (a 0.8 mm nozzle at 0.6 mm layers, the fan rule's range
open), by the pipeline in this process: the G-code the cooling and seam tests read.
The files live in the session's temporary folder (beside the workers' with pytest-xdist),
so the workers slice each once between them (a file lock), not once each, and no session
reads another's.
"""

from __future__ import annotations

import fcntl
import os
import subprocess
import sys
from pathlib import Path


REPO = Path(__file__).resolve().parents[1]
MODEL = REPO / "tests" / "models" / "xyz-cube.stl"
LAYER_HEIGHT_MM = "0.1"
MIN_COMMANDS = 20_000


#: The quality jobs' profile: few layers (0.6 mm) so every shared model slices in seconds,
#: and a fan rule whose range is open (min 35 %, max 100 %) so the tests see it work.
QUALITY_OVERRIDES = (
    "printer.nozzle_diameter_mm=0.8", "printer.min_layer_height_mm=0.2",
    "printer.max_layer_height_mm=0.6", "printer.first_layer_height_mm=0.4",
    "gcode.min_layer_time_s=10", "gcode.min_print_speed_mm_s=15",
    "gcode.fan_below_layer_time_s=60", "gcode.min_fan_percent=35",
    "gcode.max_fan_percent=100", "gcode.bridge_fan_percent=100", "gcode.fan_start_layer=1",
    "gcode.thumbnails=[]", "toolpaths.workers=1")
QUALITY_LAYER_HEIGHT_MM = 0.6


def _session_folder(tmp_path_factory) -> Path:
    """The folder this test session's processes share: with pytest-xdist the parent of the
    worker's base temporary directory (the session's), without it that directory itself
    (its parent is every session's: a file there outlives the session, and the code that
    made it)."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


def _made_once(tmp_path_factory, name: str, make) -> Path:
    """``make(part)`` writing the file ``name`` in the session's shared folder, once."""
    shared = _session_folder(tmp_path_factory)
    out = shared / name
    with open(shared / "sliced-job.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not out.exists():
            part = out.with_suffix(".part")
            make(part)
            part.rename(out)
    return out


def _sliced_once(tmp_path_factory, name: str, model: Path, *options: str) -> Path:
    """``slicerd slice model options`` into the session's shared folder, once."""
    return _made_once(tmp_path_factory, name, lambda part: subprocess.run(
        [sys.executable, "-m", "daemon.cli", "slice", str(model), *options, "-o", str(part)],
        cwd=REPO, check=True, capture_output=True, timeout=300))


def quality_config():
    from daemon.config import load_config

    return load_config(None, QUALITY_OVERRIDES)


def make_quality_job(tmp_path_factory, model: str) -> Path:
    """``tests/models/<model>.stl`` as given at :data:`QUALITY_OVERRIDES`, 0.6 mm layers."""
    from gcode.pipeline import run_pipeline

    return _made_once(tmp_path_factory, f"quality-{model}.gcode", lambda part: run_pipeline(
        REPO / "tests" / "models" / f"{model}.stl", quality_config(), part,
        optimize_direction=False, layer_height_mm=QUALITY_LAYER_HEIGHT_MM, measure=False))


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
