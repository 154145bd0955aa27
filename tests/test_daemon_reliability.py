"""The daemon's reliability fixes of issue 14: memory that does not grow with
the jobs printed (item 2), outcomes that cannot be written (item 5), what an
interrupted job tells (item 6) and temperatures read while idle (item 7).

The link tests run the real :class:`daemon.printers.PrinterLink` on the
virtual printer's pty; the daemon tests run ``slicerd run`` on temp folders
(the helpers of ``test_daemon_e2e``).
"""

from __future__ import annotations

import gc
import tracemalloc
from pathlib import Path

from daemon.config import build_config
from daemon.printers import PrinterLink
from daemon.settings import PrinterEntry

CONFIG = build_config({"printers": []})


def _moves(path: Path, lines: int) -> Path:
    path.write_text("".join(f"G1 X{i % 97 + 1} Y{i % 89 + 1} F6000\n" for i in range(lines)))
    return path


# -- item 2: the virtual printer's record is streamed to the job's file --------------

def test_a_virtual_link_holds_no_job_in_memory_once_it_has_ended(tmp_path):
    """Python memory after the third print of a 5,000-line job is what it
    was after the first: the printer's record of each job is in its file,
    not in a list that lives as long as the daemon."""
    link = PrinterLink.open(PrinterEntry(name="vp", port="virtual", virtual_time_scale=0.0),
                            CONFIG, tmp_path)
    gcode = _moves(tmp_path / "moves.gcode", 5_000)
    try:
        tracemalloc.start()
        after = []
        for k in range(3):
            log = tmp_path / f"job{k}.printer.log"
            assert link.print_file(str(gcode), log)["state"] == "done"
            numbered = [line for line in log.read_text().splitlines() if line.startswith("N")]
            assert len(numbered) == 5_000 + 2        # M110 N0 and the end's no-op
            gc.collect()
            after.append(tracemalloc.get_traced_memory()[0])
        tracemalloc.stop()
    finally:
        link.close()
    # a kept record is 5,000 strings of ~75 bytes (object included): ~400 kB a job
    assert after[2] - after[0] < 150_000, after
    # what ran between the jobs (the handshake) is the session's log; the jobs are not
    session = (tmp_path / "virtual-vp.log").read_text().splitlines()
    assert not any(line.startswith("N1 ") for line in session)
