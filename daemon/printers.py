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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from daemon.config import Config
from daemon.job_store import one_line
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
# the printer's state after a halt (M112, a kill, thermal runaway) until it is reset
HALTED = "halted"


class LinkError(RuntimeError):
    """The printer cannot be reached (one line); its jobs wait. ``halted``: it
    answered, with a halt (it needs a reset: :meth:`PrinterSlot.reset`)."""

    def __init__(self, message: str, halted: bool = False):
        super().__init__(message)
        self.halted = halted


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
    def open(cls, entry: PrinterEntry, config: Config, work: Path,
             first: str = "") -> "PrinterLink":
        """Open the port and shake hands; ``first`` is sent before the handshake
        (M999, FIRMWARE_RESTART to leave a halt; M108 to break a heating wait)."""
        from daemon.link.host import HostError, PrintHost, PrinterHalted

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
            link.info = host.connect(first=first)
        except (HostError, OSError) as exc:
            link.close()
            raise LinkError(str(exc), halted=isinstance(exc, PrinterHalted)) from None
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
            cancelled, self._cancel_pending = self._cancel_pending, False
        if cancelled:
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

    def send_lines(self, lines: list[str]) -> dict:
        """Between prints: a few G-code lines (a client's manual commands) streamed
        as a job is, numbered and checked; the result as :meth:`print_file`'s."""
        return self.host.stream(list(lines)).as_dict()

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

    def safe_stop(self) -> bool:
        """Between prints: heaters, fan and motors off (``serial.safe_stop_gcode``,
        :meth:`daemon.link.host.PrintHost.safe_stop`); True when the printer
        answered every line. HostError when the port is gone."""
        return self.host.safe_stop()

    @property
    def needs_safe_stop(self) -> bool:
        """Whether job lines ran since the last safe stop (the printer may be hot)."""
        return self.host.needs_safe_stop

    @property
    def dialect(self) -> str | None:
        """The firmware's dialect as the handshake recognised it (None: unknown)."""
        return self.info.dialect if self.info is not None else None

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


@dataclass
class ManualRequest:
    """One manual request for a printer's thread: ``action`` (``gcode``,
    ``connect``, ``disconnect``), its lines, and what came of it."""

    action: str
    lines: tuple[str, ...] = ()
    done: threading.Event = field(default_factory=threading.Event)
    error: str | None = None


class PrinterSlot:
    """One configured printer: its profile, its link and what it is doing.

    ``open_link(entry, config, work, first="") -> link`` opens the link
    (raising :class:`LinkError` when the printer cannot be reached); a link has
    ``print_file``, ``pause``, ``resume``, ``cancel``, ``status``,
    ``safe_stop``, ``needs_safe_stop`` and ``close`` like :class:`PrinterLink`.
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
        # the printer halted: {reason, since}; no job starts until reset() brings it back
        self.halted: dict | None = None
        self.reset_requested = False    # slicerd ready on a halted printer (reset())
        self.reset_done = threading.Event()
        # what left the printer as a job's lines left it, maybe hot ("interrupted job
        # 3": the daemon was killed while printing; a link lost before the safe stop):
        # the safe stop goes as soon as it can be reached (make_safe_pending)
        self.unsafe: str | None = None
        self.notice: str | None = None  # one line for status: what was done to it
        self.kept_hot_after: int | None = None  # the job printers.keep_heaters_on kept them for
        self.dialect: str | None = None     # the firmware's, from the last handshake
        # the bed-clear gate: {job, since, note} while the printer waits for a
        # person to clear its bed (kept in the job store; see gated())
        self.bed_wait: dict | None = None
        # folder profiles: inbox/<printer>/<name>/ slices with profiles[name]
        self.profiles: dict[str, Config] = {}
        self.thread: threading.Thread | None = None
        # manual requests (a client's G-code lines, connect, disconnect) for this
        # printer's thread, the one that owns its link (daemon.printing.Printing.manual)
        self.manual: list[ManualRequest] = []
        self.manual_lock = threading.Lock()
        # a client's disconnect: the thread keeps the link closed until connect
        self.held_offline = False
        # what a client's heater commands keep hot until this time.monotonic() (the
        # printer thread's safe stop then; daemon.manual_heat_timeout_s)
        self.manual_heat_until: float | None = None
        self._open_link = open_link

    def state(self) -> str:
        if self.halted is not None:
            return HALTED
        if self.offline_reason or self.held_offline:
            return "offline"
        if self.job_id is not None:
            return "paused" if self.paused else "printing"
        if self.paused:
            return "paused"
        return WAITING_FOR_BED_CLEAR if self.bed_wait is not None else "idle"

    def profile_config(self, profile: str | None) -> Config:
        """The profile a job of the folder profile ``profile`` (None: none)
        slices with on this printer, before its sidecar."""
        return self.profiles.get(profile, self.config) if profile else self.config

    def takes_jobs(self) -> bool:
        """Whether the next ready job may start on this printer now: not
        paused, not halted, and not waiting for its bed to be cleared."""
        return not self.paused and self.bed_wait is None and self.halted is None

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

    def connect(self, work: Path, first: str = "") -> bool:
        """Open the link unless it is open; False (and offline, with the
        reason, or halted) when the printer cannot be reached. ``first`` is
        sent before the handshake (:meth:`reset`'s restart; M108 for a printer
        that may still wait for a heater a killed daemon set: :attr:`unsafe`)."""
        if self.link is not None:
            return True
        try:
            self.link = self._open_link(self.entry, self.config, work,
                                        first=first or ("M108" if self.unsafe else ""))
        except LinkError as exc:
            reason = one_line(str(exc))
            if exc.halted:
                self.offline_reason = None
                self.set_halted(reason)
                return False
            if reason != self.offline_reason:       # said once, not every retry
                log.error("printer %s: %s; retrying every %g s", self.name, reason,
                          LINK_RETRY_S)
            self.offline_reason = reason
            return False
        if self.offline_reason:
            log.info("printer %s: connected again", self.name)
        self.offline_reason = None
        self.dialect = getattr(self.link, "dialect", None) or self.dialect
        return True

    def set_halted(self, reason: str) -> None:
        """The printer halted (its words in ``reason``): no job starts on it
        until :meth:`reset` (``slicerd ready``, or ``printers.on_halt: reset``)."""
        if self.halted is not None and self.halted["reason"] == reason:
            return
        self.halted = {"reason": reason, "since": time.time()}
        how = ("resetting it (printers.on_halt: reset)" if self.entry.on_halt == "reset"
               else f"its jobs wait; slicerd ready {self.name} resets it")
        log.error("printer %s: halted (%s); %s", self.name, reason, how)

    def reset(self, work: Path) -> bool:
        """Bring a halted printer back: the firmware's restart command (M999,
        FIRMWARE_RESTART: :func:`daemon.link.dialects.restart_command`) sent on
        a port opened anew, then the handshake; where only a reset leaves the
        halt (Marlin's kill), the port opened anew alone (a board that resets on
        open reboots). True when it answers again; False, still halted with the
        reason, when not."""
        from daemon.link.dialects import restart_command

        if self.halted is None:
            self.halted = {"reason": "", "since": time.time()}
        reason = self.halted["reason"]
        command = restart_command(self.dialect, reason)
        how = command or "port opened again"
        self.disconnect()
        if not self.connect(work, first=command):
            why = self.offline_reason or self.halted["reason"]
            self.offline_reason = None
            self.halted["reset_error"] = f"{how}: {why}"
            log.warning("printer %s: reset (%s) did not bring it back: %s; still halted",
                        self.name, how, why)
            return False
        self.halted = None
        log.info("printer %s: reset (%s) and connected; its jobs go on", self.name, how)
        self.notice = f"{self.name}: reset ({how}) after a halt ({reason})"
        return True

    def make_safe(self) -> bool:
        """The one stop path between jobs, on the open link: heaters, fan and
        motors off (``serial.safe_stop_gcode``). True when the printer answered
        every line; LinkError when there is no link or the port is gone."""
        from daemon.link.host import HostError

        if self.link is None:
            raise LinkError(self.offline_reason or "not connected")
        try:
            return self.link.safe_stop()
        except (HostError, OSError) as exc:
            raise LinkError(str(exc)) from None

    def needs_safe_stop(self) -> bool:
        """Whether the open link ran job lines since its last safe stop."""
        return self.link is not None and bool(getattr(self.link, "needs_safe_stop", False))

    def print_job(self, job_id: int, gcode_path: str, record_to: Path,
                  on_progress: Callable[[float], None] | None = None,
                  progress_to: Path | None = None) -> dict:
        """Print one job's G-code on the open link, its accepted commands
        recorded to ``record_to`` and its acknowledged line to
        ``progress_to``; the print result (``state``: done, failed,
        interrupted or cancelled). A print that ended with the printer
        halted halts the slot (:meth:`set_halted`). An internal error that
        reaches here (the host stops the printer itself for one inside its
        stream) fails the print through the same stop path: the safe stop on
        the link, then the link dropped."""
        from daemon.link.host import internal_error

        self.job_id = job_id
        try:
            if self.paused:
                self.link.pause()
            record_to.parent.mkdir(exist_ok=True)
            extra = {name: value for name, value in (("on_progress", on_progress),
                                                     ("progress_to", progress_to))
                     if value is not None}
            result = self.link.print_file(gcode_path, record_to, **extra)
        except Exception as exc:
            log.exception("job %d: printing failed (%s)", job_id, internal_error(exc))
            self.stop_after_bug(f"job {job_id}, cut off by an internal error")
            return {"state": "failed", "message": internal_error(exc), "link_lost": True}
        finally:
            self.job_id = None
        if result.get("halted"):
            self.set_halted(one_line(result.get("message") or "printer halted"))
        return result

    def stop_after_bug(self, what: str) -> None:
        """After a bug (``what``; the link's state is not known): the safe stop,
        where the port still takes it, then the link dropped (the next use opens
        it anew). Not sent: sent once the printer is back (:meth:`make_safe_pending`)."""
        if self.link is None:
            return
        try:
            self.make_safe()
        except LinkError as exc:
            log.warning("printer %s: safe stop not sent: %s", self.name, one_line(str(exc)))
            self.unsafe = self.unsafe or what
        except Exception:
            log.exception("printer %s: the safe stop failed", self.name)
            self.unsafe = self.unsafe or what
        finally:
            self.disconnect()

    def drop_lost_link(self, what: str) -> None:
        """The link was lost (a print's ``link_lost``): dropped; when the safe stop
        could not go after the job's lines (``what``), it goes once the printer is
        back (:meth:`make_safe_pending`)."""
        if self.needs_safe_stop():
            self.unsafe = self.unsafe or what
        self.disconnect()

    def make_safe_pending(self) -> None:
        """The printer may be as a job's lines left it (:attr:`unsafe`: the daemon
        was killed mid-print, the link was lost before the safe stop): the safe stop
        (heaters, fan and motors off; no homing, no move) as soon as it can be
        reached, said in the log and on its status line (:attr:`notice`), and until
        then that it is not yet safe."""
        what = self.unsafe
        if what is None:
            return
        if self.halted is not None:
            self.unsafe = None
            self.notice = (f"{self.name}: halted after {what} (a halted firmware has turned "
                           f"its heaters off)")
            log.warning("printer %s: halted after %s", self.name, what)
            return
        retry = f"; retrying every {LINK_RETRY_S:g} s"
        if self.link is None:
            self.notice = (f"{self.name}: not yet made safe after {what}: "
                           f"{self.offline_reason or 'not connected'}{retry}")
            return
        try:
            answered = self.make_safe()
        except LinkError as exc:
            self.disconnect()
            self.offline_reason = one_line(str(exc))
            self.notice = f"{self.name}: not yet made safe after {what}: {exc}{retry}"
            return
        self.unsafe = None
        self.notice = (f"{self.name}: made safe after {what}: heaters off" if answered else
                       f"{self.name}: safe stop sent after {what} (heaters off), the printer "
                       f"did not confirm every line")
        log.warning("printer %s: made safe after %s: %s (serial.safe_stop_gcode)", self.name,
                    what, "heaters, fan and motors off" if answered else
                    "safe stop sent, not confirmed by the printer")

    def read_temperatures(self) -> None:
        """Between prints, on an open link: fresh temperatures for status. A
        link that is gone is dropped (the next job opens a new one)."""
        from daemon.link.host import HostError, PrinterHalted

        if self.link is None or self.job_id is not None or self.halted is not None:
            return
        try:
            self.link.poll_temperatures()
        except PrinterHalted as exc:
            self.set_halted(one_line(str(exc)))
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
                "job": self.job_id, "offline_reason": self.offline_reason or (
                    "disconnected by a client (connect opens it again)"
                    if self.held_offline else None),
                "time_scale": self.entry.time_scale}
        if self.halted is not None:
            info["halted"] = dict(self.halted)
        if self.notice:
            info["notice"] = self.notice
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


def find_slot(slots: list[PrinterSlot], name: str | None) -> PrinterSlot | None:
    """The printer called ``name`` (None when there is none of that name)."""
    return next((slot for slot in slots if slot.name == name), None)
