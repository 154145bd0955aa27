"""``slicerd run`` (the daemon) and its controls ``status``, ``pause``, ``resume``, ``cancel``.

``run`` logs to stderr, one line per event. Under systemd (``JOURNAL_STREAM``
set) each line starts with its syslog priority (``<6>``) and carries no
timestamp, which journald turns into levels and times; elsewhere lines carry
a UTC timestamp and the level name.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import sys
import time

from daemon.control import ControlError, ControlRefused, request
from daemon.progress import duration, stage_text
from gcode.errors import safe_text

_PRIORITY = {logging.DEBUG: 7, logging.INFO: 6, logging.WARNING: 4, logging.ERROR: 3,
             logging.CRITICAL: 2}


class SafeFormatter(logging.Formatter):
    """Every log line's message as one printable line
    (:func:`gcode.errors.safe_text`): a file name, a sidecar's text or a
    printer's reply cannot forge a log line. A traceback (``exc_info``, or a
    job child's, given as ``extra={"traceback": text}``) follows on lines of
    its own."""

    def format(self, record: logging.LogRecord) -> str:
        record = logging.makeLogRecord(record.__dict__)     # others may hold the record
        record.msg, record.args = safe_text(record.getMessage()), None
        text = super().format(record)
        traceback = getattr(record, "traceback", None)
        if traceback:
            text += "\n" + traceback.rstrip("\n")
        return text


class _JournalFormatter(SafeFormatter):
    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        prio = _PRIORITY.get(record.levelno, 6)
        # journald reads one entry per line: keep tracebacks in one entry
        return f"<{prio}>" + text.replace("\n", "\n ")


def setup_logging(level: str) -> None:
    handler = logging.StreamHandler(sys.stderr)
    if os.environ.get("JOURNAL_STREAM"):
        handler.setFormatter(_JournalFormatter("%(name)s: %(message)s"))
    else:
        fmt = SafeFormatter("%(asctime)s.%(msecs)03dZ %(levelname)s %(name)s: %(message)s",
                            "%Y-%m-%dT%H:%M:%S")
        fmt.converter = time.gmtime
        handler.setFormatter(fmt)
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(getattr(logging, level.upper()))
    # watchdog logs every inotify event at debug: keep ours readable
    logging.getLogger("watchdog").setLevel(max(logging.INFO, root.level))


def register(subparsers, common) -> None:
    run = subparsers.add_parser(
        "run", parents=[common], help="watch the inbox: slice, print, report (the daemon)",
        description="Watch the inbox; slice every model dropped into it and print it. With no "
                    "--config: ./inbox, ./done, ./failed, ./work and the built-in virtual "
                    "printer.")
    run.add_argument("--log-level", default="info",
                     choices=("debug", "info", "warning", "error"))
    run.set_defaults(func=cmd_run)

    status = subparsers.add_parser("status", parents=[common],
                                   help="queue, current job, progress, temperatures")
    status.add_argument("--json", action="store_true", help="print the status as JSON")
    status.add_argument("--farm", action="store_true",
                        help="every host and printer of the farm (daemon.store: postgresql)")
    status.set_defaults(func=cmd_status)
    for name, text in (("pause", "pause the current print (or JOB's)"),
                       ("resume", "resume paused printing (or JOB's)"),
                       ("cancel", "cancel JOB (or the current print)")):
        sub = subparsers.add_parser(name, parents=[common], help=text)
        sub.add_argument("job", nargs="?", type=int, metavar="JOB", help="job id (see status)")
        sub.set_defaults(func=cmd_control, control=name)


def cmd_run(args: argparse.Namespace) -> int:
    from daemon.cli import config_from_args
    from daemon.service import Service

    setup_logging(args.log_level)
    config = config_from_args(args)
    service = Service(config, tuple(args.set or ()))
    if config.daemon.http_listen:
        from daemon.http.server import HttpFace

        service.faces.append(HttpFace)
    signal.signal(signal.SIGTERM, service.signal_handler)
    signal.signal(signal.SIGINT, service.signal_handler)
    from daemon.farm_store import FarmError, StoreUnavailable

    try:
        service.start()
    except (OSError, FarmError, StoreUnavailable) as exc:
        service.shutdown()
        print(f"slicerd: {exc}", file=sys.stderr)
        return 2
    service.wait()
    return 0


def _paths(args):
    from daemon.cli import config_from_args
    from daemon.settings import resolve_paths

    return resolve_paths(config_from_args(args).daemon)


def _socket_path(args):
    return _paths(args).socket


def _offline_status(args, exc: ControlError) -> int:
    """The daemon is not running: show what the job store holds."""
    from daemon.cli import config_from_args
    from daemon.farm_store import StoreUnavailable, open_store
    from daemon.job_store import ACTIVE, TERMINAL

    print(f"slicerd: {exc}", file=sys.stderr)
    if isinstance(exc, ControlRefused):
        return 2                # another user's daemon: its job store is not ours to read
    db = _paths(args).db
    try:
        store = open_store(config_from_args(args).daemon, _paths(args), readonly=True)
        if store is None:
            return 1
        db = store.path
    except StoreUnavailable as exc:
        print(f"slicerd: {exc}", file=sys.stderr)
        return 1
    except PermissionError:
        print(f"slicerd: cannot read the job store {db}: permission denied (its folder "
              f"belongs to another user)", file=sys.stderr)
        return 2
    try:
        status = {"running": False, "queue": [j.summary() for j in store.list(states=ACTIVE)],
                  "recent": [j.summary() for j in store.recent(10) if j.state in TERMINAL],
                  "counts": store.counts(),
                  **({"farm": store.farm()} if store.shared else {})}
    finally:
        store.close()
    if args.json:
        print(json.dumps(status, indent=2, ensure_ascii=False))
    else:
        print(f"not running; job store {db}:")
        if args.farm:
            _print_farm(status)
        _print_jobs(status)
    return 1


def cmd_control(args: argparse.Namespace) -> int:
    try:
        reply = request(_socket_path(args), {"cmd": args.control, "job": args.job})
    except ControlError as exc:
        print(f"slicerd: {exc}", file=sys.stderr)
        return 2 if isinstance(exc, ControlRefused) else 1
    if not reply.get("ok"):
        print(f"slicerd: {reply.get('error')}", file=sys.stderr)
        return 1
    print(reply.get("message", "ok"))
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    try:
        reply = request(_socket_path(args), {"cmd": "status"})
    except ControlError as exc:
        return _offline_status(args, exc)
    if not reply.get("ok"):
        print(f"slicerd: {reply.get('error')}", file=sys.stderr)
        return 1
    status = reply["status"]
    if args.json:
        print(json.dumps(status, indent=2, ensure_ascii=False))
        return 0
    print(f"slicerd pid {status['pid']} since {status['started_at']}, inbox {status['inbox']}"
          f" ({status['watch']}){', stopping' if status['stopping'] else ''}")
    for p in status["printers"]:
        line = f"printer {p['name']} ({p['port']}): {p['state']}"
        if p.get("offline_reason"):
            line += f" - {p['offline_reason']}"
        if p["state"] == "waiting for bed clear":
            line += f" (slicerd ready {p['name']} when it is clear)"
        halted = p.get("halted")
        if halted:
            line += f" - {halted['reason']}" + (
                f" (reset failed: {halted['reset_error']})" if halted.get("reset_error") else
                "") + f"; its jobs wait (slicerd ready {p['name']} resets it)"
        if p.get("job") is not None:
            line += f", job {p['job']}"
        if p.get("slicing"):
            line += f", slicing job {p['slicing']['job']}: {stage_text(p['slicing'])}"
        progress = p.get("progress") or {}
        if p.get("job") is not None and progress.get("percent") is not None:
            line += f", {progress['percent']:.1f} %"
            if progress.get("layers"):
                line += f", layer {progress['layer']}/{progress['layers']}"
            if progress.get("eta_s") is not None:
                line += f", {duration(progress['eta_s'])} left"
        temps = p.get("temperatures") or {}
        if temps:
            line += ", " + " ".join(
                f"{k}:{v.get('actual_c', 0):.0f}/{(v.get('target_c') or 0):.0f}"
                + (f" ({v['age_s']:.0f} s ago)" if v.get("age_s") is not None else "")
                for k, v in temps.items())
        print(line)
        if p.get("notice"):
            print(f"  {p['notice']}")
    if args.farm:
        _print_farm(status)
    _print_jobs(status)
    return 0


def _print_farm(status: dict) -> None:
    """``status --farm``: every host of the farm and every printer, by host."""
    farm = status.get("farm")
    if farm is None:
        print("farm: none (daemon.store is the SQLite file; a farm shares postgresql://)")
        return
    print(f"farm ({len(farm['hosts'])} hosts, {len(farm['printers'])} printers; this host "
          f"{farm['host']}):")
    for h in farm["hosts"]:
        print(f"  host {h['host']}: {'up' if h['alive'] else 'DOWN'}, heartbeat "
              f"{h['heartbeat_age_s']:.0f} s ago")
        for p in farm["printers"]:
            if p["host"] == h["host"]:
                print(f"    printer {p['name']} ({p['port']}): {p['state']}")


def _print_jobs(status: dict) -> None:
    if status["queue"]:
        print("queue:")
        for j in status["queue"]:
            why = f"  {j['delivery_error']}" if j.get("delivery_error") else ""
            if j.get("slicing_progress"):
                why += f"  {stage_text(j['slicing_progress'])}"
            where = (j["printer"] or "-") + (f"@{j['host']}" if j.get("host") else "")
            print(f"  {j['id']:>5}  {j['state']:<11} {where:<12} {j['file']}{why}")
    else:
        print("queue: empty")
    if status["recent"]:
        print("recent:")
        for j in status["recent"]:
            reason = f"  {j['reason']}" if j.get("reason") else ""
            print(f"  {j['id']:>5}  {j['state']:<11} {j['file']}{reason}")
