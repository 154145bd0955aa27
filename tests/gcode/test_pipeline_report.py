"""The job's record and the G-code header carry the optimizer's terms beside what was made."""

import re

import pytest

from conftest import model_path
from daemon.config import load_config
from gcode.pipeline import run_pipeline


def header(text: str) -> str:
    return text.split("\n\n", 1)[0]


def test_terms_of_a_cube_on_its_face_in_the_record_and_the_header(tmp_path):
    cube = model_path("xyz-cube.stl")
    out = tmp_path / "cube.gcode"
    result = run_pipeline(cube, load_config(), out)
    terms = result.orientation_terms
    assert terms["objective_form"] == "printable"
    # a 20 mm cube stands on a whole face: ~20 x 20 mm of flat contact (the xyz-cube's
    # embossed letters take a little of it), and needs no generated support
    assert 300.0 < terms["bed_contact_mm2"] <= 400.0
    assert terms["layers"] == pytest.approx(result.height_mm / result.layer_height_mm, rel=1e-6)
    assert terms["volume_error_mm3"] == pytest.approx(result.volume_error_modelled_mm3)
    assert result.printability["first_layer_contact_mm2"] > 300.0
    text = header(out.read_text())
    line = re.search(r"; orientation terms \(objective.form: printable\): volume error ([\d.]+) mm3, "
                     r"rounded edges ([\d.]+) mm3, ([\d.]+) layers, time (\d+) s, support region "
                     r"(\d+) mm3 \(estimated\), flat bed contact ([\d.]+) mm2", text)
    assert line, text
    assert float(line.group(1)) == pytest.approx(terms["volume_error_mm3"], abs=0.05)
    assert float(line.group(6)) == pytest.approx(terms["bed_contact_mm2"], abs=0.05)
    assert re.search(r"; support: [\d.]+ mm3 in \d+ layers", text)
    assert re.search(r"; first-layer contact: [\d.]+ mm2; adhesion: ", text)


def test_the_paper_form_writes_no_terms_line(tmp_path):
    cube = model_path("xyz-cube.stl")
    out = tmp_path / "cube.gcode"
    result = run_pipeline(cube, load_config("paper"), out, layer_height_mm=0.2)
    assert result.orientation_terms["objective_form"] == "paper"
    assert "; orientation terms" not in header(out.read_text())
