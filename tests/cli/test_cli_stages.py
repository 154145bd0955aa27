"""A slicing's stages at the command line (issue 32).

Before: ``slicerd slice`` printed nothing until it was done (13 s of silence on a
278,000-facet model), and so did ``optimize`` and ``compare``."""

from __future__ import annotations

import json
import os
import pty
import re
import subprocess
import sys
import time

from conftest import MODELS, REPO
from gcode.progress import STAGES

CUBE = MODELS / "xyz-cube.stl"


def test_slicerd_slice_on_a_terminal_shows_the_stages_live_in_order(tmp_path):
    """On a real pseudo-terminal: a bar per stage, in the pipeline's order, the
    per-layer stages filling to 100 %, all before the summary; the first stage is
    on the screen while the run goes on."""
    main, child = pty.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "daemon.cli", "slice", str(CUBE), "-o",
                             str(tmp_path / "cube.gcode")], stdin=subprocess.DEVNULL,
                            stdout=child, stderr=child, cwd=REPO)
    os.close(child)
    screen, running_at_first_stage = b"", None
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        try:
            chunk = os.read(main, 65536)
        except OSError:         # EIO: the child closed its end
            break
        if not chunk:
            break
        screen += chunk
        if running_at_first_stage is None and b"loading" in screen:
            running_at_first_stage = proc.poll() is None
    os.close(main)
    assert proc.wait(30) == 0
    text = screen.decode()
    summary = text.index("model            xyz-cube.stl")
    shown = text[:summary]
    assert running_at_first_stage is True
    # each stage's line as tqdm leaves it: rewritten in place (\r), ended by a newline
    last = [line.split("\r")[-1] for line in shown.split("\r\n") if line.strip("\r")]
    assert [line.split()[0] for line in last] == list(STAGES), last
    for line in last:
        if line.split()[0] in ("supports", "toolpaths", "writing"):
            assert re.search(r" 100 %\|.+\| \d\d:\d\d", line), line
    assert "left" in shown          # the run's ETA
    assert "Traceback" not in text


def test_elsewhere_one_line_per_stage_and_none_with_quiet_or_json(tmp_path, capsys):
    from daemon.cli import main

    args = ["slice", str(CUBE), "--no-optimize", "--layer-height", "0.3"]
    assert main(args + ["-o", str(tmp_path / "cube.gcode")]) == 0
    out = capsys.readouterr().out.splitlines()
    stages = [line for line in out if line.startswith("stage: ")]
    assert stages == [f"stage: {s}" for s in STAGES]
    assert out.index(stages[-1]) < out.index(next(l for l in out if l.startswith("model ")))
    assert main(args + ["--quiet"]) == 0
    quiet = capsys.readouterr().out
    assert "stage:" not in quiet and quiet.startswith("model ")
    assert main(args + ["--json"]) == 0
    assert json.loads(capsys.readouterr().out)["layers"] > 0
    # optimize: its two stages; a user's error stays one line on stderr
    assert main(["optimize", str(CUBE)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[:2] == ["stage: loading", "stage: optimizing"] and out[2].startswith("model ")
    bad = tmp_path / "bad.stl"
    bad.write_bytes(b"\0" * 90)
    assert main(["optimize", str(bad)]) == 2
    captured = capsys.readouterr()
    assert captured.out == "stage: loading\n" and captured.err.count("\n") == 1
