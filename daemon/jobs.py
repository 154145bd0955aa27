"""The job store: every job and its state in SQLite (WAL), surviving crashes.

A job is one claimed inbox file. Its life::

    queued -> optimizing -> slicing -> ready -> printing -> done
       \\            \\          \\         \\          \\-> interrupted | cancelled | failed
        `------------`----------`---------`-> failed | cancelled

``.gcode`` files skip straight from ``queued`` to ``ready``; with no printer a
job is ``done`` once sliced. Every change is one transaction that updates the
job row and appends an ``events`` row (timestamp, state, note), so the history
of a job is kept with its timestamps, printer and reason.

Restart recovery (:meth:`JobStore.recover`): work cut off before printing is
queued again (``attempts`` counts the starts); a job cut off while
``printing`` becomes ``interrupted`` and is never restarted by itself, because
a half-printed part is on the bed.

The store is used from several threads of one daemon (one connection, one
lock); ``slicerd status`` may read it from another process while the daemon
runs (WAL readers do not block the writer).
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

QUEUED = "queued"
OPTIMIZING = "optimizing"
SLICING = "slicing"
READY = "ready"
PRINTING = "printing"
DONE = "done"
FAILED = "failed"
INTERRUPTED = "interrupted"
CANCELLED = "cancelled"

STATES = (QUEUED, OPTIMIZING, SLICING, READY, PRINTING, DONE, FAILED, INTERRUPTED, CANCELLED)
TERMINAL = frozenset({DONE, FAILED, INTERRUPTED, CANCELLED})
ACTIVE = frozenset(STATES) - TERMINAL
# Before printing: safe to start again from the claimed file after a crash.
RESTARTABLE = frozenset({QUEUED, OPTIMIZING, SLICING, READY})

_ALLOWED = {
    QUEUED: {OPTIMIZING, READY, DONE, FAILED, CANCELLED},
    OPTIMIZING: {SLICING, READY, QUEUED, FAILED, CANCELLED, DONE},
    SLICING: {READY, QUEUED, FAILED, CANCELLED, DONE},
    READY: {PRINTING, QUEUED, FAILED, CANCELLED, DONE},
    PRINTING: {DONE, FAILED, INTERRUPTED, CANCELLED},
    DONE: set(), FAILED: set(), INTERRUPTED: set(), CANCELLED: set(),
}

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id            INTEGER PRIMARY KEY AUTOINCREMENT,
    name          TEXT NOT NULL,            -- outcome name (file stem)
    source_name   TEXT NOT NULL,            -- file name as dropped
    kind          TEXT NOT NULL,            -- 'model' or 'gcode'
    inbox_printer TEXT,                     -- subfolder it was dropped in; NULL = shared inbox
    printer       TEXT,                     -- printer that took it
    work_path     TEXT NOT NULL,            -- the claimed file
    sha256        TEXT NOT NULL,
    size_bytes    INTEGER NOT NULL,
    state         TEXT NOT NULL,
    reason        TEXT,                     -- one line, for failed/interrupted/cancelled
    outcome_path  TEXT,                     -- done/NAME or failed/NAME
    gcode_path    TEXT,                     -- G-code to print (work folder) once ready
    attempts      INTEGER NOT NULL DEFAULT 0,
    result_json   TEXT,                     -- the slicing result record (JSON)
    print_json    TEXT,                     -- the print result (JSON)
    created_at    REAL NOT NULL,
    updated_at    REAL NOT NULL,
    finished_at   REAL
);
CREATE INDEX IF NOT EXISTS jobs_state ON jobs(state);
CREATE INDEX IF NOT EXISTS jobs_sha ON jobs(sha256);
CREATE TABLE IF NOT EXISTS events (
    job_id  INTEGER NOT NULL REFERENCES jobs(id),
    at      REAL NOT NULL,
    state   TEXT NOT NULL,
    note    TEXT
);
CREATE INDEX IF NOT EXISTS events_job ON events(job_id);
"""


class TransitionError(RuntimeError):
    """A state change the life cycle does not allow (a bug, not a user error)."""


@dataclass(frozen=True)
class Job:
    id: int
    name: str
    source_name: str
    kind: str
    inbox_printer: str | None
    printer: str | None
    work_path: str
    sha256: str
    size_bytes: int
    state: str
    reason: str | None
    outcome_path: str | None
    gcode_path: str | None
    attempts: int
    result_json: str | None
    print_json: str | None
    created_at: float
    updated_at: float
    finished_at: float | None

    @property
    def result(self) -> dict | None:
        return json.loads(self.result_json) if self.result_json else None

    @property
    def print_result(self) -> dict | None:
        return json.loads(self.print_json) if self.print_json else None

    def summary(self) -> dict[str, Any]:
        return {"id": self.id, "name": self.name, "file": self.source_name, "kind": self.kind,
                "state": self.state, "printer": self.printer or self.inbox_printer,
                "reason": self.reason, "outcome": self.outcome_path, "attempts": self.attempts,
                "created_at": self.created_at, "updated_at": self.updated_at,
                "finished_at": self.finished_at}


_COLUMNS = tuple(Job.__dataclass_fields__)


class JobStore:
    """SQLite job store (WAL journal, synchronous=FULL: a committed state change
    survives a kill -9 or a power cut)."""

    def __init__(self, path: str | Path, *, readonly: bool = False):
        self.path = Path(path)
        self._lock = threading.RLock()
        if readonly:
            uri = f"file:{self.path}?mode=ro"
            self._db = sqlite3.connect(uri, uri=True, check_same_thread=False, timeout=10)
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._db = sqlite3.connect(str(self.path), check_same_thread=False, timeout=30,
                                       isolation_level=None)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.executescript(_SCHEMA)
        self._db.row_factory = sqlite3.Row

    def close(self) -> None:
        with self._lock:
            self._db.close()

    # -- writing ---------------------------------------------------------------

    def _tx(self):
        store = self

        class _Tx:
            def __enter__(self):
                store._lock.acquire()
                store._db.execute("BEGIN IMMEDIATE")
                return store._db

            def __exit__(self, exc_type, exc, tb):
                try:
                    store._db.execute("ROLLBACK" if exc_type else "COMMIT")
                finally:
                    store._lock.release()
                return False

        return _Tx()

    def add(self, *, name: str, source_name: str, kind: str, work_path: str, sha256: str,
            size_bytes: int, inbox_printer: str | None = None, state: str = QUEUED,
            reason: str | None = None) -> Job:
        if state not in (QUEUED, FAILED):
            raise TransitionError(f"a new job starts queued or failed, not {state}")
        now = time.time()
        with self._tx() as db:
            cur = db.execute(
                "INSERT INTO jobs (name, source_name, kind, inbox_printer, work_path, sha256, "
                "size_bytes, state, reason, created_at, updated_at, finished_at) "
                "VALUES (?,?,?,?,?,?,?,?,?,?,?,?)",
                (name, source_name, kind, inbox_printer, work_path, sha256, size_bytes, state,
                 reason, now, now, now if state in TERMINAL else None))
            job_id = int(cur.lastrowid)
            db.execute("INSERT INTO events (job_id, at, state, note) VALUES (?,?,?,?)",
                       (job_id, now, state, reason))
        return self.get(job_id)

    def transition(self, job_id: int, state: str, *, expect: Iterable[str] | None = None,
                   note: str | None = None, **fields: Any) -> Job:
        """Move a job to ``state`` (checked against the life cycle and, when
        given, ``expect``), updating ``fields`` in the same transaction."""
        if state not in STATES:
            raise TransitionError(f"unknown state {state!r}")
        bad = set(fields) - {"reason", "printer", "outcome_path", "gcode_path", "result_json",
                             "print_json", "attempts", "work_path"}
        if bad:
            raise TransitionError(f"cannot set {sorted(bad)}")
        now = time.time()
        with self._tx() as db:
            row = db.execute("SELECT state FROM jobs WHERE id = ?", (job_id,)).fetchone()
            if row is None:
                raise TransitionError(f"no job {job_id}")
            current = row[0]
            if expect is not None and current not in set(expect):
                raise TransitionError(f"job {job_id} is {current}, expected one of "
                                      f"{sorted(expect)}")
            if state != current and state not in _ALLOWED[current]:
                raise TransitionError(f"job {job_id}: {current} -> {state} is not allowed")
            fields = dict(fields)
            if "reason" in fields and fields["reason"] is not None:
                fields["reason"] = one_line(fields["reason"])
            sets = ", ".join(f"{k} = ?" for k in fields)
            values = list(fields.values())
            sql = "UPDATE jobs SET state = ?, updated_at = ?"
            if state in TERMINAL:
                sql += ", finished_at = ?"
                values = [now] + values
            if sets:
                sql += ", " + sets
            db.execute(sql + " WHERE id = ?", [state, now, *values, job_id])
            db.execute("INSERT INTO events (job_id, at, state, note) VALUES (?,?,?,?)",
                       (job_id, now, state, one_line(note or fields.get("reason") or "") or None))
        return self.get(job_id)

    def update(self, job_id: int, **fields: Any) -> Job:
        """Change fields without a state change."""
        job = self.get(job_id)
        return self.transition(job_id, job.state, expect=[job.state], **fields)

    def recover(self) -> list[tuple[Job, str]]:
        """After a crash or kill: restartable work back to ``queued``, prints
        cut off to ``interrupted``. Returns ``(job, old_state)`` pairs."""
        changed = []
        for job in self.list(states=ACTIVE):
            if job.state == PRINTING:
                new = self.transition(
                    job.id, INTERRUPTED, expect=[PRINTING],
                    reason="print interrupted: the daemon stopped while printing; not restarted "
                           "(a half-printed part may be on the bed)")
            elif job.state in (OPTIMIZING, SLICING) or (
                    job.state == READY and job.kind == "model"
                    and not (job.gcode_path and Path(job.gcode_path).is_file())):
                new = self.transition(job.id, QUEUED, expect=[job.state], gcode_path=None,
                                      note=f"restarted after the daemon stopped during "
                                           f"{job.state}")
            else:
                continue
            changed.append((new, job.state))
        return changed

    # -- reading ---------------------------------------------------------------

    def _job(self, row: sqlite3.Row | None) -> Job | None:
        return None if row is None else Job(**{k: row[k] for k in _COLUMNS})

    def get(self, job_id: int) -> Job:
        with self._lock:
            row = self._db.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
        job = self._job(row)
        if job is None:
            raise KeyError(job_id)
        return job

    def list(self, states: Iterable[str] | None = None, limit: int | None = None) -> list[Job]:
        sql, args = "SELECT * FROM jobs", []
        if states is not None:
            states = list(states)
            sql += f" WHERE state IN ({','.join('?' * len(states))})"
            args += states
        sql += " ORDER BY id"
        if limit is not None:
            sql += " LIMIT ?"
            args.append(int(limit))
        with self._lock:
            rows = self._db.execute(sql, args).fetchall()
        return [self._job(r) for r in rows]

    def recent(self, limit: int = 20) -> list[Job]:
        with self._lock:
            rows = self._db.execute("SELECT * FROM jobs ORDER BY id DESC LIMIT ?",
                                    (limit,)).fetchall()
        return [self._job(r) for r in rows]

    def find_duplicate(self, sha256: str, exclude_id: int | None = None) -> Job | None:
        """An earlier job with this content that is done or still active."""
        with self._lock:
            row = self._db.execute(
                f"SELECT * FROM jobs WHERE sha256 = ? AND id != ? AND state IN "
                f"({','.join('?' * (len(ACTIVE) + 1))}) ORDER BY id LIMIT 1",
                (sha256, -1 if exclude_id is None else exclude_id, DONE, *sorted(ACTIVE))
            ).fetchone()
        return self._job(row)

    def events(self, job_id: int) -> list[tuple[float, str, str | None]]:
        with self._lock:
            rows = self._db.execute("SELECT at, state, note FROM events WHERE job_id = ? "
                                    "ORDER BY rowid", (job_id,)).fetchall()
        return [(r[0], r[1], r[2]) for r in rows]

    def counts(self) -> dict[str, int]:
        with self._lock:
            rows = self._db.execute("SELECT state, COUNT(*) FROM jobs GROUP BY state").fetchall()
        return {r[0]: r[1] for r in rows}


def one_line(text: str, limit: int = 500) -> str:
    """Collapse whitespace so a reason is one line."""
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."
