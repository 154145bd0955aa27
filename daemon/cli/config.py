"""``slicerd config``: print the effective profile (after --config and --set) as YAML."""

from __future__ import annotations

from daemon.cli import config_from_args
from daemon.config import render_profile


def register(subparsers, common) -> None:
    p = subparsers.add_parser(
        "config", parents=[common], help="print the effective profile as YAML",
        description="Print the profile slicerd would use (the built-in default, or --config "
                    "FILE, with every --set applied) as YAML that --config reads back.")
    p.set_defaults(func=run)


def run(args) -> int:
    config = config_from_args(args)
    print(render_profile(config, header=f"slicerd profile from {config.source}"), end="")
    return 0
