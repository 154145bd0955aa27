"""Chaos: the real daemon killed with SIGKILL at random moments while it works (issue 14).

20 small jobs (17 G-code files and 3 models) are dropped in batches into the
inbox of the real daemon (``slicerd run``) printing on its instant virtual
printer. A driver kills it with SIGKILL at seeded random moments, 5 times,
restarting it each time, then lets it finish. Read from what is on disk only
(outcome folders, ``NAME.json``, the printers' logs), so that it holds
whatever the daemon keeps inside:

- every job has exactly one outcome folder, whole (its ``NAME.json`` names a
  terminal state; a done one holds its G-code, a failed one its reason), and
  no job is left in the inbox or without an outcome;
- no command of a job was executed twice: every command of a job's G-code is
  unique (its own coordinates), and over the printer's record of every run
  (``WORK/virtual-vp.log``, kept by the driver before each restart, and the
  logs in the outcome folders) each one appears at most once; a done job's
  commands all appear, in order;
- nothing of the daemon runs on after the last stop.
"""

from __future__ import annotations

import json
import random
import re
import time
from collections import Counter
from pathlib import Path

from test_daemon_e2e import SAMPLE, config, daemons, processes_in  # noqa: F401

SEED = 14
KILLS = 5
JOBS_PER_BATCH = (5, 5, 4, 3, 3)      # one batch as each of the killed runs starts
TERMINAL = {"done", "failed", "cancelled", "interrupted"}
UNIQUE = re.compile(r"^G1 X(\d+)\.(\d{4}) Y50 F6000$")


def gcode_job(index: int, moves: int) -> str:
    """A G-code job whose every move is unique to it: X = 10 + index + k / 10^4."""
    lines = [f"; chaos job {index}", "G28", "G90", "M82", "G1 Z0.3 F600"]
    lines += [f"G1 X{10 + index}.{k:04d} Y50 F6000" for k in range(moves)]
    lines.append("M84")
    return "\n".join(lines) + "\n"


def model_job(index: int) -> bytes:
    """The sample cube with its own 80-byte header (so not a duplicate)."""
    data = SAMPLE.read_bytes()
    return f"chaos model {index}".encode().ljust(80, b" ") + data[80:]


def make_jobs(rng: random.Random) -> list[tuple[str, bytes]]:
    jobs = []
    models = set(rng.sample(range(8, 20), 3))     # the first batch prints at once
    for i in range(20):
        if i in models:
            jobs.append((f"model-{i:02d}.stl", model_job(i)))
        else:
            jobs.append((f"job-{i:02d}.gcode", gcode_job(i, rng.randint(800, 2500)).encode()))
    return jobs


def executed(log: Path) -> list[str]:
    """The commands a printer's log says it executed (numbered and not)."""
    out = []
    for line in log.read_text(encoding="ascii", errors="replace").splitlines():
        if line.startswith("- "):
            out.append(line[2:])
        elif line.startswith("N"):
            out.append(line.partition(" ")[2])
    return out


def test_sigkill_at_random_moments_loses_and_repeats_nothing(tmp_path, daemons):
    rng = random.Random(SEED)
    jobs = make_jobs(rng)
    d = daemons(tmp_path, config(stable_s=0.2, time_scale=0.0))
    kept_logs: list[Path] = []
    session_log = tmp_path / "work" / "virtual-vp.log"

    def keep_session_log(run: int) -> None:
        if session_log.exists():
            kept = tmp_path / f"virtual-vp.run{run}.log"
            session_log.rename(kept)
            kept_logs.append(kept)

    queue = list(jobs)
    for run, batch in enumerate(JOBS_PER_BATCH, 1):
        d.start()
        for name, data in queue[:batch]:
            part = d.inbox / f".{name}.part"
            part.write_bytes(data)
            part.rename(d.inbox / name)
        del queue[:batch]
        time.sleep(rng.uniform(0.2, 2.5))
        d.kill9()
        keep_session_log(run)
    assert not queue and KILLS == len(JOBS_PER_BATCH)

    d.start()
    d.wait_for(lambda: len(_outcome_folders(tmp_path)) >= len(jobs) and all(
        (f / f"{f.name}.json").exists() for f in _outcome_folders(tmp_path)), 90,
        "every job's outcome")
    assert d.stop() == 0
    keep_session_log(KILLS + 1)
    deadline = time.monotonic() + 10
    while processes_in(tmp_path) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not processes_in(tmp_path), "a process of the daemon runs on after its stop"

    # -- one whole outcome per job ------------------------------------------------
    names = {name for name, _ in jobs}
    assert not [p.name for p in d.inbox.rglob("*") if p.is_file()], "files left in the inbox"
    by_file: dict[str, list[Path]] = {}
    states = Counter()
    for folder in _outcome_folders(tmp_path):
        record_path = folder / f"{folder.name}.json"
        assert record_path.exists(), f"{folder} is partial: no {record_path.name}"
        record = json.loads(record_path.read_text())
        assert record["state"] in TERMINAL, (folder, record["state"])
        assert (folder.parent.name == "done") == (record["state"] == "done"), folder
        assert (folder / record["file"]).exists(), f"{folder} lacks the file as dropped"
        if record["state"] == "done":
            assert (folder / f"{folder.name}.gcode").exists(), f"{folder} lacks its G-code"
        else:
            error = folder / f"{folder.name}.error.txt"
            assert error.exists() and error.read_text().strip(), f"{folder} lacks its reason"
        by_file.setdefault(record["file"], []).append(folder)
        states[record["state"]] += 1
    assert set(by_file) == names, sorted(names ^ set(by_file))
    assert all(len(f) == 1 for f in by_file.values()), {k: v for k, v in by_file.items()
                                                       if len(v) > 1}
    # one printer: a kill interrupts at most the one print it cuts off
    assert states["done"] >= len(jobs) - KILLS and states["failed"] == 0, states

    # -- no command of a job executed twice ---------------------------------------
    job_logs = [p for p in tmp_path.glob("*/*/*.printer.log")]
    logs = kept_logs + job_logs      # the session logs hold what ran between jobs
    assert logs, "no printer log to read"
    counts = Counter(c for log in logs for c in executed(log) if UNIQUE.match(c))
    twice = {c: n for c, n in counts.items() if n > 1}
    assert not twice, f"executed more than once: {sorted(twice)[:5]}"
    ran_by_job: dict[int, list[str]] = {}
    for log in logs:
        for c in executed(log):
            m = UNIQUE.match(c)
            if m:
                ran_by_job.setdefault(int(m.group(1)) - 10, []).append(c)
    for index, (name, data) in enumerate(jobs):
        if not name.endswith(".gcode"):
            continue
        commands = [c for c in data.decode().splitlines() if UNIQUE.match(c)]
        folder = by_file[name][0]
        ran = ran_by_job.get(index, [])
        if folder.parent.name == "done":
            assert ran == commands, f"{name}: done, but its moves did not all run in order"
        else:
            assert ran == commands[:len(ran)], f"{name}: its moves ran out of order"


def _outcome_folders(root: Path) -> list[Path]:
    return [f for kind in ("done", "failed") if (root / kind).is_dir()
            for f in sorted((root / kind).iterdir()) if f.is_dir()]
