"""``slicerd api-key``: the key the HTTP API wants in ``X-Api-Key``; the
applications' keys (``--list``, ``--revoke``)."""

from __future__ import annotations

import argparse
import os
import sys


def register(subparsers, common) -> None:
    p = subparsers.add_parser(
        "api-key", parents=[common],
        help="print the HTTP API key (X-Api-Key; WORK_DIR/api-key)",
        description="Print the API key that the HTTP API (the dashboard's buttons, uploads "
                    "from PrusaSlicer, Cura or OrcaSlicer as an OctoPrint host) needs in its "
                    "X-Api-Key header, from WORK_DIR/api-key (mode 0600). WORK_DIR is found as "
                    "every command finds it: daemon.work_dir, relative to the current folder, "
                    "so run this where `slicerd run` runs. The daemon makes the key on its "
                    "first start; this command makes one only in a work folder that is there "
                    "already, and otherwise fails naming the folder it looked in. --list shows "
                    "the keys applications got through OctoPrint's appkeys flow (allowed on the "
                    "dashboard; kept hashed in WORK_DIR/app-keys.json), --revoke ID_OR_APP "
                    "revokes one at once.")
    what = p.add_mutually_exclusive_group()
    what.add_argument("--list", action="store_true",
                      help="list the applications' keys (id, application, user, made)")
    what.add_argument("--revoke", metavar="ID_OR_APP",
                      help="revoke an application's key (its id from --list, or its name)")
    p.set_defaults(func=cmd_api_key)


def cmd_api_key(args: argparse.Namespace) -> int:
    from daemon.cli import config_from_args
    from daemon.http.keys import ApiKeyError, key_path, load_or_create
    from daemon.settings import resolve_paths

    settings = config_from_args(args).daemon
    work = resolve_paths(settings).work
    if not work.is_dir():       # no daemon's folder: a key made here would be nobody's
        where = "" if os.path.isabs(settings.work_dir) else \
            f", daemon.work_dir {settings.work_dir!r} taken from the current folder"
        print(f"slicerd: no work folder {work}{where}; run slicerd api-key where `slicerd run` "
              f"runs (its key is made on its first start)", file=sys.stderr)
        return 2
    if args.list or args.revoke:
        return _app_keys(work, args.revoke)
    try:
        key, created = load_or_create(work)
    except (ApiKeyError, OSError) as exc:
        print(f"slicerd: {exc}", file=sys.stderr)
        return 2
    if created:
        print(f"slicerd: made a new API key in {key_path(work)}", file=sys.stderr)
    print(key)
    return 0


def _app_keys(work, revoke: str | None) -> int:
    import time

    from daemon.http.keys import ApiKeyError, load_app_keys, revoke_app_key

    try:
        if revoke:
            gone = revoke_app_key(work, revoke)
            if not gone:
                print(f"slicerd: no application key {revoke!r} (slicerd api-key --list shows "
                      f"them)", file=sys.stderr)
                return 2
            for key in gone:
                print(f"revoked {key.id} ({key.app})")
            return 0
        keys = load_app_keys(work)
    except (ApiKeyError, OSError) as exc:
        print(f"slicerd: {exc}", file=sys.stderr)
        return 2
    if not keys:
        print("no application keys (an application asks through OctoPrint's appkeys flow; "
              "the dashboard allows it)")
    for key in keys:
        made = time.strftime("%Y-%m-%d %H:%M", time.localtime(key.created_at))
        print(f"{key.id}  {key.app}" + (f" (user {key.user})" if key.user else "")
              + f"  made {made}")
    return 0
