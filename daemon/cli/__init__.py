"""The command line: the ``slicerd`` entry point and one module per subcommand.

May import the run loop (:mod:`daemon`), the printer link and the pipeline; nothing
imports it but ``python -m daemon.cli`` and the ``slicerd`` script.

Each subcommand lives in a module with a ``register(subparsers, common)``
function; ``common`` is the parent parser carrying ``--config`` and ``--set``.
User errors (:class:`gcode.errors.InputError`, :class:`daemon.config.ConfigError`,
a :class:`PermissionError` on a path) print one line on stderr and exit 2.
Output piped into a reader that stops early (``slicerd profile list | head``)
ends quietly with 141, as a shell's own tools do on SIGPIPE; a broken pipe
that is not standard output keeps its traceback. Nothing else is caught here.

Options that take numbers (``type=int``, ``type=float`` or :func:`numbers`)
accept a negative value after a space: argparse alone reads
``--direction -0.08,0.97,-0.24`` (or ``--layer-height -1e-3``) as an unknown
option, so :class:`Parser` joins such a pair into ``--direction=-0.08,...``
before parsing.
"""

from __future__ import annotations

import argparse
import importlib
import os
import re
import select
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
    "daemon.cli.profile",
)


# a negative number or a comma-separated list of numbers starting with one
_NEGATIVE = re.compile(r"^-(?:\d|\.\d|inf|nan)", re.IGNORECASE)

NEGATIVE_HELP = ("an option's negative value may follow it (--direction -0.08,0.97,-0.24) or "
                 "be joined to it with = (--direction=-0.08,0.97,-0.24)")


def numbers(text: str) -> str:
    """argparse ``type`` of an option whose value is a comma-separated list of
    numbers (``X,Y,Z``): kept as text for the command's own check, and marked
    as numeric so that a negative first number is read as the value."""
    return text


def _takes_numbers(action: argparse.Action) -> bool:
    return action.option_strings and action.nargs is None and \
        action.type in (int, float, numbers)


class Parser(argparse.ArgumentParser):
    """An ArgumentParser that reads ``--opt -1.5`` and ``--opt -1,2,3`` as the
    option with its value when ``--opt`` takes numbers (argparse reads only
    plain negative numbers such as ``-1`` or ``-0.5`` that way). Subcommand
    parsers are made of this class too."""

    def parse_known_args(self, args=None, namespace=None):
        args = sys.argv[1:] if args is None else list(args)
        return super().parse_known_args(self._join_negative_values(args), namespace)

    def _join_negative_values(self, args: list[str]) -> list[str]:
        numeric = {option for action in self._actions if _takes_numbers(action)
                   for option in action.option_strings}
        out, i = [], 0
        while i < len(args):
            arg = args[i]
            if arg == "--":
                out.extend(args[i:])
                break
            if arg in numeric and i + 1 < len(args) and _NEGATIVE.match(args[i + 1]):
                out.append(f"{arg}={args[i + 1]}")
                i += 2
                continue
            out.append(arg)
            i += 1
        return out


def load_kernels_telling(slow_after_s: float | None = None, out=None) -> float:
    """:func:`gcode.pipeline.load_kernels`, saying once what is going on when
    it takes long (numba compiling on the first run after an install). The
    note is for a person at a terminal: it goes to ``out``, by default stderr
    when that is a terminal, else nowhere (a script's stderr keeps its one line)."""
    import threading

    from gcode import pipeline
    from daemon.worker import KERNELS_SLOW_AFTER_S, KERNELS_SLOW_NOTE

    if out is None and sys.stderr.isatty():
        out = sys.stderr
    if out is None:
        return pipeline.load_kernels()
    timer = threading.Timer(KERNELS_SLOW_AFTER_S if slow_after_s is None else slow_after_s,
                            lambda: print(f"slicerd: {KERNELS_SLOW_NOTE}", file=out, flush=True))
    timer.daemon = True
    timer.start()
    try:
        return pipeline.load_kernels()
    finally:
        timer.cancel()


def config_from_args(args: argparse.Namespace) -> Config:
    """The profile named by ``--config`` with every ``--set`` applied."""
    path = getattr(args, "config", None) or getattr(args, "default_config", None)
    return load_config(path, getattr(args, "set", None) or ())


def common_parser() -> argparse.ArgumentParser:
    common = Parser(add_help=False)
    common.add_argument("--config", metavar="FILE",
                        help="profile YAML, or the name of a shipped one (default, paper); "
                             "default: the built-in default profile")
    common.add_argument("--set", metavar="SECTION.KEY=VALUE", action="append", default=[],
                        help="override one profile key; repeatable")
    return common


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="slicerd",
        description="Printer-integrated slicing daemon: picks the build direction and layer "
                    "height (GSO), slices, writes Marlin G-code and streams it to a printer.",
        epilog=f"Every COMMAND takes --help. Numbers: {NEGATIVE_HELP}.")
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
    except PermissionError as exc:
        # a folder or file of another user (the daemon's 0700 work folder, ...)
        what = f"{exc.filename}: " if exc.filename else ""
        print(f"slicerd: {what}permission denied (it belongs to another user, or its mode "
              f"does not let you in)", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("slicerd: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        if not _stdout_is_broken():
            raise
        return 141  # 128 + SIGPIPE: what `head`'s writer gets from a shell tool


def _stdout_is_broken() -> bool:
    """True when standard output's reader has gone away (its pipe polls as an error).
    Standard output is then pointed at the null device, so the interpreter's flush
    at exit stays quiet."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, ValueError, OSError):
        return False
    poller = select.poll()
    poller.register(fd, select.POLLOUT)
    if not any(events & (select.POLLERR | select.POLLHUP) for _, events in poller.poll(0)):
        return False
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, fd)
    os.close(devnull)
    return True


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
