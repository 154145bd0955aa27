"""daemon.link.protocol against tables of real Marlin lines."""

from __future__ import annotations

import pytest

from daemon.link import protocol
from daemon.link.protocol import Temperature, parse_reply


@pytest.mark.parametrize("text, expected", [
    ("N0 M110 N0", 125),          # the line every host sends first
    ("N1 G28", 18),
    ("", 0),
    ("A", 65),
    ("AA", 0),
])
def test_checksum_is_the_xor_of_the_bytes(text, expected):
    assert protocol.checksum(text) == expected
    value = 0
    for ch in text:
        value ^= ord(ch)
    assert protocol.checksum(text.encode()) == value


def test_format_line_round_trips_through_the_firmware_parser():
    for number, command in [(0, "M110 N0"), (1, "G28"), (99999, "G1 X-1.5 Y2 E.03 F1800")]:
        line = protocol.format_line(number, command)
        body, _, digits = line.rpartition("*")
        assert body == f"N{number} {command}"
        assert int(digits) == protocol.checksum(body)
        parsed = protocol.parse_numbered_line(line)
        assert (parsed.number, parsed.command, parsed.has_checksum, parsed.checksum_ok) == \
            (number, command, True, True)


@pytest.mark.parametrize("text, number, command, has_sum, ok", [
    ("N12 G1 X5*111", 12, "G1 X5", True, False),      # wrong checksum
    ("N12 G1 X5", 12, "G1 X5", False, True),          # no checksum at all
    ("G1 X5", None, "G1 X5", False, True),            # unnumbered command
    ("N12 G1 X5*", 12, "G1 X5", True, False),         # checksum digits missing
    ("M105", None, "M105", False, True),
    ("N-1 M110 N-1*125", -1, "M110 N-1", True, True),  # signed, as Marlin's strtol reads it
    ("N+7 G1", 7, "G1", False, True),
    ("N 7 G1", 7, "G1", False, True),                  # strtol skips blanks
    ("N G1", 0, "G1", False, True),                    # no digits: strtol gives 0
])
def test_parse_numbered_line_cases(text, number, command, has_sum, ok):
    parsed = protocol.parse_numbered_line(text)
    assert (parsed.number, parsed.command, parsed.has_checksum, parsed.checksum_ok) == \
        (number, command, has_sum, ok)


@pytest.mark.parametrize("text, start, value, end", [
    ("N12 G1", 1, 12, 3), ("N-1 M110", 1, -1, 3), ("N  +5", 1, 5, 5), ("NG1", 1, 0, 1),
    ("N-", 1, 0, 1), ("N007x", 1, 7, 4),
])
def test_strtol_reads_like_c(text, start, value, end):
    assert protocol.strtol(text, start) == (value, end)


def test_printruns_first_line_is_a_valid_m110():
    line = "N-1 M110 N-1"
    parsed = protocol.parse_numbered_line(f"{line}*{protocol.checksum(line)}")
    assert (parsed.number, parsed.command, parsed.checksum_ok) == (-1, "M110 N-1", True)


def test_any_single_byte_change_breaks_the_checksum():
    line = protocol.format_line(4321, "G1 X10.5 Y-3.25 E0.0123 F1800")
    for i, original in enumerate(line):
        for replacement in "0123456789NGXYE .-*;":
            if replacement == original:
                continue
            damaged = line[:i] + replacement + line[i + 1:]
            parsed = protocol.parse_numbered_line(damaged.split(";")[0])
            intact = (parsed.number == 4321 and parsed.checksum_ok and parsed.has_checksum
                      and parsed.command == "G1 X10.5 Y-3.25 E0.0123 F1800")
            assert not intact, damaged


@pytest.mark.parametrize("raw, cleaned", [
    ("G1 X5 ; move", "G1 X5"),
    ("; only a comment", ""),
    ("   ", ""),
    ("M104 S210\r", "M104 S210"),
    (";LAYER:3", ""),
])
def test_clean_command(raw, cleaned):
    assert protocol.clean_command(raw) == cleaned


# (line as Marlin prints it, kind, expected fields)
REAL_LINES = [
    ("ok", protocol.OK, {}),
    ("ok N12 P15 B3", protocol.OK, {"line_number": 12, "planner_free": 15, "buffer_free": 3}),
    ("ok P15 B3", protocol.OK, {"line_number": None, "planner_free": 15, "buffer_free": 3}),
    ("ok T:210.0 /210.0 B:60.0 /60.0 @:127 B@:0", protocol.OK,
     {"temperatures": {"T": Temperature(210.0, 210.0), "B": Temperature(60.0, 60.0)}}),
    ("ok T:25.00 /0.00 B:24.87 /0.00 T0:25.00 /0.00 @:0 B@:0 @0:0", protocol.OK,
     {"temperatures": {"T": Temperature(25.0, 0.0), "B": Temperature(24.87, 0.0),
                       "T0": Temperature(25.0, 0.0)}}),
    ("Resend: 5", protocol.RESEND, {"line_number": 5}),
    ("Resend:5", protocol.RESEND, {"line_number": 5}),
    ("rs N7", protocol.RESEND, {"line_number": 7}),          # Repetier / Teacup
    ("Error:Line Number is not Last Line Number+1, Last Line: 4", protocol.ERROR,
     {"fatal": False, "message": "Line Number is not Last Line Number+1, Last Line: 4"}),
    ("Error:checksum mismatch, Last Line: 4", protocol.ERROR, {"fatal": False}),
    ("Error:No Checksum with line number, Last Line: 4", protocol.ERROR, {"fatal": False}),
    ("Error:Printer halted. kill() called!", protocol.ERROR,
     {"fatal": True, "message": "Printer halted. kill() called!"}),
    ("Error:Thermal Runaway, system stopped! Heater_ID: 0", protocol.ERROR, {"fatal": True}),
    ("Error:MINTEMP triggered, system stopped! Heater_ID: 0", protocol.ERROR, {"fatal": True}),
    ("Error:Heating failed, system stopped! Heater_ID: 0", protocol.ERROR, {"fatal": True}),
    ("!! Emergency stop", protocol.ERROR, {"fatal": True}),
    # Other firmwares' line errors: not fatal, whatever the words (a resend request follows).
    ("Error:expected line 14 got 15", protocol.ERROR,                       # Repetier
     {"fatal": False, "message": "expected line 14 got 15"}),
    ("Error: expected line 14 got 15", protocol.ERROR, {"fatal": False}),
    ("Error:Wrong checksum", protocol.ERROR, {"fatal": False}),             # Repetier
    ("Error:No Line Number with checksum, Last Line: 4", protocol.ERROR,    # Marlin 1.x
     {"fatal": False}),
    ("Error: Bad command: G1 X10*", protocol.ERROR, {"fatal": False}),      # an unknown error
    ("!! Must home axis first: 10.000 0.000 0.000 [0.000]", protocol.ERROR,  # Klipper
     {"fatal": False, "message": "Must home axis first: 10.000 0.000 0.000 [0.000]"}),
    ("!! Shutdown due to M112 command", protocol.ERROR, {"fatal": True}),   # Klipper
    ("!!", protocol.ERROR, {"fatal": True, "message": "!!"}),               # Smoothie, halted
    ("HALTED, M999 or $X to exit HALT state", protocol.ERROR, {"fatal": True}),
    ("fatal:Heater/sensor failure", protocol.ERROR, {"fatal": True}),       # Repetier
    ("Error:MAXTEMP triggered, system stopped! Heater_ID: 0", protocol.ERROR, {"fatal": True}),
    ("Resend:14", protocol.RESEND, {"line_number": 14}),                    # Repetier
    ("rs 14", protocol.RESEND, {"line_number": 14}),                        # RRF, Smoothie
    ("rs N14", protocol.RESEND, {"line_number": 14}),
    ("start", protocol.START, {}),
    ("echo:busy: processing", protocol.BUSY, {"message": "processing"}),
    ("echo:busy: paused for user", protocol.BUSY, {"message": "paused for user"}),
    ("busy: processing", protocol.BUSY, {}),
    (" T:201.34 /210.00 B:60.00 /60.00 @:127 B@:0 W:?", protocol.TEMPERATURE,
     {"temperatures": {"T": Temperature(201.34, 210.0), "B": Temperature(60.0, 60.0)}}),
    ("T:201.34 E:0 W:?", protocol.TEMPERATURE,                 # Marlin 1.x M109 wait
     {"temperatures": {"T": Temperature(201.34, None)}}),
    ("T:201.3 E:0 W:8", protocol.TEMPERATURE, {"temperatures": {"T": Temperature(201.3, None)}}),
    ("Cap:ADVANCED_OK:1", protocol.CAPABILITY, {"message": "ADVANCED_OK", "enabled": True}),
    ("Cap:AUTOREPORT_TEMP:0", protocol.CAPABILITY,
     {"message": "AUTOREPORT_TEMP", "enabled": False}),
    ("echo:Unknown command: \"G999\"", protocol.ECHO, {"message": "Unknown command: \"G999\""}),
    ("echo: Last Updated: 2023-08-20 | Author: (none, default config)", protocol.ECHO, {}),
    ("X:0.00 Y:0.00 Z:0.00 E:0.00 Count X:0 Y:0 Z:0", protocol.OTHER, {}),
    ("//action:pause", protocol.OTHER, {}),
]


@pytest.mark.parametrize("line, kind, fields", REAL_LINES, ids=[r[0][:40] for r in REAL_LINES])
def test_parse_reply_on_real_marlin_lines(line, kind, fields):
    reply = parse_reply(line)
    assert reply.kind == kind
    for name, value in fields.items():
        got = getattr(reply, name)
        if name == "temperatures":
            got = dict(got)
        assert got == value, name


def test_m115_firmware_line_fields():
    line = ("FIRMWARE_NAME:Marlin 2.1.2.1 (Feb  1 2024 12:00:00) SOURCE_CODE_URL:"
            "github.com/MarlinFirmware/Marlin PROTOCOL_VERSION:1.0 MACHINE_TYPE:Ender-3 V2 "
            "EXTRUDER_COUNT:1 UUID:cede2a2f-41a2-4748-9b12-c55c62f367ff")
    reply = parse_reply(line)
    assert reply.kind == protocol.FIRMWARE
    assert reply.info["FIRMWARE_NAME"] == "Marlin 2.1.2.1 (Feb  1 2024 12:00:00)"
    assert reply.info["MACHINE_TYPE"] == "Ender-3 V2"
    assert reply.info["EXTRUDER_COUNT"] == "1"
    assert reply.info["UUID"] == "cede2a2f-41a2-4748-9b12-c55c62f367ff"


@pytest.mark.parametrize("command, code, words", [
    ("G1 X5 Y-2.5 F3000", "G1", {"X": 5.0, "Y": -2.5, "F": 3000.0}),
    ("G1 E.5", "G1", {"E": 0.5}),
    ("M110 N0", "M110", {"N": 0.0}),
    ("G28", "G28", {}),
    ("G28 X", "G28", {"X": None}),
    ("T0", "T0", {}),
    ("M109 S210", "M109", {"S": 210.0}),
])
def test_command_words(command, code, words):
    assert protocol.command_words(command) == (code, words)


def test_load_job_takes_utf8_comments_and_refuses_non_ascii_commands(tmp_path):
    import pytest

    from daemon.link.host import load_job
    from gcode.errors import InputError

    good = tmp_path / "good.gcode"
    good.write_text("; nozzle 215 °C\nM104 S215 ; heat to 215 °C\nG28\n", encoding="utf-8")
    assert load_job(good) == ["M104 S215", "G28"]
    bad = tmp_path / "bad.gcode"
    bad.write_bytes(b"G28\nM117 caf\xc3\xa9\n")
    with pytest.raises(InputError, match=r"bad.gcode: line 2: not ASCII"):
        load_job(bad)
    latin = tmp_path / "latin.gcode"
    latin.write_bytes(b"G28 ; \xb0C\nG1 X\xb01\n")
    with pytest.raises(InputError, match=r"line 2: not ASCII"):
        load_job(latin)


@pytest.mark.parametrize("halt", protocol.HALTS, ids=[h.example[:40] for h in protocol.HALTS])
def test_every_known_halt_is_found_by_its_own_entry_and_is_fatal(halt):
    assert protocol.known_halt(halt.example) is halt
    reply = parse_reply(halt.example)
    assert reply.kind == protocol.ERROR and reply.fatal


@pytest.mark.parametrize("line", ["Error:expected line 14 got 15", "Error:checksum mismatch, "
                                  "Last Line: 4", "!! Unknown command: G999", "ok", "Resend: 3",
                                  "echo:Unknown command: \"M999\"", "T:20.0 /0.0"])
def test_what_is_not_a_halt(line):
    assert protocol.known_halt(line) is None
    assert not parse_reply(line).fatal
