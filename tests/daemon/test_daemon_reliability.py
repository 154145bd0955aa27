"""The daemon's reliability fixes of issue 14: memory that does not grow with
the jobs printed (item 2), outcomes that cannot be written (item 5), what an
interrupted job tells (item 6) and temperatures read while idle (item 7).

The link tests run the real :class:`daemon.printers.PrinterLink` on the
virtual printer's pty; the daemon tests run ``slicerd run`` on temp folders
(the helpers of ``test_daemon_e2e``).
"""

from __future__ import annotations

import gc
import os
import subprocess
import time
import tracemalloc
from pathlib import Path

from test_daemon_e2e import config, daemons, outcomes, record  # noqa: F401  (fixture)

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
            # the job's lines once each (besides them: M110 N0, M105 barrier, probes, the end)
            assert len([line for line in numbered if " G1 " in line]) == 5_000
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


# -- item 5: an outcome that cannot be written is shown and retried -----------------

def _read_only(folder: Path, on: bool) -> None:
    """``folder`` not writable (and writable again): chmod, and for root, whom
    modes do not stop, the immutable attribute as well."""
    if on:
        os.chmod(folder, 0o555)
    if os.geteuid() == 0:
        subprocess.run(["chattr", "+i" if on else "-i", str(folder)], check=True)
    if not on:
        os.chmod(folder, 0o755)


def test_an_outcome_that_cannot_be_written_is_shown_and_delivered_once_it_can(
        tmp_path, daemons):
    d = daemons(tmp_path, config()).start()
    done = tmp_path / "done"
    _read_only(done, True)
    try:
        (d.inbox / "moves.gcode").write_text("G28\nG90\nG1 X50 Y50 F3000\nM84\n")
        job = d.wait_for(lambda: next((j for j in d.status()["queue"]
                                       if j["state"] == "delivering"), None), 30,
                         "the job to wait for delivery")
        assert job["ended_as"] == "done" and job["file"] == "moves.gcode"
        assert job["delivery_error"].startswith(f"cannot write {done}/moves")
        assert "ermission denied" in job["delivery_error"] or "not permitted" in job[
            "delivery_error"]
        time.sleep(6)                     # a retry that fails changes nothing
        assert [j["state"] for j in d.status()["queue"]] == ["delivering"]
        assert d.status()["printers"][0]["state"] == "idle"     # the loop did not die
        shown = subprocess.run(_status_cli(d), cwd=tmp_path, capture_output=True, text=True,
                               timeout=30)
        assert "delivering" in shown.stdout and "cannot write" in shown.stdout, shown
    finally:
        _read_only(done, False)
    d.wait_outcomes(1, 20)
    assert list(outcomes(tmp_path)) == ["done/moves"]
    # the outcome folder is in place a moment before the store says the job is done
    def delivered():
        now = d.status()
        return now if not now["queue"] else None

    status = d.wait_for(delivered, 20, "the delivered job to leave the queue")
    assert status["recent"][0]["state"] == "done"
    assert status["recent"][0]["delivery_error"] is None
    assert d.stop() == 0
    logs = d.logs()
    failed = [line for line in logs.splitlines() if "outcome not delivered" in line]
    assert len(failed) == 1 and "cannot write" in failed[0], failed      # one line, once
    assert "outcome delivered to" in logs and "internal error" not in logs
    rec = record(tmp_path / "done" / "moves")
    assert rec["state"] == "done"
    assert any((e["note"] or "").startswith("outcome not delivered") for e in rec["events"])


def _status_cli(d) -> list[str]:
    from test_daemon_e2e import _slicerd
    return _slicerd() + ["status", "--config", str(d.config)]


# -- item 7: an idle printer's temperatures stay fresh ---------------------------------

def test_an_idle_printer_shows_fresh_temperatures_with_their_age(tmp_path, daemons):
    """The job heats the hotend to 60 C and switches it off as its last line:
    the last reading of the job says about 60 C. Idle, the hotend cools (at 1
    C per simulated second, 20 C/s at time scale 0.05): status must follow it
    down to near ambient, each reading a few seconds old at most."""
    d = daemons(tmp_path, config(time_scale=0.05)).start()
    (d.inbox / "heat.gcode").write_text("M104 S60\nM109 S60\nG28\nG1 X10 Y10 F3000\n"
                                        "M104 S0\n")
    d.wait_outcomes(1, 30)
    assert list(outcomes(tmp_path)) == ["done/heat"]

    def cooled():
        printer = d.status()["printers"][0]
        hotend = (printer.get("temperatures") or {}).get("T")
        return printer if printer["state"] == "idle" and hotend and hotend["target_c"] == 0 \
            and hotend["actual_c"] < 35 else None

    printer = d.wait_for(cooled, 15, "an idle status with the hotend cooled down")
    assert 0 <= printer["temperatures"]["T"]["age_s"] <= 5, printer["temperatures"]
    time.sleep(4)           # still read while idle: the ages stay small
    temps = d.status()["printers"][0]["temperatures"]
    assert all(0 <= t["age_s"] <= 5 for t in temps.values()), temps
    shown = subprocess.run(_status_cli(d), cwd=tmp_path, capture_output=True, text=True,
                           timeout=30).stdout
    assert " s ago)" in shown and "T:" in shown, shown
    assert d.stop() == 0
