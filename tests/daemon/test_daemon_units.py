"""The daemon's parts on their own: job store, inbox, config, control socket, worker."""

from __future__ import annotations

import json
import os
import sqlite3
import stat
import threading
from pathlib import Path

import pytest

from daemon.api import Request
from daemon.config import ConfigError, build_config, load_config, printer_config
from daemon.control import ControlError, ControlServer, request
from daemon.job_store import Job, JobState, JobStore, TransitionError
from daemon.watcher import Candidate, Inbox, StabilityTracker, is_ignored
from daemon.worker import CANCELLED, INPUT, MEMORY, OK, TIMEOUT, Worker, WorkRequest

MODELS = Path(__file__).resolve().parents[1] / "models"


# -- job store -------------------------------------------------------------------

def _add(store: JobStore, n: int = 0, **kw) -> Job:
    args = dict(name=f"m{n}", source_name=f"m{n}.stl", kind="model", work_path=f"/w/m{n}.stl",
                sha256=f"{n:064x}", size_bytes=10)
    args.update(kw)
    return store.add(**args)


def test_store_uses_wal_and_keeps_history(tmp_path):
    store = JobStore(tmp_path / "j.db")
    job = _add(store)
    assert job.state == JobState.QUEUED and job.attempts == 0
    store.transition(job.id, JobState.OPTIMIZING, printer="p1", attempts=1)
    store.transition(job.id, JobState.SLICING)
    store.transition(job.id, JobState.READY, gcode_path="/w/m0.gcode")
    store.transition(job.id, JobState.PRINTING)
    done = store.transition(job.id, JobState.DONE)
    assert done.printer == "p1" and done.finished_at is not None
    assert [e[1] for e in store.events(job.id)] == [
        JobState.QUEUED, JobState.OPTIMIZING, JobState.SLICING, JobState.READY,
        JobState.PRINTING, JobState.DONE]
    times = [e[0] for e in store.events(job.id)]
    assert times == sorted(times)
    store.close()
    db = sqlite3.connect(tmp_path / "j.db")
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_store_refuses_transitions_outside_the_life_cycle(tmp_path):
    store = JobStore(tmp_path / "j.db")
    job = _add(store)
    with pytest.raises(TransitionError):
        store.transition(job.id, JobState.PRINTING)          # queued -> printing skips slicing
    store.transition(job.id, JobState.FAILED, reason="bad\nfile   here")
    assert store.get(job.id).reason == "bad file here"    # one line
    with pytest.raises(TransitionError):
        store.transition(job.id, JobState.QUEUED)            # terminal is final
    with pytest.raises(TransitionError):
        store.transition(job.id, JobState.FAILED, expect=[JobState.QUEUED])


def test_a_job_s_state_is_a_job_state_kept_and_sent_as_its_word(tmp_path):
    store = JobStore(tmp_path / "j.db")
    job = _add(store)
    assert type(job.state) is JobState and job.state is JobState.QUEUED
    ready = store.transition(job.id, "optimizing")      # the word is the state
    assert ready.state is JobState.OPTIMIZING
    with pytest.raises(TransitionError, match="unknown state 'sliced'"):
        store.transition(job.id, "sliced")
    with pytest.raises(TransitionError) as err:
        store.transition(job.id, JobState.READY, expect=[JobState.QUEUED])
    assert str(err.value) == f"job {job.id} is optimizing, expected one of ['queued']"
    assert json.loads(json.dumps(ready.summary()))["state"] == "optimizing"
    assert f"{ready.state} {ready.state!s}" == "optimizing optimizing"
    store.close()
    db = sqlite3.connect(tmp_path / "j.db")
    assert db.execute("SELECT state, typeof(state) FROM jobs").fetchall() == [
        ("optimizing", "text")]


def test_recovery_restarts_work_and_interrupts_prints(tmp_path):
    gcode = tmp_path / "ready.gcode"
    gcode.write_text("G28\n")
    store = JobStore(tmp_path / "j.db")
    queued = _add(store, 0)
    slicing = _add(store, 1)
    store.transition(slicing.id, JobState.OPTIMIZING)
    store.transition(slicing.id, JobState.SLICING)
    ready = _add(store, 2)
    store.transition(ready.id, JobState.OPTIMIZING)
    store.transition(ready.id, JobState.READY, gcode_path=str(gcode))
    ready_lost = _add(store, 3)
    store.transition(ready_lost.id, JobState.OPTIMIZING)
    store.transition(ready_lost.id, JobState.READY, gcode_path=str(tmp_path / "gone.gcode"))
    printing = _add(store, 4)
    store.transition(printing.id, JobState.OPTIMIZING)
    store.transition(printing.id, JobState.READY, gcode_path=str(gcode))
    store.transition(printing.id, JobState.PRINTING)
    done = _add(store, 5)
    store.transition(done.id, JobState.FAILED, reason="x")
    store.close()

    store = JobStore(tmp_path / "j.db")        # as after a kill -9
    changed = {job.id: (old, job.state) for job, old in store.recover()}
    assert changed == {slicing.id: (JobState.SLICING, JobState.QUEUED),
                       ready_lost.id: (JobState.READY, JobState.QUEUED),
                       printing.id: (JobState.PRINTING, JobState.INTERRUPTED)}
    assert store.get(queued.id).state == JobState.QUEUED
    assert store.get(ready.id).state == JobState.READY
    assert "not restarted" in store.get(printing.id).reason
    assert store.recover() == []               # a second recovery changes nothing


def test_duplicates_are_found_among_done_and_active_jobs_only(tmp_path):
    store = JobStore(tmp_path / "j.db")
    failed = _add(store, 1, sha256="a" * 64)
    store.transition(failed.id, JobState.FAILED, reason="broken")
    assert store.find_duplicate("a" * 64) is None      # a failed file may be dropped again
    active = _add(store, 2, sha256="a" * 64)
    assert store.find_duplicate("a" * 64).id == active.id
    assert store.find_duplicate("a" * 64, exclude_id=active.id) is None
    store.transition(active.id, JobState.CANCELLED, reason="c")
    done = _add(store, 3, sha256="b" * 64)
    store.transition(done.id, JobState.DONE)
    assert store.find_duplicate("b" * 64).id == done.id


def test_store_is_safe_from_threads(tmp_path):
    store = JobStore(tmp_path / "j.db")

    def add_many(k):
        for i in range(50):
            job = _add(store, k * 1000 + i)
            store.transition(job.id, JobState.FAILED, reason="r")

    threads = [threading.Thread(target=add_many, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert store.counts() == {JobState.FAILED: 200}
    assert len({j.id for j in store.list()}) == 200


# -- inbox -----------------------------------------------------------------------

@pytest.mark.parametrize("name, ignored", [
    ("part.stl", False), ("part.stl.part", True), ("part.stl.tmp", True),
    ("model.stl.crdownload", True), (".hidden.stl", True), ("backup.stl~", True),
    ("été.stl", False), ("x.STL.PART", True)])
def test_ignored_names(name, ignored):
    assert is_ignored(name) is ignored


def test_stability_needs_unchanged_size_and_mtime_for_the_whole_time():
    now = [100.0]
    tracker = StabilityTracker(2.0, clock=lambda: now[0])
    p = Path("/inbox/a.stl")
    ready, due = tracker.observe([Candidate(p, None, 10, 1)])
    assert ready == [] and due == 102.0
    now[0] = 101.5
    ready, due = tracker.observe([Candidate(p, None, 20, 2)])    # still growing
    assert ready == [] and due == 103.5
    now[0] = 103.4
    assert tracker.observe([Candidate(p, None, 20, 2)])[0] == []
    now[0] = 103.5
    assert tracker.observe([Candidate(p, None, 20, 2)])[0] == [Candidate(p, None, 20, 2)]
    now[0] = 104.0
    tracker.observe([])                                         # gone: forgotten
    assert tracker.observe([Candidate(p, None, 20, 2)])[0] == []


def test_inbox_scans_printer_folders_and_ignores_partial_files(tmp_path):
    inbox = Inbox(tmp_path / "inbox", tmp_path / "work" / "claimed", ["p1", "p2"], 0.0)
    assert inbox.prepare() is True
    assert inbox.prepare() is False
    (tmp_path / "inbox" / "a.stl").write_bytes(b"x")
    (tmp_path / "inbox" / "p2" / "b.gcode").write_bytes(b"G28\n")
    (tmp_path / "inbox" / "c.stl.part").write_bytes(b"x")
    (tmp_path / "inbox" / ".d.stl").write_bytes(b"x")
    (tmp_path / "inbox" / "other").mkdir()
    (tmp_path / "inbox" / "other" / "e.stl").write_bytes(b"x")
    found = {(c.path.name, c.printer) for c in inbox.scan()}
    assert found == {("a.stl", None), ("b.gcode", "p2")}


def test_two_daemons_never_claim_the_same_file(tmp_path):
    """Two Inbox objects (two daemons) on one folder race for 300 files."""
    root = tmp_path / "inbox"
    a = Inbox(root, tmp_path / "wa" / "claimed", [], 0.0)
    b = Inbox(root, tmp_path / "wb" / "claimed", [], 0.0)
    a.prepare()
    b.prepare()
    for i in range(300):
        (root / f"f{i:03d}.stl").write_bytes(b"%d" % i)
    got: dict[str, list] = {"a": [], "b": []}
    candidates = a.scan()

    def take(inbox, key):
        for cand in candidates:
            claimed = inbox.claim(cand)
            if claimed is not None:
                got[key].append(claimed)

    threads = [threading.Thread(target=take, args=(a, "a")),
               threading.Thread(target=take, args=(b, "b"))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    names = [c.source_name for c in got["a"] + got["b"]]
    assert sorted(names) == sorted(f"f{i:03d}.stl" for i in range(300))   # each exactly once
    for c in got["a"] + got["b"]:
        assert c.work_path.read_bytes() == b"%d" % int(c.source_name[1:4])
    assert list(root.iterdir()) == []


def test_claim_moves_a_symlink_without_following_it(tmp_path):
    outside = tmp_path / "secret.stl"
    outside.write_bytes(b"secret")
    inbox = Inbox(tmp_path / "inbox", tmp_path / "claimed", [], 0.0)
    inbox.prepare()
    os.symlink(outside, tmp_path / "inbox" / "link.stl")
    (cand,) = inbox.scan()
    claimed = inbox.claim(cand)
    assert claimed.is_symlink and claimed.link_target == str(outside)
    assert os.path.islink(claimed.work_path)
    assert outside.read_bytes() == b"secret"


def test_claim_skips_a_file_that_changed_since_the_scan(tmp_path):
    inbox = Inbox(tmp_path / "inbox", tmp_path / "claimed", [], 0.0)
    inbox.prepare()
    f = tmp_path / "inbox" / "a.stl"
    f.write_bytes(b"12")
    (cand,) = inbox.scan()
    f.write_bytes(b"1234")
    assert inbox.claim(cand) is None
    assert f.exists()


# -- config ------------------------------------------------------------------------

def test_daemon_section_and_printers_list(tmp_path):
    profile = tmp_path / "big.yaml"
    profile.write_text("printer:\n  bed_x_mm: 300\n")
    cfg = build_config({"daemon": {"stable_time_s": 0.5, "on_sigterm": "finish"},
                        "printers": [{"name": "mk3", "port": "/dev/ttyACM0", "baud": 250000},
                                     {"name": "big", "profile": str(profile)}]},
                       ["printer.bed_y_mm=200"])
    assert cfg.daemon.stable_time_s == 0.5 and cfg.daemon.on_sigterm == "finish"
    assert [e.name for e in cfg.printer_entries()] == ["mk3", "big"]
    big = printer_config(cfg, cfg.printers[1], ["printer.bed_y_mm=200"])
    assert big.printer.bed_x_mm == 300 and big.printer.bed_y_mm == 200
    assert big.serial.port == "virtual"
    mk3 = printer_config(cfg, cfg.printers[0])
    assert mk3.printer.bed_x_mm == 220 and mk3.serial.baud == 250000
    # no list: one printer from the serial section; an empty list: slice only
    assert [(e.name, e.port) for e in load_config().printer_entries()] == [("printer", "virtual")]
    assert build_config({"printers": []}).printer_entries() == ()


@pytest.mark.parametrize("data, words", [
    ({"daemon": {"stable_time_s": -1}}, "daemon.stable_time_s = -1"),
    ({"daemon": {"watch": "magic"}}, "daemon.watch"),
    ({"daemon": {"inbox_dir": "x"}}, "unknown key daemon.inbox_dir"),
    ({"printers": {"name": "a"}}, "expected a list"),
    ({"printers": [{"port": "virtual"}]}, "printers[0]: missing key name"),
    ({"printers": [{"name": "a/b"}]}, "printers.name = 'a/b'"),
    ({"printers": [{"name": "a"}, {"name": "a"}]}, "used by an earlier printer"),
    ({"printers": [{"name": "a", "speed": 1}]}, "unknown key printers[0].speed"),
])
def test_bad_daemon_config_is_one_line(data, words):
    with pytest.raises(ConfigError) as info:
        build_config(data)
    message = str(info.value)
    assert words in message and "\n" not in message


def test_printer_profile_may_not_hold_daemon_sections(tmp_path):
    profile = tmp_path / "p.yaml"
    profile.write_text("daemon:\n  inbox: elsewhere\n")
    cfg = build_config({"printers": [{"name": "a", "profile": str(profile)}]})
    with pytest.raises(ConfigError, match="belongs in the main profile"):
        printer_config(cfg, cfg.printers[0])


# -- control socket ----------------------------------------------------------------

def test_control_socket_is_private_and_answers_json_lines(tmp_path):
    path = tmp_path / "c.sock"
    seen = []

    def handler(req):
        seen.append(req)
        return {"ok": True, "echo": req.cmd}

    server = ControlServer(path, handler)
    server.start()
    try:
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
        assert request(path, {"cmd": "status"}) == {"ok": True, "echo": "status"}
        assert request(path, {"cmd": "reboot"})["ok"] is False      # unknown command
        assert seen == [Request("status")]
        with pytest.raises(OSError, match="another slicerd is running"):
            ControlServer(path, handler).start()
    finally:
        server.close()
    assert not path.exists()
    with pytest.raises(ControlError, match="no slicerd is running"):
        request(path, {"cmd": "status"})


@pytest.mark.parametrize("given, expected", [
    ({"cmd": "status"}, Request("status")),
    ({"cmd": "cancel", "job": None}, Request("cancel")),          # null: not given
    ({"cmd": "cancel", "job": 12}, Request("cancel", job=12)),
    ({"cmd": "ready", "printer": "mk3"}, Request("ready", printer="mk3")),
    ({"cmd": "move", "job": 3, "position": 1}, Request("move", job=3, position=1)),
    ({"cmd": "cancel", "job": 2 ** 63 - 1}, Request("cancel", job=2 ** 63 - 1)),
    ({"cmd": "cancel", "job": True}, "job True: expected a job id"),     # not job 1
    ({"cmd": "cancel", "job": 2 ** 64}, "job 18446744073709551616: expected a job id, a whole "
                                        "number from 1 to 9223372036854775807"),
    ({"cmd": "cancel", "job": 0}, "job 0: expected a job id"),
    ({"cmd": "cancel", "job": "12"}, "job '12': expected a job id"),
    ({"cmd": "cancel", "job": 1.0}, "job 1.0: expected a job id"),
    ({"cmd": "move", "job": 3, "position": False}, "position False: expected a whole number"),
    ({"cmd": "move", "job": 3}, "move: name the position"),
    ({"cmd": "retry"}, "name the job to retry"),
    ({"cmd": "ready", "printer": ["mk3"]}, "printer ['mk3']: expected a printer's name"),
    ({"cmd": "status", "job": 1}, "status: unknown field 'job'; status takes no fields"),
    ({"cmd": "cancel", "jobs": 1}, "cancel: unknown field 'jobs'; cancel takes job"),
    ({"cmd": True}, "cmd True: expected one of status"),
    ([{"cmd": "status"}], "expected a JSON object"),
])
def test_a_control_request_is_read_once_into_typed_fields(given, expected):
    from daemon.api import RequestError, parse_request

    if isinstance(expected, Request):
        assert parse_request(given) == expected
        return
    with pytest.raises(RequestError) as err:
        parse_request(given)
    assert str(err.value).startswith(expected) and "\n" not in str(err.value)


def test_every_unreadable_control_line_gets_one_error_line_and_the_handler_never_sees_it(
        tmp_path):
    import json
    import socket

    path = tmp_path / "c.sock"
    seen = []
    server = ControlServer(path, lambda req: seen.append(req) or {"ok": True})
    server.start()

    def ask(line: bytes) -> dict:
        with socket.socket(socket.AF_UNIX) as s:
            s.settimeout(10)
            s.connect(str(path))
            s.sendall(line + b"\n")
            data = s.makefile("rb").readline()      # one line, or b"" when closed
        assert data, f"closed with no reply: {line[:40]!r}"
        return json.loads(data)
    try:
        for line, says in ((b"[" * 60000, "nested too deeply"), (b"{" * 30000, "not JSON"),
                           (b'{"cmd": "cancel", "job": 18446744073709551616}', "expected a job id"),
                           (b'{"cmd": "cancel", "job": true}', "job True"),
                           (b"\xff\xfe", "not JSON"), (b"status", "not JSON")):
            reply = ask(line)
            assert reply["ok"] is False and says in reply["error"], (line[:40], reply)
            assert reply["error"].startswith("bad request: ") and "\n" not in reply["error"]
        assert seen == []
        assert ask(b'{"cmd": "status"}') == {"ok": True} and seen == [Request("status")]
    finally:
        server.close()


def test_stale_socket_file_is_replaced(tmp_path):
    import socket
    path = tmp_path / "c.sock"
    s = socket.socket(socket.AF_UNIX)
    s.bind(str(path))
    s.close()                                   # a daemon killed with -9 leaves this
    server = ControlServer(path, lambda r: {"ok": True})
    server.start()
    try:
        assert request(path, {"cmd": "status"}) == {"ok": True}
    finally:
        server.close()


# -- worker --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def worker():
    return Worker(timeout_s=60, memory_mb=4096)


def _request(path, kind="gcode", gcode_path="", config=None, job_id=1):
    return WorkRequest(job_id=job_id, kind=kind, input_path=str(path),
                       display_name=Path(path).name, gcode_path=str(gcode_path), config=config)


def test_gcode_files_are_checked_in_the_child(worker, tmp_path):
    good = tmp_path / "good.gcode"
    good.write_text("; a comment\nG28\nG1 X10 Y10 F3000 ; move\nM104 S0\n\n")
    outcome = worker.run(_request(good))
    assert outcome.status == OK and outcome.result == {"kind": "gcode", "commands": 3, "moves": 1}
    for text, words in [("hello\n", "line 1: 'hello' is not a G-code command"),
                        ("G28\nG1 X" + "1" * 100 + "\n", "line 2"),
                        ("; only comments\n", "no G-code commands"),
                        ("G28\n\0\0\0", "NUL byte")]:
        bad = tmp_path / "bad.gcode"
        bad.write_bytes(text.encode())
        outcome = worker.run(_request(bad))
        assert outcome.status == INPUT, text
        assert words in outcome.reason and outcome.reason.startswith("bad.gcode: ")


def test_model_runs_through_the_pipeline_in_the_child(worker, tmp_path):
    import trimesh
    path = tmp_path / "box.stl"
    trimesh.creation.box((20, 10, 5)).export(path)
    cfg = load_config(None, ["optimizer.iterations=5", "toolpaths.infill_percent=0"])
    out = tmp_path / "box.gcode"
    reports = []
    outcome = worker.run(_request(path, "model", out, cfg), reports.append)
    assert outcome.status == OK, outcome.reason
    assert out.stat().st_size == outcome.result["gcode_bytes"] > 0
    assert abs(outcome.result["mesh_volume_mm3"] - 1000.0) < 1e-6
    # the pipeline's reports cross the child's pipe as they are: every stage, in order
    from gcode.progress import STAGES, StageProgress
    assert all(isinstance(r, StageProgress) for r in reports)
    assert list(dict.fromkeys(r.stage for r in reports)) == list(STAGES)
    assert [r.fraction for r in reports if r.stage == "toolpaths"][-1] == 1.0


def test_bad_model_gives_the_loaders_one_line(worker, tmp_path):
    path = tmp_path / "trunc.stl"
    data = bytearray(84 + 50 * 10)
    data[80:84] = (12).to_bytes(4, "little")
    path.write_bytes(bytes(data))
    outcome = worker.run(_request(path, "model", tmp_path / "x.gcode", load_config()))
    assert outcome.status == INPUT
    assert outcome.reason.startswith("trunc.stl: truncated binary STL")


@pytest.mark.long
def test_time_and_memory_limits_end_the_child_not_the_daemon(tmp_path):
    cfg = load_config(None, ["optimizer.iterations=5"])
    bunny = MODELS / "bunny.stl"
    slow = Worker(timeout_s=0.3, memory_mb=4096).run(
        _request(bunny, "model", tmp_path / "a.gcode", cfg))
    assert slow.status == TIMEOUT and "daemon.job_timeout_s" in slow.reason
    small = Worker(timeout_s=600, memory_mb=300).run(   # memory, not time, ends it (even on a busy machine)
        _request(bunny, "model", tmp_path / "b.gcode", cfg))
    assert small.status == MEMORY and "daemon.job_memory_mb" in small.reason
    assert not (tmp_path / "a.gcode").exists() and not (tmp_path / "b.gcode").exists()


def test_cancel_kills_the_running_child(tmp_path):
    worker = Worker(timeout_s=60, memory_mb=4096)
    cfg = load_config(None, ["optimizer.iterations=5"])
    result = {}
    t = threading.Thread(target=lambda: result.update(o=worker.run(
        _request(MODELS / "bunny.stl", "model", tmp_path / "c.gcode", cfg, job_id=7))))
    t.start()
    import time
    deadline = time.monotonic() + 20
    while not worker._running and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(0.2)
    assert worker.cancel(7)
    t.join(10)
    assert result["o"].status == CANCELLED and result["o"].seconds < 10


# -- logging --------------------------------------------------------------------------

def test_log_lines_for_journald_carry_priorities(monkeypatch, capsys):
    import logging
    from daemon.cli.run import setup_logging

    monkeypatch.setenv("JOURNAL_STREAM", "8:1234")
    setup_logging("info")
    try:
        logging.getLogger("slicerd").warning("job 3 refused: x.stl: empty file")
        logging.getLogger("slicerd").debug("not shown at info")
        try:
            raise RuntimeError("boom")
        except RuntimeError:
            logging.getLogger("slicerd.worker").exception("internal")
    finally:
        logging.getLogger().handlers[:] = []
    err = capsys.readouterr().err
    assert err.startswith("<4>slicerd: job 3 refused: x.stl: empty file\n")
    assert "not shown" not in err
    # a traceback stays one journal entry: continuation lines are indented
    tail = err.split("\n", 1)[1]
    assert tail.startswith("<3>slicerd.worker: internal\n ")
    assert all(line.startswith(" ") for line in tail.splitlines()[1:])


# -- service start-up recovery (in process, slice-only, .gcode jobs) -------------------

def _service(tmp_path):
    from daemon.service import Service
    cfg = build_config({"daemon": {"stable_time_s": 0, "poll_interval_s": 0.2},
                        "printers": []})
    return Service(cfg, base_dir=tmp_path)


def _wait(predicate, timeout_s=20):
    import time
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError("timed out")


def test_start_takes_claimed_files_that_never_became_jobs(tmp_path):
    # as if a daemon was killed between the claim (rename) and recording the job
    holder = tmp_path / "work" / "claimed" / "_shared" / "18f0-1-1"
    holder.mkdir(parents=True)
    (holder / "orphan.gcode").write_text("G28\nG1 X5 Y5 F3000\n")
    service = _service(tmp_path)
    service.start()
    try:
        _wait(lambda: (tmp_path / "done" / "orphan" / "orphan.json").exists())
    finally:
        service.request_stop()
        service.wait()
    assert (tmp_path / "done" / "orphan" / "orphan.gcode").read_text().startswith("G28")
    assert not holder.exists()


def test_start_completes_an_outcome_cut_off_half_way(tmp_path):
    store = JobStore(tmp_path / "work" / "slicerd.db")
    claimed = tmp_path / "work" / "claimed" / "_shared" / "x" / "bad.gcode"
    claimed.parent.mkdir(parents=True)
    claimed.write_text("nonsense\n")
    job = store.add(name="bad", source_name="bad.gcode", kind="gcode", work_path=str(claimed),
                    sha256="0" * 64, size_bytes=9)
    store.transition(job.id, JobState.FAILED, reason="bad.gcode: line 1: not G-code")
    store.close()                     # killed before the outcome folder was made
    service = _service(tmp_path)
    service.start()
    service.request_stop()
    service.wait()
    folder = tmp_path / "failed" / "bad"
    assert (folder / "bad.error.txt").read_text() == "bad.gcode: line 1: not G-code\n"
    assert (folder / "bad.gcode").read_text() == "nonsense\n"
    assert JobStore(tmp_path / "work" / "slicerd.db").get(job.id).outcome_path == str(folder)
