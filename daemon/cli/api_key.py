"""``slicerd api-key``: the key the HTTP API wants in ``X-Api-Key``."""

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
                    "already, and otherwise fails naming the folder it looked in.")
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
    try:
        key, created = load_or_create(work)
    except (ApiKeyError, OSError) as exc:
        print(f"slicerd: {exc}", file=sys.stderr)
        return 2
    if created:
        print(f"slicerd: made a new API key in {key_path(work)}", file=sys.stderr)
    print(key)
    return 0
