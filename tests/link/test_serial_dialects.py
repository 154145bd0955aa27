"""Every firmware dialect of the virtual printer, from its table entry to a sliced job
of more than 20,000 lines streamed through it by ``slicerd print``.

The table (:data:`daemon.link.dialects.DIALECTS`) is checked entry by entry against
the host's parsers: each dialect's M115 is recognised as itself, its halt is a known
halt, its line errors are not fatal and its resend requests name the line.
"""

from __future__ import annotations

import pytest

from daemon.link import dialects, protocol
from daemon.link.dialects import DIALECTS
from daemon.link.host import DONE, FAILED
from daemon.link.virtual_printer import PrinterOptions
from sliced_job import MIN_COMMANDS, job_commands, make_sliced_job
from test_serial_host import rig  # noqa: F401  (the fixture)
from test_serial_lossless import executed, print_json, start_virtual_printer, stop

NAMES = sorted(DIALECTS)


@pytest.fixture(scope="session")
def sliced_job(tmp_path_factory):
    return make_sliced_job(tmp_path_factory)


@pytest.mark.parametrize("name", NAMES)
def test_m115_is_recognised_as_its_own_dialect(name):
    d = DIALECTS[name]
    line = d.m115.format(firmware=d.firmware_name, extra="")
    reply = protocol.parse_reply(("ok " if d.m115_in_ok else "") + line)
    assert reply.info["FIRMWARE_NAME"]
    assert dialects.recognise(reply.info) == name


@pytest.mark.parametrize("name", [n for n in NAMES if DIALECTS[n].boot])
def test_the_boot_banner_is_recognised_as_its_own_dialect(name):
    assert dialects.recognise_banner(DIALECTS[name].boot) == name


def test_a_banner_that_names_no_firmware_is_not_recognised():
    assert dialects.recognise_banner(["start", "ok", "echo:busy: processing"]) is None
    assert dialects.recognise({"FIRMWARE_NAME": "Sprinter"}) is None


@pytest.mark.parametrize("name", NAMES)
def test_the_halt_is_known_and_line_errors_are_not(name):
    d = DIALECTS[name]
    assert protocol.known_halt(d.halt) is not None, d.halt
    for outcome in d.line_errors:
        reply = protocol.parse_reply(d.line_error(outcome, 13, 15))
        assert reply.kind == protocol.ERROR and not reply.fatal, reply.text
    if d.checks_line_numbers:
        assert protocol.parse_reply(d.resend.format(n=14)).line_number == 14


@pytest.mark.parametrize("name", NAMES)
def test_the_temperature_report_parses(name):
    d = DIALECTS[name]
    temps = protocol.parse_temperatures(d.temperature_report(201.5, 210.0, 60.0, 60.0, 127, 0))
    hotend = temps.get("T") or temps.get("T0")
    assert hotend == protocol.Temperature(201.5, 210.0)
    assert temps["B"] == protocol.Temperature(60.0, 60.0)
    assert protocol.parse_reply("ok " + d.temperature_report(25, 0, 25, 0, 0, 0)).temperatures


def test_an_unknown_firmware_is_refused_with_the_known_names():
    with pytest.raises(ValueError, match="expected one of .*klipper.*marlin2"):
        PrinterOptions(firmware="sprinter").check()


@pytest.mark.timeout(60)
@pytest.mark.parametrize("name", NAMES)
def test_the_host_recognises_the_firmware_and_a_halt_in_its_words_fails_the_job(rig, name):
    printer, host = rig(firmware=name, halt_after_lines=200)
    info = host.connect()
    assert info.dialect == name
    job = [f"G1 X{i % 50} Y{i % 7} F6000" for i in range(2000)]
    result = host.stream(job)
    assert result.state == FAILED
    words = protocol.error_message(DIALECTS[name].halt) or DIALECTS[name].halt
    assert words in result.message, result.message
    assert result.lines <= 200


@pytest.mark.timeout(240)
@pytest.mark.parametrize("name", NAMES)
def test_a_sliced_job_through_faults_arrives_exactly_in_every_dialect(sliced_job, tmp_path,
                                                                       name):
    commands = job_commands(sliced_job)
    assert len(commands) >= MIN_COMMANDS
    assert "M105" not in commands
    log = tmp_path / "accepted.log"
    # Klipper's pty is a local pipe that neither damages bytes nor loses answers, and
    # Klipper checks no checksum: a damaged line would run damaged whatever the host
    # did, so its run is clean. Every other dialect gets 1 % damaged lines (probes
    # among them), 0.5 % lost oks.
    faults = [] if name == "klipper" else ["--corrupt-rate", "0.01", "--drop-ok-rate", "0.005"]
    printer, port = start_virtual_printer("--firmware", name, "--time-scale", "0",
                                          "--seed", "7", *faults, "--log", str(log))
    try:
        record = print_json(sliced_job, port, 220)
    finally:
        stop(printer)
    assert record["result"] == DONE and record["lines"] == len(commands), record
    if faults:
        assert record["resends"] > 50
    # the job exactly, beside it only whole M105 probes, nothing damaged ran
    assert executed(log) == commands
    assert record["probes"] > 0


@pytest.mark.timeout(60)
@pytest.mark.parametrize("name", [n for n in NAMES if DIALECTS[n].checks_line_numbers])
def test_a_reset_mid_job_interrupts_it_with_or_without_a_banner(rig, name):
    # A board without a boot banner (RRF on USB) says nothing when it resets; its
    # request for line 1 says it: the job is interrupted, not printed again.
    printer, host = rig(firmware=name, reset_after_lines=300)
    result = host.stream([f"G1 X{i % 50} Y{i % 7} F6000" for i in range(3000)])
    assert result.state == "interrupted", result.message
    assert 250 <= result.lines <= 300
    # nothing of the job ran a second time (the safe stop's lines may follow: heaters off
    # again on a board that reset is harmless)
    executed = [e.split(" ", 1)[1] for e in printer.accepted_log
                if e.startswith("N") and " G1 X" in e]
    assert len(executed) == len(set(executed)) <= 300
