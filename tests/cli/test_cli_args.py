"""Options that take numbers accept negative values (issue 14, item 9).

argparse alone reads ``--direction -0.08,0.97,-0.24`` (or ``--layer-height
-1e-3``) as an unknown option and ends with "expected one argument": the
direction ``slicerd optimize`` prints could not be pasted back.
"""

import argparse
import json
import os
import subprocess
import sys

import pytest

from conftest import REPO
from daemon.cli import NEGATIVE_HELP, build_parser, main, numbers

SAMPLE = REPO / "gcode" / "samples" / "tilted-cube.stl"


def subcommands(parser, prefix=()):
    """(words, parser) of every subcommand, nested ones included."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield (*prefix, name), sub
                yield from subcommands(sub, (*prefix, name))


def numeric_options():
    """(words, parser, action) of every option whose value is a number or numbers."""
    found = []
    for words, parser in subcommands(build_parser()):
        for action in parser._actions:
            if action.option_strings and action.type in (int, float, numbers):
                found.append((words, parser, action))
    return found


def positionals_for(parser) -> list[str]:
    """Values that satisfy the subcommand's required positional arguments."""
    values = []
    for action in parser._actions:
        if action.option_strings or isinstance(action, argparse._SubParsersAction):
            continue
        if action.nargs in ("?", "*"):
            continue
        values.append("3" if action.type is int else "model.stl")
    return values


NEGATIVE = {int: ("-7", -7), float: ("-2.5e-1", -0.25), numbers: ("-0.08,0.97,-0.24",
                                                                  "-0.08,0.97,-0.24")}


def test_the_numeric_options_are_found():
    names = {(w[-1], a.option_strings[-1]) for w, _, a in numeric_options()}
    # a sample of what must be there (the test below covers every one found)
    assert {("slice", "--direction"), ("slice", "--layer-height"), ("slice", "--infill"),
            ("print", "--baud"), ("virtual-printer", "--time-scale"),
            ("compare", "--grid")} <= names


@pytest.mark.parametrize("words,parser,action", numeric_options(),
                         ids=lambda v: v.option_strings[-1] if isinstance(v, argparse.Action)
                         else (" ".join(v) if isinstance(v, tuple) else ""))
def test_every_numeric_option_takes_a_negative_value(words, parser, action):
    text, value = NEGATIVE[action.type]
    args = build_parser().parse_args(
        [*words, *positionals_for(parser), action.option_strings[-1], text])
    assert getattr(args, action.dest) == value
    # and joined with '=', as the help says
    joined = build_parser().parse_args(
        [*words, *positionals_for(parser), f"{action.option_strings[-1]}={text}"])
    assert getattr(joined, action.dest) == value


def test_an_option_value_that_only_looks_negative_is_left_alone():
    # a flag followed by a negative positional, and '--' ending the options
    args = build_parser().parse_args(["queue", "move", "4", "-1"])
    assert (args.job, args.position) == (4, -1)
    args = build_parser().parse_args(["slice", "--layer-height", "0.2", "--", "-model.stl"])
    assert args.model == "-model.stl" and args.layer_height == 0.2


def test_the_help_says_the_equals_form_works(capsys):
    with pytest.raises(SystemExit):
        main(["slice", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "--direction=-0.08,0.97,-0.24" in out
    with pytest.raises(SystemExit):
        main(["--help"])
    assert " ".join(NEGATIVE_HELP.split()) in " ".join(capsys.readouterr().out.split())


def test_slice_takes_a_pasted_direction_with_a_negative_first_component():
    proc = subprocess.run([sys.executable, "-m", "daemon.cli", "slice", str(SAMPLE),
                           "--direction", "-0.08,0.97,-0.24", "--layer-height", "2e-1",
                           "--json"], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert proc.returncode == 0, proc.stderr
    record = json.loads(proc.stdout)
    norm = (0.08 ** 2 + 0.97 ** 2 + 0.24 ** 2) ** 0.5
    assert record["direction"] == pytest.approx([-0.08 / norm, 0.97 / norm, -0.24 / norm])
    assert record["layer_height_mm"] == pytest.approx(0.2)
    assert record["method"].startswith("fixed")


def test_a_negative_value_out_of_range_is_one_line_naming_the_option():
    proc = subprocess.run([sys.executable, "-m", "daemon.cli", "slice", str(SAMPLE),
                           "--layer-height", "-1e-3"], capture_output=True, text=True,
                          cwd=REPO, timeout=300)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "--layer-height -0.001" in proc.stderr


def test_output_into_a_closed_pipe_ends_quietly_with_141():
    """`slicerd config | head -0`: the reader is gone before the first write. The
    command ends with 141 (128 + SIGPIPE, as a shell tool's writer would) and no
    traceback, neither from the command nor from the interpreter's flush at exit."""
    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        done = subprocess.run([sys.executable, "-m", "daemon.cli", "config"], cwd=REPO,
                              stdout=write_end, stderr=subprocess.PIPE, timeout=60)
    finally:
        os.close(write_end)
    assert done.returncode == 141, done.stderr.decode()
    assert done.stderr == b""


def test_a_broken_pipe_that_is_not_standard_output_keeps_its_traceback(monkeypatch):
    """Only standard output's reader going away is quiet: a socket's broken pipe
    inside a command is a bug's (or a link's) and propagates."""
    import daemon.cli.config as config_command

    def run(args):
        raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr(config_command, "run", run)
    with pytest.raises(BrokenPipeError):
        main(["config"])
