"""The one request path on its own (daemon.commands, daemon.api): every refusal carries its
kind and the control socket's words, every answer is the control socket's reply, and the
reads the HTTP face makes; over the service's parts as the service wires them, no thread
started."""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import pytest
from parts import GCODE
from test_printers import FakeLink

from daemon.api import Answer, ApiError, ErrorKind, Request, RequestError
from daemon.config import build_config
from daemon.job_store import JobState, JobStore
from daemon.service import Service
from daemon.watcher import SHARED, Claimed


@pytest.fixture
def service(tmp_path):
    config = build_config({"daemon": {"stable_time_s": 0, "reprocess_duplicates": True},
                           "printers": [{"name": "vp", "port": "virtual"}]})
    service = Service(config, base_dir=tmp_path)
    p = service.paths
    for folder in (p.work, p.claimed / SHARED, p.jobs, p.done, p.failed, p.inbox):
        folder.mkdir(parents=True, exist_ok=True)
    service.assemble(JobStore(p.db), worker=None)
    service.seen = []
    service.events.listeners.append(lambda kind, fields: service.seen.append(
        (kind, fields["job_id"])))
    yield service
    service.store.close()


def take(service, name: str, text: str = GCODE, **fields):
    """A file claimed into the shared inbox and taken (a queued job)."""
    holder = service.paths.claimed / SHARED / f"h-{name}"
    holder.mkdir(parents=True)
    path = holder / name
    path.write_text(text)
    return service.intake.take(Claimed(source_name=name, printer=None, work_path=path,
                                       is_symlink=False, link_target=None,
                                       size_bytes=len(text), **fields))


def refusal(service, request: Request) -> tuple[ErrorKind, dict]:
    with pytest.raises(ApiError) as err:
        service.commands.handle(request)
    assert service.commands.reply(request) == err.value.as_dict()
    return err.value.kind, err.value.as_dict()


def test_every_refusal_carries_its_kind_and_the_control_socket_s_words(service):
    store = service.store
    queued = take(service, "q.gcode")
    done = store.transition(take(service, "d.gcode").id, JobState.DONE)
    gone = store.transition(take(service, "g.gcode").id, JobState.FAILED, reason="g: no")
    Path(gone.work_path).unlink()
    cases = [
        (Request("cancel", job=99), ErrorKind.NOT_FOUND, "no job 99"),
        (Request("cancel", job=done.id), ErrorKind.CONFLICT,
         f"job {done.id} is done; nothing to cancel"),
        (Request("cancel"), ErrorKind.BAD_INPUT,
         "name the job to cancel (slicerd status lists them)"),
        (Request("ready", printer="nope"), ErrorKind.NOT_FOUND, "no printer 'nope'; printers: vp"),
        (Request("pause", job=queued.id), ErrorKind.CONFLICT,
         f"job {queued.id} is queued, not printing; only a print can be paused"),
        (Request("move", job=done.id, position=1), ErrorKind.CONFLICT,
         f"job {done.id} is done; only jobs not yet printing (queued, optimizing, slicing, "
         f"ready) can be moved"),
        (Request("retry", job=queued.id), ErrorKind.CONFLICT,
         f"job {queued.id} is queued; only failed, cancelled or interrupted jobs can be "
         f"retried"),
        (Request("retry", job=gone.id), ErrorKind.REFUSED,
         f"job {gone.id}: its file g.gcode is no longer in {gone.work_path}; drop it again"),
        (Request("bogus"), ErrorKind.BAD_INPUT, "unknown command 'bogus'"),
    ]
    for request, kind, message in cases:
        assert refusal(service, request) == (kind, {"ok": False, "error": message}), request


def test_nothing_to_cancel_is_a_conflict(service):
    assert refusal(service, Request("cancel")) == (
        ErrorKind.CONFLICT, {"ok": False, "error": "nothing to cancel"})


def test_answers_are_the_control_socket_s_replies(service):
    reply = service.commands.reply
    first, second = take(service, "a.gcode"), take(service, "b.gcode")
    assert reply(Request("move", job=second.id, position=1)) == {
        "ok": True, "message": f"job {second.id} is now at queue position 1"}
    assert [row["id"] for row in reply(Request("queue"))["queue"]] == [second.id, first.id]
    assert reply(Request("cancel", job=first.id)) == {"ok": True,
                                                      "message": f"cancelled job {first.id}"}
    assert service.seen[-1] == ("cancelled", first.id)
    retried = reply(Request("retry", job=first.id))
    new = service.store.list()[-1]
    assert retried == {"ok": True, "message": f"job {first.id} queued again as job {new.id}",
                       "job": new.id}
    assert new.retry_of == first.id and service.seen[-1] == ("queued", new.id)
    status = reply(Request("status"))
    assert list(status) == ["ok", "status"] and status["ok"] is True
    assert list(status["status"]) == ["pid", "started_at", "stopping", "inbox", "watch",
                                      "printers", "queue", "recent", "counts"]
    assert [p["name"] for p in status["status"]["printers"]] == ["vp"]
    assert {j["id"] for j in status["status"]["queue"]} == {second.id, new.id}
    json.dumps(status)          # the socket sends it as it is


def test_pause_and_resume_reach_the_printers(service):
    slot = service.printers[0]
    slot.link = FakeLink()
    assert service.commands.reply(Request("pause")) == {"ok": True, "message": "paused vp"}
    assert slot.paused and slot.link.calls == ["pause"]
    assert service.commands.reply(Request("resume")) == {"ok": True, "message": "resumed vp"}
    assert not slot.paused


def test_ready_opens_the_gate_and_releases_one_held_job(service):
    reply = service.commands.reply
    slot = service.printers[0]
    assert reply(Request("ready")) == {"ok": True,
                                       "message": "no printer is waiting for bed clear"}
    assert reply(Request("ready", printer="vp")) == {
        "ok": True, "message": "printer vp was not waiting for bed clear"}
    held = take(service, "h.gcode")
    service.store.transition(held.id, JobState.READY, printer="vp",
                             options_json='{"hold": true}')
    slot.bed_wait = {"job": 1, "since": 0.0, "note": ""}
    assert reply(Request("ready")) == {
        "ok": True,
        "message": f"printer vp: bed clear; the next job may start (job {held.id} released)"}
    assert slot.bed_wait is None and service.store.get(held.id).options == {}
    slot.job_id = held.id
    assert reply(Request("ready", printer="vp")) == {
        "ok": False, "error": f"printer vp is printing job {held.id}; say ready once that "
                              f"print has ended and its bed is clear"}


def test_the_reads_the_http_face_makes(service):
    api = service.commands
    job = take(service, "part.gcode")
    assert api.job(job.id) == job
    with pytest.raises(ApiError) as err:
        api.job(99)
    assert (err.value.kind, str(err.value)) == (ErrorKind.NOT_FOUND, "no job 99")
    with pytest.raises(ApiError) as err:
        api.printer("nope")
    assert err.value.kind == ErrorKind.NOT_FOUND
    assert api.printer("vp")["name"] == "vp"
    assert api.folders() == {"vp": ("default", "fine", "paper")}     # the shipped profiles
    assert api.jobs([JobState.QUEUED]) == [job] and api.recent(5) == [job]
    assert [state for _, state, _ in api.events(job.id)] == ["queued"]
    with api.open_gcode(job) as fh:
        assert fh.read().decode() == GCODE
    with api.open_model(job) as fh:         # the file as dropped
        assert fh.read().decode() == GCODE
    (service.paths.inbox / "waiting.stl").write_text("solid\n")
    assert api.in_inbox("waiting.stl")
    for outside in ("../work/slicerd.db", "/etc/passwd", "missing.stl"):
        assert not api.in_inbox(outside), outside
    assert (api.work, api.inbox, api.claimed) == (service.paths.work, service.paths.inbox,
                                                  service.paths.claimed)
    heard = []
    api.add_listener(lambda kind, fields: heard.append(kind))
    service.commands.reply(Request("cancel", job=job.id))
    assert heard == ["cancelled"]
    cancelled = service.store.get(job.id)
    kept = Path(cancelled.outcome_path) / "part.gcode"
    with api.open_model(cancelled) as fh:       # now from its outcome folder
        assert fh.read().decode() == GCODE
    kept.unlink()
    with pytest.raises(ApiError) as err:
        api.open_model(cancelled)
    assert (err.value.kind, str(err.value)) == (
        ErrorKind.NOT_FOUND, f"job {job.id}: its model part.gcode is no longer kept")


def test_answer_and_refusal_records():
    assert Answer("done").as_dict() == {"ok": True, "message": "done"}
    assert Answer("again", job=4).as_dict() == {"ok": True, "message": "again", "job": 4}
    assert Answer(queue=[]).as_dict() == {"ok": True, "queue": []}
    assert Answer(status={"pid": 1}).as_dict() == {"ok": True, "status": {"pid": 1}}
    error = RequestError("job true: expected a job id")
    assert error.kind == ErrorKind.BAD_INPUT and isinstance(error, ValueError)
    assert error.as_dict() == {"ok": False, "error": "job true: expected a job id"}
    assert [k.value for k in ErrorKind] == ["bad input", "not found", "conflict", "refused"]


def test_a_job_being_sliced_shows_its_stage_in_status_the_queue_and_its_printer(
        service, monkeypatch, capsys):
    """Issue 32: ``slicerd status``, the JSON API's status and queue, and the printer
    the job is sliced for carry the pipeline's last report; before, only the state."""
    from daemon.cli import main
    from daemon.cli import run as cli_run
    from gcode.progress import StageProgress

    job = take(service, "cube.stl", "solid cube\nendsolid cube\n")
    service.store.transition(job.id, JobState.OPTIMIZING, printer="vp")
    service.store.transition(job.id, JobState.SLICING)
    slicing = service.slicing
    slicing.job_id, slicing.stage = job.id, JobState.SLICING
    slicing.progress = StageProgress("toolpaths", 0.43, 0.5, 2.0, 9.0)
    slicing.progress_at = time.monotonic()
    status = service.commands.status()
    item = next(i for i in status["queue"] if i["id"] == job.id)
    report = item["slicing_progress"]
    assert (report["stage"], report["fraction"], report["job"], report["file"],
            report["printer"]) == ("toolpaths", 0.43, job.id, "cube.stl", "vp")
    assert 2.0 <= report["elapsed_s"] < 3.0 and 8.0 < report["eta_s"] <= 9.0
    assert status["printers"][0]["slicing"] == report
    row = next(r for r in service.commands.queue() if r["id"] == job.id)
    assert row["slicing_progress"]["stage"] == "toolpaths"
    # slicerd status, as the control socket would answer it
    monkeypatch.setattr(cli_run, "request", lambda path, message: {"ok": True,
                                                                  "status": status})
    assert main(["status"]) == 0
    out = capsys.readouterr().out
    assert f"slicing job {job.id}: toolpaths 43 %, 0:09 left" in out
    assert re.search(rf"{job.id}\s+slicing\s+vp\s+cube.stl\s+toolpaths 43 %, 0:09 left", out)
    slicing.job_id = slicing.progress = None
    assert service.commands.status()["printers"][0]["slicing"] is None
