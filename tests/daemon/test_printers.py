"""The printer side on its own (daemon.printers): a slot with a stand-in link, and one real
link on the virtual printer's pty."""

from __future__ import annotations

from pathlib import Path

import pytest

from daemon.config import build_config
from daemon.printers import LinkError, PrinterLink, PrinterSlot
from daemon.settings import PrinterEntry

CONFIG = build_config({"printers": []})
DONE = {"state": "done", "message": "printed 3 lines"}


class FakeLink:
    """Stands in for PrinterLink: records what the slot asks of it."""

    def __init__(self, result=DONE, status=None):
        self.calls: list[str] = []
        self.result = result            # a dict, or an exception to raise
        self._status = status if status is not None else {"progress": {"state": "idle"}}
        self.printing_as: list = []     # (job id, paused) while print_file runs
        self.slot: PrinterSlot | None = None

    def print_file(self, path, record_to=None):
        self.calls.append(f"print {path} -> {record_to.name}")
        self.printing_as.append((self.slot.job_id, self.slot.state()))
        if isinstance(self.result, Exception):
            raise self.result
        return self.result

    def pause(self):
        self.calls.append("pause")

    def resume(self):
        self.calls.append("resume")

    def cancel(self):
        self.calls.append("cancel")

    def safe_stop(self):
        self.calls.append("safe stop")
        return True

    def status(self):
        if isinstance(self._status, Exception):
            raise self._status
        return self._status

    def close(self):
        self.calls.append("close")


class Opener:
    """open_link for a slot: hands out the next of ``links`` (a LinkError is raised)."""

    def __init__(self, *links):
        self.links = list(links)
        self.opened: list[tuple] = []

    def __call__(self, entry, config, work, first=""):
        self.opened.append((entry.name, work) + ((first,) if first else ()))
        link = self.links.pop(0)
        if isinstance(link, Exception):
            raise link
        return link


def make_slot(*links, port="virtual") -> tuple[PrinterSlot, Opener]:
    opener = Opener(*links)
    slot = PrinterSlot(PrinterEntry(name="vp", port=port), CONFIG, 0, open_link=opener)
    for link in links:
        if isinstance(link, FakeLink):
            link.slot = slot
    return slot, opener


# -- the slot ------------------------------------------------------------------------

def test_a_new_slot_is_idle_without_a_link():
    slot, opener = make_slot()
    assert slot.state() == "idle" and slot.takes_jobs() and slot.link is None
    assert slot.status() == {"name": "vp", "port": "virtual", "state": "idle", "job": None,
                             "offline_reason": None, "time_scale": 0.01}
    assert opener.opened == []


def test_connect_opens_the_link_once(tmp_path):
    link = FakeLink()
    slot, opener = make_slot(link)
    assert slot.connect(tmp_path) and slot.connect(tmp_path)
    assert slot.link is link and opener.opened == [("vp", tmp_path)]


def test_an_unreachable_printer_is_offline_until_a_link_opens(tmp_path):
    link = FakeLink()
    slot, opener = make_slot(LinkError("serial port /dev/ttyX: no such\n device"), link)
    assert not slot.connect(tmp_path)
    assert slot.state() == "offline" and slot.link is None
    assert slot.status()["offline_reason"] == "serial port /dev/ttyX: no such device"
    assert slot.connect(tmp_path)
    assert slot.state() == "idle" and slot.offline_reason is None and len(opener.opened) == 2


def test_a_print_is_the_slot_s_job_while_it_runs(tmp_path):
    link = FakeLink()
    slot, _ = make_slot(link)
    slot.connect(tmp_path)
    (tmp_path / "jobs").mkdir()
    record_to = tmp_path / "jobs" / "4" / "cube.printer.log"
    assert slot.print_job(4, "/w/cube.gcode", record_to) == DONE
    assert link.printing_as == [(4, "printing")]
    assert link.calls == ["print /w/cube.gcode -> cube.printer.log"]
    assert record_to.parent.is_dir()            # made for the printer's record
    assert slot.job_id is None and slot.state() == "idle"


def test_a_paused_slot_takes_no_jobs_and_starts_its_next_print_paused(tmp_path):
    link = FakeLink()
    slot, _ = make_slot(link)
    slot.set_paused(True)                       # before the link is open: only the flag
    assert slot.state() == "paused" and not slot.takes_jobs()
    slot.connect(tmp_path)
    slot.print_job(5, "/w/a.gcode", tmp_path / "a.printer.log")
    assert link.calls[0] == "pause" and link.printing_as == [(5, "paused")]
    slot.set_paused(False)
    assert link.calls[-1] == "resume" and slot.takes_jobs() and slot.state() == "idle"


def test_an_internal_error_while_printing_stops_the_printer_fails_the_print_and_drops_the_link(
        tmp_path):
    link = FakeLink(result=RuntimeError("port vanished"))
    slot, _ = make_slot(link)
    slot.connect(tmp_path)
    result = slot.print_job(6, "/w/a.gcode", tmp_path / "a.printer.log")
    assert result == {"state": "failed", "message": "internal error: RuntimeError: port vanished",
                      "link_lost": True}
    # the one stop path: the safe stop, then the link dropped
    assert link.calls[-2:] == ["safe stop", "close"]
    assert slot.link is None and slot.job_id is None


def test_a_print_that_halted_the_printer_halts_the_slot_until_a_reset(tmp_path):
    halted = {"state": "failed", "halted": True,
              "message": "printer error: Printer stopped due to errors. Fix the error and use "
                         "M999 to restart. (at line 3 of 9)"}
    first, second = FakeLink(result=halted), FakeLink()
    first.dialect = "prusa"
    slot, opener = make_slot(first, LinkError("no answer"), second)
    slot.connect(tmp_path)
    assert slot.print_job(7, "/w/a.gcode", tmp_path / "a.printer.log") == halted
    assert slot.state() == "halted" and not slot.takes_jobs()
    assert slot.status()["halted"]["reason"] == halted["message"]
    assert slot.link is first                   # kept as it is until the reset
    assert not slot.reset(tmp_path)             # M999 sent on a port opened anew: no answer
    assert slot.state() == "halted" and slot.halted["reset_error"] == "M999: no answer"
    assert slot.reset(tmp_path)
    assert slot.state() == "idle" and slot.takes_jobs() and slot.link is second
    assert opener.opened[1:] == [("vp", tmp_path, "M999"), ("vp", tmp_path, "M999")]
    assert first.calls[-1] == "close"
    assert slot.status()["notice"].startswith("vp: reset (M999) after a halt (printer error:")


def test_a_printer_whose_link_went_before_the_safe_stop_is_made_safe_once_it_is_back(tmp_path):
    lost, back = FakeLink(), FakeLink()
    lost.needs_safe_stop = True                 # job lines ran; the stop could not go
    slot, _ = make_slot(lost, LinkError("serial port /dev/ttyX: no such device"), back)
    slot.connect(tmp_path)
    slot.drop_lost_link("job 3, cut off by a lost link")
    assert slot.link is None and lost.calls == ["close"]
    assert not slot.connect(tmp_path)
    slot.make_safe_pending()
    assert slot.notice == ("vp: not yet made safe after job 3, cut off by a lost link: serial "
                           "port /dev/ttyX: no such device; retrying every 10 s")
    assert slot.connect(tmp_path)
    slot.make_safe_pending()
    assert back.calls == ["safe stop"] and slot.unsafe is None
    assert slot.status()["notice"] == "vp: made safe after job 3, cut off by a lost link: " \
                                      "heaters off"
    slot.make_safe_pending()                    # once
    assert back.calls == ["safe stop"]


def test_a_link_dropped_after_its_safe_stop_leaves_nothing_pending(tmp_path):
    link = FakeLink()
    link.needs_safe_stop = False
    slot, _ = make_slot(link)
    slot.connect(tmp_path)
    slot.drop_lost_link("job 4, cut off by a lost link")
    assert slot.unsafe is None and slot.link is None


def test_cancel_reaches_only_the_job_being_printed(tmp_path):
    link = FakeLink()
    slot, _ = make_slot(link)
    assert not slot.cancel_print()              # no link
    slot.connect(tmp_path)
    assert not slot.cancel_print()              # nothing printing
    slot.job_id = 8
    assert not slot.cancel_print(9)
    assert link.calls == []
    assert slot.cancel_print(8) and slot.cancel_print()
    assert link.calls == ["cancel", "cancel"]


def test_status_adds_the_link_s_progress_or_its_error(tmp_path):
    link = FakeLink(status={"progress": {"state": "printing", "percent": 50.0}})
    slot, _ = make_slot(link)
    slot.connect(tmp_path)
    slot.job_id = 3
    assert slot.status() == {"name": "vp", "port": "virtual", "state": "printing", "job": 3,
                             "offline_reason": None, "time_scale": 0.01,
                             "progress": {"state": "printing", "percent": 50.0}}
    link._status = OSError("EIO")
    assert slot.status()["status_error"] == "EIO"


def test_disconnect_closes_once_and_the_next_job_opens_a_new_link(tmp_path):
    first, second = FakeLink(), FakeLink()
    slot, opener = make_slot(first, second)
    slot.disconnect()                           # nothing open: nothing to do
    slot.connect(tmp_path)
    slot.disconnect()
    slot.disconnect()
    assert first.calls == ["close"] and slot.link is None
    slot.connect(tmp_path)
    assert slot.link is second and len(opener.opened) == 2


def test_a_link_that_fails_to_close_is_dropped_all_the_same(tmp_path):
    link = FakeLink()
    link.close = lambda: (_ for _ in ()).throw(OSError("EBADF"))
    slot, _ = make_slot(link)
    slot.connect(tmp_path)
    with pytest.raises(OSError):
        slot.disconnect()
    assert slot.link is None


# -- the link ------------------------------------------------------------------------

def test_a_missing_serial_port_is_a_link_error(tmp_path):
    entry = PrinterEntry(name="p1", port=str(tmp_path / "ttyNONE"))
    with pytest.raises(LinkError, match=r"ttyNONE: no such device"):
        PrinterLink.open(entry, CONFIG, tmp_path)


def test_a_virtual_link_prints_and_records_what_the_printer_accepted(tmp_path):
    link = PrinterLink.open(PrinterEntry(name="vp", port="virtual", virtual_time_scale=0.0),
                            CONFIG, tmp_path)
    try:
        gcode = tmp_path / "a.gcode"
        gcode.write_text("G28\nG1 X5 Y5 F3000\n")
        result = link.print_file(str(gcode), tmp_path / "a.printer.log")
        assert result["state"] == "done" and result["lines"] == 2
        numbered = [line for line in (tmp_path / "a.printer.log").read_text().splitlines()
                    if not line.startswith("- ")]
        # N1: the host's barrier before the job; N4: its end-of-job no-op (numbered M105s)
        assert numbered == ["N0 M110 N0", "N1 M105", "N2 G28", "N3 G1 X5 Y5 F3000", "N4 M105"]
        assert link.status()["progress"]["state"] == "done"
        link.cancel()                           # between prints: the next one does not start
        assert link.print_file(str(gcode), tmp_path / "b.printer.log") == {
            "state": "cancelled", "message": "cancelled before the first line"}
        assert not (tmp_path / "b.printer.log").exists()
        assert link.print_file(str(gcode))["state"] == "done"
    finally:
        link.close()
    assert (tmp_path / "virtual-vp.log").exists()
