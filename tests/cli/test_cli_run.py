"""What ``slicerd run`` says in the terminal (issue 14, item 8), on the real daemon.

Before: nothing between "printing on" and "done"; "done" did not say where the
outcome went; Ctrl-C on an idle daemon said "current print: stopped safely"; a
job cancelled while it was being sliced left no line in the log.
"""

from __future__ import annotations

import re
import shutil
import signal
import subprocess

from test_daemon_e2e import MODELS, SAMPLE, config, daemons, outcomes  # noqa: F401

PROGRESS = re.compile(r"INFO slicerd: job 1 tilted-cube\.stl: printing (\d+) % "
                      r"\(layer (\d+)/(\d+)\), (\d+):(\d\d) left$")


def test_the_run_log_tells_progress_outcome_cancel_and_stop(tmp_path, daemons):
    d = daemons(tmp_path, config(time_scale=0.003)).start()
    shutil.copy(SAMPLE, d.inbox / "tilted-cube.stl")
    # while it prints, status has the layer and the ETA from the G-code's estimate
    printing = d.wait_for(lambda: next((p["progress"] for p in d.status()["printers"]
                                        if (p.get("progress") or {}).get("layers")), None),
                          120, "the cube printing")
    assert printing["layers"] > 10 and printing["eta_s"] is not None
    d.wait_outcomes(1, 120)
    assert "done/tilted-cube" in outcomes(tmp_path)

    # cancelled while slicing: the bunny takes seconds to optimize
    shutil.copy(MODELS / "bunny.stl", d.inbox / "bunny.stl")
    job = d.wait_for(lambda: next((j for j in d.jobs() if j["file"] == "bunny.stl" and
                                   j["state"] in ("optimizing", "slicing")), None),
                     60, "the bunny being sliced")
    assert d.control("cancel", job["id"])["ok"]
    d.wait_outcomes(2, 60)
    assert "failed/bunny" in outcomes(tmp_path)

    # Ctrl-C with nothing printing
    d.proc.send_signal(signal.SIGINT)
    assert d.proc.wait(30) == 0
    d.log.close()
    log = d.logs().splitlines()

    progress = [m for m in map(PROGRESS.search, log) if m]
    assert progress, "\n".join(log)
    percents = [int(m.group(1)) for m in progress]
    assert percents == sorted(set(percents)) and len(percents) <= 9
    assert all(p >= 10 * (i + 1) for i, p in enumerate(percents))
    assert {int(m.group(3)) for m in progress} == {int(m.group(3)) for m in progress[:1]}

    assert any(re.search(r"job 1 tilted-cube\.stl: done in [\d.]+ s -> done/tilted-cube$", line)
               for line in log), "\n".join(log)
    assert any(re.search(rf"job {job['id']} bunny\.stl: cancel requested while "
                         r"(optimizing|slicing)$", line) for line in log)
    assert any(re.search(rf"job {job['id']} bunny\.stl: cancelled while slicing$", line)
               for line in log), "\n".join(log)
    stopping = [line for line in log if "stopping (SIGINT)" in line]
    assert len(stopping) == 1 and "nothing was printing" in stopping[0]
    assert "stopped safely" not in stopping[0]
