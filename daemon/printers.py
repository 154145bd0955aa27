"""The printer side of the run loop: one slot per configured printer and its link.

:class:`PrinterLink` opens the serial side of one printer (the streaming host,
and for ``port: virtual`` an in-process virtual Marlin printer on a pty);
:class:`PrinterSlot` is what the service knows of one printer: its profile,
its link (opened on first use, dropped when lost), the job it prints, whether
it is paused and why it is offline. The service's printer thread is the only
one that opens, uses and drops a slot's link while it runs; the control
socket's thread pauses, resumes and cancels through the slot.
"""

from __future__ import annotations

import ctypes
import json
import logging
import math
import os
import threading
import time
from pathlib import Path
from typing import Callable

from daemon.config import Config
from daemon.jobs import one_line
from daemon.settings import PrinterEntry

log = logging.getLogger("slicerd")

# a printer that cannot be reached is tried again after this long
LINK_RETRY_S = 10.0

# an idle printer's temperatures are read this often (autoreport or M105)
IDLE_TEMPERATURE_S = 2.0

# a print's acknowledged line is written down at most this often (see print_file)
PROGRESS_WRITE_S = 1.0

# the printer's state between a print that ended and `slicerd ready`
WAITING_FOR_BED_CLEAR = "waiting for bed clear"


class LinkError(RuntimeError):
    """The printer cannot be reached (one line); its jobs wait."""


class PrinterLink:
    """The serial side of one printer: the streaming host that owns the port
    (:class:`daemon.link.host.PrintHost`) and, for ``port: virtual``, an
    in-process virtual Marlin printer on a real pty
    (:class:`daemon.link.virtual_printer.VirtualPrinter`).

    With a virtual printer each job's accepted commands (the printer's own
    record, ``N<n> <command>``) are written, as they run, to the job's
    ``NAME.printer.log`` (kept beside its outcome); what it runs between jobs
    (the handshake, idle temperature reads) goes to ``WORK/virtual-NAME.log``.
    Nothing of it is held in memory, whatever the number of jobs.
    """

    def __init__(self, entry: PrinterEntry, host, virtual=None):
        self.entry = entry
        self.host = host
        self.virtual = virtual
        self._lock = threading.Lock()
        self._cancel_pending = False
        self.info = None

    @classmethod
    def open(cls, entry: PrinterEntry, config: Config, work: Path) -> "PrinterLink":
        from daemon.link.host import HostError, PrintHost

        virtual = None
        port = entry.port
        if port == "virtual":
            from daemon.link.virtual_printer import PrinterOptions, VirtualPrinter

            virtual = VirtualPrinter(PrinterOptions(time_scale=entry.virtual_time_scale),
                                     log_path=work / f"virtual-{entry.name}.log",
                                     keep_accepted=False)
            port = virtual.start()
            log.info("printer %s: virtual Marlin printer on %s (time scale %g)", entry.name,
                     port, entry.virtual_time_scale)
        elif not os.path.exists(port):
            raise LinkError(f"serial port {port}: no such device")
        # a virtual printer's pty has no UART: no baud, so no link utilization that
        # would compare its speed with one
        host = PrintHost(port, config.serial, baud=0 if virtual is not None else entry.baud)
        link = cls(entry, host, virtual)
        try:
            link.info = host.connect()
        except (HostError, OSError) as exc:
            link.close()
            raise LinkError(str(exc)) from None
        firmware = (link.info.firmware or {}).get("FIRMWARE_NAME", "unknown firmware")
        log.info("printer %s: connected on %s (%s)", entry.name, port, firmware)
        return link

    def print_file(self, path: str, record_to: Path | None = None,
                   on_progress: Callable[[float], None] | None = None,
                   progress_to: Path | None = None) -> dict:
        """Stream one G-code file; the print result as a dict (``state`` is
        done, failed, interrupted or cancelled). ``on_progress(percent)`` is
        called every ``serial.progress_interval_s``; ``progress_to`` gets the
        last line the printer acknowledged (``{"lines_done", "lines_total"}``,
        JSON, replaced at most every ``PROGRESS_WRITE_S``) so that a print cut
        off by a kill still tells how far it got."""
        from gcode.errors import InputError

        with self._lock:
            if self._cancel_pending:
                self._cancel_pending = False
                return {"state": "cancelled", "message": "cancelled before the first line"}
        recording = self.virtual is not None and record_to is not None
        if recording:
            # streamed to the job's file as the printer runs it: nothing of a job
            # stays in memory once it has ended
            self.virtual.record_to(record_to)
        try:
            result = self.host.stream(path, _progress_callback(on_progress, progress_to)
                                      ).as_dict()
        except InputError as exc:
            result = {"state": "failed", "message": str(exc)}
        finally:
            if recording:
                self.virtual.wait_drained(timeout_s=10.0)
                self.virtual.record_to(None)
            trim_heap()
        return result

    def pause(self) -> None:
        self.host.pause()

    def resume(self) -> None:
        self.host.resume()

    def cancel(self) -> None:
        with self._lock:
            self._cancel_pending = self.host.progress.state not in ("printing", "paused")
        self.host.cancel()

    def status(self) -> dict:
        from daemon.worker import to_jsonable

        progress = self.host.progress
        ages = self.host.temperature_ages_s
        temperatures = {name: dict(to_jsonable(reading), age_s=round(ages[name], 1)
                                   if name in ages else None)
                        for name, reading in self.host.temperatures.items()}
        return {"progress": {"state": progress.state, "lines_done": progress.lines_done,
                             "lines_total": progress.lines_total, "percent": progress.percent,
                             "elapsed_s": progress.elapsed_s, "eta_s": progress.eta_s,
                             "resends": progress.resends, "timeouts": progress.timeouts},
                "temperatures": temperatures}

    def poll_temperatures(self) -> None:
        """Between prints: read the printer's temperatures (autoreport or
        M105, see :meth:`daemon.link.host.PrintHost.poll_temperatures`)."""
        self.host.poll_temperatures()

    def close(self) -> None:
        try:
            self.host.close()
        finally:
            if self.virtual is not None:
                self.virtual.stop()


def trim_heap() -> None:
    """Give the heap's free pages back to the system (glibc ``malloc_trim``).

    A print builds and frees a whole job's lines (a bunny-sized job: ~900,000
    strings) in the printer thread; glibc keeps freed memory in that thread's
    malloc arena, fragmented, and the daemon's resident size would creep up
    job after job. Without glibc this does nothing."""
    global _MALLOC_TRIM
    if _MALLOC_TRIM is None:
        try:
            _MALLOC_TRIM = ctypes.CDLL(None).malloc_trim
        except (OSError, AttributeError):
            _MALLOC_TRIM = False
    if _MALLOC_TRIM:
        _MALLOC_TRIM(0)


_MALLOC_TRIM = None


def _progress_callback(on_progress: Callable[[float], None] | None,
                       progress_to: Path | None):
    """The host's progress callback: ``on_progress(percent)`` and the
    acknowledged line written to ``progress_to`` (None when neither)."""
    if on_progress is None and progress_to is None:
        return None
    written = [-math.inf, -1]       # when, and the line written then

    def callback(progress) -> None:
        if on_progress is not None:
            on_progress(progress.percent or 0.0)
        now = time.monotonic()
        if progress_to is not None and progress.lines_done != written[1] and (
                now - written[0] >= PROGRESS_WRITE_S or progress.state != "printing"):
            written[:] = [now, progress.lines_done]
            tmp = progress_to.with_name(progress_to.name + ".tmp")
            tmp.write_text(json.dumps({"lines_done": progress.lines_done,
                                       "lines_total": progress.lines_total}))
            os.replace(tmp, progress_to)    # whole or absent after a kill
    return callback


class PrinterSlot:
    """One configured printer: its profile, its link and what it is doing.

    ``open_link(entry, config, work) -> link`` opens the link (raising
    :class:`LinkError` when the printer cannot be reached); a link has
    ``print_file``, ``pause``, ``resume``, ``cancel``, ``status`` and ``close``
    like :class:`PrinterLink`.
    """

    def __init__(self, entry: PrinterEntry, config: Config, index: int,
                 open_link: Callable[..., PrinterLink] = PrinterLink.open):
        self.entry = entry
        self.name = entry.name
        self.config = config
        self.index = index
        self.link = None              # opened on first use (connect)
        self.job_id: int | None = None
        self.paused = False
        self.offline_reason: str | None = None
        # the bed-clear gate: {job, since, note} while the printer waits for a
        # person to clear its bed (kept in the job store; see gated())
        self.bed_wait: dict | None = None
        # folder profiles: inbox/<printer>/<name>/ slices with profiles[name]
        self.profiles: dict[str, Config] = {}
        self.thread: threading.Thread | None = None
        self._open_link = open_link

    def state(self) -> str:
        if self.offline_reason:
            return "offline"
        if self.job_id is not None:
            return "paused" if self.paused else "printing"
        if self.paused:
            return "paused"
        return WAITING_FOR_BED_CLEAR if self.bed_wait is not None else "idle"

    def takes_jobs(self) -> bool:
        """Whether the next ready job may start on this printer now: not
        paused, and not waiting for its bed to be cleared."""
        return not self.paused and self.bed_wait is None

    def gated(self) -> bool:
        """Whether a print on this printer shuts the gate when it starts (the
        store keeps it shut through a kill). A printer with ``auto_start:
        false`` waits after every print; one that ejects its own parts
        (``eject_gcode``) opens again after a print that ended done and was
        ejected; an ``auto_start`` printer without an eject template (the
        virtual one) never waits."""
        return not self.entry.auto_start or bool(self.entry.eject_gcode)

    def eject_text(self, print_height_mm: float | None) -> str:
        """The printer's ``eject_gcode`` with its variables filled in."""
        printer, toolpaths = self.config.printer, self.config.toolpaths
        return self.entry.eject_gcode.format(
            bed_x_mm=printer.bed_x_mm, bed_y_mm=printer.bed_y_mm, max_z_mm=printer.max_z_mm,
            print_height_mm=print_height_mm if print_height_mm is not None else printer.max_z_mm,
            printer_name=printer.name, travel_speed_mm_min=toolpaths.travel_speed_mm_s * 60)

    def connect(self, work: Path) -> bool:
        """Open the link unless it is open; False (and offline, with the
        reason) when the printer cannot be reached."""
        if self.link is not None:
            return True
        try:
            self.link = self._open_link(self.entry, self.config, work)
        except LinkError as exc:
            self.offline_reason = one_line(str(exc))
            log.error("printer %s: %s; retrying in %g s", self.name, self.offline_reason,
                      LINK_RETRY_S)
            return False
        self.offline_reason = None
        return True

    def print_job(self, job_id: int, gcode_path: str, record_to: Path,
                  on_progress: Callable[[float], None] | None = None,
                  progress_to: Path | None = None) -> dict:
        """Print one job's G-code on the open link, its accepted commands
        recorded to ``record_to`` and its acknowledged line to
        ``progress_to``; the print result (``state``: done, failed,
        interrupted or cancelled). An internal error fails the print and
        drops the link."""
        self.job_id = job_id
        try:
            if self.paused:
                self.link.pause()
            record_to.parent.mkdir(exist_ok=True)
            extra = {name: value for name, value in (("on_progress", on_progress),
                                                     ("progress_to", progress_to))
                     if value is not None}
            return self.link.print_file(gcode_path, record_to, **extra)
        except Exception as exc:
            log.exception("job %d: printing failed", job_id)
            self.disconnect()
            return {"state": "failed", "message": f"internal error: {exc}"}
        finally:
            self.job_id = None

    def read_temperatures(self) -> None:
        """Between prints, on an open link: fresh temperatures for status. A
        link that is gone is dropped (the next job opens a new one)."""
        from daemon.link.host import HostError

        if self.link is None or self.job_id is not None:
            return
        try:
            self.link.poll_temperatures()
        except (HostError, OSError) as exc:
            log.warning("printer %s: lost while idle (%s); reconnecting for the next job",
                        self.name, one_line(str(exc)))
            self.disconnect()

    def set_paused(self, paused: bool) -> None:
        """Pause or resume: the current print, and the printer between jobs
        (the link keeps the flag)."""
        self.paused = paused
        if self.link is not None:
            (self.link.pause if paused else self.link.resume)()

    def cancel_print(self, job_id: int | None = None) -> bool:
        """Cancel the current print (only if it is ``job_id``'s, when given);
        False when there is none to cancel."""
        current = self.job_id
        if self.link is None or current is None or job_id not in (None, current):
            return False
        self.link.cancel()
        return True

    def status(self) -> dict:
        info = {"name": self.name, "port": self.entry.port, "state": self.state(),
                "job": self.job_id, "offline_reason": self.offline_reason,
                "time_scale": self.entry.time_scale}
        link = self.link
        if link is not None:
            try:
                info.update(link.status())
            except Exception as exc:
                info["status_error"] = str(exc)
        return info

    def disconnect(self) -> None:
        """Close the link (if open); the next job opens a new one."""
        link, self.link = self.link, None
        if link is not None:
            link.close()
