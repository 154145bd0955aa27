"""``slicerd api-key``: the key the HTTP API wants in ``X-Api-Key``."""

from __future__ import annotations

import argparse
import sys


def register(subparsers, common) -> None:
    p = subparsers.add_parser(
        "api-key", parents=[common],
        help="print the HTTP API key (X-Api-Key; made on first use, WORK_DIR/api-key)",
        description="Print the API key that the HTTP API (the dashboard's buttons, uploads "
                    "from PrusaSlicer, Cura or OrcaSlicer as an OctoPrint host) needs in its "
                    "X-Api-Key header. It is made on the daemon's first start, or here if "
                    "that has not happened yet, and kept in WORK_DIR/api-key (mode 0600).")
    p.set_defaults(func=cmd_api_key)


def cmd_api_key(args: argparse.Namespace) -> int:
    from daemon.cli import config_from_args
    from daemon.http.keys import ApiKeyError, key_path, load_or_create
    from daemon.service import resolve_paths

    work = resolve_paths(config_from_args(args).daemon).work
    try:
        key, created = load_or_create(work)
    except (ApiKeyError, OSError) as exc:
        print(f"slicerd: {exc}", file=sys.stderr)
        return 2
    if created:
        print(f"slicerd: made a new API key in {key_path(work)}", file=sys.stderr)
    print(key)
    return 0
