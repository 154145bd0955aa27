"""The command line on a farm's store with no daemon running on this host:
``slicerd queue``, ``history`` and ``status --farm`` read the shared store and
name every job's host and every printer of the farm."""

from __future__ import annotations

import json
import subprocess
import sys

from test_farm_store import _add, _store

from daemon.job_store import JobState


def _cli(root, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "daemon.cli", *args, "--config",
                           "slicerd.yaml"], cwd=root, capture_output=True, text=True, timeout=120)


def test_queue_history_and_status_show_the_whole_farm(farm_db, tmp_path):
    a, b = _store(farm_db, "a", tmp_path), _store(farm_db, "b", tmp_path)
    a.register([{"name": "a1", "state": "idle", "port": "virtual"}])
    b.register([{"name": "b1", "state": "printing", "port": "/dev/ttyACM0"}])
    waiting, printed = _add(a, tmp_path, 1), _add(a, tmp_path, 2)
    b.claim(["b1"])
    b.transition(waiting.id, JobState.READY, printer="b1")
    b.claim(["b1"])
    b.transition(printed.id, JobState.READY, printer="b1")
    b.transition(printed.id, JobState.PRINTING)
    b.transition(printed.id, JobState.DONE)
    (tmp_path / "slicerd.yaml").write_text(f'daemon:\n  store: "{farm_db}"\n'
                                          f'  host_name: c\n')
    queue = json.loads(_cli(tmp_path, "queue", "--json").stdout)
    assert not queue["running"]
    assert [(r["id"], r["printer"], r["host"], r["printer_state"]) for r in queue["queue"]] == [
        (waiting.id, "b1", "b", "printing")]
    history = json.loads(_cli(tmp_path, "history", "--json").stdout)
    assert [(r["id"], r["state"], r["printer"], r["host"]) for r in history] == [
        (printed.id, "done", "b1", "b")]
    shown = _cli(tmp_path, "status", "--farm")
    assert shown.returncode == 1            # no daemon here: the store as it holds it
    assert "farm (2 hosts, 2 printers; this host c):" in shown.stdout, shown
    assert "printer a1 (virtual): idle" in shown.stdout
    assert "printer b1 (/dev/ttyACM0): printing" in shown.stdout
    assert "b1@b" in shown.stdout          # the queue names the job's host


def test_a_store_that_cannot_be_reached_or_named_stops_the_start_with_one_line(tmp_path):
    (tmp_path / "slicerd.yaml").write_text('daemon:\n  store: "postgresql://slicerd@127.0.0.1:1/x"\n'
                                          '  http_listen: ""\n')
    run = _cli(tmp_path, "run")
    assert run.returncode == 2
    assert run.stderr.strip().splitlines()[-1].startswith(
        "slicerd: daemon.store: cannot reach postgresql://slicerd@127.0.0.1:1/x:"), run.stderr
    assert "Traceback" not in run.stderr
    (tmp_path / "slicerd.yaml").write_text('daemon:\n  store: "mysql://db/x"\n')
    run = _cli(tmp_path, "run")
    assert run.returncode != 0 and "Traceback" not in run.stderr
    assert "daemon.store = 'mysql://db/x': expected empty or 'sqlite'" in run.stderr, run.stderr
