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
from daemon.link.window import (END_NOOP, FINISHED, PROBE_BYTES, PROBE_RESERVE, SENDING, SYNC,
                                SYNC_DUE, Window, WindowError, line_bytes)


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
    pos.set_relative(True)                              # G91: every axis
    assert pos.move({"X": 3.0, "Y": 4.0, "E": 1.0}) == pytest.approx(0.5)
    assert pos.axes == {"X": 13.0, "Y": 14.0, "Z": 0.0, "E": 1.0}
    pos.set_relative(False)
    pos.relative_e = True                               # M83
    pos.move({"X": 13.0, "E": 1.0})
    assert pos.axes["X"] == 13.0 and pos.axes["E"] == 2.0
    pos.set_position({"E": 0.0, "X": 100.0})            # G92
    assert pos.move({"X": 94.0}) == pytest.approx(0.6)
    pos.home()
    assert pos.axes == {"X": 0.0, "Y": 0.0, "Z": 0.0, "E": 0.0}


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


def fill(window):
    """What the host's fill does: send while the window allows; the numbers sent."""
    sent = []
    while (number := window.next_number()) is not None:
        window.sent_next(wire_bytes(number, window.commands[number - 1]))
        sent.append(number)
    return sent


def test_line_bytes_estimate_covers_the_formatted_line():
    for number in (1, 9, 10, 99, 100, 12345):
        for command in ("G28", "G1 X100.125 Y57.5 E0.01234 F1800", "M105"):
            estimate = line_bytes(number, command)
            assert wire_bytes(number, command) <= estimate <= wire_bytes(number, command) + 2


def test_window_sends_while_the_bytes_in_flight_fit_the_rx_buffer():
    commands = [f"G1 X{i % 10}" for i in range(1, 41)]
    window = Window(commands, rx_buffer_size=128)
    assert PROBE_RESERVE == 2 * len("M105\n")
    limit = 128 - 10
    sent = fill(window)
    # "N1 G1 X1*cs\n" is 12 bytes for lines 1..9: 108 in flight; line 10 (estimated
    # 14 bytes, 13 on the wire) would make 121 > 118
    assert sent == list(range(1, 10)) and window.cursor == 10
    in_flight = sum(wire_bytes(n, commands[n - 1]) for n in sent)
    assert window.inflight_bytes == in_flight == 108
    nxt = 10
    assert in_flight + line_bytes(nxt, commands[nxt - 1]) > limit
    # one ok frees the oldest line's bytes, and exactly one more line goes
    window.on_ok()
    assert window.confirmed == 1
    assert window.inflight_bytes == in_flight - wire_bytes(1, commands[0])
    assert fill(window) == [nxt]
    # the probe reserve keeps room for an M105 when the job fills the window
    assert window.inflight_bytes + PROBE_BYTES <= 128 and window.probe_fits()


def test_a_line_larger_than_the_buffer_still_goes_alone():
    window = Window(["M117 " + "x" * 80, "G28"], rx_buffer_size=64)
    assert fill(window) == [1]
    window.on_ok()
    assert fill(window) == [2, 3]                       # 3: the end's no-op


def test_ping_pong_sends_one_job_line_at_a_time():
    window = Window(["G28", "G1 X1", "G1 X2"], ping_pong=True, rx_buffer_size=4096)
    assert fill(window) == [1]
    window.probe_sent(PROBE_BYTES)                       # a probe does not hold the job
    window.on_ok()
    assert window.confirmed == 1 and fill(window) == [2]
    assert window.blocking == 0


def test_blocking_commands_are_counted_in_flight():
    window = Window(["G28", "M109 S200", "G1 X1"], rx_buffer_size=4096)
    assert fill(window) == [1, 2, 3, 4]
    assert window.blocking == 2 and not window.probe_fits()
    window.on_ok()
    window.on_ok()
    assert window.blocking == 0 and window.inflight_job == 2


def test_resend_rewinds_and_the_echoes_of_lines_on_the_wire_are_not_served_again():
    """Lines 1..5 and the end's no-op (6) sent; line 3 arrives damaged. The printer
    answers ok, ok, Resend: 3 + ok, then, for 4, 5 and 6 (already on the wire),
    Resend: 3 + ok each."""
    commands = ["G1 X1", "G1 X2", "G1 X3", "G1 X4", "G1 X5"]
    window = Window(commands, rx_buffer_size=4096)
    assert fill(window) == [1, 2, 3, 4, 5, 6]
    assert window.commands[5] == END_NOOP == "M105" and window.job_total == 5
    window.on_ok()
    window.on_ok()
    window.on_resend(3)
    assert window.cursor == 3 and window.confirmed == 2 and window.resends == 1
    window.on_ok()
    for _ in range(3):                                  # the echoes
        window.on_resend(3)
        window.on_ok()
    assert window.resends == 1 and window.cursor == 3 and not window.inflight
    assert window.inflight_bytes == 0 and window.confirmed == 2
    assert fill(window) == [3, 4, 5, 6]
    for _ in range(4):
        window.on_ok()
    assert window.confirmed == 5                        # the no-op is not a job line
    # the echoes left doubt: the no-op goes once more (never a job line), and
    # Resend: 7 proves the end
    assert window.finish_step() == SYNC_DUE
    window.sent(6, wire_bytes(6, END_NOOP), SYNC)
    assert not window.doubt and window.finish_step() == SENDING
    window.on_resend(7)
    window.on_ok()
    assert window.all_accepted and window.finish_step() == FINISHED


def test_a_firmware_that_skips_line_numbers_proves_the_end_with_the_no_ops_answer():
    """Klipper runs the repeated no-op (M105) instead of refusing it: its ok T:
    answers the sync, and nothing of the job ran twice."""
    window = Window(["G1 X1"], rx_buffer_size=4096)
    assert fill(window) == [1, 2]
    window.probe_sent(PROBE_BYTES)
    window.on_ok()                                      # line 1
    window.on_ok(temperatures=True)                     # the no-op's ok T:
    window.on_ok()                                      # a plain ok for the probe: doubt
    assert window.doubt and window.finish_step() == SYNC_DUE
    window.sent(2, wire_bytes(2, END_NOOP), SYNC)
    window.on_ok(temperatures=True)
    assert window.all_accepted and window.finish_step() == FINISHED


def test_resend_for_a_line_never_sent_and_a_resend_loop_end_the_job():
    window = Window(["G1 X1", "G1 X2", "G1 X3"], ping_pong=True, max_resend_repeats=3)
    fill(window)
    with pytest.raises(WindowError, match="asked for line 3, but lines 1...1 were sent"):
        window.on_resend(3)
    with pytest.raises(WindowError, match="asked for line 0"):
        window.on_resend(0)
    window.on_ok()
    # line 2 never gets through: whatever is sent, the printer answers Resend: 2 and ok
    sent = []
    with pytest.raises(WindowError, match="resend loop: the printer asked for line 2 3 times"):
        for _ in range(10):
            for number in fill(window):
                sent.append(number)
                window.on_resend(2)
                window.on_ok()
    assert 3 <= sent.count(2) and len(sent) <= 2 * 3


def test_a_second_request_for_a_resent_line_is_served_at_once():
    window = Window(["G1 X1", "G1 X2", "G1 X3"], ping_pong=True)
    fill(window)
    window.on_ok()
    assert fill(window) == [2]
    window.on_resend(2)                                 # damaged: no echoes owed
    window.on_ok()
    assert fill(window) == [2]
    window.on_resend(2)                                 # damaged again: a new request
    window.on_ok()
    assert window.confirmed == 1 and fill(window) == [2]


def test_a_request_for_line_1_after_lines_were_answered_means_a_reset():
    window = Window(["G1 X1", "G1 X2", "G1 X3"], rx_buffer_size=4096)
    fill(window)
    assert window.lost_its_place(1) is False            # line 1 may be damaged
    window.on_ok()
    assert window.lost_its_place(1) is False            # line 1 taken, line 2 damaged
    window.on_ok()
    assert window.lost_its_place(1) and not window.lost_its_place(3)


def test_lost_ok_is_healed_by_the_probe_answer():
    """Window mode without ADVANCED_OK: the ok of line 1 is lost; M105's ok T: answers
    everything sent before it, and the count of oks is right again."""
    window = Window(["G1 X1", "G1 X2", "G1 X3", "G1 X4"], rx_buffer_size=4096)
    for number in range(1, 5):                          # the job, not yet the end's no-op
        window.sent_next(wire_bytes(number, window.commands[number - 1]))
    window.probe_sent(PROBE_BYTES)
    window.on_ok()                                      # line 2's ok (1's was lost)
    window.on_ok()                                      # line 3's
    window.on_ok()                                      # line 4's
    assert len(window.inflight) == 2 and window.probes_out == 1
    window.on_ok(temperatures=True)                     # the probe's ok T:...
    assert not window.inflight and window.inflight_bytes == 0 and window.probes_out == 0
    assert window.confirmed == 4 and window.doubt
    assert fill(window) == [5]                          # the no-op
    window.on_ok(temperatures=True)
    assert window.finish_step() == SYNC_DUE             # in doubt: proven by the printer


def test_advanced_ok_answers_every_line_up_to_its_number():
    window = Window([f"G1 X{i}" for i in range(1, 6)], rx_buffer_size=4096, advanced_ok=True)
    fill(window)
    window.on_ok(line_number=3)                         # the oks of 1 and 2 were lost
    assert window.confirmed == 3 and [e.number for e in window.inflight] == [4, 5, 6]
    assert window.oks_since_rewind == 3                 # it counts as the three oks
    assert not window.doubt
    window.on_ok(line_number=6)                         # the end's no-op
    assert window.confirmed == 5 and window.finish_step() == FINISHED


def test_a_plain_ok_for_a_probe_means_the_count_slipped():
    window = Window(["G28"], rx_buffer_size=4096)
    window.probe_sent(PROBE_BYTES)
    window.on_ok()
    assert window.doubt and window.probes_out == 0
    window.on_ok()                                      # an ok for nothing in flight
    assert not window.inflight


def test_sync_probe_is_due_every_n_lines_without_advanced_ok():
    window = Window([f"G1 X{i}" for i in range(1, 10)], rx_buffer_size=4096,
                    sync_probe_lines=3)
    due = [window.sent_next(20) for _ in range(3)]
    assert due == [False, False, True]
    window.probe_sent(PROBE_BYTES)
    assert [window.sent_next(20) for _ in range(3)] == [False, False, False]  # one is out
    assert not Window(["G28"] * 3, advanced_ok=True, sync_probe_lines=1).sent_next(10)
    assert not Window(["G28"] * 3, ping_pong=True, sync_probe_lines=1).sent_next(10)


def test_the_last_line_sent_is_the_no_op_and_an_empty_job_ends_at_once():
    window = Window(["G28", "G1 X1"], rx_buffer_size=4096)
    assert fill(window) == [1, 2, 3] and window.inflight[-1].is_m105
    assert window.total == 3 and window.job_total == 2
    assert Window([]).finish_step() == FINISHED and Window([]).total == 0


# ------------------------------------------------------------------ silence
def window_with(*commands):
    window = Window(list(commands), rx_buffer_size=4096)
    fill(window)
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
    assert not window.probe_fits()
    assert silence.deadline(window) == pytest.approx(10.0)
    assert silence.on_quiet(10.0, window) == WAIT_PROBE
    window.probe_sent(PROBE_BYTES)
    assert silence.deadline(window) == pytest.approx(1800.0)
    assert silence.on_quiet(1000.0, window) is None
    silence.heard(1000.0, proves=False)                 # an autoreport proves nothing
    assert silence.on_quiet(1800.0, window) == PROBE


def test_temperature_autoreport_does_not_count_as_heard():
    silence = Silence(10.0, 1800.0, now=0.0)
    silence.heard(5.0, proves=False)
    assert silence.last_rx == 0.0
    silence.heard(6.0)
    assert silence.last_rx == 6.0 and silence.last_ok == 0.0
