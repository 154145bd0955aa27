"""Issue 33's rules one by one, in process: the bounded YAML reader, the one
rule for names (``safe_text``), NAMEs cut by bytes, the no-follow reader, the
printer's maximum temperatures, one port per printer, the claim that sees a
swap, late sidecars, and the log formatter.
"""

from __future__ import annotations

import errno
import logging
import os
import stat
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from daemon import watcher as W
from daemon.config import (ConfigError, YamlUnreadable, build_config, printer_config,
                           read_yaml)
from daemon.link.protocol import heater_targets, temperature_problem
from daemon.outcomes import MAX_NAME_BYTES, open_kept, safe_stem
from daemon.settings import PrinterEntry
from daemon.sidecar import SidecarError, parse_sidecar
from gcode.errors import quote, safe_text
from gcode.settings import GcodeSettings, PrinterSettings, ToolpathSettings
from gcode.types import Toolpaths

from test_intake_e2e import BOMB, DEEP

BASE = build_config({})


# -- the bounded YAML reader -------------------------------------------------------------

@pytest.mark.parametrize("text, problem", [
    ("copies: 2001-02-30\n", "not valid YAML: day is out of range for month"),
    ("priority: " + "9" * 5000, "an integer of more than 4300 digits; no setting takes one"),
    (DEEP, "nested deeper than 8 levels; a sidecar is not that deep"),
    (BOMB, "more than 2000 values once its aliases are expanded; a sidecar holds far fewer"),
    ("a: !!float x\n", "not valid YAML: could not convert string to float: 'x'"),
    ("a: [\n", "not valid YAML: while parsing a flow node; expected the node content, but "
               "found '<stream end>'"),
    ("a: 1\n---\nb: 2\n", "not valid YAML: expected a single document in the stream; but "
                         "found another document"),
])
def test_what_the_yaml_reader_refuses_is_one_short_line(text, problem):
    with pytest.raises(YamlUnreadable) as err:
        read_yaml(text, max_nodes=2000, max_depth=8, what="sidecar")
    assert err.value.problem == problem
    assert len(err.value.message("s.yaml")) < 120


def test_an_alias_counts_as_what_it_stands_for():
    # the mapping, 2 keys, a list of 9 and a list of 9 such lists: 1 + 2 + 10 + (1 + 9 * 10)
    text = "a: &a [1, 2, 3, 4, 5, 6, 7, 8, 9]\nb: [*a, *a, *a, *a, *a, *a, *a, *a, *a]\n"
    assert read_yaml(text, max_nodes=104, max_depth=3)["b"][8] == list(range(1, 10))
    with pytest.raises(YamlUnreadable, match="more than 103 values"):
        read_yaml(text, max_nodes=103, max_depth=3)
    recursive = read_yaml("a: &a [1, *a]\n", max_nodes=10, max_depth=3)   # refers to itself
    assert recursive["a"][1] is recursive["a"]


def test_a_huge_value_is_quoted_short():
    long = "x" * 60000
    with pytest.raises(SidecarError) as err:
        parse_sidecar(f"copies: {long}\n", "s.yaml", BASE)
    assert len(str(err.value)) < 150 and str(err.value).startswith("s.yaml: copies = 'xxx")
    assert len(quote([[["a" * 1000] * 1000] * 1000])) <= 160


@pytest.mark.parametrize("given, direction", [
    ("[1e200, 0, 0]", [1.0, 0.0, 0.0]),
    ("[1e-320, 0, 0]", [1.0, 0.0, 0.0]),
    ("[1.7e308, 1.7e308, 1.7e308]", [3 ** -0.5] * 3),
    ("0,-5e-324,0", [0.0, -1.0, 0.0]),
])
def test_orientation_vectors_at_the_ends_of_the_float_range_are_normalised(given, direction):
    got = parse_sidecar(f"orientation: {given}\n", "s.yaml", BASE)["orientation"]
    assert got == pytest.approx(direction, rel=1e-12)
    assert np.linalg.norm(got) == pytest.approx(1.0, rel=1e-12)


@pytest.mark.parametrize("given", ["[0, 0, 0]", "[.inf, 0, 0]", "[.nan, 1, 0]", "[1, 2]",
                                   "[[1], 2, 3]", "[1e999, 0, 0]"])
def test_orientation_that_is_no_direction_is_one_line(given):
    with pytest.raises(SidecarError, match=r"^s\.yaml: orientation = "):
        parse_sidecar(f"orientation: {given}\n", "s.yaml", BASE)


def test_a_sidecar_cannot_raise_the_printers_limits():
    with pytest.raises(SidecarError, match="the printer's own limit"):
        parse_sidecar("printer.max_nozzle_temp_c: 400\n", "s.yaml", BASE)
    with pytest.raises(SidecarError, match=r"gcode\.nozzle_temp_c = 280: nozzle target 280"):
        parse_sidecar("gcode.nozzle_temp_c: 280\n", "s.yaml", BASE)


# -- one rule for names ----------------------------------------------------------------

@pytest.mark.parametrize("text, safe", [
    ("inj\nM140 S111\nM211 S0\n;x.stl", "inj_M140 S111_M211 S0_;x.stl"),
    ("a\rb\tc\x1b[2Jd", "a_b_c_[2Jd"),
    ("evil\u202egpj.stl", "evil_gpj.stl"),             # a bidirectional override
    ("line\u2028sep\u0085nel", "line_sep_nel"),
    (os.fsdecode(b"bad\xff\xfename.stl"), "bad__name.stl"),
    ("non\u00a0breaking", "non breaking"),
    ("würfel ü 立方体.stl", "würfel ü 立方体.stl"),
])
def test_safe_text_makes_one_printable_line(text, safe):
    assert safe_text(text) == safe


@given(st.text())
def test_safe_text_is_printable_and_never_longer(text):
    safe = safe_text(text)
    assert safe.isprintable() or set(safe) - set(c for c in safe if c.isprintable()) <= {" "}
    assert "\n" not in safe and "\r" not in safe
    assert len(safe) == len(text)
    assert len(safe.encode("utf-8")) <= len(text.encode("utf-8", "surrogatepass"))


@given(st.text(min_size=1, max_size=300))
def test_a_name_is_at_most_200_bytes_cut_at_a_character(stem):
    name = safe_stem(stem)
    assert 0 < len(name.encode()) <= MAX_NAME_BYTES and os.sep not in name
    assert name.isprintable() and name not in (".", "..")


def test_long_multibyte_stem_is_cut_by_bytes():
    assert safe_stem("é" * 125) == "é" * 100
    assert safe_stem("a" + "é" * 125) == "a" + "é" * 99


def test_the_gcode_header_takes_no_line_from_a_name():
    from gcode.writer import HeaderInfo, build_program, render_gcode

    printer = PrinterSettings(name="evil\nM211 S0")
    program = build_program(Toolpaths(layers=()), ToolpathSettings(), printer)
    header = HeaderInfo("inj\nM140 S111\r;x.stl", 4, (0, 0, 1), 0, 0, 0.2, 0.2, 0, "uniform", 0,
                        0, None, 1.0, "fixed\nM104 S300", orientation="o\nM140 S99")
    gcode = GcodeSettings(start_gcode="M117 {printer_name}\nG28")
    text, _ = render_gcode(program, np.zeros(0), header, printer, gcode, ToolpathSettings())
    lines = [line.strip() for line in text.splitlines()]
    assert not {"M211 S0", "M140 S111", "M104 S300", "M140 S99", ";x.stl"} & set(lines)
    assert "; model: inj_M140 S111_;x.stl (4 facets, 0.001 cm3)" in lines
    assert "M117 evil_M211 S0" in lines


# -- the printer's maximum temperatures --------------------------------------------------------

@pytest.mark.parametrize("command, targets", [
    ("M109 S999", [("nozzle", 999.0)]),
    ("M104 S200 T1", [("nozzle", 200.0)]),
    ("N12 M104 S200 B260*91", [("nozzle", 200.0), ("nozzle", 260.0)]),
    ("M109 R180", [("nozzle", 180.0)]),
    ("M140S121", [("bed", 121.0)]),
    ("m190 r100", [("bed", 100.0)]),
    ("M303 E-1 S130 C8", [("bed", 130.0)]),
    ("M303 E0 S300", [("nozzle", 300.0)]),
    ("M303 E-2 S300", []),                   # the chamber: no limit in a printer profile
    ("M104 S200 S300", [("nozzle", 200.0), ("nozzle", 300.0)]),
    ("M104", []), ("G1 X1 S999", []), ("M106 S255", []), ("M117 M109 S999", []),
])
def test_heater_targets_of_a_command(command, targets):
    assert heater_targets(command) == targets


def test_a_temperature_above_the_profile_is_named_with_its_limit():
    printer = PrinterSettings(max_nozzle_temp_c=250, max_bed_temp_c=100)
    assert temperature_problem("M104 S250", printer) is None
    assert temperature_problem("M109 S250.5", printer) == (
        "nozzle target 250.5 °C is above the printer's maximum of 250 °C "
        "(printer.max_nozzle_temp_c)")
    assert "max_bed_temp_c" in temperature_problem("M190 S101", printer)


def test_the_profile_is_held_to_its_own_maximum_temperatures():
    with pytest.raises(ConfigError, match=r"^config: gcode\.first_layer_bed_temp_c = 130: bed "):
        build_config({"gcode": {"first_layer_bed_temp_c": 130, "bed_temp_c": 100}})
    with pytest.raises(ConfigError, match=r"^config: gcode\.end_gcode: line 2: nozzle target "
                                          r"300 °C"):
        build_config({"gcode": {"end_gcode": "M104 S0\nM109 S300 ; {layer_count} layers"}})
    hot = build_config({"printer": {"max_nozzle_temp_c": 320}, "gcode": {"nozzle_temp_c": 300}})
    assert hot.gcode.nozzle_temp_c == 300
    entry = PrinterEntry(name="belt", port="virtual", eject_gcode="M140 S130\nG28")
    with pytest.raises(ConfigError, match=r"printers\.belt\.eject_gcode: line 1: bed target 130"):
        printer_config(BASE, entry)


def test_two_printers_on_one_port_are_one_line(tmp_path):
    (tmp_path / "ttyACM0").write_text("")
    os.symlink(tmp_path / "ttyACM0", tmp_path / "usb-printer")
    printers = [{"name": "a", "port": str(tmp_path / "ttyACM0")},
                {"name": "v1", "port": "virtual"}, {"name": "v2", "port": "virtual"},
                {"name": "b", "port": str(tmp_path / "usb-printer")}]
    with pytest.raises(ConfigError) as err:
        build_config({"printers": printers})
    assert str(err.value) == (f"config: printers[3].port = '{tmp_path}/usb-printer' "
                              f"({tmp_path}/ttyACM0): printer 'a' is on that port already; one "
                              f"port drives one printer")
    assert len(build_config({"printers": printers[:3]}).printers) == 3     # virtual: each its own


# -- reading what is kept, never through a link ---------------------------------------------

def test_open_kept_reads_regular_files_and_refuses_links_anywhere_below_the_root(tmp_path):
    root = tmp_path / "failed"
    (root / "job").mkdir(parents=True)
    (root / "job" / "a.gcode").write_text("G28\n")
    (tmp_path / "elsewhere").mkdir()
    (tmp_path / "elsewhere" / "a.gcode").write_text("secret\n")
    with open_kept(root / "job" / "a.gcode", [root]) as fh:
        assert fh.read() == b"G28\n"
    os.symlink(tmp_path / "elsewhere" / "a.gcode", root / "job" / "link.gcode")
    os.symlink(tmp_path / "elsewhere", root / "folder")
    for path in (root / "job" / "link.gcode", root / "folder" / "a.gcode"):
        with pytest.raises(OSError) as err:
            open_kept(path, [root])
        assert err.value.errno in (errno.ELOOP, errno.ENOTDIR) and str(path) in str(err.value)
    os.mkfifo(root / "job" / "fifo.gcode")
    started = time.monotonic()
    with pytest.raises(OSError, match="not a regular file"):
        open_kept(root / "job" / "fifo.gcode", [root])       # refused, not waited on
    assert time.monotonic() - started < 5
    with pytest.raises(OSError) as err:     # outside every root: its own name still counts
        open_kept(root / "job" / "link.gcode", [tmp_path / "done"])
    assert err.value.errno == errno.ELOOP


# -- claims: a swap after the check, late sidecars ---------------------------------------------

def _inbox(tmp_path) -> W.Inbox:
    inbox = W.Inbox(tmp_path / "inbox", tmp_path / "work" / "claimed", [], 0.0)
    inbox.prepare()
    return inbox


@pytest.mark.parametrize("was_link", [True, False])
def test_a_file_swapped_after_the_check_is_claimed_as_what_it_is(tmp_path, monkeypatch,
                                                                 was_link):
    inbox = _inbox(tmp_path)
    target = tmp_path / "outside.gcode"
    target.write_text("G28\n")
    path = inbox.inbox / "r.gcode"
    if was_link:
        os.symlink(target, path)
    else:
        path.write_text("G28\n")
    [cand], _ = inbox.ready()
    rename = os.rename

    def swap_then_rename(src, dst):
        if Path(src) == path:           # another writer, between the check and the rename
            path.unlink()
            if was_link:
                path.write_text("G1 X1\n")
            else:
                os.symlink(target, path)
        return rename(src, dst)

    monkeypatch.setattr(W.os, "rename", swap_then_rename)
    claimed = inbox.claim(cand)
    monkeypatch.undo()
    assert claimed is not None and claimed.work_path.parent.parent.name == W.SHARED
    assert claimed.is_symlink is not was_link
    assert claimed.link_target == (None if was_link else str(target))
    assert os.path.lexists(claimed.work_path) and not path.exists()


def test_a_sidecar_after_its_model_is_late_and_one_before_the_next_is_not(tmp_path):
    inbox = _inbox(tmp_path)
    (inbox.inbox / "cube.stl").write_bytes(b"model")
    [cand], _ = inbox.ready()
    model = inbox.claim(cand)
    assert model.sidecar is None and model.late_for is None
    (inbox.inbox / "cube.yaml").write_text("copies: 2\n")
    [late], _ = inbox.ready()
    claimed = inbox.claim(late)
    assert claimed.late_for == "cube.stl" and claimed.work_path.name == "cube.yaml"
    assert claimed.work_path.parent != model.work_path.parent
    # that model is no longer waited for: a sidecar dropped now waits for the next cube
    (inbox.inbox / "cube.yaml").write_text("copies: 3\n")
    assert inbox.ready()[0] == []
    (inbox.inbox / "cube.stl").write_bytes(b"model 2")
    [cand], _ = inbox.ready()
    taken = inbox.claim(cand)
    assert taken.sidecar is not None and taken.sidecar.read_text() == "copies: 3\n"
    # a model taken with its sidecar: a sidecar after it is for the next one
    (inbox.inbox / "cube.yaml").write_text("copies: 4\n")
    assert inbox.ready()[0] == []


def test_names_are_claimed_under_their_safe_name(tmp_path):
    inbox = _inbox(tmp_path)
    raw = os.path.join(os.fsencode(inbox.inbox), b"a\nb\xff.stl")
    with open(raw, "wb") as fh:
        fh.write(b"model")
    side = os.path.join(os.fsencode(inbox.inbox), b"a\nb\xff.yaml")
    with open(side, "w") as fh:
        fh.write("copies: 2\n")
    [cand], _ = inbox.ready()
    claimed = inbox.claim(cand)
    assert claimed.work_path.name == claimed.source_name == "a_b_.stl"
    assert claimed.sidecar.name == "a_b_.yaml"


# -- the log -------------------------------------------------------------------------------

def test_a_log_line_is_one_line_whatever_it_quotes_and_tracebacks_stay(capsys):
    from daemon.cli.run import setup_logging

    setup_logging("info")
    try:
        log = logging.getLogger("slicerd")
        log.warning("job 3 refused: %s", "inj\nM140 S111\n2026-01-01 INFO forged")
        try:
            raise RuntimeError("boom")
        except RuntimeError:
            log.exception("internal %s", "a\nb")
        log.error("job 4: %s", "x.stl: internal error", extra={"traceback": "Traceback\n  f\n"})
    finally:
        logging.getLogger().handlers[:] = []
    lines = capsys.readouterr().err.splitlines()
    assert lines[0].endswith("job 3 refused: inj_M140 S111_2026-01-01 INFO forged")
    assert lines[1].endswith("internal a_b") and lines[2] == "Traceback (most recent call last):"
    assert "RuntimeError: boom" in lines
    assert lines[-3].endswith("job 4: x.stl: internal error") and lines[-2:] == ["Traceback",
                                                                                 "  f"]


def test_a_refused_sidecar_is_not_retried_as_a_job(tmp_path):
    from daemon.job_store import JobState, JobStore, QueueError
    from daemon.queueing import retry_job

    store = JobStore(tmp_path / "slicerd.db")
    side = tmp_path / "failed" / "cube" / "cube.yaml"
    side.parent.mkdir(parents=True)
    side.write_text("copies: 2\n")
    job = store.add(name="cube", source_name="cube.yaml", kind="sidecar", work_path=str(side),
                    sha256="", size_bytes=10, state=JobState.FAILED, reason="cube.yaml: came after")
    store.update(job.id, outcome_path=str(side.parent))
    with pytest.raises(QueueError, match=r"^job 1: cube\.yaml is not a model or a G-code file"):
        retry_job(store, tmp_path / "work" / "claimed", job.id, BASE)
    store.close()
