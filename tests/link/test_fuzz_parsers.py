"""Fuzzing the printer link's parsers and the config loader (issue 14).

Arbitrary and mutated inputs (real firmware replies, real numbered lines, the
shipped default profile) go through:

- :func:`daemon.link.protocol.parse_reply` (every line a printer sends);
- :func:`daemon.link.protocol.parse_numbered_line` and the virtual printer's
  :class:`daemon.link.line_check.LineChecker` (every line a host sends);
- :func:`daemon.link.protocol.command_words`;
- :func:`daemon.config.load_config` (a profile file's bytes),
  :func:`daemon.config.build_config` (parsed YAML of any shape, near the real
  keys) and ``--set`` overrides.

The parsers must never raise; the loader raises only
:class:`daemon.config.ConfigError`, whose text is one short line. Each check
is a plain function (``check_*``) with its strategy (``*_inputs``), so that
``benchmarks/fuzz_long_parsers.py`` runs the same targets for long.

What these found, and is fixed: a checksum written in non-ASCII digits
(``N1 G1*²``: ``str.isdigit`` is true, ``int`` fails) raised ValueError; a
line number or word of more than 4300 digits raised ValueError (Python's
int-from-text limit); a profile whose YAML makes a bad date (``2001-02-30``),
an over-long integer or a bad ``!!int`` raised ValueError, an integer beyond
any float for a number setting OverflowError, and one nested
a few thousand levels deep RecursionError, instead of the one-line error; a
value quoted in an error message could be as long as the file (or, through
YAML aliases, exponentially longer).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from conftest import REPO
from daemon.config import ConfigError, build_config, load_config, parse_override
from daemon.link import protocol
from daemon.link.dialects import DIALECTS
from daemon.link.line_check import LineChecker

CI = settings(max_examples=int(os.environ.get("SLICERD_FUZZ_EXAMPLES", "200")), deadline=10_000,
              database=None,
              suppress_health_check=[HealthCheck.too_slow], derandomize=True)

KINDS = {protocol.OK, protocol.RESEND, protocol.ERROR, protocol.START, protocol.BUSY,
         protocol.TEMPERATURE, protocol.CAPABILITY, protocol.FIRMWARE, protocol.ECHO,
         protocol.OTHER}


# -- mutation ----------------------------------------------------------------------

NASTY = ["\x00", "\r", "\t", " ", "*", ";", ":", "/", "-", "+", ".", "N", "n", "ok", "T:",
         "9" * 30, "9" * 4400, "²", "١", "\u2028", "\ufeff", "é", "\udcff", "nan", "inf",
         "1e999", "-0", "Resend:", "Error:", "!!", "echo:busy:", "Cap:", "FIRMWARE_NAME:"]


@st.composite
def mutated(draw, seeds):
    """A seed string with a few edits: delete, insert (a nasty piece or any
    character), replace, repeat a slice, cut."""
    text = draw(st.sampled_from(seeds))
    for _ in range(draw(st.integers(0, 4))):
        op = draw(st.sampled_from(("delete", "insert", "replace", "repeat", "cut")))
        i = draw(st.integers(0, len(text)))
        j = draw(st.integers(i, min(len(text), i + 8)))
        piece = draw(st.one_of(st.sampled_from(NASTY), st.text(max_size=3)))
        if op == "delete":
            text = text[:i] + text[j:]
        elif op == "insert":
            text = text[:i] + piece + text[i:]
        elif op == "replace":
            text = text[:i] + piece + text[j:]
        elif op == "repeat":
            text = text[:j] + text[i:j] * draw(st.integers(1, 5)) + text[j:]
        else:
            text = text[:i]
    return text


def _reply_seeds() -> list[str]:
    seeds = ["ok", "ok N12 P15 B3", "ok T:210.0 /215.0 B:60.0 /60.0 @:127 B@:0",
             "Resend: 42", "rs N7", "start", "echo:busy: processing", "busy: paused for user",
             "T:210.00 /210.00 B:60.00 /60.00 @:0 B@:0 W:?", "T0:200 /200 T1:25 /0 B:60 /60",
             "Cap:AUTOREPORT_TEMP:1", "echo:Unknown command: \"G999\"",
             "Error:Line Number is not Last Line Number+1, Last Line: 41",
             "Error:checksum mismatch, Last Line: 99", "!! Thermal runaway", "fatal: x",
             "ALARM: Hard limit", "ok FIRMWARE_NAME:Klipper HOST_VERSION:v0.12"]
    for d in DIALECTS.values():
        seeds += [line for line in d.boot if line]
        seeds += [d.resend.format(n=17), d.halt]
        fields = dict(last=5, n=6, expected=6, got=7, t=210.0, tt=215.0, b=60.0, bt=60.0,
                      tp=127, bp=0)
        seeds += [text.format(**fields) for text in d.line_errors.values()]
        seeds.append(d.temperature.format(**fields))
    seeds += [halt.example for halt in protocol.HALTS]
    return sorted({s for s in seeds if s})


REPLY_SEEDS = _reply_seeds()
reply_inputs = st.one_of(st.text(max_size=200), mutated(REPLY_SEEDS))


def check_reply(line: str) -> None:
    reply = protocol.parse_reply(line)
    assert reply.kind in KINDS and reply.text == line.strip()
    if reply.kind == protocol.RESEND:
        assert isinstance(reply.line_number, int) and reply.line_number >= 0
    for temperature in reply.temperatures.values():
        assert isinstance(temperature.actual_c, float)
    protocol.error_message(line)
    protocol.known_halt(line)
    protocol.parse_temperatures(line)
    protocol.firmware_fields(line)


# -- numbered lines -------------------------------------------------------------------

LINE_SEEDS = [protocol.format_line(n, c) for n, c in
              ((1, "G28"), (2, "G1 X10.5 Y-3 E0.25 F1800"), (0, "M110 N0"), (12, "M105"),
               (99999, "M104 S215"), (3, "T0"), (4, "M117 Hello world"))] + [
    "G1 X1", "N5 G1 X1", "N-1 M110 N-1*97", "M105*", "N*", "*", "N3 G1*abc", "n7 g1*0"]
command_text = st.text(st.characters(min_codepoint=32, max_codepoint=126, blacklist_characters="*"),
                       max_size=60)
line_inputs = st.one_of(st.text(max_size=120), mutated(LINE_SEEDS),
                        st.builds(protocol.format_line, st.integers(-10, 10 ** 12), command_text))


def check_numbered_line(text: str) -> None:
    line = protocol.parse_numbered_line(text)
    assert line.number is None or isinstance(line.number, int)
    assert isinstance(line.command, str) and isinstance(line.checksum_ok, bool)
    protocol.command_words(line.command)


@st.composite
def formatted_and_mutated(draw):
    """(number, command, a formatted line, the line with one body character changed)."""
    number = draw(st.integers(0, 10 ** 9))
    command = draw(command_text.map(str.strip).filter(lambda c: c and c[0] not in "Nn"))
    text = protocol.format_line(number, command)
    star = text.rfind("*")
    i = draw(st.integers(0, star - 1))
    new = draw(st.characters(min_codepoint=32, max_codepoint=126, blacklist_characters="*")
               .filter(lambda ch: ch != text[i]))
    return number, command, text, text[:i] + new + text[i + 1:]


def check_round_trip(case) -> None:
    number, command, text, broken = case
    line = protocol.parse_numbered_line(text)
    assert (line.number, line.command, line.has_checksum, line.checksum_ok) == \
        (number, command, True, True)
    # XOR sees every single changed byte of the body
    assert not protocol.parse_numbered_line(broken).checksum_ok


line_streams = st.lists(st.one_of(line_inputs, st.builds(
    protocol.format_line, st.integers(0, 30), st.sampled_from(["G1 X1", "M110 N0", "M105"]))),
    max_size=30)


def check_line_stream(lines: list[str]) -> None:
    checker = LineChecker()
    for text in lines:
        text = protocol.clean_command(text)
        if not text:
            continue
        before = checker.last_n
        verdict = checker.check(text)
        if verdict.error is None and verdict.number is not None and \
                not verdict.command.upper().startswith("M110"):
            assert verdict.number == before + 1 and checker.last_n == verdict.number
        if verdict.error is not None:
            assert checker.last_n == before


# -- the config loader -----------------------------------------------------------------

DEFAULT_YAML = (REPO / "config" / "default.yaml").read_text(encoding="utf-8")
_DEFAULT = yaml.safe_load(DEFAULT_YAML)
SECTIONS = sorted(_DEFAULT)
KEYS = sorted({(s, k) for s, v in _DEFAULT.items() if isinstance(v, dict) for k in v})
# an error is one line a person reads: what it quotes is cut short, and the
# longest thing it may list is a section's keys
MAX_MESSAGE_CHARS = 300 + max(len(", ".join(v)) for v in _DEFAULT.values()
                              if isinstance(v, dict))

scalars = st.one_of(st.none(), st.booleans(), st.integers(-10 ** 30, 10 ** 30),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=20),
                    st.sampled_from(["on", "off", "1e-5", "0x10", "1_000", "inf", "~", "auto"]))
values = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=4)),
    max_leaves=12)


@st.composite
def profile_data(draw):
    """Parsed YAML near the real schema: real sections and keys with any
    values, some unknown names, some wrong shapes."""
    data = {}
    for _ in range(draw(st.integers(0, 5))):
        section, key = draw(st.sampled_from(KEYS))
        section = draw(st.one_of(st.just(section), st.text(max_size=8)))
        key = draw(st.one_of(st.just(key), st.text(max_size=8)))
        holder = data.setdefault(section, {})
        if isinstance(holder, dict):
            holder[key] = draw(values)
    if draw(st.booleans()):
        data["printers"] = draw(st.one_of(values, st.lists(st.dictionaries(
            st.sampled_from(["name", "port", "baud", "auto_start", "profile", "x"]), values,
            max_size=4), max_size=3)))
    if draw(st.integers(0, 9)) == 0:
        data = draw(values)             # not a mapping at all
    return data


def _assert_one_line(exc: ConfigError) -> None:
    text = str(exc)
    assert "\n" not in text and "\r" not in text and len(text) <= MAX_MESSAGE_CHARS, text


def check_profile_data(data) -> None:
    try:
        build_config(data)
    except ConfigError as exc:
        _assert_one_line(exc)


override_inputs = st.one_of(
    st.text(max_size=60),
    st.builds(lambda sk, v: f"{sk[0]}.{sk[1]}={v}", st.sampled_from(KEYS),
              st.one_of(st.text(max_size=30), mutated(["1", "0.2", "true", "[a, b]", "{x: 1}",
                                                       "2001-02-30", "9" * 5000, "[[[[[", "-1e-3"]))))


def check_override(text: str) -> None:
    try:
        parse_override(text)
        build_config({}, [text])
    except ConfigError as exc:
        _assert_one_line(exc)


_DEFAULT_LINES = DEFAULT_YAML.splitlines(keepends=True)
profile_texts = st.one_of(
    st.text(max_size=300),
    st.binary(max_size=300).map(lambda b: b.decode("utf-8", "replace")),
    mutated(["".join(_DEFAULT_LINES[i:i + 12]) for i in range(0, len(_DEFAULT_LINES), 12)]),
    st.sampled_from(["a: 2001-02-30\n", "daemon: {job_timeout_s: " + "9" * 5000 + "}\n",
                     "a: !!int x\n", "x: &a [1]\ny: *b\n"]))

_TMP = Path(tempfile.mkdtemp(prefix="slicerd-fuzz-"))


def check_profile_text(text: str) -> None:
    path = _TMP / "profile.yaml"
    path.write_text(text, encoding="utf-8", errors="surrogatepass")
    try:
        load_config(path)
    except ConfigError as exc:
        _assert_one_line(exc)


# -- the tests (a few hundred examples each; the long run is the benchmark script) -------

TARGETS = {
    "reply": (check_reply, reply_inputs),
    "numbered-line": (check_numbered_line, line_inputs),
    "round-trip": (check_round_trip, formatted_and_mutated()),
    "line-stream": (check_line_stream, line_streams),
    "profile-data": (check_profile_data, profile_data()),
    "override": (check_override, override_inputs),
    "profile-text": (check_profile_text, profile_texts),
}


@CI
@given(reply_inputs)
def test_reply_parser(line):
    check_reply(line)


@CI
@given(line_inputs)
def test_numbered_line_parser(text):
    check_numbered_line(text)


@CI
@given(formatted_and_mutated())
def test_numbered_line_round_trip_and_one_changed_byte(case):
    check_round_trip(case)


@CI
@given(line_streams)
def test_line_checker_on_streams(lines):
    check_line_stream(lines)


@CI
@given(profile_data())
def test_config_from_any_data(data):
    check_profile_data(data)


@CI
@given(override_inputs)
def test_config_overrides(text):
    check_override(text)


@CI
@given(profile_texts)
def test_config_from_any_file(text):
    check_profile_text(text)


def test_the_cases_the_fuzzers_found():
    """Each was an exception other than the one-line error before its fix."""
    assert not protocol.parse_numbered_line("N1 G1*²").checksum_ok
    assert protocol.parse_numbered_line("N" + "9" * 5000 + " G1*1").number > 0
    assert protocol.parse_reply("Resend: " + "9" * 5000).kind == protocol.RESEND
    assert protocol.parse_reply("ok N" + "9" * 5000).kind == protocol.OK
    check_override("gcode.retract_acceleration_mm_s2=" + "9" * 400)
    for text in ("a: 2001-02-30\n", "printer: {bed_x_mm: " + "9" * 5000 + "}\n",
                 "[" * 1100 + "]" * 1100, "a: !!int x\n", "a: !!float x\n"):
        try:
            check_profile_text(text)
        except ConfigError:
            pass
    # a value quoted in an error is cut short, even one YAML aliases blow up
    bomb = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{c}: &{c} [*{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}]\n"
        for p, c in zip("abcdefgh", "bcdefghi")) + "daemon: {apprise_urls: *i}\n"
    path = _TMP / "bomb.yaml"
    path.write_text(bomb)
    try:
        load_config(path)
    except ConfigError as exc:
        _assert_one_line(exc)
    else:
        raise AssertionError("a list of lists is not a list of strings")
