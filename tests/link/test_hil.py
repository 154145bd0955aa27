"""The virtual printer as a product (docs/testing.md): its state and run-time faults through
the public API (``daemon.testing``), the pytest plugin's fixture and markers, and real
printers' sessions replayed (``tests/link/serial_logs``) against slicerd's own host."""

from __future__ import annotations

import subprocess
import sys
import time
from contextlib import closing
from dataclasses import fields, replace
from pathlib import Path

import pytest

from conftest import REPO
from daemon.link import protocol
from daemon.link.dialects import CHECKSUM, NO_CHECKSUM, dialect
from daemon.link.host import DONE, FAILED, PrintHost
from daemon.link.protocol import format_line
from daemon.link.replay import parse_log, recording, recording_from_text, temperature_template
from daemon.testing import PrinterOptions, options
from test_serial_host import FAST, executed_job_lines, spiral_gcode
from test_serial_printer import Wire

pytestmark = pytest.mark.timeout(60)

LOGS = Path(__file__).parent / "serial_logs"
MARLIN, PRUSA, KLIPPER = (LOGS / "marlin2-advanced-ok.serial.log", LOGS / "prusa-mk3s.serial.log",
                          LOGS / "klipper.serial.log")


def wire_to(printer) -> Wire:
    wire = Wire(printer.path)
    if printer.dialect.boot:
        wire.lines_until(lambda line: line == printer.dialect.boot[-1])
    return wire


# ------------------------------------------------------------------ the library's API
def test_the_printer_tells_its_state_and_waits_for_a_command(virtual_printer):
    printer = virtual_printer(time_scale=0)
    with closing(wire_to(printer)) as wire:
        for i, command in enumerate(["M110 N0", "M104 S215", "M140 S60", "G1 X12.5 Y7 Z0.3 F3000",
                                     "M106 S200", "G92 E4"]):
            wire.send(format_line(i, command))
            wire.until_ok()
        wire.send("M107")
        assert printer.wait_for("m107") == (None, "M107")        # unnumbered, any case
        entry = printer.wait_for("M104")
        assert (entry.number, entry.command) == (1, "M104 S215")
        assert printer.wait_for("G1 X12.5 Y7 Z0.3 F3000").number == 3
        assert printer.temperatures["T"].target_c == 215
        assert printer.temperatures["T"].temp_c == pytest.approx(215)   # time_scale 0
        assert printer.temperatures["B"].target_c == 60
        assert printer.position == {"X": 12.5, "Y": 7.0, "Z": 0.3, "E": 4.0}
        assert printer.fan_pwm == 0 and "M106 S200" in [e.command for e in printer.executed]
        assert [str(e) for e in printer.executed][:2] == ["N0 M110 N0", "N1 M104 S215"]
        with pytest.raises(TimeoutError, match="did not execute 'M109'.*M107"):
            printer.wait_for("M109", timeout_s=0.2)


def test_the_planner_queue_fills_with_moves_that_take_their_time(virtual_printer):
    printer = virtual_printer(time_scale=1.0)
    with closing(wire_to(printer)) as wire:
        wire.send(*(format_line(i, f"G1 X{10 * i} F6000") for i in range(1, 6)))
        printer.wait_for("G1 X50")
        assert 3 <= printer.planner_queue <= 5       # 100 ms moves: queued, not yet done
        assert printer.wait_drained(5.0)
        deadline = time.monotonic() + 2.0
        while printer.planner_queue and time.monotonic() < deadline:
            time.sleep(0.02)
        assert printer.planner_queue == 0


def test_run_time_faults_halt_reset_lost_oks_runaway_and_disconnect(virtual_printer):
    printer = virtual_printer(time_scale=0)
    with closing(wire_to(printer)) as wire:
        printer.drop_oks(2)
        wire.send("M105", "M105", "G4 P0")
        printer.wait_for("G4")
        assert wire.until_ok() == ["ok"]                     # the two M105 oks were lost
        assert printer.stats.oks_dropped == 2
        printer.reset()
        assert wire.lines_until(lambda line: line == "start")[-1] == "start"
        wire.lines_until(lambda line: line == printer.dialect.boot[-1])
        wire.send("M104 S200")
        printer.wait_for("M104")
        printer.halt("MAXTEMP triggered, system stopped! Heater_ID: 0")
        assert wire.lines_until(lambda line: "kill()" in line)[-2:] == [
            "Error:MAXTEMP triggered, system stopped! Heater_ID: 0",
            "Error:Printer halted. kill() called!"]
        assert printer.halted and printer.temperatures["T"].target_c == 0
        printer.reset()
        wire.lines_until(lambda line: line == "start")
        assert not printer.halted
        wire.send("M140 S50")
        printer.wait_for("M140 S50")
        printer.thermal_runaway()
        assert wire.lines_until(lambda line: "kill()" in line)[-2] == \
            "Error:" + protocol.ERR_THERMAL_RUNAWAY + "0"
        assert printer.temperatures["B"].target_c == 0
        printer.disconnect()
        assert printer.wait_closed(2.0)



def test_a_halts_words_go_out_only_once_the_board_has_halted_with_its_heaters_off(
        virtual_printer):
    """A host that has read the halt's words sees the halt: a loaded CI machine read
    ``kill() called!`` before the board's state said halted (the words went first)."""
    printer = virtual_printer(time_scale=0)
    seen = []
    send = printer._send

    def spy(text):
        heaters = printer._heaters.by_name
        seen.append((text, printer.halted, heaters["T"].target_c, heaters["B"].target_c))
        send(text)

    printer._send = spy
    with closing(wire_to(printer)) as wire:
        wire.send("M104 S200")
        wire.send("M140 S60")
        printer.wait_for("M140")
        printer.halt("MAXTEMP triggered, system stopped! Heater_ID: 0")
        wire.lines_until(lambda line: "kill()" in line)
    assert ("Error:Printer halted. kill() called!", True, 0.0, 0.0) in seen

def test_options_are_checked_by_name():
    with pytest.raises(ValueError, match=r"unknown option 'firmwar'.*firmware"):
        options(firmwar="prusa")
    with pytest.raises(ValueError, match="firmware 'sprinter'"):
        options(firmware="sprinter")
    with pytest.raises(ValueError, match="no-such.log"):
        options(replay="/nonexistent/no-such.log")
    assert options(firmware="klipper", time_scale=0) == PrinterOptions(firmware="klipper",
                                                                        time_scale=0)


def test_the_docs_name_every_option_of_the_printer():
    page = (REPO / "docs" / "testing.md").read_text(encoding="utf-8")
    missing = [f.name for f in fields(PrinterOptions) if f"- `{f.name}` (default" not in page]
    assert not missing, f"docs/testing.md lacks the options {missing}"


# ------------------------------------------------------------------ the plugin
@pytest.mark.firmware("all")
@pytest.mark.virtual_printer(time_scale=0)
def test_the_firmware_marker_runs_a_test_in_every_dialect(virtual_printer,
                                                          virtual_printer_firmware):
    printer = virtual_printer()
    assert printer.dialect.name == virtual_printer_firmware
    host = PrintHost(printer.path, FAST)
    try:
        info = host.connect()
        assert info.dialect == virtual_printer_firmware
    finally:
        host.close()


@pytest.mark.virtual_printer(time_scale=0, bufsize=2)
class TestTheOptionsMarker:
    @pytest.mark.virtual_printer(bufsize=3)
    def test_the_closest_marker_wins_and_the_call_wins_over_both(self, virtual_printer):
        assert virtual_printer().options.bufsize == 3
        assert virtual_printer().options.time_scale == 0
        assert virtual_printer(bufsize=7).options.bufsize == 7


# ------------------------------------------------------------------ replay
def test_the_session_logs_are_read_and_other_lines_skipped():
    text = MARLIN.read_text()
    exchanges = parse_log(text)
    assert exchanges[0].text == "start" and exchanges[0].direction == "Recv"
    assert not any("monitoring state" in e.text for e in exchanges)
    assert exchanges[1].t_s - exchanges[0].t_s == pytest.approx(0.002, abs=1e-6)
    with pytest.raises(ValueError, match="my.log: no 'Send:'/'Recv:' lines"):
        recording_from_text("Changing monitoring state\n", "my.log")


def test_a_temperature_report_becomes_its_template():
    template = temperature_template("T:24.8 /0.0 B:24.4 /0.0 T0:24.8 /0.0 @:0 B@:0 P:0.0 A:29.1")
    assert template == ("T:{t:.1f} /{tt:.1f} B:{b:.1f} /{bt:.1f} T0:{t:.1f} /{tt:.1f} @:{tp} "
                        "B@:{bp} P:0.0 A:29.1")
    assert template.format(t=210, tt=215, b=60, bt=60, tp=5, bp=9) == \
        "T:210.0 /215.0 B:60.0 /60.0 T0:210.0 /215.0 @:5 B@:9 P:0.0 A:29.1"


def recorded_replies(path: Path, command: str) -> list[str]:
    """The printer's answer to ``command`` in a session log, up to its ok."""
    exchanges = parse_log(path.read_text())
    at = next(i for i, e in enumerate(exchanges)
              if e.direction == "Send" and e.text.split("*")[0].split(" ", 1)[-1] == command)
    out = []
    for e in exchanges[at + 1:]:
        if e.direction == "Recv":
            out.append(e.text)
            if e.text.startswith("ok"):
                return out
    return out


@pytest.mark.parametrize("log, firmware", [(MARLIN, "marlin2"), (PRUSA, "prusa"),
                                           (KLIPPER, "klipper")], ids=["marlin2", "prusa", "klipper"])
def test_a_replayed_printer_has_the_recorded_banner_m115_and_capabilities(virtual_printer, log,
                                                                          firmware):
    recorded = recording(log)
    # a firmware without a banner (Klipper) does not reset when the port opens: a reset
    # would be a race with the first line sent, which nothing says when to send
    printer = virtual_printer(replay=log, time_scale=0, reset_on_open=bool(recorded.dialect.boot))
    wire = Wire(printer.path)
    try:
        boot = recorded.dialect.boot
        if boot:
            assert wire.lines_until(lambda line: line == boot[-1]) == list(boot)
        wire.send("M115")
        answer = wire.until_ok()
        # the recorded words, and ADVANCED_OK's ok form where the recording had it
        expected = recorded_replies(log, "M115")
        assert [line for line in answer if not line.startswith("ok")] == \
            [line for line in expected if not line.startswith("ok")]
        assert answer[-1].split(" N")[0].split(" P")[0] == expected[-1].split(" N")[0]
        wire.send("M105")
        reply = wire.until_ok()[-1]
        assert protocol.parse_temperatures(reply).keys() == \
            protocol.parse_temperatures(recorded_replies(log, "M105")[-1]).keys()
        wire.send("M8")
        assert wire.until_ok()[0] == recorded_replies(log, "M8")[0]     # its unknown words
    finally:
        wire.close()
    host = PrintHost(printer.path, FAST)
    try:
        info = host.connect()
        fields_recorded = protocol.firmware_fields(
            next(line for line in expected if "FIRMWARE_NAME" in line).removeprefix("ok "))
        assert info.firmware == fields_recorded and info.dialect == firmware
        caps = [line for line in expected if line.startswith("Cap:")]
        assert {name for name, on in info.capabilities.items() if on} == \
            {line.split(":")[1] for line in caps if line.endswith(":1")}
    finally:
        host.close()


@pytest.mark.parametrize("log", [MARLIN, PRUSA], ids=lambda p: p.name.split(".")[0])
def test_a_replayed_printer_refuses_damaged_lines_in_its_words_and_the_job_arrives(
        virtual_printer, log):
    printer = virtual_printer(replay=log, time_scale=0, corrupt_rate=0.03, seed=5)
    host = PrintHost(printer.path, replace(FAST, mode="window"))
    try:
        job = spiral_gcode(400)
        result = host.stream(job)
        assert result.state == DONE, result.message
        assert executed_job_lines(printer) == job
        assert result.resends > 0
    finally:
        host.close()
    recorded = [e.text for e in parse_log(log.read_text()) if e.direction == "Recv"]
    checksum_words = next(t for t in recorded if "checksum" in t).rsplit(":", 1)[0]
    said = [line.split(" Recv: ", 1)[1] for line in printer.transcript() if " Recv: " in line]
    assert any(line.startswith(checksum_words) for line in said)
    # an ADVANCED_OK recording gives ADVANCED_OK's oks
    advanced = any(t.startswith("ok N") and " P" in t for t in recorded)
    assert any(line.startswith("ok N") for line in said) == advanced


@pytest.mark.parametrize("log", [MARLIN, PRUSA, KLIPPER], ids=lambda p: p.name.split(".")[0])
def test_a_replayed_halt_fails_the_job_in_the_recorded_words(virtual_printer, log):
    printer = virtual_printer(replay=log, time_scale=0, halt_after_lines=50)
    host = PrintHost(printer.path, FAST)
    try:
        result = host.stream(spiral_gcode(300))
        assert result.state == FAILED
        assert recording(log).dialect.halt.split("Error:")[-1].strip("! ")[:30] in result.message
    finally:
        host.close()


def test_a_replayed_prusa_leaves_its_halt_with_m999_and_klipper_with_firmware_restart():
    assert recording(PRUSA).dialect.restart == "M999"
    assert recording(KLIPPER).dialect.restart == "FIRMWARE_RESTART"
    assert recording(MARLIN).dialect.restart == ""      # only a reset leaves Marlin's kill()


def test_what_a_recording_never_showed_is_the_recognised_dialects_default():
    marlin, prusa = recording(MARLIN).dialect, recording(PRUSA).dialect
    # neither session refused a line without a checksum: Marlin's words for it
    assert marlin.line_errors[NO_CHECKSUM] == dialect("marlin2").line_errors[NO_CHECKSUM]
    assert prusa.line_errors[NO_CHECKSUM] == dialect("prusa").line_errors[NO_CHECKSUM]
    # what they did show is theirs, not the default's
    assert marlin.boot[1] == "echo:Marlin 2.1.2.1" != dialect("marlin2").boot[1]
    assert prusa.halt.startswith("Error:Printer stopped due to errors")
    klipper = recording(KLIPPER).dialect
    assert (klipper.busy, klipper.checks_line_numbers) == ("", False)   # Klipper's own


def test_replay_timing_gives_the_recorded_boot_gaps(virtual_printer):
    gaps = recording(PRUSA).boot_gaps_s
    assert sum(gaps) > 0.7
    printer = virtual_printer(replay=PRUSA, replay_timing=True, time_scale=0)
    wire = Wire(printer.path)
    try:
        wire.lines_until(lambda line: line == "start")
        start = time.monotonic()
        wire.lines_until(lambda line: line == "echo:SD card ok")
        assert time.monotonic() - start >= sum(gaps) - 0.05
        begin = time.monotonic()
        wire.send("M115")
        wire.until_ok()
        assert time.monotonic() - begin >= recording(PRUSA).reply_delays_s["M115"]
    finally:
        wire.close()


@pytest.mark.parametrize("firmware", ["repetier", "smoothie"])
def test_a_link_log_replayed_answers_in_the_recorded_printers_words(virtual_printer, tmp_path,
                                                                    firmware):
    """slicerd's own link log (a virtual printer's transcript file) replayed gives the same
    dialect back: banner, M115, line errors, resend form, temperature report."""
    log = tmp_path / "link.log"
    printer = virtual_printer(firmware=firmware, time_scale=0, transcript_path=log)
    wire = wire_to(printer)
    try:
        wire.send("M115")
        wire.until_ok() if dialect(firmware).capabilities else wire.lines_until(
            lambda line: line.startswith("ok"))
        wire.send(format_line(0, "M110 N0"))
        wire.until_ok()
        wire.send(format_line(1, "G1 X1")[:-1] + "0")     # a damaged checksum
        wire.lines_until(lambda line: protocol.parse_reply(line).kind == protocol.RESEND)
        wire.send("M105")
        wire.until_ok()
    finally:
        wire.close()
        printer.stop()
    original, replayed = dialect(firmware), recording(log).dialect
    assert replayed.boot == original.boot
    assert replayed.resend == original.resend
    assert replayed.ok_after_resend == original.ok_after_resend
    assert replayed.line_errors[CHECKSUM] == original.line_errors[CHECKSUM]
    assert replayed.temperature.format(t=1, tt=2, b=3, bt=4, tp=5, bp=6) == \
        original.temperature.format(t=1, tt=2, b=3, bt=4, tp=5, bp=6)
    assert replayed.m115.format(extra="") == original.m115.format(
        firmware=original.firmware_name, extra="")


def test_the_command_line_replays_a_serial_log(tmp_path):
    from test_serial_lossless import start_virtual_printer, stop
    transcript = tmp_path / "link.log"
    proc, port = start_virtual_printer("--replay", str(PRUSA), "--time-scale", "0",
                                       "--transcript", str(transcript))
    host = PrintHost(port, FAST)
    try:
        info = host.connect()
        assert info.firmware["FIRMWARE_NAME"] == "Prusa-Firmware 3.14.1 based on Marlin"
        assert info.dialect == "prusa"
    finally:
        host.close()
        stop(proc)
    said = parse_log(transcript.read_text())        # the exchange, as a link log
    assert [e.text for e in said if e.direction == "Recv"][:2] == ["start", "echo: 3.14.1-8237"]
    assert any(e.direction == "Send" and "M115" in e.text for e in said)
    assert recording(transcript).dialect.m115 == recording(PRUSA).dialect.m115
    bad = subprocess.run([sys.executable, "-m", "daemon.cli", "virtual-printer", "--replay",
                          str(tmp_path / "none.log")], capture_output=True, text=True, timeout=30)
    assert bad.returncode == 2
    assert bad.stderr.strip().splitlines() == [
        f"slicerd: virtual-printer: {tmp_path / 'none.log'}: No such file or directory"]
    lonely = subprocess.run([sys.executable, "-m", "daemon.cli", "virtual-printer",
                             "--replay-timing"], capture_output=True, text=True, timeout=30)
    assert lonely.returncode == 2 and lonely.stderr.strip().splitlines() == [
        "slicerd: virtual-printer: --replay-timing needs --replay SERIAL.LOG"]
