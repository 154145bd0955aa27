"""A clean link never resends (docs/serial.md, *A clean link*): the default G-code of
featuretype and xyz-cube streamed by ``slicerd print`` to ``slicerd virtual-printer``
(separate processes, a real pty, no faults) in every firmware dialect: 0 resends,
0 printer errors, 0 timeouts, and the job arrives exactly.

At time scale 0.01 on a bare pty, where oks come every 0.3 ms, the printer with its
planner full is quiet for tens of ms at featuretype's long moves while the window is
full: the host used to ask it with the barrier sync (refused by design: ``Error:Line
Number is not Last Line Number+1`` and a resend request) at the same lines of every copy
of the job, the first at lines 421, 698, 1778 and 2215. The first 2400 commands hold
those four. Of xyz-cube (short moves, clean before too) the first 3000 commands: the
start G-code, the brim and the first layers (the whole job, 10,700 commands, takes 10 s
a dialect more).
"""

from __future__ import annotations

import pytest

from daemon.link.dialects import DIALECTS
from daemon.link.host import DONE
from sliced_job import job_commands, make_default_job
from test_serial_lossless import executed, print_json, start_virtual_printer, stop

FEATURETYPE_COMMANDS = 2400
XYZ_CUBE_COMMANDS = 3000


@pytest.fixture(scope="session")
def clean_jobs(tmp_path_factory):
    """(name, the commands sent) of each job: featuretype's first 2400, xyz-cube's 3000."""
    featuretype = job_commands(make_default_job(tmp_path_factory, "featuretype"))
    xyz_cube = job_commands(make_default_job(tmp_path_factory, "xyz-cube"))
    assert len(featuretype) > 100_000 and len(xyz_cube) > 10_000
    return [("featuretype", featuretype[:FEATURETYPE_COMMANDS]),
            ("xyz-cube", xyz_cube[:XYZ_CUBE_COMMANDS])]


@pytest.mark.timeout(240)
@pytest.mark.parametrize("name", sorted(DIALECTS))
def test_a_clean_link_never_resends_in_any_dialect(clean_jobs, tmp_path, name):
    for model, commands in clean_jobs:
        assert "M105" not in commands
        gcode = tmp_path / f"{model}.gcode"
        gcode.write_text("\n".join(commands) + "\n")
        log = tmp_path / f"{model}.log"
        printer, port = start_virtual_printer("--firmware", name, "--time-scale", "0.01",
                                              "--log", str(log))
        try:
            record = print_json(gcode, port, 200)
        finally:
            stop(printer)
        assert record["result"] == DONE, (model, record)
        assert (record["resends"], record["printer_errors"], record["timeouts"]) == (0, 0, 0), \
            (model, record)
        assert executed(log) == commands, model
