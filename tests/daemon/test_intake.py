"""Intake on its own (daemon.intake): claims into jobs or refusals, copies, a bug while
taking one, and the claim folders a kill left, over a job store in a temp folder."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import pytest
from parts import GCODE, Bench

from daemon.config import build_config
from daemon.intake import Intake
from daemon.job_store import JobState
from daemon.printers import PrinterSlot
from daemon.settings import DaemonSettings, PrinterEntry
from daemon.watcher import Claimed

CONFIG = build_config({"printers": []})


@pytest.fixture
def bench(tmp_path):
    bench = Bench(tmp_path, DaemonSettings(max_file_size_mb=1.0))
    yield bench
    bench.close()


def intake(bench: Bench, printers=()) -> tuple[Intake, list[int]]:
    woken: list[int] = []
    bench.run.wake = lambda: woken.append(1)
    part = Intake(bench.settings, bench.paths.inbox, bench.paths.claimed, bench.store,
                  list(printers), CONFIG, bench.outcomes, bench.delivery, bench.events, bench.run)
    return part, woken


def claimed(path: Path, **fields) -> Claimed:
    return Claimed(source_name=path.name, printer=None, work_path=path, is_symlink=False,
                   link_target=None, size_bytes=path.stat().st_size, **fields)


def test_a_claimed_file_becomes_a_queued_job_and_wakes_the_slicer(bench):
    part, woken = intake(bench)
    path = bench.claim("part.gcode")
    job = part.take(claimed(path))
    assert (job.state, job.kind, job.source_name, job.work_path) == (
        JobState.QUEUED, "gcode", "part.gcode", str(path))
    assert bench.seen == [("queued", job.id)] and woken == [1]


@pytest.mark.parametrize("name, text, size, reason", [
    ("empty.gcode", "", None, "empty.gcode: empty file (0 bytes)"),
    ("notes.txt", "hello\n", None, "notes.txt: unsupported file type '.txt'; expected one of "
                                   ".stl, .obj, .ply, .3mf, .gcode, .gco, .g"),
    ("big.gcode", "G28\n", 2 * 1048576, "big.gcode: file is 2.0 MB, above the 1 MB cap "
                                         "(daemon.max_file_size_mb)"),
])
def test_a_refused_file_is_a_failed_job_with_one_line_and_its_outcome(bench, name, text, size,
                                                                      reason):
    part, woken = intake(bench)
    path = bench.claim(name, text)
    given = claimed(path)
    if size is not None:
        given = dataclasses.replace(given, size_bytes=size)
    job = part.take(given)
    assert job.state == JobState.FAILED and job.reason == reason
    stem = Path(name).stem
    assert (bench.paths.failed / stem / f"{stem}.error.txt").read_text() == reason + "\n"
    assert not path.parent.exists()          # the claim folder went with the outcome
    assert bench.seen == [] and woken == []


def test_a_link_is_refused_unread_naming_its_target(bench):
    part, _ = intake(bench)
    path = bench.claim("x.gcode")
    path.unlink()
    os.symlink("/etc/passwd", path)
    job = part.take(Claimed(source_name="x.gcode", printer=None, work_path=path,
                            is_symlink=True, link_target="/etc/passwd", size_bytes=0))
    assert job.state == JobState.FAILED
    assert job.reason == ("x.gcode: symbolic link to '/etc/passwd' (outside the inbox) refused, "
                          "and not kept; drop the file itself (nothing outside the inbox is "
                          "read)")
    assert not os.path.lexists(bench.paths.failed / "x" / "x.gcode")


def test_copies_are_jobs_of_their_own_with_their_file_linked(bench):
    part, _ = intake(bench)
    path = bench.claim("cube.gcode")
    side = path.with_name("cube.yaml")
    side.write_text("copies: 3\n")
    first = part.take(claimed(path, sidecar=side))
    jobs = bench.store.list()
    assert [(j.copy_index, j.copies, j.parent_id) for j in jobs] == [
        (1, 3, None), (2, 3, first.id), (3, 3, first.id)]
    for copy in jobs[1:]:
        work = Path(copy.work_path)
        assert work.parent.name.endswith(f"-copy{copy.copy_index}")
        assert os.stat(work).st_ino == os.stat(path).st_ino      # a hard link, not a copy
        assert (work.parent / "cube.yaml").is_file()
    assert [kind for kind, _ in bench.seen] == ["queued"] * 3


def test_a_bug_while_taking_a_claim_sets_it_aside_and_leaves_nothing_claimed(bench,
                                                                             monkeypatch):
    part, _ = intake(bench)
    path = bench.claim("part.gcode")

    def broken(**fields):
        raise RuntimeError("injected")
    monkeypatch.setattr(bench.store, "add", broken)
    assert part.take(claimed(path)) is None
    folder = bench.paths.failed / "part"
    assert (folder / "part.error.txt").read_text() == (
        "part.gcode: internal error while taking it (RuntimeError); the daemon's log has the "
        "traceback\n")
    assert (folder / "part.gcode").read_text() == GCODE
    assert not path.parent.exists()


def test_recover_claims_takes_orphans_sets_strays_aside_and_drops_unrecorded_copies(bench):
    part, _ = intake(bench)
    orphan = bench.claim("orphan.gcode", holder="18f0-1-1")
    known = bench.claim("known.gcode", holder="18f0-1-2")
    copy = bench.claim("copy.gcode", holder="18f0-1-copy2")
    (bench.paths.claimed / "stray.gcode").write_text("G28\n")
    part.recover_claims({str(known)})
    jobs = bench.store.list()
    assert [(j.source_name, j.state) for j in jobs] == [("orphan.gcode", JobState.QUEUED)]
    assert jobs[0].work_path == str(orphan)
    assert known.exists() and not copy.parent.exists()
    reason = (bench.paths.failed / "stray" / "stray.error.txt").read_text()
    assert reason == f"stray.gcode: found in {bench.paths.claimed}, which holds only claim " \
                     f"folders\n"


def test_the_base_profile_is_the_folder_s_then_the_printer_s_then_the_main_one(bench):
    fine = build_config({"printers": []})
    slot = PrinterSlot(PrinterEntry(name="vp", port="virtual"), build_config({"printers": []}), 0)
    slot.profiles = {"fine": fine}
    part, _ = intake(bench, [slot])
    assert part.base_config("vp", "fine") is fine
    assert part.base_config("vp", None) is slot.config
    assert part.base_config("vp", "unknown") is slot.config
    assert part.base_config(None, None) is slot.config          # the shared inbox: the first
    alone, _ = intake(bench)
    assert alone.base_config(None, None) is CONFIG
