"""The host's wake-ups: the port in line mode (canonical, ``serial.line_mode``) while a
job streams, and coalesced wake-ups on a paced link (real ptys; the window's bulk paths against
their line-at-a-time forms)."""

from __future__ import annotations

import random
import termios
from bisect import bisect_right
import threading
from dataclasses import asdict, replace

import pytest

from daemon.link import protocol
from daemon.link.host import CANCELLED, DONE, PrintHost
from daemon.link.settings import SerialSettings
from daemon.testing import PrinterOptions, VirtualPrinter
from daemon.link.window import Window

pytestmark = pytest.mark.timeout(120)

FAST = SerialSettings(baud=0, connect_timeout_s=5.0, response_timeout_s=1.0)
PACED = SerialSettings(baud=250000, connect_timeout_s=5.0, response_timeout_s=1.0)
LINES = replace(FAST, line_mode=True)
PACED_LINES = replace(PACED, line_mode=True)


def moves(n: int) -> list[str]:
    return [f"G1 X{100 + i % 50:.2f} Y{100 + i % 37:.2f} E0.0123" for i in range(n)]


def job_lines(printer: VirtualPrinter) -> list[str]:
    printer.wait_drained(timeout_s=5.0)
    return [command for number, _, command in (e.partition(" ") for e in printer.accepted_log)
            if number.startswith("N") and number != "N0" and command != "M105"]


class WakeCountingHost(PrintHost):
    """Counts the wake-ups that took bytes from the port while a job streamed."""

    receives = 0
    sleeps = 0
    streaming = False

    def _receive(self, timeout):
        got = super()._receive(timeout)
        if got and self.streaming:
            self.receives += 1
        return got

    def _sleep(self, seconds):
        self.sleeps += 1
        return super()._sleep(seconds)

    def _run(self, progress_callback):
        self.streaming = True           # the job's lines (not the handshake before them)
        try:
            return super()._run(progress_callback)
        finally:
            self.streaming = False


def run(start, host_class, options: PrinterOptions, settings: SerialSettings, job, **stream):
    """A job through ``host_class`` to a virtual printer that ``start`` (the plugin's
    ``virtual_printer`` fixture) started with ``options``; the plugin stops it."""
    printer = start(**asdict(options))
    host = host_class(printer.path, settings)
    try:
        host.connect()
        before = termios.tcgetattr(host._fd)
        result = host.stream(job, **stream)
        after = termios.tcgetattr(host._fd)
        return printer, host, result, before, after
    finally:
        host.close()


def test_a_reply_cut_into_bytes_wakes_the_host_once_a_line_in_line_mode(virtual_printer):
    job = moves(150)
    options = PrinterOptions(time_scale=0.0, bytewise_replies=True)
    printer, host, result, before, after = run(virtual_printer, WakeCountingHost, options,
                                               LINES, job)
    assert result.state == DONE, result.message
    assert job_lines(printer) == job
    # every line answered by an ok, a few by more (the barrier's and the probes' ok T:)
    assert host.receives <= 1.1 * len(job)
    assert after == before                          # the port's settings put back
    # the same bytes in raw mode (the default) wake the host for about every byte of every ok
    printer, raw, result, _, _ = run(virtual_printer, WakeCountingHost, options, FAST, job)
    assert result.state == DONE and job_lines(printer) == job
    assert raw.receives >= 1.5 * len(job)


@pytest.mark.parametrize("settings", [FAST, LINES, PACED, PACED_LINES],
                         ids=["unpaced", "unpaced-line-mode", "paced", "paced-line-mode"])
def test_replies_ending_in_cr_lf_stream_a_job_exactly_resends_included(virtual_printer, settings):
    job = moves(400)
    options = PrinterOptions(time_scale=0.0, baud=settings.baud, line_end="\r\n", seed=3,
                             corrupt_rate=0.03)
    printer, host, result, before, after = run(virtual_printer, WakeCountingHost, options,
                                               settings, job)
    assert result.state == DONE, result.message
    assert result.resends > 0 and job_lines(printer) == job
    assert printer.stats.rx_bytes_lost == 0
    assert after == before


def test_line_mode_is_on_while_the_job_streams_and_the_port_is_put_back_after_a_cancel(
        virtual_printer):
    """With ``serial.line_mode`` (off by default)."""
    job = moves(4000)
    options = PrinterOptions(time_scale=0.0, baud=115200)
    printer = virtual_printer(**asdict(options))
    host = PrintHost(printer.path, replace(PACED_LINES, baud=115200,
                                           progress_interval_s=0.05))
    seen = []

    def progress(p):
        if p.state == "printing":
            seen.append(termios.tcgetattr(host._fd)[3] & termios.ICANON)

    try:
        host.connect()
        before = termios.tcgetattr(host._fd)
        assert not before[3] & termios.ICANON
        timer = threading.Timer(0.5, host.cancel)
        timer.start()
        result = host.stream(job, progress)
        timer.join()
        assert result.state == CANCELLED
        assert seen and all(seen)
        assert termios.tcgetattr(host._fd) == before
        ran = job_lines(printer)
        stop = ran.index("M108")                    # the safe stop ran, after the job's lines
        assert 0 < stop < len(job) and ran[:stop] == job[:stop]
        host.poll_temperatures(timeout_s=1.0)       # raw mode again between jobs
    finally:
        host.close()


def test_on_a_paced_link_a_wake_up_takes_two_oks_and_nothing_overruns(virtual_printer):
    # at 38400 a line is 10 ms of wire: more than the lateness a loaded machine may
    # add to the wait (BATCH_MAX_LATE_S), so the oks are coalesced whatever the load
    job = moves(300)
    options = PrinterOptions(time_scale=0.0, baud=38400, seed=11, corrupt_rate=0.01,
                             drop_ok_rate=0.005)
    printer, host, result, _, _ = run(virtual_printer, WakeCountingHost, options,
                                      replace(PACED, baud=38400), job)
    assert not host._canonical                      # raw mode unless asked
    assert result.state == DONE, result.message
    assert job_lines(printer) == job and result.resends > 0
    assert printer.stats.rx_bytes_lost == 0         # no wake-up wrote past the RX buffer
    counts = host.counts
    assert counts.sleeps > 0.3 * len(job)           # the oks mostly slept through...
    # ...two a wake-up, mostly (one an ok was 1.0)
    assert counts.waits + counts.sleeps < 0.85 * len(job)
    # mostly by the steady state (daemon.link.steady): faults and probes hand back
    assert counts.coasted_lines > 0.5 * len(job)


def ahead_fill(window: Window) -> bytes:
    """What the host's steady state (daemon.link.steady) sends: the lines of
    run_ahead's chunk that fit the RX buffer, reported with took_ahead, then what
    fill allows beyond them (a blocking line, the next chunk)."""
    ahead = window.run_ahead()
    sent = b""
    if ahead is not None:
        chunk, ends, k, stop = ahead
        start = max(window.answered, window.read)
        room = window.limit - (window.cum_bytes[-1] - window.cum_bytes[start])
        hi = bisect_right(ends, ends[k] + room, k, stop + 1) - 1
        if hi == k and start >= len(window.send_number):
            hi = k + 1                          # a line larger than the window goes alone
        before = window.highest_sent
        window.took_ahead(hi - k)
        sent = chunk[ends[k]:ends[hi]]
        assert sent == b"".join(window.lines[before + 1:window.highest_sent + 1])
    return sent + window.fill()


@pytest.mark.parametrize("options", [{"line_end": "\r\n"}, {"firmware": "repetier"},
                                     {"advanced_ok": True}], ids=["crlf", "repetier", "adv-ok"])
def test_oks_the_steady_state_cannot_take_leave_the_job_to_the_general_loop(virtual_printer,
                                                                           options):
    # "ok\r\n", Repetier's "ok 12", ADVANCED_OK's "ok N12 P15 B3": the steady state
    # (daemon.link.steady) gives up after a few tries, or (ADVANCED_OK) is not tried
    job = moves(300)
    printer, host, result, _, _ = run(
        virtual_printer, PrintHost,
        PrinterOptions(time_scale=0.0, baud=250000, seed=4, corrupt_rate=0.01, **options),
        PACED, job)
    assert result.state == DONE, result.message
    assert job_lines(printer) == job and result.resends > 0
    assert printer.stats.rx_bytes_lost == 0
    assert host.counts.coasted_lines <= (0 if options.get("advanced_ok") else 8 * 4)


def drive(window: Window, rng: random.Random, bulk: bool | str) -> list:
    """Feed a window a fixed script of answers (plain oks, resends, oks T:), filling
    after each; ``bulk``: all it allows at once and the oks in one call, else a line
    and an ok at a time; ``"ahead"``: as bulk, the fresh lines by the host's steady
    state (:func:`ahead_fill`). Returns its history."""
    steps = 0
    while window.finish_step() != "finished" and steps < 20000:
        steps += 1
        if bulk == "ahead":
            ahead_fill(window)
        elif bulk:
            window.fill()
        else:
            while window.fill(1):
                pass
        r = rng.random()
        if r < 0.03 and window.highest_sent > 3:
            window.on_resend(rng.randint(max(2, window.highest_sent - 3), window.highest_sent))
        elif r < 0.06:
            window.on_ok(temperatures=True)
        else:
            count = rng.randint(1, 3)
            if bulk:
                window.on_plain_oks(count)
            else:
                for _ in range(count):
                    window.on_plain_ok()
        if window.unanswered == 0 and window.finish_step() == "sync-due":
            window.sync()
            window.on_ok(temperatures=True)
    names = ("line_job", "line_blocking", "line_m105", "first_seq", "job_upto", "m105_numbers",
             "send_number", "cum_bytes", "cum_blocking", "sync_seqs")
    return [list(getattr(window, name)) for name in names] + [
        window.answered, window.confirmed, window.probes, window.end_number,
        window.last_job_seq, window.oks_since_rewind, window.accepted_since,
        [window.lines[n] for n in range(len(window.lines))]]


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_windows_bulk_fill_and_oks_record_what_a_line_at_a_time_does(seed):
    rng = random.Random(seed)
    job = [rng.choice(["G28", "M109 S210", "M105", "G4 P1"]) if rng.random() < 0.05 else
           f"G1 X{rng.uniform(0, 200):.3f} E0.0{rng.randint(0, 999)}" for _ in range(1500)]
    slow = drive(Window(job, sync_probe_lines=20), random.Random(seed), bulk=False)
    fast = drive(Window(job, sync_probe_lines=20), random.Random(seed), bulk=True)
    assert fast == slow
    ahead = drive(Window(job, sync_probe_lines=20), random.Random(seed), bulk="ahead")
    assert ahead == slow


def test_the_steady_state_is_offered_only_when_nothing_but_plain_oks_can_change_the_window():
    job = [f"G1 X{i}.5 E0.01" for i in range(40)] + ["G28"] + [f"G1 Y{i}" for i in range(40)]
    window = Window(job, sync_probe_lines=0)
    chunk, ends, k, stop = window.run_ahead()
    assert (k, stop) == (0, 40)                     # up to the blocking line, not past it
    # its bytes are the numbered, checksummed lines from the job's first, line 2
    assert chunk[:ends[2]].decode() == "".join(
        protocol.format_line(n, job[n - 2]) + "\n" for n in (2, 3))
    window.took_ahead(3)
    assert window.run_ahead()[2:] == (3, 40)        # the run in flight continues it
    window.on_resend(3)                             # a rewind: the general loop serves it
    assert window.run_ahead() is None
    window.fill()
    window.on_plain_oks(window.unanswered)
    assert window.run_ahead() is not None
    window.took_ahead(window.run_ahead()[3] - window.run_ahead()[2])
    window.on_plain_oks(window.unanswered)
    assert window.run_ahead() is None               # the G28 is next: the general loop's
    assert window.fill().startswith(b"N42 G28*")
    assert window.blocking and window.run_ahead() is None
    assert Window(job, ping_pong=True).run_ahead() is None


def test_line_mode_passes_every_byte_a_terminal_would_act_on_and_waits_for_whole_lines():
    import os
    import tty
    master, slave = os.openpty()
    tty.setraw(slave)
    host = PrintHost(os.ttyname(slave), FAST)
    try:
        host._open()
        before = termios.tcgetattr(host._fd)
        host._line_mode(True)
        assert host._canonical
        # DEL (VERASE), ^U (VKILL), ^W (VWERASE), ^D (VEOF), ^C (VINTR), ^Z (VSUSP),
        # ^S/^Q (VSTOP/VSTART), ^V (VLNEXT), ^R (VREPRINT), NUL, CR: all plain bytes here
        line = b"echo:a\x7fb\x15c\x17d\x04e\x03f\x1ag\x13h\x11i\x16j\x12k\x00l\r\n"
        for i in range(len(line) - 1):
            os.write(master, line[i:i + 1])
        assert not host._receive(0.05)              # no whole line yet: nothing to wake for
        os.write(master, b"\n" + b"ok\n" + b"ok 12\r\n")
        assert host._receive(1.0)
        assert bytes(host._rxbuf) == line + b"ok\n" + b"ok 12\r\n"   # every line, one wake-up
        host._line_mode(False)
        assert termios.tcgetattr(host._fd) == before
    finally:
        host.close()
        os.close(master)
        os.close(slave)
