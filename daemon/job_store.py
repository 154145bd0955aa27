"""The job store: every job and its state in SQLite (WAL), surviving crashes.

A job is one claimed inbox file. Its life::

    queued -> optimizing -> slicing -> ready -> printing -> done
       \\            \\          \\         \\          \\-> interrupted | cancelled | failed
        `------------`----------`---------`-> failed | cancelled

``.gcode`` files skip straight from ``queued`` to ``ready``; with no printer a
job is ``done`` once sliced. Every change is one transaction that updates the
job row and appends an ``events`` row (timestamp, state, note), so the history
of a job is kept with its timestamps, printer and reason.

An ended job whose outcome folder could not be written keeps the state it
ended in and a ``delivery_error`` (one line) until the service has put it in
place; meanwhile it shows as ``delivering`` (:attr:`Job.shown_state`).

Restart recovery (:meth:`JobStore.recover`): work cut off before printing is
queued again (``attempts`` counts the starts); a job cut off while
``printing`` becomes ``interrupted`` and is never restarted by itself, because
a half-printed part is on the bed.

The queue: jobs not yet printing (:data:`WAITING`) are ordered by
``queue_pos``; a new job goes after every waiting job of its priority or
higher (:meth:`JobStore.add`), :meth:`JobStore.move` puts one anywhere.
The ``beds`` table holds the printers waiting for their bed to be cleared
(:meth:`JobStore.set_bed_waiting`), so that survives a restart too. Columns
added since the first release are added to an older store when it is opened.

The store is used from several threads of one daemon (one connection, one
lock); ``slicerd status`` may read it from another process while the daemon
runs (WAL readers do not block the writer).

Its SQL is written once: :mod:`daemon.farm_store` runs the same store (the
same queries, life cycle and queue rules) on PostgreSQL for a farm of hosts
(``daemon.store``), through the hooks ``_write``, ``_read`` and the few
class attributes where the two databases differ.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any, Callable, Iterable

from daemon.api import ApiError, ErrorKind
from gcode.errors import safe_text

class JobState(StrEnum):
    """A job's stored state (its life cycle above). A member is its word: it
    compares equal to the string, and is stored, logged and sent as it."""

    QUEUED = "queued"
    OPTIMIZING = "optimizing"
    SLICING = "slicing"
    READY = "ready"
    PRINTING = "printing"
    DONE = "done"
    FAILED = "failed"
    INTERRUPTED = "interrupted"
    CANCELLED = "cancelled"


# not a stored state: an ended job whose outcome is not in place yet shows as
# this (its state is the one it ended in; ``delivery_error`` says why)
DELIVERING = "delivering"

TERMINAL = frozenset({JobState.DONE, JobState.FAILED, JobState.INTERRUPTED, JobState.CANCELLED})
ACTIVE = frozenset(JobState) - TERMINAL
# jobs not yet printing: the part of the queue that ``slicerd queue move`` orders
WAITING = (JobState.QUEUED, JobState.OPTIMIZING, JobState.SLICING, JobState.READY)

_S = JobState
_ALLOWED = {
    _S.QUEUED: {_S.OPTIMIZING, _S.READY, _S.DONE, _S.FAILED, _S.CANCELLED},
    _S.OPTIMIZING: {_S.SLICING, _S.READY, _S.QUEUED, _S.FAILED, _S.CANCELLED, _S.DONE},
    _S.SLICING: {_S.READY, _S.QUEUED, _S.FAILED, _S.CANCELLED, _S.DONE},
    _S.READY: {_S.PRINTING, _S.QUEUED, _S.FAILED, _S.CANCELLED, _S.DONE},
    _S.PRINTING: {_S.DONE, _S.FAILED, _S.INTERRUPTED, _S.CANCELLED},
    _S.DONE: set(), _S.FAILED: set(), _S.INTERRUPTED: set(), _S.CANCELLED: set(),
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
    finished_at   REAL,
    profile       TEXT,                     -- folder profile (inbox/<printer>/<profile>/)
    options_json  TEXT,                     -- the sidecar's options (JSON), see daemon.sidecar
    priority      INTEGER NOT NULL DEFAULT 0,
    queue_pos     REAL,                     -- order in the queue (lower first)
    parent_id     INTEGER,                  -- copies: the job whose G-code they print
    copy_index    INTEGER,                  -- copies: 1..copies
    copies        INTEGER,
    retry_of      INTEGER,                  -- slicerd retry: the job this one repeats
    delivery_error TEXT                     -- why its outcome is not in place yet (retried)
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
CREATE TABLE IF NOT EXISTS beds (
    printer TEXT PRIMARY KEY,               -- a printer waiting for its bed to be cleared
    job_id  INTEGER,                        -- the print that ended on it
    since   REAL NOT NULL,
    note    TEXT
);
"""

# columns added after the first release: added to an older store on open
_ADDED_COLUMNS = (("profile", "TEXT"), ("options_json", "TEXT"),
                  ("priority", "INTEGER NOT NULL DEFAULT 0"), ("queue_pos", "REAL"),
                  ("parent_id", "INTEGER"), ("copy_index", "INTEGER"), ("copies", "INTEGER"),
                  ("retry_of", "INTEGER"), ("delivery_error", "TEXT"))


class TransitionError(RuntimeError):
    """A state change the life cycle does not allow (a bug, not a user error)."""


class FileUnavailable(RuntimeError):
    """A job's file cannot be had on this host (a farm's store lacks it, or its
    copy fails its SHA-256 check): that job's failure, one line."""


class QueueError(ApiError, ValueError):
    """A queue request that cannot be done: its kind and one line for the user."""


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
    state: JobState
    reason: str | None
    outcome_path: str | None
    gcode_path: str | None
    attempts: int
    result_json: str | None
    print_json: str | None
    created_at: float
    updated_at: float
    finished_at: float | None
    profile: str | None = None
    options_json: str | None = None
    priority: int = 0
    queue_pos: float | None = None
    parent_id: int | None = None
    copy_index: int | None = None
    copies: int | None = None
    retry_of: int | None = None
    delivery_error: str | None = None
    # a farm's (daemon.farm_store; None in the SQLite store): the host the job
    # came in on, the host that claimed it, its sliced G-code's SHA-256 in the store
    host: str | None = None
    claimed_by: str | None = None
    gcode_sha256: str | None = None

    @property
    def options(self) -> dict:
        return json.loads(self.options_json) if self.options_json else {}

    @property
    def result(self) -> dict | None:
        return json.loads(self.result_json) if self.result_json else None

    @property
    def print_result(self) -> dict | None:
        return json.loads(self.print_json) if self.print_json else None

    @property
    def shown_state(self) -> str:
        """The state a user sees: ``delivering`` for an ended job whose
        outcome could not be put in place yet (it is retried)."""
        return DELIVERING if self.delivery_error else self.state

    def summary(self) -> dict[str, Any]:
        return {"id": self.id, "name": self.name, "file": self.source_name, "kind": self.kind,
                "state": self.shown_state, "ended_as": self.state,
                "delivery_error": self.delivery_error,
                "printer": self.printer or self.inbox_printer,
                "reason": self.reason, "outcome": self.outcome_path, "attempts": self.attempts,
                "created_at": self.created_at, "updated_at": self.updated_at,
                "finished_at": self.finished_at, "profile": self.profile,
                "priority": self.priority,
                "copy": f"{self.copy_index}/{self.copies}" if self.copies else None,
                "retry_of": self.retry_of, **self.farm_fields()}

    def farm_fields(self) -> dict[str, Any]:
        """In a farm, ``host``: the host the job is on (the one that claimed it,
        else the one it came in on); nothing in the SQLite store."""
        where = self.claimed_by or self.host
        return {"host": where} if where else {}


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
            have = {r[1] for r in self._db.execute("PRAGMA table_info(jobs)")}
            for column, kind in _ADDED_COLUMNS:
                if column not in have:
                    self._db.execute(f"ALTER TABLE jobs ADD COLUMN {column} {kind}")
        self._db.row_factory = sqlite3.Row

    def close(self) -> None:
        with self._lock:
            self._db.close()

    # -- writing ---------------------------------------------------------------

    # the store's SQL is written once, for both back ends (``?`` placeholders;
    # :class:`daemon.farm_store.FarmStore` runs it on PostgreSQL); these hooks
    # are where they differ
    _EVENT_ORDER = "rowid"                      # events in the order they were added
    _OLD_STORE = (sqlite3.OperationalError,)    # a table missing from an older store
    _RELEASE: dict[str, Any] = {}      # what a job queued again gives up besides its G-code
    _LOCK_ROW = ""      # a job's row locked for its change (a SQLite write locks it all)
    # the fields a state change may set besides the state
    _SETTABLE = frozenset({"reason", "printer", "outcome_path", "gcode_path", "result_json",
                           "print_json", "attempts", "work_path", "delivery_error",
                           "options_json"})

    def _write(self, work: Callable[[Any], Any]) -> Any:
        """``work(db)`` in one transaction (committed, or rolled back when it
        raises); its result."""
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                result = work(self._db)
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")
            return result

    def _read(self, sql: str, args: Iterable[Any] = ()) -> list:
        """The rows of one query."""
        with self._lock:
            return self._db.execute(sql, list(args)).fetchall()

    def _add_columns(self) -> dict[str, Any]:
        """Columns a new job gets besides the ones :meth:`add` sets."""
        return {}

    def add(self, *, name: str, source_name: str, kind: str, work_path: str, sha256: str,
            size_bytes: int, inbox_printer: str | None = None,
            state: JobState = JobState.QUEUED,
            reason: str | None = None, profile: str | None = None,
            options_json: str | None = None, priority: int = 0, parent_id: int | None = None,
            copy_index: int | None = None, copies: int | None = None,
            retry_of: int | None = None) -> Job:
        """A new job, placed in the queue after every waiting job of its
        priority or higher and before the first of a lower one."""
        if state not in (JobState.QUEUED, JobState.FAILED):
            raise TransitionError(f"a new job starts queued or failed, not {state}")
        now = time.time()
        columns = dict(name=name, source_name=source_name, kind=kind,
                       inbox_printer=inbox_printer, work_path=work_path, sha256=sha256,
                       size_bytes=size_bytes, state=str(state), reason=reason, created_at=now,
                       updated_at=now, finished_at=now if state in TERMINAL else None,
                       profile=profile, options_json=options_json, priority=int(priority),
                       parent_id=parent_id, copy_index=copy_index, copies=copies,
                       retry_of=retry_of, **self._add_columns())

        def work(db):
            values = dict(columns, queue_pos=self._place_for(db, priority))
            job_id = int(db.execute(
                f"INSERT INTO jobs ({', '.join(values)}) VALUES "
                f"({','.join('?' * len(values))}) RETURNING id", list(values.values())
            ).fetchone()[0])
            db.execute("INSERT INTO events (job_id, at, state, note) VALUES (?,?,?,?)",
                       (job_id, now, str(state), reason))
            return job_id
        return self.get(self._write(work))

    def transition(self, job_id: int, state: JobState, *,
                   expect: Iterable[JobState] | None = None,
                   note: str | None = None, **fields: Any) -> Job:
        """Move a job to ``state`` (checked against the life cycle and, when
        given, ``expect``), updating ``fields`` in the same transaction."""
        try:
            state = JobState(state)
        except ValueError:
            raise TransitionError(f"unknown state {state!r}") from None
        bad = set(fields) - self._SETTABLE
        if bad:
            raise TransitionError(f"cannot set {sorted(bad)}")
        now = time.time()
        fields = dict(fields)
        if "reason" in fields and fields["reason"] is not None:
            fields["reason"] = one_line(fields["reason"])

        def work(db):
            row = db.execute("SELECT state FROM jobs WHERE id = ?" + self._LOCK_ROW,
                             (job_id,)).fetchone()
            if row is None:
                raise TransitionError(f"no job {job_id}")
            current = JobState(row[0])
            if expect is not None and current not in set(expect):
                raise TransitionError(f"job {job_id} is {current}, expected one of "
                                      f"{sorted(str(s) for s in expect)}")
            if state != current and state not in _ALLOWED[current]:
                raise TransitionError(f"job {job_id}: {current} -> {state} is not allowed")
            sets = ", ".join(f"{k} = ?" for k in fields)
            values = list(fields.values())
            sql = "UPDATE jobs SET state = ?, updated_at = ?"
            if state in TERMINAL and state != current:
                sql += ", finished_at = ?"
                values = [now] + values
            if sets:
                sql += ", " + sets
            db.execute(sql + " WHERE id = ?", [str(state), now, *values, job_id])
            db.execute("INSERT INTO events (job_id, at, state, note) VALUES (?,?,?,?)",
                       (job_id, now, str(state),
                        one_line(note or fields.get("reason") or "") or None))
        self._write(work)
        return self.get(job_id)

    # -- the queue -----------------------------------------------------------------

    _ORDER = " ORDER BY COALESCE(queue_pos, id), id"

    def _place_for(self, db, priority: int) -> float:
        """A queue position for a new job of ``priority`` (inside a transaction)."""
        rows = db.execute(f"SELECT COALESCE(queue_pos, id), priority FROM jobs WHERE state IN "
                          f"({','.join('?' * len(WAITING))})" + self._ORDER,
                          _words(WAITING)).fetchall()
        last = db.execute("SELECT MAX(COALESCE(queue_pos, id)) FROM jobs").fetchone()[0] or 0.0
        before = None
        for index, (pos, prio) in enumerate(rows):
            if prio < priority:
                before = index
                break
        if before is None:
            return float(last) + 1.0
        low = rows[before - 1][0] if before > 0 else rows[before][0] - 1.0
        return (low + rows[before][0]) / 2.0

    def queue(self, states: Iterable[str] = WAITING) -> list[Job]:
        """Jobs in ``states`` in queue order (what slices and prints next first)."""
        states = _words(states)
        rows = self._read(f"SELECT * FROM jobs WHERE state IN "
                          f"({','.join('?' * len(states))})" + self._ORDER, states)
        return [self._job(r) for r in rows]

    def move(self, job_id: int, position: int) -> int:
        """Put a waiting job at ``position`` (1 = next) of the waiting jobs;
        the position it got (a position past the end means last)."""
        def work(db):
            row = db.execute("SELECT state FROM jobs WHERE id = ?" + self._LOCK_ROW,
                             (job_id,)).fetchone()
            if row is None:
                raise QueueError(ErrorKind.NOT_FOUND, f"no job {job_id}")
            if row[0] not in WAITING:
                raise QueueError(ErrorKind.CONFLICT,
                                 f"job {job_id} is {row[0]}; only jobs not yet printing "
                                 f"({', '.join(WAITING)}) can be moved")
            if position < 1:
                raise QueueError(ErrorKind.BAD_INPUT,
                                 f"position {position}: expected 1 or more (1 = next)")
            ids = [r[0] for r in db.execute(
                f"SELECT id FROM jobs WHERE state IN ({','.join('?' * len(WAITING))})"
                + self._ORDER, _words(WAITING)).fetchall()]
            ids.remove(job_id)
            index = min(position - 1, len(ids))
            ids.insert(index, job_id)
            base = db.execute("SELECT MIN(COALESCE(queue_pos, id)) FROM jobs WHERE state IN "
                              f"({','.join('?' * len(WAITING))})", _words(WAITING)).fetchone()[0]
            for k, other in enumerate(ids):
                db.execute("UPDATE jobs SET queue_pos = ? WHERE id = ?", (base + k, other))
            db.execute("INSERT INTO events (job_id, at, state, note) VALUES (?,?,?,?)",
                       (job_id, time.time(), row[0], f"moved to queue position {index + 1}"))
            return index + 1
        return self._write(work)

    # -- the bed-clear gate ------------------------------------------------------------

    def set_bed_waiting(self, printer: str, job_id: int | None, note: str) -> None:
        """``printer`` waits for a person to clear its bed (survives a restart)."""
        self._write(lambda db: db.execute(
            "INSERT INTO beds (printer, job_id, since, note) VALUES (?,?,?,?) "
            "ON CONFLICT (printer) DO UPDATE SET job_id = excluded.job_id, "
            "since = excluded.since, note = excluded.note",
            (printer, job_id, time.time(), one_line(note))))

    def clear_bed(self, printer: str) -> bool:
        """The bed of ``printer`` is clear; False if it was not waiting."""
        return self._write(lambda db: db.execute("DELETE FROM beds WHERE printer = ?",
                                                 (printer,)).rowcount > 0)

    def beds_waiting(self) -> dict[str, dict[str, Any]]:
        """printer -> {job, since, note} for every printer waiting for bed clear."""
        try:
            rows = self._read("SELECT printer, job_id, since, note FROM beds")
        except self._OLD_STORE:     # a store from before the gate (read-only)
            return {}
        return {r[0]: {"job": r[1], "since": r[2], "note": r[3]} for r in rows}

    def update(self, job_id: int, **fields: Any) -> Job:
        """Change fields without a state change."""
        job = self.get(job_id)
        return self.transition(job_id, job.state, expect=[job.state], **fields)

    def recover(self) -> list[tuple[Job, str]]:
        """After a crash or kill: restartable work back to ``queued``, prints
        cut off to ``interrupted``. Returns ``(job, old_state)`` pairs."""
        changed = []
        for job in self.list(states=ACTIVE):
            if not self.is_local(job):
                continue        # a farm: another host's job
            if job.state == JobState.PRINTING:
                new = self.transition(
                    job.id, JobState.INTERRUPTED, expect=[JobState.PRINTING],
                    reason=f"{job.source_name}: print interrupted: the daemon stopped while "
                           f"printing; not restarted (a half-printed part may be on the bed)")
            elif job.state in (JobState.OPTIMIZING, JobState.SLICING) or (
                    job.state == JobState.READY and job.kind == "model"
                    and not (job.gcode_path and Path(job.gcode_path).is_file())):
                new = self.transition(job.id, JobState.QUEUED, expect=[job.state], gcode_path=None,
                                      note=f"restarted after the daemon stopped during "
                                           f"{job.state}", **self._RELEASE)
            else:
                continue
            changed.append((new, job.state))
        return changed

    # -- reading ---------------------------------------------------------------

    def _job(self, row: sqlite3.Row | None) -> Job | None:
        if row is None:
            return None
        have = row.keys()       # an older store read-only lacks the added columns
        values = {k: row[k] for k in _COLUMNS if k in have}
        return Job(**dict(values, state=JobState(values["state"])))

    def get(self, job_id: int) -> Job:
        rows = self._read("SELECT * FROM jobs WHERE id = ?", (job_id,))
        job = self._job(rows[0] if rows else None)
        if job is None:
            raise KeyError(job_id)
        return job

    def list(self, states: Iterable[str] | None = None, limit: int | None = None) -> list[Job]:
        sql, args = "SELECT * FROM jobs", []
        if states is not None:
            states = _words(states)
            sql += f" WHERE state IN ({','.join('?' * len(states))})"
            args += states
        sql += " ORDER BY id"
        if limit is not None:
            sql += " LIMIT ?"
            args.append(int(limit))
        return [self._job(r) for r in self._read(sql, args)]

    def recent(self, limit: int = 20) -> list[Job]:
        return [self._job(r) for r in self._read("SELECT * FROM jobs ORDER BY id DESC LIMIT ?",
                                                 (limit,))]

    def undelivered(self) -> list[Job]:
        """Ended jobs whose outcome could not be put in place (to retry)."""
        try:
            rows = self._read("SELECT * FROM jobs WHERE delivery_error IS NOT NULL ORDER BY id")
        except self._OLD_STORE:     # an older store read-only
            return []
        return [self._job(r) for r in rows]

    def job_for_path(self, work_path: str) -> Job | None:
        """The job recorded for a claimed file, if any."""
        rows = self._read("SELECT * FROM jobs WHERE work_path = ? ORDER BY id LIMIT 1",
                          (work_path,))
        return self._job(rows[0] if rows else None)

    def find_duplicate(self, sha256: str, exclude_id: int | None = None) -> Job | None:
        """An earlier job with this content that is done or still active."""
        rows = self._read(
            f"SELECT * FROM jobs WHERE sha256 = ? AND id != ? AND state IN "
            f"({','.join('?' * (len(ACTIVE) + 1))}) ORDER BY id LIMIT 1",
            (sha256, -1 if exclude_id is None else exclude_id,
             *_words([JobState.DONE, *sorted(ACTIVE)])))
        return self._job(rows[0] if rows else None)

    def events(self, job_id: int) -> list[tuple[float, str, str | None]]:
        rows = self._read("SELECT at, state, note FROM events WHERE job_id = ? "
                          "ORDER BY " + self._EVENT_ORDER, (job_id,))
        return [(r[0], r[1], r[2]) for r in rows]

    def counts(self) -> dict[str, int]:
        rows = self._read("SELECT state, COUNT(*) FROM jobs GROUP BY state")
        return {r[0]: r[1] for r in rows}

    # -- what a farm's store adds (daemon.farm_store); one host has it all ------------

    shared = False      # whether other hosts share this store (a farm)

    def is_local(self, job: Job) -> bool:
        """Whether ``job``'s files and outcome are this host's to handle."""
        return True

    def local_file(self, job: Job, which: str) -> str:
        """The path on this host of ``job``'s ``"source"`` (the file as dropped)
        or ``"gcode"`` (what it prints)."""
        return job.work_path if which == "source" else job.gcode_path


def _words(states: Iterable[str]) -> list[str]:
    """States as the plain words the store holds."""
    return [str(s) for s in states]


def one_line(text: str, limit: int = 500) -> str:
    """A reason as one short printable line: whitespace collapsed, anything
    else unprintable made safe (:func:`gcode.errors.safe_text`), at most
    ``limit`` characters."""
    text = safe_text(" ".join(str(text).split()))
    return text if len(text) <= limit else text[: limit - 3] + "..."
