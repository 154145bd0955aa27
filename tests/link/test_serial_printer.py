"""The virtual Marlin printer, spoken to by hand over a real pty with pyserial."""

from __future__ import annotations

import time

import pytest
import serial

from daemon.link.protocol import format_line, parse_reply

pytestmark = pytest.mark.timeout(60)


class Wire:
    """A test-side port: write lines, read the printer's lines with a deadline."""

    def __init__(self, path: str):
        self.ser = serial.Serial(path, 115200, timeout=0.05)
        self.buf = b""

    def send(self, *lines: str) -> None:
        self.ser.write("".join(line + "\n" for line in lines).encode())

    def lines_until(self, predicate, timeout_s: float = 5.0) -> list[str]:
        deadline = time.monotonic() + timeout_s
        out: list[str] = []
        while time.monotonic() < deadline:
            while b"\n" in self.buf:
                raw, self.buf = self.buf.split(b"\n", 1)
                out.append(raw.decode().strip("\r"))
                if predicate(out[-1]):
                    return out
            self.buf += self.ser.read(4096)
        raise AssertionError(f"timed out; got {out!r}")

    def until_ok(self, timeout_s: float = 5.0) -> list[str]:
        return self.lines_until(lambda line: line.startswith("ok"), timeout_s)

    def close(self):
        self.ser.close()


@pytest.fixture
def make(virtual_printer):
    """A virtual printer (slicerd's pytest plugin) and a pyserial wire to it."""
    wires = []

    def _make(**options):
        printer = virtual_printer(**options)
        wire = Wire(printer.path)
        wires.append(wire)
        return printer, wire

    yield _make
    for wire in wires:
        wire.close()


def test_opening_the_port_boots_the_board_with_a_start_banner(make):
    printer, wire = make(time_scale=0)
    lines = wire.lines_until(lambda line: line.startswith("echo: Free Memory"))
    assert lines[0] == "start"
    assert printer.stats.resets == 1


def test_line_numbers_and_checksums_get_marlins_replies(make):
    printer, wire = make(time_scale=0)
    wire.lines_until(lambda line: line == "start")
    wire.send(format_line(0, "M110 N0"))
    assert wire.until_ok()[-1] == "ok"
    wire.send(format_line(2, "G1 X1"))                          # skips line 1
    assert wire.until_ok()[-3:] == ["Error:Line Number is not Last Line Number+1, Last Line: 0",
                                    "Resend: 1", "ok"]
    good = format_line(1, "G1 X1")
    body, _, digits = good.rpartition("*")
    wire.send(f"{body}*{(int(digits) + 1) % 256}")               # wrong checksum
    assert wire.until_ok()[-3:] == ["Error:checksum mismatch, Last Line: 0", "Resend: 1", "ok"]
    wire.send("N1 G1 X1")                                       # no checksum
    assert wire.until_ok()[-3:] == ["Error:No Checksum with line number, Last Line: 0",
                                    "Resend: 1", "ok"]
    wire.send(good, format_line(2, "G1 X2"))
    wire.until_ok()
    wire.until_ok()
    wire.send(format_line(2, "G1 X2"))                          # a duplicate of an accepted line
    assert wire.until_ok()[-3:] == ["Error:Line Number is not Last Line Number+1, Last Line: 2",
                                    "Resend: 3", "ok"]
    wire.send(format_line(40, "M110 N40"))                      # M110 sets the line number
    wire.until_ok()
    wire.send(format_line(41, "G1 X3"))
    assert wire.until_ok()[-1] == "ok"
    assert printer.accepted_log == ["N0 M110 N0", "N1 G1 X1", "N2 G1 X2", "N40 M110 N40",
                                    "N41 G1 X3"]


def test_m115_capabilities_and_advanced_ok(make):
    printer, wire = make(time_scale=0, advanced_ok=True, bufsize=4, block_buffer_size=16)
    wire.lines_until(lambda line: line == "start")
    wire.send("M115")
    lines = wire.until_ok()
    firmware = [parse_reply(l) for l in lines if l.startswith("FIRMWARE_NAME:")]
    assert firmware[0].info["FIRMWARE_NAME"].startswith("Marlin")
    caps = {parse_reply(l).message: parse_reply(l).enabled for l in lines if l.startswith("Cap:")}
    assert caps["ADVANCED_OK"] is True and caps["AUTOREPORT_TEMP"] is True
    wire.send(format_line(0, "M110 N0"), format_line(1, "G1 X1"))
    assert wire.until_ok()[-1].startswith("ok N0 P16 B")
    reply = parse_reply(wire.until_ok()[-1])
    assert (reply.line_number, reply.planner_free) == (1, 16)   # moves are instant here
    assert 0 <= reply.buffer_free <= 4


def test_m109_blocks_with_a_temperature_report_each_simulated_second(make):
    printer, wire = make(time_scale=0.01, hotend_heat_rate_c_s=2.0)
    wire.lines_until(lambda line: line == "start")
    wire.send("M109 S45")                                       # 25 -> 45 C at 2 C/s: 10 s
    lines = wire.until_ok()
    reports = [parse_reply(l) for l in lines if parse_reply(l).kind == "temperature"]
    assert 9 <= len(reports) <= 11
    temps = [r.temperatures["T"].actual_c for r in reports]
    assert temps == sorted(temps) and temps[0] == pytest.approx(25.0, abs=0.5)
    assert all(r.temperatures["T"].target_c == 45.0 for r in reports)
    assert any(l == "echo:busy: processing" for l in lines)
    wire.send("M105")
    assert parse_reply(wire.until_ok()[-1]).temperatures["T"].actual_c == pytest.approx(45.0)


def test_g28_sends_busy_and_m155_autoreports(make):
    printer, wire = make(time_scale=0.05, home_time_s=5.0, keepalive_s=1.0)
    wire.lines_until(lambda line: line == "start")
    wire.send("G28")
    lines = wire.until_ok()
    assert lines.count("echo:busy: processing") >= 4
    wire.send("M155 S0.1")
    wire.until_ok()
    reports = wire.lines_until(lambda line: line.startswith(" T:"), timeout_s=2)
    assert parse_reply(reports[-1]).kind == "temperature"


def test_rx_buffer_overrun_loses_bytes(make):
    # While G4 dwells the firmware reads nothing: 200 bytes cannot fit 128.
    printer, wire = make(time_scale=1.0, rx_buffer_size=128)
    wire.lines_until(lambda line: line == "start")
    wire.send("G4 P300", *(f"G1 X{i}" for i in range(40)))
    time.sleep(0.6)
    assert printer.stats.rx_bytes_lost > 0


@pytest.mark.parametrize("sent, lost", [(127, 0), (128, 1)])
def test_the_rx_buffer_holds_one_byte_less_than_its_size(make, sent, lost):
    # a ring buffer keeps a slot free (Marlin's store_rxd_char): RX_BUFFER_SIZE 128 holds 127
    printer, wire = make(time_scale=1.0, rx_buffer_size=128)
    wire.lines_until(lambda line: line == "start")
    wire.send("G4 P500")
    time.sleep(0.15)                        # the dwell runs: the firmware reads nothing
    wire.send("M117 " + "x" * (sent - 6))   # ``sent`` bytes with its newline
    time.sleep(0.15)
    assert printer.stats.rx_bytes_lost == lost


def test_baud_pacing_takes_the_uart_time(make):
    printer, wire = make(time_scale=0, baud=9600)
    wire.lines_until(lambda line: line.startswith("echo: Free Memory"))
    lines = [f"G1 X{i}.123 Y{i}.456" for i in range(20)]     # ~20 x 18 bytes
    sent = sum(len(l) + 1 for l in lines)
    start = time.monotonic()
    for line in lines:                # one at a time: stays within the RX buffer
        wire.send(line)
        wire.until_ok()
    elapsed = time.monotonic() - start
    # Each byte is 10 bits at 9600 baud both ways ("ok\n" back for every line).
    assert elapsed >= 0.95 * (sent + 3 * len(lines)) * 10 / 9600


def test_m112_kills_the_printer(make):
    printer, wire = make(time_scale=0)
    wire.lines_until(lambda line: line == "start")
    wire.send("M112")
    assert "Error:Printer halted. kill() called!" in wire.lines_until(
        lambda line: line.startswith("Error:"))
    wire.send("M105")
    with pytest.raises(AssertionError):
        wire.until_ok(timeout_s=0.3)           # a halted board answers nothing


def test_corruption_is_seeded_and_reproducible(virtual_printer):
    def run():
        printer = virtual_printer(time_scale=0, corrupt_rate=0.3, seed=7)
        wire = Wire(printer.path)
        try:
            wire.lines_until(lambda line: line == "start")
            replies = []
            for i in range(1, 12):
                wire.send(format_line(i, f"G1 X{i}"))
                replies.append(wire.until_ok()[0])
            return replies, printer.stats.lines_damaged
        finally:
            wire.close()
            printer.stop()
    first, second = run(), run()
    assert first == second and first[1] > 0


def test_wait_drained_returns_once_every_received_line_has_run(make):
    # G4 P300 holds the queue 0.3 s: the lines behind it are received, not yet run
    printer, wire = make(time_scale=1.0)
    wire.lines_until(lambda line: line == "start")
    wire.send(format_line(0, "M110 N0"), format_line(1, "G4 P300"), format_line(2, "G1 X1"),
              format_line(3, "M84"))
    time.sleep(0.1)
    assert "N3 M84" not in printer.accepted_log
    assert printer.wait_drained(timeout_s=5.0)
    assert printer.accepted_log[-3:] == ["N1 G4 P300", "N2 G1 X1", "N3 M84"]
    wire.send(format_line(4, "G4 P2000"))
    time.sleep(0.1)
    assert not printer.wait_drained(timeout_s=0.2)          # still dwelling: timed out
