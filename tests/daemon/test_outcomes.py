"""Outcome delivery on its own (daemon.outcomes): folders on a tmp tree, a job record, no daemon."""

from __future__ import annotations

import json
import os
from dataclasses import replace
from pathlib import Path

import pytest

from daemon.job_store import Job, JobState
from daemon.outcomes import Outcomes, iso_utc, record, reserve, safe_stem, summary

RESULT = {"direction": [0.0, 0.0, 1.0], "layer_height_mm": 0.2, "objective": 12.5,
          "volume_error_modelled_mm3": 3.25, "volume_error_measured_mm3": 3.5, "seconds": 1.5,
          "layers": 100}
EVENTS = [(0.25, JobState.QUEUED, None), (1.5, JobState.OPTIMIZING, None),
          (3.0, JobState.DONE, "sliced")]


class Tree:
    """A daemon's folders under tmp: an inbox claim, a job's work folder, done/ and failed/."""

    def __init__(self, root: Path):
        self.root = root
        self.outcomes = Outcomes(root / "done", root / "failed", root / "work" / "jobs")
        self.remembered: list[Path] = []

    def claim(self, name: str, text: str = "G28\n") -> Path:
        path = self.root / "work" / "claimed" / "_shared" / f"c-{name}" / name
        path.parent.mkdir(parents=True)
        path.write_text(text)
        return path

    def job(self, source_name: str, state: str, kind: str = "model", job_id: int = 7,
            **kw) -> Job:
        claimed = self.claim(source_name, kw.pop("text", "solid x\n"))
        fields = dict(id=job_id, name=safe_stem(os.path.splitext(source_name)[0]),
                      source_name=source_name, kind=kind, inbox_printer=None, printer="vp",
                      work_path=str(claimed), sha256="ab" * 32, size_bytes=9, state=state,
                      reason=None, outcome_path=None, gcode_path=None, attempts=1,
                      result_json=None, print_json=None, created_at=0.0, updated_at=3.0,
                      finished_at=3.0)
        fields.update(kw)
        return Job(**fields)

    def deliver(self, job: Job, events=EVENTS) -> Path:
        return self.outcomes.deliver(job, events, self.remembered.append)


@pytest.fixture
def tree(tmp_path) -> Tree:
    return Tree(tmp_path)


def listing(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


# -- folder names --------------------------------------------------------------------

def test_reserve_never_reuses_a_folder(tmp_path):
    base = tmp_path / "done"
    first = reserve(base, "cube", 4)
    (first / "cube.gcode").write_text("kept")
    assert first == base / "cube"
    assert reserve(base, "cube", 4) == base / "cube-4"
    assert reserve(base, "cube", 4) == base / "cube-4-2"
    assert reserve(base, "cube", 4) == base / "cube-4-3"
    assert reserve(base, "cube", 5) == base / "cube-5"
    assert (first / "cube.gcode").read_text() == "kept"
    assert all(not any(p.iterdir()) for p in base.iterdir() if p != first)


def test_reserve_skips_a_plain_file_of_that_name(tmp_path):
    (tmp_path / "done").mkdir()
    (tmp_path / "done" / "cube").write_text("not a folder")
    assert reserve(tmp_path / "done", "cube", 9) == tmp_path / "done" / "cube-9"
    assert (tmp_path / "done" / "cube").read_text() == "not a folder"


@pytest.mark.parametrize("stem, name", [
    ("cube", "cube"), ("  cube  ", "cube"), ("a/b", "a_b"), ("../up", ".._up"),
    ("", "job"), ("   ", "job"), (".", "job"), ("..", "job"), ("x" * 300, "x" * 200),
    ("tête à tête", "tête à tête"),
])
def test_safe_stem_is_one_path_component(stem, name):
    assert safe_stem(stem) == name
    assert os.sep not in safe_stem(stem) and safe_stem(stem) not in ("", ".", "..")


def test_iso_utc_keeps_milliseconds():
    assert iso_utc(0.25) == "1970-01-01T00:00:00.250Z"
    assert iso_utc(1_700_000_000.5) == "2023-11-14T22:13:20.500Z"


# -- NAME.json -----------------------------------------------------------------------

def test_summary_picks_the_headline_figures_under_stable_names():
    assert summary(RESULT) == {"direction": [0.0, 0.0, 1.0], "layer_height_mm": 0.2,
                               "objective_Y": 12.5, "volume_error_modelled_mm3": 3.25,
                               "volume_error_measured_mm3": 3.5, "seconds": 1.5,
                               "support_volume_mm3": None, "brim": None,
                               "support_estimated_mm3": None, "bed_contact_mm2": None}
    assert summary({"printability": {"support_volume_mm3": 120.0, "brim": True}})[
        "support_volume_mm3"] == 120.0
    assert set(summary({}).values()) == {None}


def test_record_holds_the_job_its_choice_its_print_and_its_history(tree):
    job = tree.job("cube.stl", JobState.DONE, result_json=json.dumps(RESULT),
                   print_json=json.dumps({"state": "done", "seconds": 4.0}))
    out = record(job, EVENTS)
    assert out["job"] == 7 and out["file"] == "cube.stl" and out["state"] == JobState.DONE
    assert out["printer"] == "vp" and out["kind"] == "model" and out["attempts"] == 1
    assert out["objective_Y"] == 12.5 and out["layer_height_mm"] == 0.2
    assert out["slicing"] == RESULT
    assert out["print"] == {"state": "done", "seconds": 4.0}
    assert out["events"] == [
        {"at": "1970-01-01T00:00:00.250Z", "state": "queued", "note": None},
        {"at": "1970-01-01T00:00:01.500Z", "state": "optimizing", "note": None},
        {"at": "1970-01-01T00:00:03.000Z", "state": "done", "note": "sliced"}]


def test_record_of_a_refused_file_has_no_slicing_and_names_its_inbox_printer(tree):
    job = tree.job("x.txt", JobState.FAILED, kind="unknown", printer=None, inbox_printer="p2",
                   reason="x.txt: unsupported file type '.txt'")
    out = record(job, [])
    assert out["printer"] == "p2" and out["slicing"] is None and out["print"] is None
    assert out["direction"] is None and out["events"] == []


# -- delivery ------------------------------------------------------------------------

def test_a_printed_model_is_delivered_whole_into_done(tree):
    job = tree.job("cube.stl", JobState.DONE, result_json=json.dumps(RESULT))
    job_dir = tree.outcomes.job_dir(job.id)
    job_dir.mkdir(parents=True)
    (job_dir / "cube.a1.gcode").write_text("G28\n")
    tree.outcomes.printer_log(job).write_text("N1 G28\n")
    job = replace(job, gcode_path=str(job_dir / "cube.a1.gcode"))
    claim = Path(job.work_path).parent
    target = tree.deliver(job)
    assert target == tree.root / "done" / "cube" and tree.remembered == [target]
    assert listing(target) == ["cube.gcode", "cube.json", "cube.printer.log", "cube.stl"]
    assert (target / "cube.gcode").read_text() == "G28\n"
    assert (target / "cube.printer.log").read_text() == "N1 G28\n"
    assert json.loads((target / "cube.json").read_text()) == json.loads(
        json.dumps(record(job, EVENTS)))
    assert not job_dir.exists() and not claim.exists()
    assert not (tree.root / "failed").exists()


def test_a_failed_job_gets_a_one_line_reason_and_no_gcode(tree):
    job = tree.job("bad.stl", JobState.FAILED, reason="bad.stl: not an STL\n  (line 3)")
    job_dir = tree.outcomes.job_dir(job.id)
    job_dir.mkdir(parents=True)
    (job_dir / "bad.a1.gcode").write_text("half\n")
    job = replace(job, gcode_path=str(job_dir / "bad.a1.gcode"))
    target = tree.deliver(job)
    assert target == tree.root / "failed" / "bad"
    assert listing(target) == ["bad.error.txt", "bad.json", "bad.stl"]
    assert (target / "bad.error.txt").read_text() == "bad.stl: not an STL (line 3)\n"
    assert json.loads((target / "bad.json").read_text())["reason"] == job.reason


@pytest.mark.parametrize("state", [JobState.CANCELLED, JobState.INTERRUPTED])
def test_a_job_without_a_reason_names_its_state(tree, state):
    target = tree.deliver(tree.job("cube.stl", state))
    assert target.parent == tree.root / "failed"
    assert (target / "cube.error.txt").read_text() == f"{state}\n"


@pytest.mark.parametrize("source, kept", [("part.gco", ["part.gcode", "part.json"]),
                                          ("part.gcode", ["part.gcode", "part.json"])])
def test_a_printed_gcode_file_is_kept_as_name_gcode(tree, source, kept):
    job = tree.job(source, JobState.DONE, kind="gcode", text="G28\nG1 X1\n")
    target = tree.deliver(job)
    assert listing(target) == kept
    assert (target / "part.gcode").read_text() == "G28\nG1 X1\n"


def test_a_failed_gcode_file_keeps_its_own_name(tree):
    target = tree.deliver(tree.job("part.gco", JobState.FAILED, kind="gcode", reason="no"))
    assert listing(target) == ["part.error.txt", "part.gco", "part.json"]


def test_a_taken_name_gets_the_job_id_and_the_earlier_outcome_is_untouched(tree):
    earlier = tree.root / "done" / "cube"
    earlier.mkdir(parents=True)
    (earlier / "cube.json").write_text("{}")
    target = tree.deliver(tree.job("cube.stl", JobState.DONE, job_id=12))
    assert target == tree.root / "done" / "cube-12"
    assert listing(earlier) == ["cube.json"] and (earlier / "cube.json").read_text() == "{}"


def test_delivery_cut_off_after_the_reservation_fills_the_reserved_folder(tree):
    # killed after the folder was reserved and remembered, before the move
    reserved = tree.root / "failed" / "bad-3"
    reserved.mkdir(parents=True)
    job = tree.job("bad.stl", JobState.FAILED, job_id=3, reason="bad", outcome_path=str(reserved))
    assert tree.deliver(job) == reserved
    assert tree.remembered == []
    assert listing(reserved) == ["bad.error.txt", "bad.json", "bad.stl"]
    assert not (tree.root / "failed" / "bad").exists()


def test_delivering_again_leaves_the_outcome_in_place(tree):
    job = tree.job("cube.stl", JobState.DONE)
    target = tree.deliver(job)
    before = {p.name: p.read_bytes() for p in target.iterdir()}
    # killed after the move, before the work folder was removed: delivered again on restart
    tree.outcomes.job_dir(job.id).mkdir(parents=True)
    again = tree.deliver(replace(job, outcome_path=str(target)), events=[])
    assert again == target and tree.remembered == [target]
    assert {p.name: p.read_bytes() for p in target.iterdir()} == before
    assert not tree.outcomes.job_dir(job.id).exists()
    assert listing(tree.root / "done") == ["cube"]


def test_a_remembered_folder_that_is_gone_is_reserved_again(tree):
    job = tree.job("cube.stl", JobState.DONE, outcome_path=str(tree.root / "done" / "gone"))
    target = tree.deliver(job)
    assert target == tree.root / "done" / "cube" and tree.remembered == [target]


def test_only_a_finished_job_is_delivered(tree):
    job = tree.job("cube.stl", JobState.PRINTING)
    with pytest.raises(AssertionError):
        tree.deliver(job)
    assert Path(job.work_path).exists() and not (tree.root / "done").exists()


def test_a_failed_move_is_raised_and_keeps_the_staged_outcome_for_another_try(tree,
                                                                              monkeypatch):
    job = tree.job("cube.stl", JobState.DONE)
    real_rename = os.rename

    def rename(src, dst):
        if Path(dst) == tree.root / "done" / "cube":
            raise OSError(18, "Invalid cross-device link")
        real_rename(src, dst)

    monkeypatch.setattr(os, "rename", rename)
    with pytest.raises(OSError, match="cross-device"):
        tree.deliver(job)
    staged = tree.outcomes.job_dir(job.id) / "out"
    assert listing(staged) == ["cube.json", "cube.stl"]
    assert listing(tree.root / "done" / "cube") == []
    monkeypatch.setattr(os, "rename", real_rename)
    # the next try (a restart) delivers into the folder already reserved
    assert tree.deliver(replace(job, outcome_path=str(tree.remembered[0]))) == tree.remembered[0]
    assert listing(tree.root / "done" / "cube") == ["cube.json", "cube.stl"]
    assert not tree.outcomes.job_dir(job.id).exists()


# -- a print that did not end done (issue 14, item 6) ---------------------------------

LAYERED = """; a header comment
G28 ; home
G90
G1 Z5 F600
;LAYER_CHANGE
;Z:0.2
;LAYER:0
G1 Z0.2 F600
G1 X10 Y10 E1
G1 X20 Y10 E1
;LAYER_CHANGE
;Z:0.4
;LAYER:1
G1 Z0.8 ; hop
G1 Z0.4
G1 X10 Y20 E1
G91
G1 Z1.5
G90
M84
"""


def test_stopped_at_names_the_line_its_layer_and_the_height_reached(tmp_path):
    from daemon.outcomes import stopped_at

    gcode = tmp_path / "p.gcode"
    gcode.write_text(LAYERED)
    # the host's numbering: line n is the n-th command, comments and blanks dropped
    expect = {0: (None, None, None), 1: ("G28", None, 0.0), 3: ("G1 Z5 F600", None, 5.0),
              4: ("G1 Z0.2 F600", 0, 0.2), 6: ("G1 X20 Y10 E1", 0, 0.2),
              7: ("G1 Z0.8", 1, 0.8), 9: ("G1 X10 Y20 E1", 1, 0.4),
              11: ("G1 Z1.5", 1, 1.9), 13: ("M84", 1, 1.9)}
    for line, (command, layer, z_mm) in expect.items():
        assert stopped_at(gcode, line) == {"line": line, "lines_total": 13, "command": command,
                                           "layer": layer, "z_mm": z_mm}, line


def test_an_interrupted_print_keeps_its_gcode_printer_log_and_how_far_it_got(tree):
    job = tree.job("part.stl", JobState.INTERRUPTED,
                   reason="part.stl: print interrupted: the daemon stopped while printing")
    job_dir = tree.outcomes.job_dir(job.id)
    job_dir.mkdir(parents=True)
    (job_dir / "part.a1.gcode").write_text(LAYERED)
    tree.outcomes.printer_log(job).write_text("N0 M110 N0\nN1 G28\n")
    # a kill cut the print off: no print result, only the line written down as it went
    tree.outcomes.print_progress(job).write_text('{"lines_done": 9, "lines_total": 13}')
    target = tree.deliver(replace(job, gcode_path=str(job_dir / "part.a1.gcode")))
    assert target == tree.root / "failed" / "part"
    assert listing(target) == ["part.error.txt", "part.gcode", "part.json", "part.printer.log",
                               "part.stl"]
    assert (target / "part.gcode").read_text() == LAYERED
    rec = json.loads((target / "part.json").read_text())
    assert rec["stopped_at"] == {"line": 9, "lines_total": 13, "command": "G1 X10 Y20 E1",
                                 "layer": 1, "z_mm": 0.4}
    assert (target / "part.error.txt").read_text() == (
        "part.stl: print interrupted: the daemon stopped while printing; the printer "
        "acknowledged line 9 of 13, layer 1, Z 0.4 mm\n")
