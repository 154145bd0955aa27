"""PrusaSlicer's macro language (gcode/placeholders.py) against its semantics
(PlaceholderParser.cpp, 2.5), and every printer preset of the installed vendor bundles
expanded (issue 28).

The vendor walk reads /usr/share/PrusaSlicer/profiles (Debian's prusa-slicer; CI installs
it): it skips only where PrusaSlicer is not installed and the run is not CI's.
"""

import os
from pathlib import Path

import pytest

from gcode.placeholders import (PlaceholderError, evaluate_boolean, expand, layer_variables,
                                print_variables, variables)
from gcode.prusa_options import Option, parse_value, split_strings

BUNDLES = Path("/usr/share/PrusaSlicer/profiles")


def config(**texts):
    return {key: parse_value(key, text) for key, text in texts.items()}


def run(template, **texts):
    return expand(template, config(**texts).get)


@pytest.mark.parametrize("template, texts, expected", [
    # legacy: a scalar as written, a vector's current (0) or given element
    ("M104 S[temperature]", {"temperature": "215,200"}, "M104 S215"),
    ("M104 S[temperature_1]", {"temperature": "215,200"}, "M104 S200"),
    ("M104 S[temperature_5]", {"temperature": "215,200"}, "M104 S215"),   # out of range: 0
    ("[layer_height]", {"layer_height": "0.20"}, "0.2"),
    ("[first_layer_height]", {"first_layer_height": "75%"}, "75%"),
    ("[temperature[perimeters]]", {"temperature": "215,200", "perimeters": "1"}, "200"),
    # expressions: integer arithmetic stays integer, a double is written %g
    ("{first_layer_temperature[0] - 10}", {"first_layer_temperature": "215"}, "205"),
    ("{7 / 2} {7.0 / 2} {-7 / 2} {7 % 3}", {}, "3 3.5 -3 1"),
    ("{layer_height * 3}", {"layer_height": "0.1"}, "0.3"),
    ("{1.0 / 3}", {}, "0.333333"),
    ("{min(max_print_height, 250)} {max(2, 3.5)}", {"max_print_height": "210"}, "210 3.5"),
    ("{int(2.7)} {round(2.5)} {round(-2.5)}", {}, "2 3 -3"),
    ("{digits(3.14159, 6, 2)}|{zdigits(7, 3)}", {}, "  3.14|007"),
    ('{"a" + 1 + "b"}', {}, "a1b"),
    # conditions, nested, the first true branch wins, else and elsif
    ("{if layer_height < 0.075}100{elsif layer_height < 0.15}97{else}95{endif}",
     {"layer_height": "0.1"}, "97"),
    ("{if nozzle_diameter[0] == 0.4}{if 1 > 2}x{else}y{endif}{endif}",
     {"nozzle_diameter": "0.4"}, "y"),
    ("{if printer_notes =~ /.*MK3.*/ and not (1 == 2)}ok{endif}",
     {"printer_notes": "PRINTER_MODEL_MK3\nX"}, "ok"),
    ("{if printer_model !~ /MINI/}yes{endif}", {"printer_model": "MK3S"}, "yes"),
    ("{(layer_height > 0.1 ? 1 : 2)}", {"layer_height": "0.2"}, "1"),
    ("{if 0.1 + 0.2 == 0.3}eq{endif}", {}, "eq"),         # doubles equal within 1e-8
    ("{if use_relative_e_distances}M83{else}M82{endif}", {"use_relative_e_distances": "1"}, "M83"),
    ("G1 X{ extruder_offset[0] } ; spaces", {"extruder_offset": "10.5x20"}, "G1 X10.5x20 ; spaces"),
])
def test_expansion_follows_prusaslicer(template, texts, expected):
    assert run(template, **texts) == expected


@pytest.mark.parametrize("template, texts, said", [
    ("M104 S[no_such_key]", {}, "variable 'no_such_key' does not exist"),
    ("{temperature}", {"temperature": "215"}, "'temperature' is a vector"),
    ("{layer_height[0]}", {"layer_height": "0.2"}, "'layer_height' is a scalar"),
    ("{if 1}x{endif}", {}, "not a boolean expression"),
    ("{if 1 == 1}x", {}, "{if} without its {endif}"),
    ("a{else}b", {}, "{else} without an {if}"),
    ("{1 / 0}", {}, "division by zero"),
    ("line\n{if 1 == 1}{foo}{else}x{endif}", {}, "line 2: variable 'foo'"),   # every branch
    ("; [ comment ]", {}, "'[' opens no legacy variable"),
    ("{first_layer_height}", {"first_layer_height": "75%"}, "a percentage"),
])
def test_what_cannot_expand_is_one_line(template, texts, said):
    with pytest.raises(PlaceholderError) as caught:
        run(template, **texts)
    assert said in str(caught.value)
    assert "\n" not in str(caught.value)


def test_condition_and_variables():
    printer = config(nozzle_diameter="0.6", printer_notes="PRINTER_VENDOR_PRUSA3D")
    assert evaluate_boolean("nozzle_diameter[0]==0.6 and printer_notes=~/.*PRUSA3D.*/",
                            printer.get)
    assert not evaluate_boolean("nozzle_diameter[0]!=0.6", printer.get)
    assert variables("M104 S[first_layer_temperature] {if a=~/b c/}{d[0]}{endif}[t_1]") == {
        "first_layer_temperature", "a", "d", "t_1", "t"}


def test_values_read_and_written_as_prusaslicer_does():
    assert split_strings('"Prusament PLA";"Generic PETG";plain') == [
        "Prusament PLA", "Generic PETG", "plain"]
    assert split_strings('"open') is None
    assert parse_value("retract_length_toolchange", "30;30").value == (30.0,)   # istream >>
    assert parse_value("start_gcode", r"G28 ; home\nG1 Z5").value == "G28 ; home\nG1 Z5"
    assert parse_value("bed_shape", "0x0,250x0,250x210,0x210").text() == "0x0,250x0,250x210,0x210"
    assert parse_value("compatible_printers", '"a b";c').text() == '"a b";c'


def _vendor_walk():
    from daemon.prusa_profiles import (Selection, bundle_names, load_bundle, merged_keys,
                                       select, typed_config)
    for name in bundle_names(BUNDLES):
        bundle = load_bundle(BUNDLES, name)
        for printer in bundle.raw["printer"]:
            keys = bundle.resolved("printer", printer)
            fff = keys.get("printer_technology", "FFF") == "FFF"
            if printer in bundle.names("printer") and fff:
                selection = select(bundle, printer, None, None)
            else:       # an abstract section, or an SLA printer: its own values alone
                selection = Selection(merged_keys({"printer": keys}, {"printer": printer}), {}, "")
            yield name, printer, selection.config if fff else typed_config(selection.keys)


def test_every_printer_preset_of_the_vendor_bundles_expands():
    if not BUNDLES.is_dir():
        if os.environ.get("CI"):
            pytest.fail(f"{BUNDLES} missing: CI installs prusa-slicer")
        pytest.skip("PrusaSlicer's vendor bundles are not installed")
    count, failed, uses = 0, [], set()
    for bundle, printer, cfg in _vendor_walk():
        count += 1
        values = dict(cfg)
        values.update(print_variables(bed_min_xy=(0, 0), bed_max_xy=(250, 210),
                                      first_layer_min_xy=(100, 90), first_layer_max_xy=(120, 110),
                                      layer_count=100, input_filename="xyz-cube.stl"))
        values.update(layer_variables(99, 20.0, 20.0))
        for key in ("start_gcode", "end_gcode", "before_layer_gcode", "layer_gcode"):
            text = cfg[key].value
            uses |= {w for w in ("{if", "{else}", "=~", "?", "[layer_z]", "max_layer_z")
                     if w in text}
            try:
                out = expand(text, values.get)
            except PlaceholderError as exc:
                failed.append(f"{bundle} / {printer} / {key}: {exc}")
                continue
            assert "[layer_z]" not in out and "{if" not in out
    assert count >= 505, count          # Debian's 2.5: 505 printer sections in 18 bundles
    assert not failed, failed[:5]
    # the walk exercised the language's parts the vendors use
    assert {"{if", "{else}", "=~", "?", "[layer_z]", "max_layer_z"} <= uses


from hypothesis import given, settings, strategies as st

_PIECES = st.sampled_from(["{", "}", "[", "]", "if ", "elsif ", "else", "endif", "temperature",
                           "layer_height", "[0]", " == ", " =~ /a.*/", "+", "-", "*", "/", "%",
                           "(", ")", "?", ":", '"s"', "1", "0.5", "max(", ",", "and", "not ",
                           "\n", "G1 X", ";", "digits(", "true"])


@settings(max_examples=300, deadline=None)
@given(st.lists(_PIECES, max_size=25).map("".join))
def test_any_template_expands_or_is_one_placeholder_error(template):
    values = config(temperature="215,200", layer_height="0.2")
    try:
        out = expand(template, values.get)
    except PlaceholderError as exc:
        assert "\n" not in str(exc)
    else:
        assert isinstance(out, str)


@settings(max_examples=200, deadline=None)
@given(st.text(alphabet="[]=;#ab \n:%\\\"*", max_size=80))
def test_any_ini_text_reads_or_is_one_profile_error(text):
    from daemon.prusa_profiles import ProfileError, parse_ini
    try:
        parse_ini(text, "fuzz.ini")
    except ProfileError as exc:
        assert "\n" not in str(exc)
