"""Print progress in the terminal, and the kernels' first compile (issue 14, item 8).

Before: ``slicerd print`` showed nothing unless stderr was a terminal, its ETA was
the elapsed time per confirmed line (about 100 s left of a 3.5 s print in its
first second: heating and homing are a few lines that take long); ``slicerd run``
logged nothing between "printing" and "done"; nothing was said while the
kernels compiled on a first run.
"""

from __future__ import annotations

import io
import re
import time

import pytest

from conftest import REPO
from daemon.config import load_config
from daemon.link.host import load_job
from daemon.progress import (EtaTracker, StepReporter, TimeMarks, parse_duration,
                             progress_bar, progress_line, read_time_marks)

SAMPLE = REPO / "gcode" / "samples" / "tilted-cube.stl"


@pytest.fixture(scope="module")
def cube_gcode(tmp_path_factory):
    from gcode.pipeline import run_pipeline

    out = tmp_path_factory.mktemp("progress") / "tilted-cube.gcode"
    run_pipeline(SAMPLE, load_config(), out, measure=False)
    return out


def header_value(path, pattern):
    for line in path.read_text().splitlines():
        m = re.search(pattern, line)
        if m:
            return m.group(1)
    raise AssertionError(pattern)


def test_the_marks_of_slicerds_gcode(cube_gcode):
    marks = read_time_marks(cube_gcode)
    assert marks.commands == len(load_job(cube_gcode))
    assert marks.total_s == float(header_value(cube_gcode, r"estimated printing time: .*\((\d+) s\)"))
    assert len(marks.layers) == int(header_value(cube_gcode, r"; layer height: .*?(\d+) layers"))
    fractions = [f for _, f in marks.marks]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    # every layer starts with an M73: the marks' lines are the layers' first commands
    assert set(marks.layers) <= {line for line, _ in marks.marks}
    assert marks.time_fraction(0) == 0.0 and marks.time_fraction(marks.commands) == 1.0
    assert marks.layer_at(0) == 0 and marks.layer_at(marks.commands) == len(marks.layers)


def test_other_slicers_headers(tmp_path):
    prusa = tmp_path / "prusa.gcode"
    prusa.write_text("; estimated printing time (normal mode) = 1h 2m 3s\nM73 P0 R62\nG28\n"
                     ";LAYER_CHANGE\nG1 X1\nM73 P50 R31\n;LAYER_CHANGE\nG1 X2\nG1 X3\n")
    m = read_time_marks(prusa)
    assert m.total_s == 3723 and m.commands == 6 and m.layers == (2, 4)
    assert m.time_fraction(3) == 0.5 and m.time_fraction(4) == pytest.approx(2 / 3)
    cura = tmp_path / "cura.gcode"
    cura.write_text(";FLAVOR:Marlin\n;TIME:200\nG28\n;LAYER:0\nG1 X1\n;TIME_ELAPSED:50\n"
                    ";LAYER:1\nG1 X2\nG1 X3\nG1 X4\n;TIME_ELAPSED:200\n")
    m = read_time_marks(cura)
    assert m.total_s == 200 and m.commands == 5 and m.layers == (1, 2)
    assert m.time_fraction(2) == pytest.approx(0.25)
    assert m.time_fraction(4) == pytest.approx(0.25 + 0.75 * 2 / 3)
    bare = tmp_path / "bare.gcode"
    bare.write_text("G28\nG1 X1\nG1 X2\nG1 X3\n")
    m = read_time_marks(bare)
    assert m.total_s is None and m.marks == ()
    # no estimate: the elapsed time per line
    e = EtaTracker(m).update(1, 10.0)
    assert e.percent == 25.0 and e.eta_s == pytest.approx(30.0)
    assert parse_duration("2d 3h") == 2 * 86400 + 3 * 3600 and parse_duration("soon") is None


def test_the_eta_follows_a_slower_printer_after_heating():
    """A printer 1.5 times slower than the estimate, heating 120 s first: the
    ETA is the estimate while it heats and moves to the truth as it prints."""
    marks = TimeMarks(commands=1000, total_s=1000.0,
                      marks=tuple((10 + 99 * k, k / 10) for k in range(11)), layers=())
    tracker = EtaTracker(marks)
    assert tracker.update(5, 60.0).eta_s == 1000.0          # heating: nothing printed yet
    truth_total = 120 + 1.5 * 1000
    errors = []
    for k in range(1, 10):
        lines = 10 + 99 * k
        elapsed = 120 + 1.5 * 100 * k
        eta = tracker.update(lines, elapsed).eta_s
        errors.append(abs(eta - (truth_total - elapsed)) / (truth_total - elapsed))
    assert errors[0] < 0.35 and max(errors[3:]) < 0.1, errors
    assert errors == sorted(errors, reverse=True)


def printer_seconds(commands: list[str], heating_s: float) -> list[float]:
    """Seconds each command takes on a simple printer, another model than the
    G-code's estimate: the virtual printer's (distance / feedrate, no
    acceleration), and ``heating_s`` for each heating wait."""
    from daemon.link.planner import Position

    pos, seconds = Position(), []
    for command in commands:
        code, *words = command.split()
        values = {w[0].upper(): float(w[1:]) for w in words if len(w) > 1 and w[0].isalpha()}
        took = 0.0
        if code in ("G0", "G1"):
            took = pos.move(values)
        elif pos.apply(code, values):
            pass
        elif code in ("M109", "M190"):
            took = heating_s
        seconds.append(took)
    return seconds


def test_the_eta_is_near_the_truth_from_the_first_percent(cube_gcode):
    """The cube's G-code on a printer that is not the estimate's (no
    acceleration, 90 s per heating wait): from 2 % of the print on, the ETA is
    within 35 % of the time really left, and within 15 % (+1 % of the whole)
    from a third on; the
    elapsed time per line (what the host alone knows) is several times off at
    first."""
    commands = load_job(cube_gcode)
    took = printer_seconds(commands, heating_s=90.0)
    total = sum(took)
    tracker = EtaTracker(read_time_marks(cube_gcode))
    elapsed, checked = 0.0, 0
    naive_errors = []
    for done, seconds in enumerate(took, 1):
        elapsed += seconds
        if done % 20:
            continue
        e = tracker.update(done, elapsed, len(commands))
        left = total - elapsed
        printed = (elapsed - 180.0) / (total - 180.0)       # of the time after heating
        if 0.02 <= printed <= 0.95:
            bound = 0.35 * left if printed < 1 / 3 else 0.15 * left + 0.01 * total
            assert abs(e.eta_s - left) <= bound, (done, printed, e, left)
            checked += 1
            if printed < 0.1:
                naive = elapsed / done * (len(commands) - done)
                naive_errors.append(abs(naive - left) / left)
    assert checked > 100 and min(naive_errors) > 1.0, naive_errors[:5]


def test_slicerd_print_shows_a_line_every_ten_percent(cube_gcode, capsys, virtual_printer):
    from daemon.cli import main

    printer = virtual_printer(time_scale=0.003)
    code = main(["print", str(cube_gcode), "--port", printer.path])
    out = capsys.readouterr().out.splitlines()
    assert code == 0 and out[-1].startswith("done: printed")
    lines = out[:-1]
    pattern = re.compile(r"^printing: (\d+) % \(layer (\d+)/(\d+)\), (\d+):(\d\d) left$")
    parsed = [pattern.match(line) for line in lines]
    assert lines and all(parsed), lines
    percents = [int(m.group(1)) for m in parsed]
    layers = [int(m.group(2)) for m in parsed]
    assert len(lines) <= 9 and percents == sorted(set(percents)) and layers == sorted(layers)
    assert all(p >= 10 * (i + 1) for i, p in enumerate(percents))
    assert {int(m.group(3)) for m in parsed} == {len(read_time_marks(cube_gcode).layers)}


def test_the_live_bar_rewrites_one_line(cube_gcode):
    from daemon.cli.serial import ProgressShow
    from daemon.link.host import Progress

    out = io.StringIO()
    show = ProgressShow(str(cube_gcode), out, live=True, time_scale=1.0)
    total = read_time_marks(cube_gcode).commands
    for k in range(0, 11):
        show(Progress("printing" if k < 10 else "done", total * k // 10, total, 0, 10.0 * k,
                      5.0 * k, None, 0, 0))
    show.end()
    text = out.getvalue()
    assert text.endswith("\n") and text.count("\n") == 1
    frames = [f.rstrip() for f in text.rstrip("\n").split("\r") if f]
    assert len(frames) == 11 and all(
        re.match(r"^\[[#-]{30}\] +\d+ %  layer \d+/\d+  \d+:\d\d left", f) for f in frames), frames
    assert frames[0].startswith("[" + "-" * 30 + "]   0 %")
    assert frames[-1].startswith("[" + "#" * 30 + "] 100 %") and frames[-1].endswith("done")


def test_step_reporter_and_formats():
    steps = StepReporter(10)
    assert [p for p in (0, 5, 10, 12, 35, 36, 99.9, 100) if steps.due(p)] == [10, 35, 99.9]
    marks = TimeMarks(100, 600.0, ((0, 0.0),), (0, 50))
    e = EtaTracker(marks).update(60, 30.0)
    assert progress_line(e) == f"{e.percent:.0f} % (layer 2/2), {int(e.eta_s // 60)}:" \
                               f"{int(round(e.eta_s)) % 60:02d} left"
    assert progress_bar(e).startswith("[" + "#" * round(0.3 * e.percent) + "-")


# -- the kernels' first compile --------------------------------------------------

def test_the_cli_says_once_that_the_kernels_are_being_compiled(monkeypatch, capsys):
    from gcode import pipeline
    from daemon.cli import load_kernels_telling

    monkeypatch.setattr(pipeline, "load_kernels", lambda: time.sleep(0.4) or 0.4)
    terminal = io.StringIO()
    load_kernels_telling(slow_after_s=0.1, out=terminal)
    assert terminal.getvalue().count("\n") == 1
    assert "numba compiles them on the first run" in terminal.getvalue()
    # stderr that is no terminal (a script's) keeps its one line for errors
    load_kernels_telling(slow_after_s=0.1)
    assert capsys.readouterr().err == ""
    monkeypatch.setattr(pipeline, "load_kernels", lambda: 0.0)
    fast = io.StringIO()
    load_kernels_telling(slow_after_s=0.1, out=fast)
    time.sleep(0.2)
    assert fast.getvalue() == ""


def test_the_daemons_worker_reports_its_kernels():
    from daemon.worker import Worker

    worker = Worker(60, 1024)
    calls = []
    state = worker.warm_up(lambda: calls.append(time.monotonic()), slow_after_s=0.0)
    # the session's first process loaded them (conftest): from the cache here
    assert state is not None and state.get("compiled") is False and state["seconds"] > 0
    assert len(calls) == 1
    calls.clear()
    assert worker.warm_up(lambda: calls.append(1), slow_after_s=30.0) == state and not calls
