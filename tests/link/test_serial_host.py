"""The streaming host against the virtual printer and scripted firmware, over real ptys."""

from __future__ import annotations

import math
import os
import select
import threading
import time
import tty
from dataclasses import replace

import pytest

from daemon.link import protocol
from daemon.link.host import (CANCELLED, DONE, FAILED, INTERRUPTED, HostError, PrintHost,
                                load_job)
from daemon.link.settings import SerialSettings
from daemon.testing import VirtualPrinter
from gcode.errors import InputError

pytestmark = pytest.mark.timeout(120)

FAST = SerialSettings(baud=0, connect_timeout_s=5.0, response_timeout_s=0.5)


def spiral_gcode(n_moves: int, segment_mm: float = 0.25) -> list[str]:
    """A dense spiral: many short G1 segments, like a slicer's curved perimeters."""
    lines = ["G28", "G90", "M83", "G1 Z0.2 F3000"]
    radius, angle = 5.0, 0.0
    for _ in range(n_moves):
        angle += segment_mm / radius
        radius += 0.0005
        lines.append(f"G1 X{100 + radius * math.cos(angle):.3f} "
                     f"Y{100 + radius * math.sin(angle):.3f} E0.01234 F1800")
    return lines


def executed_job_lines(printer: VirtualPrinter) -> list[str]:
    """Commands the printer executed with a job line number (M110 N0 is line 0; the
    host ends every job with a numbered M105, and these jobs have no M105 of their own)."""
    return [command for number, _, command in (e.partition(" ") for e in printer.accepted_log)
            if number.startswith("N") and number != "N0" and command != "M105"]


@pytest.fixture
def rig(virtual_printer):
    """A virtual printer (slicerd's pytest plugin: daemon.testing.plugin) and a host on it;
    the hosts are closed before the plugin stops the printers."""
    hosts = []

    def _rig(settings: SerialSettings = FAST, mode: str = "window", **options):
        options.setdefault("time_scale", 0.0)
        printer = virtual_printer(**options)
        host = PrintHost(printer.path, replace(settings, mode=mode))
        hosts.append(host)
        return printer, host

    yield _rig
    for host in hosts:
        host.close()


@pytest.mark.parametrize("mode", ["ping-pong", "window"])
def test_clean_job_arrives_whole_in_both_modes(rig, mode):
    printer, host = rig(mode=mode)
    info = host.connect()
    assert info.firmware["FIRMWARE_NAME"].startswith("Marlin")
    assert info.reset_on_open
    job = spiral_gcode(1500)
    result = host.stream(job)
    assert result.state == DONE, result.message
    assert executed_job_lines(printer) == job
    assert (result.lines, result.lines_total, result.resends, result.timeouts) == \
        (len(job), len(job), 0, 0)
    sent = sum(len(protocol.format_line(i, c)) + 1 for i, c in enumerate(job, 1))
    assert result.bytes >= sent
    assert printer.stats.rx_bytes_lost == 0


@pytest.mark.parametrize("mode, advanced_ok", [("ping-pong", False), ("window", False),
                                               ("window", True)])
def test_noisy_link_loses_duplicates_and_reorders_nothing(rig, mode, advanced_ok):
    printer, host = rig(mode=mode, advanced_ok=advanced_ok, seed=11, corrupt_rate=0.02,
                        drop_ok_rate=0.01, spurious_resend_rate=0.005)
    job = spiral_gcode(1500)
    result = host.stream(job)
    assert result.state == DONE, result.message
    assert executed_job_lines(printer) == job
    assert printer.stats.lines_damaged > 10 and printer.stats.oks_dropped > 3
    assert result.resends >= printer.stats.lines_damaged
    assert printer.stats.rx_bytes_lost == 0          # the window never overran the UART


def test_window_mode_uses_advanced_ok_line_numbers(rig):
    job = spiral_gcode(800)
    probes = {}
    for advanced_ok in (False, True):
        printer, host = rig(settings=replace(FAST, sync_probe_lines=0), mode="window",
                            advanced_ok=advanced_ok, drop_ok_rate=0.05, seed=3)
        result = host.stream(job)
        assert result.state == DONE and executed_job_lines(printer) == job
        assert printer.stats.oks_dropped > 20
        probes[advanced_ok] = result.probes
    # Plain oks: a lost ok leaves the window short until a probe re-counts.
    # ok N<n> acknowledges everything up to line n, so lost oks mostly heal alone.
    assert probes[True] * 3 < probes[False]


def test_with_advanced_ok_the_window_follows_the_printers_queue(rig):
    """Moves that take time fill the printer's queue: ``ok N<n> P<p> B<b>`` says
    which lines are queued, out of the RX buffer though unanswered, and the window
    puts that many more lines on the wire, without an overrun."""
    # Each move takes its real 8 ms, so the printer's queue is full whenever an ok
    # leaves even on a loaded machine (at 2.5 ms a move a busy CI host once fell behind);
    # a fast travel to the spiral's start keeps the silence before it short.
    job = spiral_gcode(240)
    job.insert(4, "G0 X105 Y100 F12000")
    printer, host = rig(settings=replace(FAST, response_timeout_s=5.0), advanced_ok=True,
                        time_scale=1.0)
    result = host.stream(job)
    assert result.state == DONE and executed_job_lines(printer) == job
    window = host._window
    assert window.most_queued >= 3                    # B reported 3 or 4 lines queued
    assert window.most_unanswered_bytes > printer.options.rx_buffer_size
    assert printer.stats.rx_bytes_lost == 0
    assert host.progress.buffer_free is not None and host.progress.planner_free is not None


def test_reset_mid_job_interrupts_at_once(rig):
    printer, host = rig(reset_after_lines=300)
    start = time.monotonic()
    result = host.stream(spiral_gcode(5000))
    assert time.monotonic() - start < 2.0
    assert result.state == INTERRUPTED
    assert "reset" in result.message and "start" in result.message
    assert 250 <= result.lines <= 300


def test_halt_fails_with_the_firmware_words(rig):
    printer, host = rig(halt_after_lines=200)
    start = time.monotonic()
    result = host.stream(spiral_gcode(5000))
    assert time.monotonic() - start < 2.0
    assert result.state == FAILED
    assert "Printer halted. kill() called!" in result.message


def test_thermal_runaway_fails_within_two_seconds(rig):
    # Real-time moves: the job would take minutes; the runaway comes 0.5 s after M104.
    printer, host = rig(time_scale=1.0, thermal_runaway_after_s=0.5)
    job = ["M104 S200"] + [f"G1 X{i % 2 * 50} F3000" for i in range(200)]   # 1 s per move
    start = time.monotonic()
    result = host.stream(job)
    assert time.monotonic() - start < 0.5 + 2.0
    assert result.state == FAILED
    assert "Thermal Runaway" in result.message


def test_disconnect_is_reported_not_a_hang(rig):
    printer, host = rig(disconnect_after_lines=400)
    start = time.monotonic()
    result = host.stream(spiral_gcode(5000))
    assert time.monotonic() - start < 2.0
    assert result.state == FAILED and result.link_lost
    assert "disconnected" in result.message
    assert printer.wait_closed(1.0)


def test_long_m109_wait_completes_without_a_timeout(rig):
    # 25 -> 145 C at 2 C/s is a 60 s simulated wait; 20x faster than real time it
    # still outlasts the host's 0.5 s response timeout six times over.
    printer, host = rig(time_scale=0.05, hotend_heat_rate_c_s=2.0)
    seen = []
    job = ["M109 S145", "G1 X10 F6000", "G1 X20"]
    start = time.monotonic()
    result = host.stream(job, progress_callback=lambda p: seen.append(p.temperatures.get("T")))
    assert result.state == DONE, result.message
    assert result.timeouts == 0
    assert time.monotonic() - start >= 2.5
    temps = [t.actual_c for t in seen if t is not None]
    assert temps and temps[-1] == pytest.approx(145.0, abs=2.5)
    assert any(40 < t < 140 for t in temps)            # parsed while it heated
    assert executed_job_lines(printer) == job


def test_a_silent_g28_is_not_a_timeout(rig):
    # Homing for 1.5 s with no keepalive inside it: five times the response
    # timeout of silence, which only a blocking command may take.
    printer, host = rig(settings=replace(FAST, response_timeout_s=0.3), time_scale=1.0,
                        home_time_s=1.5, keepalive_s=10.0)
    result = host.stream(["G28", "G1 X5 F6000"])
    assert result.state == DONE, result.message
    assert result.timeouts == 0
    assert result.probes <= 1        # one M105 asks whether the wait's ok was lost
    assert result.seconds >= 1.5


def test_pause_resume_and_cancel_with_safe_stop(rig):
    printer, host = rig(time_scale=1.0)
    job = ["M104 S200"] + [f"G1 X{i % 2} F3000" for i in range(3000)]     # 20 ms per move
    box = {}
    worker = threading.Thread(target=lambda: box.setdefault("r", host.stream(job)))
    worker.start()
    time.sleep(0.5)
    host.pause()
    time.sleep(0.3)                          # what was in flight drains
    paused_at = len(printer.accepted_log)
    time.sleep(0.4)
    assert len(printer.accepted_log) == paused_at
    assert host.progress.state == "paused"
    host.resume()
    time.sleep(0.4)
    assert len(printer.accepted_log) > paused_at
    cancel_at = time.monotonic()
    host.cancel()
    worker.join(5)
    result = box["r"]
    assert time.monotonic() - cancel_at < 2.0
    assert result.state == CANCELLED
    # the safe stop is numbered and checksummed like the job (after M108 and an M110)
    tail = [entry.partition(" ") for entry in printer.accepted_log[-6:]]
    assert [command for _, _, command in tail] == ["M108", f"M110 {tail[1][0]}", "M104 S0",
                                                   "M140 S0", "M107", "M84"]
    assert all(number.startswith("N") for number, _, _ in tail)
    assert 0 < result.lines < len(job)


def test_progress_reports_lines_bytes_percent_and_eta(rig):
    printer, host = rig(time_scale=1.0)
    job = [f"G1 X{i % 2 * 2} F6000" for i in range(80)]                    # 20 ms per move
    seen = []
    result = host.stream(job, progress_callback=seen.append)
    assert result.state == DONE
    assert len(seen) >= 4
    done = [p.lines_done for p in seen]
    assert done == sorted(done) and seen[-1].percent == 100.0
    assert any(p.eta_s is not None and p.eta_s > 0 for p in seen[:-1])
    assert seen[-1].bytes_sent == result.bytes
    assert "T" in host.temperatures


def test_a_prints_elapsed_time_stops_at_its_end(rig):
    printer, host = rig(time_scale=1.0)
    result = host.stream([f"G1 X{i % 2 * 2} F6000" for i in range(20)])    # 20 ms per move
    assert result.state == DONE
    ended = host.progress
    time.sleep(0.5)
    assert host.progress.elapsed_s == ended.elapsed_s
    assert ended.state == DONE and ended.elapsed_s == pytest.approx(result.seconds, abs=1e-6)


def test_load_job_refuses_what_marlin_cannot_take(tmp_path):
    with pytest.raises(InputError, match="no such G-code file"):
        load_job(tmp_path / "missing.gcode")
    long = tmp_path / "long.gcode"
    long.write_text("G28\nM117 " + "x" * 100 + "\n")
    with pytest.raises(InputError, match=r"long.gcode: line 2: .*at most 96 bytes"):
        load_job(long)
    ok = tmp_path / "ok.gcode"
    ok.write_text("; header\nG28 ; home\n\n  G1 X1  \n")
    assert load_job(ok) == ["G28", "G1 X1"]


# --------------------------------------------------------------- scripted firmware
class ScriptedMarlin:
    """A minimal Marlin on a pty whose misbehaviour a test scripts exactly.

    ``answer(line) -> list[str] | None`` may override the reply to a line; None
    keeps Marlin's own (line-number check, ok).
    """

    def __init__(self, answer=None):
        self.master, slave = os.openpty()
        tty.setraw(slave)
        self.path = os.ttyname(slave)
        self._slave = slave
        self.answer = answer or (lambda line: None)
        self.received: list[str] = []
        self.accepted: list[tuple[int, str]] = []
        self.last_n = 0
        self._stop_r, self._stop_w = os.pipe()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _reply(self, line: str) -> list[str]:
        if line == "M115":
            return ["FIRMWARE_NAME:Marlin scripted", "Cap:ADVANCED_OK:0", "ok"]
        parsed = protocol.parse_numbered_line(line)
        if parsed.number is None:
            return ["ok T:20.0 /0.0 B:20.0 /0.0 @:0 B@:0" if line == "M105" else "ok"]
        if parsed.command.startswith("M110"):
            self.last_n = parsed.number
            return ["ok"]
        if parsed.number != self.last_n + 1:
            return [f"Error:Line Number is not Last Line Number+1, Last Line: {self.last_n}",
                    f"Resend: {self.last_n + 1}", "ok"]
        self.last_n = parsed.number
        if parsed.command == "M105":             # the host's end-of-job no-op
            return ["ok T:20.0 /0.0 B:20.0 /0.0 @:0 B@:0"]
        self.accepted.append((parsed.number, parsed.command))
        return ["ok"]

    def _run(self):
        buf = b""
        while True:
            ready, _, _ = select.select([self.master, self._stop_r], [], [])
            if self._stop_r in ready:
                return
            try:
                buf += os.read(self.master, 4096)
            except OSError:
                return
            while b"\n" in buf:
                raw, buf = buf.split(b"\n", 1)
                line = raw.decode().strip()
                self.received.append(line)
                replies = self.answer(line)
                if replies is None:
                    replies = self._reply(line)
                if replies:
                    os.write(self.master, "".join(r + "\n" for r in replies).encode())

    def close(self):
        os.write(self._stop_w, b"x")
        self._thread.join(2)
        for fd in (self.master, self._slave, self._stop_r, self._stop_w):
            os.close(fd)


def stream_through(firmware: "ScriptedMarlin", job: list[str], settings: SerialSettings):
    """Stream ``job`` to a scripted firmware, then close both."""
    host = PrintHost(firmware.path, settings)
    try:
        return host.stream(job)
    finally:
        host.close()
        firmware.close()


def test_resend_echoes_from_lines_on_the_wire_are_served_once():
    damaged = {"done": False}
    firmware = None

    def answer(line):
        parsed = protocol.parse_numbered_line(line)
        if parsed.number == 3 and not damaged["done"]:
            damaged["done"] = True    # as if line 3 arrived with a bad checksum
            return ["Error:checksum mismatch, Last Line: 2", "Resend: 3", "ok"]
        return None

    firmware = ScriptedMarlin(answer)
    job = [f"G1 X{i}" for i in range(1, 21)]
    result = stream_through(firmware, job, replace(FAST, mode="window", rx_buffer_size=128))
    assert result.state == DONE
    assert [c for _, c in firmware.accepted] == job
    numbers = [protocol.parse_numbered_line(l).number for l in firmware.received
               if l.startswith("N") and not l.startswith("N0 ")]
    assert numbers.count(3) == 2           # sent, and re-sent once despite the echoes
    assert max(numbers.count(n) for n in range(4, 21)) <= 2
    assert result.resends == 1


@pytest.mark.parametrize("words, resend", [
    ("Error: expected line {n} got {m}", "Resend:{n}"),              # Repetier
    ("Error:Line Number is not Last Line Number+1, Last Line: {last}", "Resend: {n}"),
    ("Error: Bad checksum for line {n}", "rs {n}"),                  # words nobody here wrote
    ("error:checksum mismatch", "rs N{n}"),
])
def test_any_error_followed_by_a_resend_request_is_served(words, resend):
    damaged = {"done": False}

    def answer(line):
        parsed = protocol.parse_numbered_line(line)
        if parsed.number == 14 and not damaged["done"]:
            damaged["done"] = True      # line 14 arrives damaged; 15.. are already on the wire
            return [words.format(n=14, m=15, last=13), resend.format(n=14), "ok"]
        if parsed.number and parsed.number > firmware.last_n + 1:
            firmware_words = words.format(n=firmware.last_n + 1, m=parsed.number,
                                          last=firmware.last_n)
            return [firmware_words, resend.format(n=firmware.last_n + 1), "ok"]
        return None

    firmware = ScriptedMarlin(answer)
    job = [f"G1 X{i}" for i in range(1, 41)]
    result = stream_through(firmware, job, replace(FAST, mode="window"))
    assert result.state == DONE, result.message
    assert [c for _, c in firmware.accepted] == job
    assert result.resends == 1 and result.printer_errors >= 1


def test_an_unknown_error_without_a_resend_is_counted_not_fatal():
    def answer(line):
        if protocol.parse_numbered_line(line).command == "M117 hello":
            parsed = protocol.parse_numbered_line(line)
            firmware.last_n = parsed.number
            firmware.accepted.append((parsed.number, parsed.command))
            return ["Error:LCD not attached", "ok"]
        return None

    firmware = ScriptedMarlin(answer)
    job = ["G1 X1", "M117 hello", "G1 X2"]
    result = stream_through(firmware, job, replace(FAST, mode="ping-pong"))
    assert result.state == DONE, result.message
    assert [c for _, c in firmware.accepted] == job
    assert result.printer_errors == 1


def test_real_silence_is_probed_then_the_last_line_resent_then_fails():
    hung = {"now": False}

    def answer(line):
        # The board hangs when the job's fourth line (number 5: line 1 is the
        # barrier) arrives: nothing is answered from then on.
        hung["now"] = hung["now"] or protocol.parse_numbered_line(line).number == 5
        return [] if hung["now"] else None

    firmware = ScriptedMarlin(answer)
    settings = replace(FAST, mode="ping-pong", response_timeout_s=0.3)
    host = PrintHost(firmware.path, settings)
    try:
        start = time.monotonic()
        result = host.stream([f"G1 X{i}" for i in range(1, 11)])
        elapsed = time.monotonic() - start
    finally:
        host.close()
        firmware.close()
    assert result.state == FAILED and "stopped answering" in result.message
    assert result.timeouts == 3
    assert elapsed < 3.0
    after = firmware.received[firmware.received.index(protocol.format_line(5, "G1 X4")) + 1:]
    commands = [protocol.parse_numbered_line(line).command for line in after]
    assert commands.count("M105") >= 2                       # probed, then probed again
    assert protocol.format_line(5, "G1 X4") not in after     # no job line twice
    assert "M104 S0" in commands and "M84" in commands      # safe stop was attempted
    # every line after the job began was numbered and checksummed, probes included
    assert all(protocol.parse_numbered_line(line).has_checksum for line in after)


def test_a_resend_loop_ends_the_job_with_a_clear_message():
    def answer(line):
        parsed = protocol.parse_numbered_line(line)
        if parsed.number == 6:                   # job line 5 (line 1 is the barrier)
            return ["Error:checksum mismatch, Last Line: 5", "Resend: 6", "ok"]
        return None

    firmware = ScriptedMarlin(answer)
    result = stream_through(firmware, [f"G1 X{i}" for i in range(1, 11)],
                            replace(FAST, mode="ping-pong", max_resend_repeats=6))
    assert result.state == FAILED
    assert "resend loop" in result.message and "line 6" in result.message
    job_lines = [c for _, c in firmware.accepted if c.startswith("G1")]
    assert job_lines == [f"G1 X{i}" for i in range(1, 5)]
    # the safe stop got through although line 5 never did: its M110 renumbers it
    assert [c for _, c in firmware.accepted][-4:] == ["M104 S0", "M140 S0", "M107", "M84"]


def test_a_board_that_does_not_answer_m115_is_recognised_by_its_boot_banner():
    booted = {"done": False}

    def answer(line):
        if line == "M115":
            return ["ok"]                       # no FIRMWARE_NAME
        if "M110" in line and not booted["done"]:
            booted["done"] = True
            return ["start", "echo:Marlin 1.1.9.1", "ok"]
        return None

    firmware = ScriptedMarlin(answer)
    host = PrintHost(firmware.path, FAST)
    try:
        info = host.connect()
    finally:
        host.close()
        firmware.close()
    assert not info.firmware and info.dialect == "marlin1"


def test_connect_to_a_silent_port_fails_in_time():
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        host = PrintHost(os.ttyname(slave), replace(FAST, connect_timeout_s=0.6))
        start = time.monotonic()
        with pytest.raises(HostError, match="no answer"):
            host.connect()
        assert time.monotonic() - start < 2.0
        host.close()
    finally:
        os.close(master)
        os.close(slave)


def test_a_safe_stop_on_a_full_rx_buffer_is_paced_and_nothing_of_it_is_lost(rig):
    """Cancel during a heating wait with the printer's RX buffer full of job lines:
    the stop's lines go out only as they fit beside what is in flight (the window's
    rule). Written at once they overflowed the buffer: the last one (M84), lost
    whole, was never answered nor asked for, and the stop waited out
    response_timeout_s (the intermittent slow cancel of the clients' tests)."""
    stop = "M104 S0\nM140 S0\nM107\nG91\nG1 Z5 F600\nG90\nM84"
    settings = replace(FAST, response_timeout_s=6.0, safe_stop_gcode=stop)
    printer, host = rig(settings, time_scale=1.0, hotend_heat_rate_c_s=2.0)
    # short lines: more of them in flight than the command queue takes, so the
    # rest wait in the RX buffer while M109 waits
    job = ["M109 S200"] + [f"G1 X{i % 2}" for i in range(200)]
    box = {}
    worker = threading.Thread(target=lambda: box.setdefault("r", host.stream(job)))
    worker.start()
    printer.wait_for("M109 S200", timeout_s=5)
    time.sleep(0.5)                                  # the window fills the RX buffer
    cancel_at = time.monotonic()
    host.cancel()
    worker.join(10)
    assert box["r"].state == CANCELLED
    assert time.monotonic() - cancel_at < 3.0
    assert printer.stats.rx_bytes_lost == 0
    assert [e.partition(" ")[2] for e in printer.accepted_log[-7:]] == stop.splitlines()
    assert printer.temperatures["T"].target_c == 0
