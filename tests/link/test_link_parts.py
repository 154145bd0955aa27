"""The printer link's parts with their own state, each alone: the virtual
printer's line checks, heaters, position and planner, and faults; the host's
flow-control window and silence watch. No pty, no threads, no clock: times are arguments, expectations are
closed-form."""

from __future__ import annotations

import math
import random

import pytest

from daemon.link import protocol
from daemon.link.faults import DAMAGE_CHARS, DISCONNECT, HALT, RESET, Faults
from daemon.link.heaters import Heaters, sim_seconds
from daemon.link.line_check import ERR_NO_LINE_NUMBER, LineChecker, Verdict
from daemon.link.planner import Planner, Position
from daemon.link.silence import GIVE_UP, PROBE, RESEND, STALL_PROBE, WAIT_PROBE, Silence
from daemon.link.window import (BARRIER_LINE, END_NOOP, FINISHED, SENDING, SYNC_DUE, Window,
                                WindowError)


# --------------------------------------------------------------- line check
@pytest.mark.parametrize("text, error, last_n", [
    (protocol.format_line(1, "G28"), None, 1),
    (protocol.format_line(2, "G28"), protocol.ERR_LINE_NUMBER, 0),     # 1 expected
    ("N1 G28", protocol.ERR_NO_CHECKSUM, 0),
    ("N1 G28*99", protocol.ERR_CHECKSUM, 0),                           # xor is 18
    ("G28*18", ERR_NO_LINE_NUMBER, 0),
    ("G28", None, 0),                                                  # unnumbered: taken
    (protocol.format_line(7, "M110 N41"), None, 41),                   # M110 may jump
    (protocol.format_line(7, "M110"), None, 7),                        # ... to its own N
    ("N7 M110", protocol.ERR_NO_CHECKSUM, 0),                          # still checksummed
])
def test_line_checks_in_marlins_order(text, error, last_n):
    checker = LineChecker()
    verdict = checker.check(text)
    assert verdict.error == error and checker.last_n == last_n
    if error is None:
        assert verdict.command in ("G28", "M110 N41", "M110")


def test_printruns_m110_n_minus_1_makes_n0_the_next_line():
    checker = LineChecker()
    checker.last_n = 57
    m110 = "N-1 M110 N-1"
    assert checker.check(f"{m110}*{protocol.checksum(m110)}").error is None
    assert checker.last_n == -1
    assert checker.check(protocol.format_line(0, "G28")) == Verdict(0, "G28")
    assert checker.last_n == 0


def test_line_numbers_run_on_and_a_refusal_keeps_the_last():
    checker = LineChecker()
    verdicts = [checker.check(protocol.format_line(n, f"G1 X{n}")) for n in (1, 2, 4, 3)]
    assert [v.error for v in verdicts] == [None, None, protocol.ERR_LINE_NUMBER, None]
    assert [v.number for v in verdicts] == [1, 2, 4, 3] and checker.last_n == 3
    checker.reset()
    assert checker.check(protocol.format_line(4, "G28")).error == protocol.ERR_LINE_NUMBER
    assert checker.check(protocol.format_line(1, "G28")).error is None


# ------------------------------------------------------------------ heaters
def test_hotend_reaches_its_target_after_the_computed_time():
    heaters = Heaters(ambient_c=25.0, hotend_heat_rate_c_s=2.0, bed_heat_rate_c_s=1.0)
    heaters.set_target("T", 205.0)
    hotend = heaters["T"]
    # 180 degrees at 2 C/s: 90 s; M109 S is done 1 degree early, at 89.5 s.
    heaters.advance(89.4)
    assert hotend.temp_c == pytest.approx(203.8)
    assert not hotend.reached()
    heaters.advance(0.1)
    assert hotend.temp_c == pytest.approx(204.0) and hotend.reached()
    heaters.advance(0.5)
    assert hotend.temp_c == pytest.approx(205.0)
    heaters.advance(1000.0)
    assert hotend.temp_c == 205.0                       # holds, no overshoot
    assert heaters["B"].temp_c == 25.0                  # the bed was never switched on


def test_bed_heats_at_its_own_rate_and_cools_to_ambient_when_off():
    heaters = Heaters(ambient_c=20.0, hotend_heat_rate_c_s=3.0, bed_heat_rate_c_s=0.5,
                      cool_rate_c_s=2.0)
    heaters.set_target("B", 60.0)
    heaters.advance(79.0)                               # 40 degrees at 0.5 C/s: 80 s
    assert heaters["B"].temp_c == pytest.approx(59.5) and heaters["B"].reached()
    heaters.advance(1.0)
    heaters.set_target("B", 0.0)
    heaters.advance(19.0)                               # 40 degrees down at 2 C/s: 20 s
    assert heaters["B"].temp_c == pytest.approx(22.0)
    heaters.advance(100.0)
    assert heaters["B"].temp_c == 20.0                  # ambient, not below


def test_exact_wait_R_needs_cooling_to_the_target_and_S_does_not():
    heaters = Heaters(ambient_c=25.0, hotend_heat_rate_c_s=2.0, cool_rate_c_s=1.0)
    heaters.set_target("T", 205.0)
    heaters.advance(math.inf)                           # time_scale 0: at the goal at once
    heaters.set_target("T", 150.0)
    hotend = heaters["T"]
    assert hotend.reached() and not hotend.reached(exact=True)
    heaters.advance(53.9)                               # 205 -> 151 takes 54 s at 1 C/s
    assert not hotend.reached(exact=True)
    heaters.advance(0.1)
    assert hotend.temp_c == pytest.approx(151.0) and hotend.reached(exact=True)


def test_report_is_marlins_line_and_parses_back():
    heaters = Heaters(ambient_c=25.0, hotend_heat_rate_c_s=2.0)
    heaters.set_target("T", 200.0)
    heaters.set_target("B", -5.0)                       # a negative target is off
    heaters.advance(10.0)
    line = heaters.report()
    assert line == "T:45.00 /200.00 B:25.00 /0.00 @:127 B@:0"
    temps = protocol.parse_reply("ok " + line).temperatures
    assert temps["T"].actual_c == 45.0 and temps["T"].target_c == 200.0
    assert temps["B"].actual_c == 25.0 and temps["B"].target_c == 0.0
    heaters.all_off()
    assert heaters["T"].target_c == 0.0 and heaters.report().endswith("@:0 B@:0")


def test_simulated_seconds_follow_the_time_scale():
    assert sim_seconds(2.0, 0.5) == 4.0
    assert sim_seconds(2.0, 1.0) == 2.0
    assert sim_seconds(0.0, 0.0) == math.inf           # instant: any wait is enough


# ------------------------------------------------------------------ planner
def test_move_time_is_distance_over_feedrate():
    pos = Position(feedrate_mm_s=50.0)
    assert pos.move({"X": 30.0, "Y": 40.0, "F": 600.0}) == pytest.approx(5.0)   # 50 mm, 10 mm/s
    assert pos.feedrate_mm_s == 10.0
    # E does not add to an XY move's length; the feedrate persists
    assert pos.move({"X": 30.0, "Y": 10.0, "E": 5.0}) == pytest.approx(3.0)
    # an E-only move takes its E distance
    assert pos.move({"E": 2.0, "F": 120.0}) == pytest.approx(1.5)             # 3 mm, 2 mm/s
    assert pos.move({"X": 30.0}) == 0.0                                       # already there
    assert pos.move({"X": 31.0, "F": 0.0}) == pytest.approx(0.5)              # F0 keeps 2 mm/s
    assert pos.axes == {"X": 31.0, "Y": 10.0, "Z": 0.0, "E": 2.0}


def test_relative_modes_g92_and_homing():
    pos = Position(feedrate_mm_s=10.0)
    pos.move({"X": 10.0, "Y": 10.0})
    assert pos.apply("G91", {})                         # every axis
    assert pos.move({"X": 3.0, "Y": 4.0, "E": 1.0}) == pytest.approx(0.5)
    assert pos.axes == {"X": 13.0, "Y": 14.0, "Z": 0.0, "E": 1.0}
    assert pos.apply("G90", {}) and pos.apply("M83", {})
    pos.move({"X": 13.0, "E": 1.0})
    assert pos.axes["X"] == 13.0 and pos.axes["E"] == 2.0
    assert pos.apply("G92", {"E": 0.0, "X": 100.0})
    assert pos.move({"X": 94.0, "E": 0.5}) == pytest.approx(0.6)
    assert pos.apply("M82", {})
    pos.move({"E": 0.25})
    assert pos.axes["E"] == 0.25                        # absolute E again
    assert pos.apply("G28", {})
    assert pos.axes == {"X": 0.0, "Y": 0.0, "Z": 0.0, "E": 0.25}    # homing keeps E
    assert not pos.apply("G1", {"X": 5.0}) and pos.axes["X"] == 0.0  # not a modal command


def test_planner_queues_moves_back_to_back_and_frees_blocks_as_they_finish():
    planner = Planner(block_buffer_size=3)
    assert planner.last_end is None and planner.free(0.0) == 3
    assert [planner.add(0.0, d) for d in (1.0, 2.0, 3.0)] == [1.0, 3.0, 6.0]
    assert planner.full and planner.next_end == 1.0 and planner.last_end == 6.0
    assert planner.free(0.5) == 0
    assert planner.free(1.0) == 1                       # a move ending now is done
    assert not planner.full
    assert planner.add(2.0, 0.5) == 6.5                 # after the last queued one
    assert planner.free(6.5) == 3 and planner.last_end is None
    assert planner.add(10.0, 0.25) == 10.25             # an idle planner starts now
    planner.clear()
    assert len(planner) == 0 and planner.free(0.0) == 3


def test_a_full_planner_takes_the_next_move_when_the_oldest_ends():
    """16 one-second moves and a 17th: it waits 1 s; all end after 17 s."""
    planner = Planner(block_buffer_size=16)
    now = 0.0
    for _ in range(17):
        planner.purge(now)
        while planner.full:
            now = planner.next_end
            planner.purge(now)
        planner.add(now, 1.0)
    assert now == 1.0 and planner.last_end == 17.0


# ------------------------------------------------------------------- faults
def test_faults_with_zero_rates_draw_nothing_and_fire_nothing():
    faults = Faults(seed=5)
    state = faults.rng.getstate()
    assert faults.corrupt("N1 G28*18") is None
    assert not faults.drop_ok() and not faults.spurious_resend()
    assert faults.after_line(10 ** 6) is None and faults.runaway_after_s(200.0) is None
    assert faults.rng.getstate() == state               # the seed's sequence is untouched


def test_corruption_damages_exactly_one_character():
    faults = Faults(seed=1, corrupt_rate=1.0)
    text = "N12 G1 X5.000 Y7.250 E0.0123*87"
    for _ in range(200):
        damaged = faults.corrupt(text)
        diff = [i for i, (a, b) in enumerate(zip(text, damaged)) if a != b]
        assert len(damaged) == len(text) and len(diff) == 1
        assert damaged[diff[0]] in DAMAGE_CHARS


def test_a_seed_gives_one_sequence_and_the_rate_is_kept():
    def draws(seed):
        faults = Faults(seed=seed, drop_ok_rate=0.25, corrupt_rate=0.1)
        return [(faults.drop_ok(), faults.corrupt("G1 X1")) for _ in range(4000)]

    first = draws(7)
    assert first == draws(7) and first != draws(8)
    dropped = sum(d for d, _ in first)
    # binomial(4000, 0.25): mean 1000, sigma 27.4; 5 sigma
    assert abs(dropped - 1000) < 137
    # the same draws as the rates' own random() calls, in order
    rng = random.Random(7)
    expected = rng.random() < 0.25
    assert first[0][0] == expected


def test_line_faults_fire_once_each_in_order():
    faults = Faults(disconnect_after_lines=10, halt_after_lines=5, reset_after_lines=5)
    assert faults.after_line(4) is None
    assert faults.after_line(5) == HALT
    assert faults.after_line(5) == RESET
    assert faults.after_line(9) is None
    assert faults.after_line(12) == DISCONNECT
    assert faults.after_line(13) is None


def test_thermal_runaway_is_armed_once_by_a_heater_switched_on():
    faults = Faults(thermal_runaway_after_s=30.0)
    assert faults.runaway_after_s(0.0) is None          # switching off does not arm it
    assert faults.runaway_after_s(200.0) == 30.0
    assert faults.runaway_after_s(200.0) is None


def test_faults_from_printer_options():
    from daemon.link.virtual_printer import PrinterOptions

    faults = Faults.from_options(PrinterOptions(seed=3, drop_ok_rate=1.0, halt_after_lines=2))
    assert faults.drop_ok() and faults.after_line(2) == HALT


# ------------------------------------------------------------------- window
def wire_bytes(number, command):
    return len(protocol.format_line(number, command)) + 1


def numbers(data: bytes) -> list[int]:
    """The line numbers in a piece the window gave to write."""
    return [protocol.parse_numbered_line(line).number for line in data.decode().splitlines()]


def test_lines_are_numbered_as_they_are_sent_from_2_and_their_bytes_are_the_protocols():
    job = [f"G1 X{i} Y{i * 7 % 13}.25 E0.0{i}" for i in range(1, 30)]
    window = Window(job, rx_buffer_size=4096)
    data = window.fill()
    assert numbers(data) == list(range(2, 32))           # 1 is the barrier; 31 the no-op
    expected = "".join(protocol.format_line(n, c) + "\n"
                       for n, c in enumerate(job + [END_NOOP], 2)).encode()
    assert data == expected and window.lines[1] == BARRIER_LINE
    assert BARRIER_LINE == (protocol.format_line(1, "M105") + "\n").encode()
    # the checksums computed at once are the slow path's
    assert protocol.xor_each([c.encode() for c in job]) == [protocol.checksum(c) for c in job]
    assert window.end_number == 31 and window.cursor == 32


def test_window_sends_while_the_bytes_in_flight_fit_the_rx_buffer_less_one_sync_once_needed():
    commands = [f"G1 X{i % 10}" for i in range(1, 41)]
    sizes = [wire_bytes(n, c) for n, c in enumerate(commands, 2)]
    clean = Window(commands, rx_buffer_size=128)
    assert clean.limit == 127                            # no loss yet: all a 128 B ring holds
    full = max(k for k in range(len(sizes)) if sum(sizes[:k]) <= 127)     # the slow way
    assert numbers(clean.fill()) == list(range(2, 2 + full))
    window = Window(commands, rx_buffer_size=128)
    window.keep_reserve()                                # an answer was lost: room for a sync
    assert window.limit == 127 - len(BARRIER_LINE) == 116
    sent = numbers(window.fill())
    fit = max(k for k in range(len(sizes)) if sum(sizes[:k]) <= 116)
    in_flight = sum(sizes[:fit])
    assert sent == list(range(2, 2 + fit)) and window.inflight_bytes == in_flight
    assert in_flight + sizes[fit] > 116
    window.on_ok()                                       # one ok frees the oldest line
    assert window.inflight_bytes == in_flight - wire_bytes(2, commands[0])
    assert numbers(window.fill()) == [2 + fit]
    # a sync always fits
    assert window.sync_fits() and window.inflight_bytes + len(BARRIER_LINE) <= 127


def test_a_line_larger_than_the_window_still_goes_alone():
    window = Window(["M117 " + "x" * 80, "G28"], rx_buffer_size=64)
    assert numbers(window.fill()) == [2]
    window.on_ok()
    assert numbers(window.fill()) == [3, 4]              # 4: the end's no-op


def test_probes_are_numbered_lines_that_wait_for_room_like_any_line():
    job = [f"G1 X{i}" for i in range(1, 8)]
    window = Window(job, rx_buffer_size=4096, sync_probe_lines=3)
    data = window.fill().decode().splitlines()
    commands = [protocol.parse_numbered_line(line).command for line in data]
    assert commands == ["G1 X1", "G1 X2", "G1 X3", "M105", "G1 X4", "G1 X5", "G1 X6", "M105",
                        "G1 X7", "M105"]                 # the last M105 is the end's no-op
    assert numbers(window.fill() or b"") == [] and window.probes == 2
    rx = sum(len(line) for line in window.lines[2:6])    # three lines and the probe (11 B)
    small = Window(job, rx_buffer_size=rx + 1, sync_probe_lines=3)    # holds rx bytes
    assert numbers(small.fill()) == [2, 3, 4, 5]
    small = Window(job, rx_buffer_size=rx + 1, sync_probe_lines=3)
    small.keep_reserve()
    assert numbers(small.fill()) == [2, 3, 4]            # no room left for the probe
    small.on_ok()
    small.on_ok()
    assert numbers(small.fill()) == [5, 6]               # it goes when there is
    assert small.lines[5] == (protocol.format_line(5, "M105") + "\n").encode()
    # no probes with ADVANCED_OK or in ping-pong: the oks say enough
    assert Window(job, advanced_ok=True, sync_probe_lines=3).probe_every == 0
    assert Window(job, ping_pong=True, sync_probe_lines=3).probe_every == 0


def test_a_resend_is_served_from_the_history_with_its_probe_and_echoes_are_not_served_again():
    """Lines 2..6 (a probe at 4) and the end's no-op (7) sent; line 4, the probe,
    arrives damaged. The printer answers ok, ok, Resend: 4 + ok, then for 5, 6 and 7
    (already on the wire) Resend: 4 + ok each."""
    window = Window(["G1 X1", "G1 X2", "G1 X3", "G1 X4"], rx_buffer_size=4096,
                    sync_probe_lines=2)
    first = window.fill()
    assert numbers(first) == [2, 3, 4, 5, 6, 7] and window.line_m105[4]
    window.on_ok()
    window.on_ok()
    window.on_resend(4)
    assert window.cursor == 4 and window.confirmed == 2 and window.resends == 1
    window.on_ok()
    for _ in range(3):                                   # the echoes
        window.on_resend(4)
        window.on_ok()
    assert window.resends == 1 and window.cursor == 4 and window.unanswered == 0
    again = window.fill()
    assert again == b"".join(window.lines[4:8]) and first.endswith(again)   # exactly as before
    window.on_ok(temperatures=True)                      # the probe ran
    window.on_ok()
    window.on_ok()
    assert window.finish_step() == SENDING
    window.on_ok(temperatures=True)                      # the no-op ran: proven
    assert window.all_accepted and window.finish_step() == FINISHED and window.confirmed == 4


def test_ok_t_is_the_first_m105_above_what_is_known_to_have_run_and_heals_lost_oks():
    job = [f"G1 X{i}" for i in range(1, 13)]
    window = Window(job, rx_buffer_size=4096, sync_probe_lines=4)
    window.fill()        # 2-5 job, 6 probe, 7-10 job, 11 probe, 12-15 job, 16 no-op
    assert list(window.m105_numbers) == [6, 11, 16]
    for _ in range(3):
        window.on_ok()                                   # 2, 3, 4; the ok of 5 is lost
    window.on_ok(temperatures=True)                      # 6 ran: 2..6 were read
    assert window.answered == 5 and window.known_number == 6
    for _ in range(4):
        window.on_ok()                                   # 7..10
    assert window.answered == 9                          # the lost ok is healed
    # the ok T: of 11 is lost; 12..15 answered: the next ok T: is above 11 + 4
    for _ in range(4):
        window.on_ok()
    window.on_ok(temperatures=True)
    assert window.known_number == 16 and window.all_accepted
    assert window.finish_step() == FINISHED


def test_a_refusals_ok_is_not_counted_as_an_accepted_line():
    window = Window([f"G1 X{i}" for i in range(1, 9)], rx_buffer_size=4096, sync_probe_lines=3)
    window.fill()        # 2-4 job, 5 probe, 6-8 job, 9 probe, 10-11 job, 12 no-op
    window.on_ok()
    window.on_resend(3)                                  # 3 damaged
    window.on_ok()                                       # its ok: a refusal
    assert window.accepted_since == 1
    for _ in range(9):                                   # the echoes of 4..12
        window.on_resend(3)
        window.on_ok()
    assert window.accepted_since == 1 and window.unanswered == 0
    window.fill()
    for _ in range(2):
        window.on_ok()                                   # 3, 4
    window.on_ok(temperatures=True)                      # 5, not 9: 1 + 1 + 2 accepted = 4 < 5
    assert window.known_number == 5


def test_advanced_ok_follows_the_printers_line_numbers_and_queue():
    window = Window([f"G1 X{i}" for i in range(1, 12)], rx_buffer_size=4096, advanced_ok=True)
    window.fill()                                        # 2..12 and the no-op 13
    window.on_ok(line_number=2, planner_free=15, buffer_free=4)    # learns BUFSIZE free: 4
    window.on_ok(line_number=4, planner_free=14, buffer_free=1)    # 3's ok lost; 3 queued
    assert window.answered == 3 and window.confirmed == 3 and not window.all_accepted
    # 5, 6 and 7 are in the printer's queue: out of the RX buffer, answers still owed
    assert window.read == 6 and window.unread == window.sent_count - 6
    assert window.inflight_bytes == sum(len(window.lines[n]) for n in range(8, 14))
    assert (window.planner_free, window.buffer_free) == (14, 1)
    assert window.unanswered == window.sent_count - 3
    window.on_ok(line_number=13)                         # the end's no-op
    assert window.all_accepted and window.finish_step() == FINISHED


def test_a_quiet_printer_is_asked_with_the_barrier_or_a_fresh_m105():
    job = [f"G1 X{i} Y{i}" for i in range(1, 5)]
    brim = Window(job, rx_buffer_size=46)                # holds 45 bytes
    assert numbers(brim.fill()) == [2, 3, 4]             # 3 x 15 B: the buffer to the brim
    assert brim.sync() is None                           # no room: the timeout step forces it
    assert numbers(brim.sync(force=True)) == [5] and brim.limit == 45 - 11
    clean = Window(job, rx_buffer_size=42)               # holds 41 bytes
    assert numbers(clean.fill()) == [2, 3]               # 2 x 15 B, 11 B left
    # no loss shown: the barrier, which the printer refuses, does not go where it fits
    assert not clean.sync_fits() and clean.sync() is None and not clean.sync_seqs
    window = Window(job, rx_buffer_size=42)
    window.keep_reserve()                                # an answer is known to be lost
    assert numbers(window.fill()) == [2, 3]              # 2 x 15 B; a third would not fit 30
    assert window.sync_fits()                            # both oks are lost
    data = window.sync()
    assert data == BARRIER_LINE and list(window.sync_seqs) == [2]          # no room for a fresh one
    window.on_resend(4)                                  # Resend: H+1, the sync was read
    window.on_ok()
    assert window.read == 3 and window.inflight_bytes == 0 and window.cursor == 4
    assert numbers(window.fill()) == [4, 5]
    assert window.sync() == BARRIER_LINE                 # still no room for a fresh one
    window.on_resend(6)
    assert numbers(window.sync()) == [6] and window.line_m105[6]      # now: it will run
    window.on_ok(temperatures=True)                      # 6 ran: all before it answered
    assert window.answered == window.sent_count and window.known_number == 6
    assert numbers(window.fill()) == [7]                 # the no-op
    assert Window(job, checks_numbers=False).reserve == 17   # Klipper: only fresh M105s
    klipper = Window(job, rx_buffer_size=4096, checks_numbers=False)
    klipper.fill()
    assert numbers(klipper.sync()) == [7]


def test_without_a_proof_the_end_asks_with_a_fresh_m105():
    window = Window(["G1 X1"], rx_buffer_size=4096)
    window.fill()
    window.on_ok()
    window.on_ok()                                       # a plain ok for the no-op (an
    assert window.finish_step() == SYNC_DUE              # echo... or a lost ok T:): no proof
    assert numbers(window.sync()) == [4]
    assert window.finish_step() == SENDING
    window.on_ok(temperatures=True)
    assert window.finish_step() == FINISHED
    repeat = Window(["G1 X1"], rx_buffer_size=4096)
    repeat.fill()
    repeat.on_resend(4)                                  # Resend: H+1 after the no-op
    assert repeat.finish_step() == FINISHED
    assert Window([]).finish_step() == FINISHED


def test_rrf_requests_count_as_answers_and_repetier_skips_answer_the_sync():
    rrf = Window([f"G1 X{i}" for i in range(1, 6)], rx_buffer_size=4096, resend_has_ok=False)
    rrf.fill()                                           # 2..6 and the no-op 7
    rrf.on_ok()
    for _ in range(5):                                   # 3 damaged; 4..7 echo: rs 3, no ok
        rrf.on_resend(3)
    assert rrf.unanswered == 0 and rrf.resends == 1 and rrf.cursor == 3
    repetier = Window(["G1 X1"], rx_buffer_size=24)     # holds 12 B and the barrier
    repetier.keep_reserve()
    assert numbers(repetier.fill()) == [2]
    assert repetier.sync() == BARRIER_LINE               # no room for a fresh M105 (12 B)
    repetier.on_skip(1)                                  # skip 1: the sync was read
    repetier.on_ok()
    assert repetier.read == 2 and repetier.inflight_bytes == 0 and repetier.accepted_since == 0


def test_ping_pong_sends_one_job_line_at_a_time():
    window = Window(["G28", "G1 X1", "G1 X2"], ping_pong=True, rx_buffer_size=4096)
    assert numbers(window.fill()) == [2]
    assert numbers(window.sync()) == [3]                 # a probe does not hold the job
    window.on_ok()
    assert window.confirmed == 1 and numbers(window.fill()) == [4]
    assert window.blocking == 0


def test_blocking_commands_are_counted_until_answered():
    window = Window(["G28", "M109 S200", "G1 X1"], rx_buffer_size=4096)
    assert numbers(window.fill()) == [2, 3, 4, 5]
    assert window.blocking == 2 and not window.sync_fits()
    window.on_ok()
    window.on_ok()
    assert window.blocking == 0 and window.unanswered == 2


def test_resend_for_a_line_never_sent_and_a_resend_loop_end_the_job():
    window = Window(["G1 X1", "G1 X2", "G1 X3"], ping_pong=True, max_resend_repeats=3)
    window.fill()
    with pytest.raises(WindowError, match="asked for line 4, but lines 1...2 were sent"):
        window.on_resend(4)
    with pytest.raises(WindowError, match="asked for line 0"):
        window.on_resend(0)
    window.on_ok()
    sent = []
    with pytest.raises(WindowError, match="resend loop: the printer asked for line 3 3 times"):
        for _ in range(10):          # line 3 never gets through: Resend: 3 and ok
            for number in numbers(window.fill() or b""):
                sent.append(number)
                window.on_resend(3)
                window.on_ok()
    assert 3 <= sent.count(3) and len(sent) <= 2 * 3


def test_a_request_for_the_barrier_during_a_job_means_a_reset():
    window = Window(["G1 X1", "G1 X2"], rx_buffer_size=4096)
    window.fill()
    assert window.lost_its_place(1) and not window.lost_its_place(2)


class MarlinModel:
    """A Marlin, slow and obvious, for the window to talk to: the bytes on the wire,
    an RX buffer, a command queue of BUFSIZE read only when it has room, the line
    checks, refusals answered as they are read, oks when a command has run."""

    def __init__(self, rng, *, bufsize=4, damage=0.0, drop=0.0, ok_after_resend=True,
                 advanced_ok=False):
        self.rng, self.bufsize, self.damage, self.drop = rng, bufsize, damage, drop
        self.ok_after_resend, self.advanced_ok = ok_after_resend, advanced_ok
        self.wire, self.rx, self.queue, self.out, self.ran = bytearray(), bytearray(), [], [], []
        self.last = 1                                   # the barrier was taken

    def _answer(self, line):
        if line.startswith("ok") and self.rng.random() < self.drop:
            return
        self.out.append(line)

    def events(self):
        can = []
        if self.wire:
            can.append(self.arrive)
        if b"\n" in self.rx and len(self.queue) < self.bufsize:
            can.append(self.read)
        if self.queue:
            can.append(self.execute)
        return can

    def arrive(self):
        n = self.rng.randint(1, 20)
        self.rx += self.wire[:n]
        del self.wire[:n]

    def read(self):
        end = self.rx.index(b"\n")
        text = self.rx[:end].decode()
        del self.rx[:end + 1]
        line = protocol.parse_numbered_line(text)
        if self.rng.random() < self.damage or line.number != self.last + 1:
            self.out += [f"Error:refused, Last Line: {self.last}", f"Resend: {self.last + 1}"]
            if self.ok_after_resend:
                self._answer("ok")
            return
        self.last = line.number
        self.queue.append((line.number, line.command))

    def execute(self):
        number, command = self.queue.pop(0)
        self.ran.append((number, command))
        if command == "M105":
            self._answer("ok T:20.0 /0.0 B:20.0 /0.0")
        elif self.advanced_ok:
            self._answer(f"ok N{number} P15 B{self.bufsize - len(self.queue)}")
        else:
            self._answer("ok")


def drive(window, printer, rng, rx_buffer_size):
    """The host's loop against the model, one event at a time; checks after each that
    the window's bound covers what the model really holds unread."""
    steps = 0
    while window.finish_step() != FINISHED:
        steps += 1
        assert steps < 200_000, "no progress"
        printer.wire += window.fill()
        if window.finish_step() == SYNC_DUE:
            printer.wire += window.sync() or b""
        can = printer.events() + ([None] if printer.out else [])
        if not can:                                     # quiet: ask where it is
            data = window.sync()
            if data is None:                            # the host's timeout step
                data = window.sync(force=True) or window.force_next()
            printer.wire += data
            continue
        event = rng.choice(can)
        if event is not None:
            event()
        else:
            reply = protocol.parse_reply(printer.out.pop(0))
            if reply.kind == protocol.OK:
                window.on_ok(reply.line_number, bool(reply.temperatures),
                             reply.planner_free, reply.buffer_free)
            elif reply.kind == protocol.RESEND:
                assert not window.lost_its_place(reply.line_number)
                window.on_resend(reply.line_number)
        unread = len(printer.wire) + len(printer.rx)
        assert unread <= window.inflight_bytes <= rx_buffer_size + 17, (unread, steps)
        assert len(printer.rx) <= rx_buffer_size        # never an overrun


@pytest.mark.parametrize("seed", range(12))
def test_the_window_never_counts_less_in_the_rx_buffer_than_is_there(seed):
    """Damaged lines, lost oks, refusals that overtake queued oks, ok after a resend
    or not, ADVANCED_OK or not: at every step the window's count of bytes that may
    be unread covers the model's, and the job runs exactly once, in order, with only
    whole M105 probes beside it."""
    rng = random.Random(seed)
    job = [f"G1 X{i % 97} Y{i % 13}" if i % 37 else "M105" for i in range(1, 400)]
    kinds = dict(ok_after_resend=seed % 3 != 2, advanced_ok=seed % 4 == 3)
    printer = MarlinModel(rng, bufsize=1 + seed % 4, damage=0.03, drop=0.02, **kinds)
    window = Window(job, rx_buffer_size=96, sync_probe_lines=20, advanced_ok=kinds["advanced_ok"],
                    resend_has_ok=kinds["ok_after_resend"])
    drive(window, printer, rng, 96)
    ran_job = [command for number, command in printer.ran if window.line_job[number] >= 0]
    assert ran_job == job
    assert all(command == "M105" for number, command in printer.ran
               if window.line_job[number] < 0)
    assert [number for number, _ in printer.ran] == list(range(2, len(printer.ran) + 2))


# ------------------------------------------------------------------ silence
def window_with(*commands):
    window = Window(list(commands), rx_buffer_size=4096)
    window.fill()
    return window


def test_silence_has_no_deadline_with_nothing_in_flight():
    silence = Silence(10.0, 1800.0, now=100.0)
    window = Window(["G28"])
    assert silence.deadline(window) is None and silence.on_quiet(1e9, window) is None


def test_quiet_steps_probe_then_resend_then_give_up_and_a_reply_resets_them():
    silence = Silence(10.0, 1800.0, now=0.0)
    window = window_with("G1 X1")
    silence.stall_level = 16                            # keep the stall probe out of the way
    assert silence.on_quiet(9.9, window) is None
    assert silence.on_quiet(10.0, window) == PROBE
    assert silence.deadline(window) == pytest.approx(20.0)
    assert silence.on_quiet(20.0, window) == RESEND
    silence.heard(25.0)                                 # e.g. busy: the printer reads
    assert silence.on_quiet(35.0, window) == PROBE
    assert silence.on_quiet(45.0, window) == RESEND
    assert silence.on_quiet(55.0, window) == GIVE_UP
    assert silence.on_quiet(65.0, window) == GIVE_UP


def test_stall_probe_after_twenty_ok_gaps_doubling_until_an_ok():
    silence = Silence(10.0, 1800.0, now=0.0)
    window = window_with("G1 X1")
    assert silence.stall_s() == pytest.approx(0.2)      # 20 x the initial 10 ms gap
    assert silence.deadline(window) == pytest.approx(0.2)
    assert silence.on_quiet(0.19, window) is None
    assert silence.on_quiet(0.2, window) == STALL_PROBE
    assert silence.stall_s() == pytest.approx(0.4)
    assert silence.on_quiet(0.5, window) == STALL_PROBE
    assert silence.deadline(window) == pytest.approx(0.8)
    silence.heard(1.0, ok=True)                         # an ok: back to the base, gap smoothed
    assert silence.stall_level == 0
    assert silence.ok_gap_s == pytest.approx(0.01 + 0.05 * (1.0 - 0.01))
    assert silence.stall_s() == pytest.approx(20 * silence.ok_gap_s)
    for _ in range(400):                                # 1 s between oks: capped at 10 s / 4
        silence.heard(silence.last_ok + 5.0, ok=True)
    assert silence.ok_gap_s == pytest.approx(1.0) and silence.stall_s() == 2.5


def test_a_blocking_wait_gets_one_probe_and_the_long_limit():
    silence = Silence(10.0, 1800.0, now=0.0)
    window = window_with("M109 S200")
    assert not window.sync_fits()
    assert silence.deadline(window) == pytest.approx(10.0)
    assert silence.on_quiet(10.0, window) == WAIT_PROBE
    window.sync()
    assert silence.deadline(window) == pytest.approx(1800.0)
    assert silence.on_quiet(1000.0, window) is None
    silence.heard(1000.0, proves=False)                 # an autoreport proves nothing
    assert silence.on_quiet(1800.0, window) == PROBE


def test_a_blocking_wait_with_no_room_for_a_probe_waits_for_the_long_limit():
    silence = Silence(10.0, 1800.0, now=0.0)
    window = Window(["M109 S200", "G1 X1 Y1", "G1 X2 Y2"], rx_buffer_size=44)
    assert numbers(window.fill()) == [2, 3]              # 11 B left: only the barrier fits
    assert not window.can_sync()                         # no loss shown: it may not go
    assert silence.deadline(window) == pytest.approx(1800.0)
    assert silence.on_quiet(10.0, window) is None        # no probe that cannot go, no spin
    window.keep_reserve()                                # a loss shown: the barrier may go
    assert window.can_sync() and silence.on_quiet(10.0, window) == WAIT_PROBE


def test_temperature_autoreport_does_not_count_as_heard():
    silence = Silence(10.0, 1800.0, now=0.0)
    silence.heard(5.0, proves=False)
    assert silence.last_rx == 0.0
    silence.heard(6.0)
    assert silence.last_rx == 6.0 and silence.last_ok == 0.0
