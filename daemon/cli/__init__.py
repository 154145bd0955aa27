"""The command line: the ``slicerd`` entry point and one module per subcommand.

May import the run loop (:mod:`daemon`), the printer link and the pipeline; nothing
imports it but ``python -m daemon.cli`` and the ``slicerd`` script.

Each subcommand lives in a module with a ``register(subparsers, common)``
function; ``common`` is the parent parser carrying ``--config`` and ``--set``.
User errors (:class:`gcode.errors.InputError`, :class:`daemon.config.ConfigError`)
print one line on stderr and exit 2; nothing else is caught here.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

# The matrix products here are thin ((k, 3) x (3, s)); BLAS threads only add
# contention (several times slower on a busy 2-core machine). Set before numpy
# is imported; an explicit setting in the environment wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from gcode import __version__
from gcode.errors import InputError
from daemon.config import Config, ConfigError, load_config

# Modules that contribute subcommands, in --help order.
COMMAND_MODULES = (
    "daemon.cli.optimize",
    "daemon.cli.config",
    "daemon.cli.compare",
    "daemon.cli.slice",
    "daemon.cli.run",
    "daemon.cli.queue",
    "daemon.cli.serial",
    "daemon.cli.api_key",
)


def config_from_args(args: argparse.Namespace) -> Config:
    """The profile named by ``--config`` with every ``--set`` applied."""
    path = getattr(args, "config", None) or getattr(args, "default_config", None)
    return load_config(path, getattr(args, "set", None) or ())


def common_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--config", metavar="FILE",
                        help="profile YAML, or the name of a shipped one (default, paper); "
                             "default: the built-in default profile")
    common.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[],
                        help="override one profile key; repeatable")
    return common


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="slicerd",
        description="Printer-integrated slicing daemon: picks the build direction and layer "
                    "height (GSO), slices, writes Marlin G-code and streams it to a printer.")
    parser.add_argument("--version", action="version", version=f"slicerd {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    common = common_parser()
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers, common)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (InputError, ConfigError) as exc:
        print(f"slicerd: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("slicerd: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
