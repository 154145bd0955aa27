"""The farm's job store on a real PostgreSQL: the schema, atomic claims, files
checked by SHA-256, a silent host's jobs, and the server going away."""

from __future__ import annotations

import hashlib
import logging
import threading
import time

import psycopg
import pytest

from daemon.job_store import FileUnavailable

from daemon.farm_store import SCHEMA_VERSION, FarmStore, FileUnavailable
from daemon.job_store import JobState, TransitionError


def _store(url, host, tmp_path) -> FarmStore:
    return FarmStore(url, host, tmp_path / host / "farm-files")


def _add(store, tmp_path, n, **kw):
    path = tmp_path / f"job{n}.gcode"
    path.write_text(f"G1 X{n}\nM117 job {n}\n")
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    return store.add(name=f"job{n}", source_name=path.name, kind="gcode",
                     work_path=str(path), sha256=digest, size_bytes=path.stat().st_size, **kw)


def test_schema_is_created_once_and_versioned(farm_db, tmp_path):
    a = _store(farm_db, "a", tmp_path)
    assert a.migrate() == SCHEMA_VERSION            # already there: nothing to do
    b = _store(farm_db, "b", tmp_path)
    with psycopg.connect(farm_db) as conn:
        assert conn.execute("SELECT version FROM schema_version").fetchall() == [(SCHEMA_VERSION,)]
    job = _add(a, tmp_path, 1)
    assert b.get(job.id).state == JobState.QUEUED and b.get(job.id).host == "a"
    # the one life cycle (daemon.job_store's table) holds here too
    with pytest.raises(TransitionError):
        b.transition(job.id, JobState.PRINTING)
    b.transition(job.id, JobState.CANCELLED, reason="x\ny")
    assert [e[1] for e in a.events(job.id)] == ["queued", "cancelled"]
    assert a.get(job.id).reason == "x y" and a.get(job.id).finished_at is not None
    # one queue for the farm: priorities and moves as on one host
    first, second = _add(a, tmp_path, 2), _add(b, tmp_path, 3)
    urgent = _add(b, tmp_path, 4, priority=5)
    assert [j.id for j in a.queue()] == [urgent.id, first.id, second.id]
    assert b.move(second.id, 1) == 1
    assert [j.id for j in a.queue()] == [second.id, urgent.id, first.id]
    a.set_bed_waiting("a1", first.id, "job 2 printed on it")
    a.set_bed_waiting("a1", second.id, "job 3 printed on it")
    assert b.beds_waiting()["a1"]["job"] == second.id and b.clear_bed("a1")


def test_two_hosts_never_claim_one_job(farm_db, tmp_path):
    stores = [_store(farm_db, h, tmp_path) for h in ("a", "b", "c")]
    ids = {_add(stores[0], tmp_path, n).id for n in range(60)}
    taken: dict[str, list[int]] = {s.host: [] for s in stores}
    start = threading.Barrier(len(stores))

    def claim(store):
        start.wait()
        while (job := store.claim(["p"])) is not None:
            taken[store.host].append(job.id)
            store.transition(job.id, JobState.READY, expect=[JobState.QUEUED], printer="p")

    threads = [threading.Thread(target=claim, args=(s,)) for s in stores]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    every = [i for got in taken.values() for i in got]
    assert sorted(every) == sorted(ids)             # each job once, none twice
    assert sum(1 for got in taken.values() if got) >= 2, taken
    for store in stores:
        for job_id in taken[store.host]:
            assert stores[0].get(job_id).claimed_by == store.host


def test_a_pinned_job_waits_for_its_printers_host(farm_db, tmp_path):
    a, b = _store(farm_db, "a", tmp_path), _store(farm_db, "b", tmp_path)
    pinned = _add(a, tmp_path, 1, inbox_printer="a1")
    assert b.claim(["b1", "b2"]) is None
    assert a.claim(["a1"]).id == pinned.id


def test_files_are_read_from_the_store_and_checked(farm_db, tmp_path):
    a, b = _store(farm_db, "a", tmp_path), _store(farm_db, "b", tmp_path)
    job = _add(a, tmp_path, 7)
    assert a.local_file(job, "source") == job.work_path       # its own host's file
    copy = b.local_file(job, "source")
    assert copy != job.work_path and open(copy).read() == "G1 X7\nM117 job 7\n"
    # a copy changed on disk is read again; a store copy that fails its hash is refused
    open(copy, "w").write("G1 X0\n")
    assert open(b.local_file(job, "source")).read() == "G1 X7\nM117 job 7\n"
    with psycopg.connect(farm_db) as conn:
        conn.execute("UPDATE files SET data = %s", (b"M112\n",))
    (tmp_path / "b" / "farm-files").joinpath(f"{job.sha256}.gcode").unlink()
    with pytest.raises(FileUnavailable, match="does not match its SHA-256"):
        b.local_file(job, "source")
    # a model's sliced G-code goes into the store when the job is made ready
    sliced = tmp_path / "sliced.gcode"
    sliced.write_text("G28\nG1 X1\n")
    b.claim(["b1"])
    ready = b.transition(job.id, JobState.READY, gcode_path=str(sliced), printer="b1")
    assert ready.gcode_sha256 == hashlib.sha256(sliced.read_bytes()).hexdigest()
    c = _store(farm_db, "c", tmp_path)
    assert open(c.local_file(ready, "gcode")).read() == "G28\nG1 X1\n"


def test_a_silent_host_has_its_prints_interrupted_and_its_jobs_released(farm_db, tmp_path):
    a, b = _store(farm_db, "a", tmp_path), _store(farm_db, "b", tmp_path)
    a.register([{"name": "a1", "state": "idle"}])
    b.register([{"name": "b1", "state": "idle"}])
    printing, ready, unclaimed = (_add(a, tmp_path, n) for n in range(3))
    for job in (printing, ready):
        assert a.claim(["a1"]).id == job.id
        a.transition(job.id, JobState.READY, printer="a1")
    a.transition(printing.id, JobState.PRINTING)
    b.connected_at -= 10                    # b has been beating long enough to judge
    assert b.reap(timeout_s=0.5) == []      # a beat just now
    time.sleep(0.7)
    b.beat([{"name": "b1", "state": "idle"}])
    changed = {job.id: (job.state, old) for job, old in b.reap(timeout_s=0.5)}
    assert changed == {printing.id: (JobState.INTERRUPTED, JobState.PRINTING),
                       ready.id: (JobState.QUEUED, JobState.READY)}
    assert "stopped heart-beating" in b.get(printing.id).reason
    assert b.reap(timeout_s=0.5) == []      # once
    assert [b.claim(["b1"]).id, b.claim(["b1"]).id] == [ready.id, unclaimed.id]
    farm = b.farm()
    assert {(p["name"], p["host"], p["state"]) for p in farm["printers"]} == {
        ("a1", "a", "host down"), ("b1", "b", "idle")}
    # a host that comes back beats again; its interrupted print stays interrupted
    a.register([{"name": "a1", "state": "idle"}])
    assert a.recover() == [] and a.get(printing.id).state == JobState.INTERRUPTED


def test_a_restarted_host_releases_what_it_had_claimed(farm_db, tmp_path):
    a, b = _store(farm_db, "a", tmp_path), _store(farm_db, "b", tmp_path)
    claimed, slicing = _add(a, tmp_path, 1, ), _add(a, tmp_path, 2)
    a.claim(["a1"])                         # a kill -9 right after the claim
    a.claim(["a1"])
    a.transition(slicing.id, JobState.OPTIMIZING, printer="a1")      # ... or while slicing
    assert b.claim(["b1"]) is None
    a2 = _store(farm_db, "a", tmp_path)     # the host started again
    assert [(j.id, old) for j, old in a2.recover()] == [(slicing.id, JobState.OPTIMIZING)]
    assert sorted([b.claim(["b1"]).id, b.claim(["b1"]).id]) == [claimed.id, slicing.id]


def test_a_printer_name_is_the_farms(farm_db, tmp_path):
    from daemon.farm_store import FarmError

    a, b = _store(farm_db, "a", tmp_path), _store(farm_db, "b", tmp_path)
    a.register([{"name": "mk4", "state": "idle"}])
    with pytest.raises(FarmError, match="host 'a' of the farm has a printer of that name"):
        b.register([{"name": "mk4", "state": "idle"}])


def test_the_server_going_away_refuses_claims_and_the_store_reconnects(postgres, tmp_path,
                                                                       caplog):
    caplog.set_level(logging.INFO, "slicerd")
    url = postgres.new_database()
    a = _store(url, "a", tmp_path)
    job = _add(a, tmp_path, 1)
    postgres.stop()
    try:
        assert a.claim(["a1"]) is None          # refused at once, not waited for
        done = []
        waiting = threading.Thread(target=lambda: done.append(a.get(job.id)))
        waiting.start()                         # a read waits for the server
        time.sleep(1.5)
        assert not done
    finally:
        postgres.start()
    waiting.join(30)
    assert done and done[0].id == job.id
    assert a.claim(["a1"]).id == job.id
    lines = [r.getMessage() for r in caplog.records if "unreachable" in r.getMessage()]
    assert len(lines) == 1 and "no new claims until it is back" in lines[0]
    assert any("reachable again" in r.getMessage() for r in caplog.records)


def test_a_host_that_stops_hands_its_waiting_jobs_back(farm_db, tmp_path):
    a, b = _store(farm_db, "a", tmp_path), _store(farm_db, "b", tmp_path)
    a.register([{"name": "a1", "state": "idle"}])
    ready, printing = _add(a, tmp_path, 1), _add(a, tmp_path, 2)
    for job in (ready, printing):
        a.claim(["a1"])
        a.transition(job.id, JobState.READY, printer="a1")
    a.transition(printing.id, JobState.PRINTING)
    assert [j.id for j in a.leave()] == [ready.id]
    assert b.claim(["b1"]).id == ready.id               # at once, not after a timeout
    assert b.get(printing.id).state == JobState.PRINTING     # its own stop path ends it
    assert {(p["name"], p["state"]) for p in b.farm()["printers"]} == {("a1", "host stopped")}
    assert [h["alive"] for h in b.farm()["hosts"]] == [False]
