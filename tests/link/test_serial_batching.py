"""The host's bulk paths: the job held in one buffer, lines formatted in chunks and
written in runs, and coalesced wake-ups on a paced link (real ptys where it is on the wire)."""

from __future__ import annotations

import random
import re
import termios
import threading
import time
from dataclasses import replace

import numpy as np
import pytest

from daemon.link import protocol
from daemon.link.host import CANCELLED, DONE, PrintHost, load_job_lines
from daemon.link.job_lines import JobLines
from daemon.link.settings import SerialSettings
from daemon.testing import VirtualPrinter
from daemon.link.window import BLOCKING_CODES, END_NOOP, Window, number_xor
from gcode.errors import InputError

pytestmark = pytest.mark.timeout(120)


def slow_commands(text: str) -> list[str]:
    """The obvious reading, line by line (what the host sent before the bulk path)."""
    return [c for c in (protocol.clean_command(raw) for raw in text.splitlines()) if c]


def random_gcode(rng: random.Random, n: int) -> str:
    pieces = []
    for i in range(n):
        kind = rng.random()
        if kind < 0.1:
            pieces.append("; a comment °C")
        elif kind < 0.15:
            pieces.append("   ")
        elif kind < 0.2:
            pieces.append(rng.choice(["M109 S210", "m190 S60", "G28", "G4 P10", "M105",
                                      "M1050", "G280 X1", "M400 ; wait"]))
        else:
            pieces.append(f"  G1 X{rng.uniform(0, 200):.3f} Y{rng.uniform(0, 200):.3f} "
                          f"E{rng.uniform(0, 1):.5f}\t; move {i}")
    ends = ["\n", "\r\n"]
    return "".join(p + rng.choice(ends) for p in pieces)


def test_the_job_held_in_one_buffer_equals_the_line_by_line_reading(tmp_path):
    rng = random.Random(7)
    text = random_gcode(rng, 3000)
    path = tmp_path / "job.gcode"
    path.write_text(text, encoding="utf-8")
    job = load_job_lines(path)
    expected = slow_commands(text)
    assert job.commands() == expected and len(job) == len(expected)
    assert [job.command(i) for i in range(len(job))] == expected
    assert list(job.xor) == [protocol.checksum(c) for c in expected]
    codes = [c.partition(" ")[0].upper() for c in expected]
    assert list(job.blocking) == [int(code in BLOCKING_CODES) for code in codes]
    assert list(job.m105) == [int(code == "M105") for code in codes]
    assert JobLines.load(expected, BLOCKING_CODES).commands() == expected


def test_the_bulk_reading_names_the_file_line_of_a_command_that_cannot_be_sent(tmp_path):
    path = tmp_path / "bad.gcode"
    for body, words in [("G28\n\n; x\nG1 X1*12\n", "line 4: '*' is reserved"),
                        ("G28\r\nM117 " + "x" * 90 + "\n", "line 2: command of 95 characters"),
                        ("G28 ; °C\nG1 X°1\n", "line 2: not ASCII")]:
        path.write_text(body, encoding="utf-8")
        with pytest.raises(InputError, match=re.escape(f"bad.gcode: {words}")):
            load_job_lines(path)


def test_line_number_checksums_computed_at_once_are_the_bytes():
    numbers = np.array([0, 1, 9, 10, 99, 100, 999, 1000, 9999, 10000, 10001, 99999, 123456,
                        999999, 1000000, 99999999, 100000000, 123456789012], dtype=np.int64)
    assert number_xor(numbers).tolist() == [protocol.xor_of(b"N%d " % n) for n in numbers]


def lines_of(data: bytes) -> list[bytes]:
    return [line + b"\n" for line in data.split(b"\n")[:-1]]


def test_a_batch_never_exceeds_the_window_and_carries_each_numbers_own_bytes():
    """A whole job against a printer model that reads lines in order and answers
    a random number of them per step (a few lost): at every write the bytes
    unproven read fit the RX buffer (or one line goes alone), and every piece
    written is the lines of its numbers, formatted as the slow path does."""
    rng = random.Random(3)
    job = [f"G1 X{rng.uniform(0, 200):.{rng.randint(0, 4)}f} E0.{rng.randint(0, 9999)}"
           for _ in range(2500)] + ["M117 " + "y" * 70]
    for rx, probe_lines in [(128, 0), (96, 25), (256, 7)]:
        window = Window(job, rx_buffer_size=rx, sync_probe_lines=probe_lines)
        in_flight: list[bytes] = []
        writes = 0
        while True:
            data = window.fill()
            if data:
                writes += 1
                pieces = lines_of(data)
                start = window.sent_count - len(pieces)
                for seq, line in enumerate(pieces, start):
                    number = window.send_number[seq]
                    assert line == window.line_bytes(number)
                    assert protocol.parse_numbered_line(line.decode().strip()).number == number
                in_flight += pieces
                assert window.inflight_bytes == sum(map(len, in_flight))
                assert window.inflight_bytes <= window.limit or len(in_flight) == 1
            if not in_flight:
                break
            for _ in range(min(len(in_flight), rng.randint(1, 3))):
                in_flight.pop(0)
                window.on_ok()
        assert window.end_number is not None and window.cursor == window.end_number + 1
        commands = [protocol.parse_numbered_line(window.line_bytes(n).decode().strip()).command
                    for n in window.send_number]
        assert [c for c in commands if c != END_NOOP] == job
        assert commands.count(END_NOOP) == window.probes + 1 and commands[-1] == END_NOOP
        assert writes < window.sent_count          # runs of lines went in one write


def test_a_resend_in_the_middle_of_a_batch_sends_the_same_bytes_again():
    job = [f"G1 X{i}.5 Y{i * 3 % 17} E0.0{i}" for i in range(40)]
    window = Window(job, rx_buffer_size=160)
    first = window.fill()
    pieces = lines_of(first)
    assert len(pieces) >= 4                        # one write of a run of lines
    middle = window.send_number[2]                 # the third line of the run
    window.on_ok()
    window.on_resend(middle)                       # refused: line middle and after again
    window.on_ok()                                 # the refused line's ok
    again = lines_of(window.fill())
    assert again and again == pieces[2:2 + len(again)]     # exactly as sent the first time
    assert again[0] == (protocol.format_line(middle, job[middle - 2]) + "\n").encode()


# ------------------------------------------------------------- on real ptys
PACED = SerialSettings(baud=115200, connect_timeout_s=5.0, response_timeout_s=1.0)


def paced_rig(start, **options):
    """A virtual printer that ``start`` (the plugin's fixture) started, and a host on it."""
    printer = start(time_scale=0.0, baud=115200, **options)
    host = PrintHost(printer.path, replace(PACED, mode="window"))
    return printer, host


def job_lines(printer: VirtualPrinter) -> list[str]:
    return [command for number, _, command in (e.partition(" ") for e in printer.accepted_log)
            if number.startswith("N") and number != "N0" and command != "M105"]


def test_on_a_paced_link_wakeups_are_batched_losslessly_and_the_port_is_left_as_found(
        virtual_printer):
    # a sliced job's line length: three numbered lines fit Marlin's 128-byte RX buffer;
    # at 38400 a line is 10 ms of wire, more than a late printer or host can take
    # from the wait behind two oks (BATCH_MAX_LATE_S), so they are coalesced on a
    # loaded machine too
    job = [f"G1 X{100 + i % 50:.2f} Y{100 + i % 37:.2f} E0.0123" for i in range(300)]
    printer = virtual_printer(time_scale=0.0, baud=38400, seed=5, corrupt_rate=0.02)
    host = PrintHost(printer.path, replace(PACED, baud=38400, mode="window"))
    try:
        info = host.connect()
        assert info.firmware.get("UART_BAUD") == "38400"
        before = termios.tcgetattr(host._fd)
        result = host.stream(job)
        assert result.state == DONE, result.message
        assert job_lines(printer) == job and result.resends > 0
        assert printer.stats.rx_bytes_lost == 0                 # no batch overran the RX buffer
        # two oks a wake-up, mostly: one write a line (and more with the resends) would be
        # over len(job); a loaded CI host showed 0.85 of it, so the bound is 0.9
        assert host.counts.writes < 0.9 * len(job)
        assert termios.tcgetattr(host._fd) == before            # line mode undone
        host.poll_temperatures(timeout_s=1.0)                   # a lone ok ends a wait again
    finally:
        host.close()


def test_a_cancel_between_batches_stops_the_job_at_once_with_the_safe_stop(virtual_printer):
    job = [f"G1 X{100 + i % 50:.3f} Y{100 + i % 37:.3f} E0.01234 F1800" for i in range(5000)]
    printer, host = paced_rig(virtual_printer)
    try:
        host.connect()
        timer = threading.Timer(0.4, host.cancel)
        timer.start()
        started = time.monotonic()
        result = host.stream(job)
        took = time.monotonic() - started
        assert result.state == CANCELLED
        assert took < 0.4 + 0.6                     # no batch to wait for; the stop is short
        printer.wait_drained(timeout_s=5.0)
        ran = job_lines(printer)
        stop = ran.index("M108")                    # the safe stop begins
        assert 0 < stop < len(job) // 4 and ran[:stop] == job[:stop]
        assert ran[stop:] == ["M108", ran[stop + 1], "M104 S0", "M140 S0", "M107", "M84"]
    finally:
        host.close()


def test_a_window_and_its_job_are_freed_when_let_go_not_at_the_next_collection():
    """A reference cycle would keep a whole job's buffers alive until the cyclic
    collector ran, after the heap was trimmed: the daemon's memory would then
    depend on when that happened."""
    import gc
    import weakref

    window = Window([f"G1 X{i}" for i in range(5000)], rx_buffer_size=4096)
    window.fill()
    assert window.lines[5] == window.line_bytes(5)
    refs = weakref.ref(window), weakref.ref(window._job)
    enabled = gc.isenabled()
    gc.disable()
    try:
        del window
        assert all(ref() is None for ref in refs)
    finally:
        if enabled:
            gc.enable()
