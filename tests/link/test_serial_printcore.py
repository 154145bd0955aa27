"""A real third-party host against our printer: Printrun's ``printcore`` streams a
sliced job through ``slicerd virtual-printer`` (a separate process, a real pty).

printcore numbers the job from ``N0`` after ``N-1 M110 N-1*<cs>``, which Marlin
takes because it reads N with ``strtol``; so must we, or line 0 is never run.
"""

from __future__ import annotations

import time

import pytest

from sliced_job import MIN_COMMANDS, job_commands, make_sliced_job
from test_serial_lossless import start_virtual_printer, stop

printcore = pytest.importorskip("printrun.printcore")
gcoder = pytest.importorskip("printrun.gcoder")


@pytest.fixture(scope="session")
def sliced_job(tmp_path_factory):
    return make_sliced_job(tmp_path_factory)


def numbered_job_lines(log_text: str) -> list[str]:
    """Numbered commands the printer executed, without printcore's M110 resets."""
    out = []
    for entry in log_text.splitlines():
        number, _, command = entry.partition(" ")
        if number.startswith("N") and not command.startswith("M110"):
            out.append(command)
    return out


@pytest.mark.timeout(300)
def test_printcore_streams_a_sliced_job_and_the_printer_runs_every_line(sliced_job, tmp_path):
    commands = job_commands(sliced_job)
    assert len(commands) >= MIN_COMMANDS
    log = tmp_path / "accepted.log"
    printer, port = start_virtual_printer("--time-scale", "0", "--log", str(log))
    core = printcore.printcore()
    try:
        core.connect(port, 115200)
        deadline = time.monotonic() + 20
        while not core.online and time.monotonic() < deadline:
            time.sleep(0.05)
        assert core.online, "printcore never saw the printer answer"
        assert core.startprint(gcoder.LightGCode(sliced_job.read_text().splitlines()))
        deadline = time.monotonic() + 280
        while core.printing and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not core.printing, "printcore did not finish in time"
        time.sleep(0.3)                     # the last oks and the final M110
    finally:
        core.disconnect()
        stop(printer)
    text = log.read_text()
    numbered = [entry for entry in text.splitlines() if entry.startswith("N")]
    assert numbered[0] == "N-1 M110 N-1"                     # taken, as Marlin takes it
    assert numbered[1].startswith("N0 ")                     # so printcore's line 0 ran
    assert numbered_job_lines(text) == commands
