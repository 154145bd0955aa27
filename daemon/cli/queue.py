"""``slicerd queue``, ``queue move``, ``ready``, ``retry`` and ``history``.

``queue`` and ``history`` read the job store (SQLite; read-only, so they work
while the daemon runs and when it does not); with the daemon running,
``queue`` asks it instead, for the current print's remaining time. ``queue
move`` and ``retry`` go through the daemon's control socket when it runs and
write the job store themselves when it does not (the daemon takes the change
on its next start). ``ready`` is for a running daemon only: it opens a
printer's bed-clear gate. Each takes ``--json``.
"""

from __future__ import annotations

import argparse
import csv
import datetime as dt
import json
import sys

from daemon.control import ControlError, ControlRefused, request


def _command(subparsers, common, name: str, func, text: str, description: str,
             with_json: bool = True):
    """One subcommand parser (with ``--json`` unless told otherwise)."""
    parser = subparsers.add_parser(name, parents=[common], help=text, description=description)
    if with_json:
        parser.add_argument("--json", action="store_true", help="print JSON")
    parser.set_defaults(func=func)
    return parser


def register(subparsers, common) -> None:
    queue = _command(subparsers, common, "queue", cmd_queue,
                     "the queue: position, printer, state, ETA; queue move",
                     "List the jobs printing and waiting, in the order they print (position 1 = "
                     "next), with printer, state and estimated time to the end of their print; "
                     "'queue move JOB POSITION' reorders.")
    move = _command(queue.add_subparsers(dest="action", metavar="ACTION"), common, "move",
                    cmd_move, "put JOB at POSITION (1 = next)",
                    "Put a job that is not yet printing at POSITION of the queue (1 = next).")
    move.add_argument("job", type=int, metavar="JOB")
    move.add_argument("position", type=int, metavar="POSITION")
    _command(subparsers, common, "ready", cmd_ready,
             "the bed of PRINTER is clear: the next job may start",
             "Tell the daemon a person has cleared the printer's bed; the printer waits for "
             "this after every print unless it has auto_start: true. PRINTER may be left out "
             "when only one printer waits.").add_argument("printer", nargs="?", metavar="PRINTER")
    _command(subparsers, common, "retry", cmd_retry,
             "queue a failed, cancelled or interrupted JOB again",
             "Queue a failed, cancelled or interrupted job again, as a new job, from its own "
             "file (kept in its outcome folder) and its sidecar.").add_argument(
        "job", type=int, metavar="JOB")
    history = _command(subparsers, common, "history", cmd_history,
                       "finished jobs: times, filament, layer height, reason",
                       "Every finished job, oldest first: file, printer, state, started, ended, "
                       "print seconds (real and estimated), filament, layer height, direction, "
                       "reason.", with_json=False)
    history.add_argument("--since", metavar="DATE",
                         help="only jobs that ended on or after DATE (YYYY-MM-DD or ISO 8601 "
                              "time; UTC unless it gives an offset)")
    form = history.add_mutually_exclusive_group()
    form.add_argument("--csv", action="store_true", help="print CSV (a header row first)")
    form.add_argument("--json", action="store_true", help="print JSON")


# -- plumbing -----------------------------------------------------------------

def _config(args):
    from daemon.cli import config_from_args

    return config_from_args(args)


def _paths(args):
    from daemon.settings import resolve_paths

    return resolve_paths(_config(args).daemon)


def _ask(args, message: dict) -> dict | None:
    """The daemon's reply, or None when no daemon runs."""
    try:
        return request(_paths(args).socket, message)
    except ControlError as exc:
        if "no slicerd is running" in str(exc):
            return None
        raise


def _store(args, *, readonly: bool):
    """The job store ``daemon.store`` names (None: no SQLite file yet)."""
    from daemon.cli import config_from_args
    from daemon.farm_store import open_store

    return open_store(config_from_args(args).daemon, _paths(args), readonly=readonly)


def _fail(message, code: int = 1) -> int:
    """One line on stderr; exit 2 for a daemon of another user (nothing to fall back on)."""
    print(f"slicerd: {message}", file=sys.stderr)
    return 2 if isinstance(message, ControlRefused) else code


def _done(args, reply: dict) -> int:
    if not reply.get("ok"):
        return _fail(reply.get("error", "failed"))
    if args.json:
        print(json.dumps(reply, ensure_ascii=False))
    else:
        print(reply.get("message", "ok"))
    return 0


# -- commands -----------------------------------------------------------------

def cmd_queue(args: argparse.Namespace) -> int:
    from daemon.queueing import queue_rows

    try:
        reply = _ask(args, {"cmd": "queue"})
    except ControlError as exc:
        return _fail(exc)
    if reply is not None:
        if not reply.get("ok"):
            return _fail(reply.get("error", "failed"))
        rows, running = reply["queue"], True
    else:
        store = _store(args, readonly=True)
        rows, running = [], False
        if store is not None:
            try:
                rows = queue_rows(store, [])
            finally:
                store.close()
    if args.json:
        print(json.dumps({"running": running, "queue": rows}, indent=2, ensure_ascii=False))
        return 0
    if not running:
        print("slicerd is not running; the queue as the job store holds it:")
    if not rows:
        print("queue: empty")
        return 0
    print(f"{'pos':>4}  {'job':>5}  {'state':<11} {'printer':<12} {'eta':>9}  file")
    for r in rows:
        pos = "now" if r["position"] == 0 else str(r["position"])
        eta = "-" if r["eta_s"] is None else _duration(r["eta_s"])
        extra = []
        if r.get("copy"):
            extra.append(f"copy {r['copy']}")
        if r.get("profile"):
            extra.append(f"profile {r['profile']}")
        if r.get("priority"):
            extra.append(f"priority {r['priority']}")
        if r.get("printer_state") == "waiting for bed clear" and r["position"]:
            extra.append("printer waits for bed clear")
        more = f"  ({', '.join(extra)})" if extra else ""
        print(f"{pos:>4}  {r['id']:>5}  {r['state']:<11} {_where(r):<12} {eta:>9}  "
              f"{r['file']}{more}")
    return 0


def _where(row: dict) -> str:
    """A row's printer, ``printer@host`` in a farm."""
    where = row["printer"] or "-"
    return f"{where}@{row['host']}" if row.get("host") else where


def _duration(seconds: float) -> str:
    seconds = int(round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


def _daemon_or_store(args, message: dict, offline) -> int:
    """Send ``message`` to the running daemon; with none running, do
    ``offline(store) -> reply`` on the job store itself."""
    from daemon.job_store import QueueError

    try:
        reply = _ask(args, message)
    except ControlError as exc:
        return _fail(exc)
    if reply is None:
        store = _store(args, readonly=False)
        if store is None:
            return _fail(f"no job {args.job} (no job store yet)")
        try:
            reply = offline(store)
        except QueueError as exc:
            return _fail(exc)
        finally:
            store.close()
    return _done(args, reply)


def cmd_move(args: argparse.Namespace) -> int:
    def offline(store):
        where = store.move(args.job, args.position)
        return {"ok": True, "message": f"job {args.job} is now at queue position {where}"}

    return _daemon_or_store(args, {"cmd": "move", "job": args.job, "position": args.position},
                            offline)


def cmd_ready(args: argparse.Namespace) -> int:
    try:
        reply = request(_paths(args).socket, {"cmd": "ready", "printer": args.printer})
    except ControlError as exc:
        return _fail(exc)
    return _done(args, reply)


def cmd_retry(args: argparse.Namespace) -> int:
    from daemon.queueing import retry_job

    def offline(store):
        job = retry_job(store, _paths(args).claimed, args.job, _config(args))
        return {"ok": True, "message": f"job {args.job} queued again as job {job.id} (it runs "
                                       f"when slicerd starts)", "job": job.id}

    return _daemon_or_store(args, {"cmd": "retry", "job": args.job}, offline)


HISTORY_COLUMNS = ("id", "file", "printer", "state", "started", "ended", "print_seconds",
                   "estimated_seconds", "filament_mm", "filament_g", "layer_height_mm",
                   "direction", "profile", "copy", "retry_of", "reason")


def parse_since(text: str) -> float:
    """``--since`` as seconds since the epoch (UTC unless the text has an offset)."""
    from gcode.errors import InputError

    try:
        when = dt.datetime.fromisoformat(text.strip().replace("Z", "+00:00"))
    except ValueError:
        raise InputError(f"--since {text!r}: expected a date YYYY-MM-DD or an ISO 8601 time "
                         f"such as 2026-12-15T08:00") from None
    if when.tzinfo is None:
        when = when.replace(tzinfo=dt.timezone.utc)
    return when.timestamp()


def cmd_history(args: argparse.Namespace) -> int:
    from daemon.queueing import history_rows

    since = parse_since(args.since) if args.since else None
    store = _store(args, readonly=True)
    rows = []
    if store is not None:
        try:
            rows = history_rows(store, since)
        finally:
            store.close()
    if args.json:
        print(json.dumps(rows, indent=2, ensure_ascii=False))
        return 0
    if args.csv:
        writer = csv.writer(sys.stdout, lineterminator="\n")
        writer.writerow(HISTORY_COLUMNS)
        for r in rows:
            r = dict(r, direction=",".join(f"{v:.6f}" for v in r["direction"])
                     if r["direction"] else None)
            writer.writerow(["" if r[c] is None else r[c] for c in HISTORY_COLUMNS])
        return 0
    if not rows:
        print("history: no finished jobs" + (f" since {args.since}" if since else ""))
        return 0
    for r in rows:
        real = "-" if r["print_seconds"] is None else f"{r['print_seconds']:.0f} s"
        est = "-" if r["estimated_seconds"] is None else f"{r['estimated_seconds']:.0f} s"
        h = "-" if r["layer_height_mm"] is None else f"{r['layer_height_mm']:.2f} mm"
        fil = "-" if r["filament_g"] is None else f"{r['filament_g']:.1f} g"
        reason = f"  {r['reason']}" if r["reason"] else ""
        print(f"{r['id']:>5}  {r['state']:<11} {_where(r):<10} {r['ended'][:19]}  "
              f"print {real} (est. {est})  {fil}  h {h}  {r['file']}{reason}")
    return 0
