"""Typed settings for the daemon side (folders, printers; the serial link's own
section, :class:`SerialSettings`, lives with the link in :mod:`daemon.link.settings`).

Same convention as :mod:`gcode.settings`: one frozen dataclass per YAML
section, bounds declared with :func:`gcode.settings.setting`.
"""

from __future__ import annotations

import ipaddress
import os
import re
import socket
from dataclasses import dataclass
from pathlib import Path

from daemon.link.settings import SerialSettings  # noqa: F401  (the serial: section)
from gcode.settings import SettingsError, setting, template_fields


_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


@dataclass(frozen=True)
class DaemonSettings:
    """The ``daemon:`` section: folders, completeness check, limits, behaviour.

    Relative folders are taken from the directory ``slicerd run`` starts in.
    ``done/`` and ``failed/`` sit beside the inbox by default; ``work/`` holds
    claimed files, the job store and the control socket.
    """

    inbox: str = setting("inbox", doc="watched folder; one subfolder per printer, files at the "
                                      "top are served by the first idle printer")
    done_dir: str = setting("done", doc="outcomes that printed (or sliced, with no printer)")
    failed_dir: str = setting("failed", doc="refused, failed, cancelled and interrupted jobs")
    work_dir: str = setting("work", doc="claimed files, the job store and the control socket; must "
                                        "be on the inbox's file system (claims are renames)")
    db_path: str = setting("", doc="job store (SQLite, WAL); empty = WORK_DIR/slicerd.db")
    store: str = setting("", doc="the job store: empty or 'sqlite' = the SQLite file db_path; "
                                 "postgresql://USER@HOST/DB = a farm's shared queue "
                                 "(docs/farm.md)")
    host_name: str = setting("", doc="this host's name in a farm (daemon.store: postgresql://); "
                                     "empty = the machine's host name")
    heartbeat_s: float = setting(2.0, above=0, max=60,
                                 doc="a farm host beats (and updates its printers) this often")
    host_timeout_s: float = setting(
        15.0, above=0, max=3600,
        doc="a farm host silent this long is down: its prints interrupted, its other jobs "
            "back in the queue")
    socket_path: str = setting("", doc="control socket (mode 0600); empty = WORK_DIR/control.sock")
    stable_time_s: float = setting(2.0, min=0, max=3600,
                                   doc="size and mtime unchanged this long before a file is taken")
    watch: str = setting("auto", choices=("auto", "inotify", "poll"),
                         doc="auto: watchdog's native observer, polling if it cannot start")
    poll_interval_s: float = setting(1.0, above=0, max=3600,
                                     doc="rescan period (the polling fallback, and the safety net)")
    max_file_size_mb: float = setting(512.0, above=0,
                                      doc="larger inbox files are refused before they are read")
    job_timeout_s: float = setting(900.0, above=0, doc="wall time for one model's slicing")
    job_memory_mb: float = setting(4096.0, min=64,
                                   doc="memory (address space) a slicing job may add to its "
                                       "child's start-up size")
    reprocess_duplicates: bool = setting(
        False, doc="process a file whose content equals an earlier done or active job's")
    on_sigterm: str = setting("stop", choices=("stop", "finish"),
                              doc="stop: cancel the print (safe-stop, job interrupted); "
                                  "finish: let the current print end, then exit")
    on_event: str = setting("", doc="shell command run (detached) on each job event, the job in "
                                    "SLICERD_* environment variables; empty = none")
    on_event_timeout_s: float = setting(30.0, above=0, max=3600,
                                        doc="an on_event command running longer is killed")
    progress_percent: float = setting(25.0, min=0, max=100,
                                      doc="a progress event every this many percent of a "
                                          "print; 0 = none")
    apprise_urls: tuple[str, ...] = setting(
        (), doc="apprise notification URLs (pip install 'slicerd[notify]'), same events")
    http_listen: str = setting(
        "127.0.0.1:5000", doc="HOST:PORT of the web dashboard and the OctoPrint-compatible "
                              "upload API; empty = off; a port in use leaves the daemon running "
                              "without it")
    http_allow_remote: bool = setting(
        False, doc="let http_listen be an address other hosts reach (not loopback); every "
                   "change still needs the API key")
    http_read_without_key: bool = setting(
        True, doc="requests that only read (the dashboard, status, the event stream) from "
                  "loopback need no X-Api-Key; anything that changes something always does")
    http_max_upload_mb: float = setting(
        256.0, above=0, doc="larger uploads are refused (413): at once when their "
                            "Content-Length says so, else while they arrive")
    http_zeroconf: bool = setting(
        True, doc="announce the dashboard and API as an _octoprint._tcp service by mDNS "
                  "(pip install 'slicerd[zeroconf]'), so phone apps and Cura find it; only "
                  "when http_listen is an address other hosts reach")
    manual_gcode_allow: tuple[str, ...] = setting(
        ("G0", "G1", "G28", "G90", "G91", "G92", "M18", "M82", "M83", "M84", "M104", "M105",
         "M106", "M107", "M109", "M114", "M117", "M140", "M190", "M220", "M221"),
        doc="the G-code commands a client may send an idle printer (OctoPrint's "
            "/api/printer/command, tool, bed, printhead); a line of any other is refused (400)")
    manual_heat_timeout_s: float = setting(
        1800.0, above=0, max=86400,
        doc="heaters a client's command switched on stay on this long without a job, "
            "then the safe stop switches them off")

    @property
    def store_url(self) -> str:
        """The farm's PostgreSQL URL; empty for the SQLite file."""
        return "" if self.store in ("", "sqlite") else self.store

    @property
    def host(self) -> str:
        """This host's name in a farm."""
        return self.host_name or socket.gethostname()

    def check(self) -> None:
        if self.store not in ("", "sqlite") and not re.match(r"postgres(ql)?://", self.store):
            raise SettingsError(f"daemon.store = {self.store!r}: expected empty or 'sqlite' (the "
                                f"SQLite file) or postgresql://USER@HOST/DB (a farm)")
        if self.host_name and not _SAFE_NAME.match(self.host_name):
            raise SettingsError(f"daemon.host_name = {self.host_name!r}: expected 1-64 letters, "
                                f"digits, '_', '.', '-'")
        if self.host_timeout_s < 2 * self.heartbeat_s:
            raise SettingsError(f"daemon.host_timeout_s = {self.host_timeout_s:g}: expected at "
                                f"least twice daemon.heartbeat_s ({self.heartbeat_s:g})")
        if self.http_listen:
            host, _port = http_address(self.http_listen)
            if not self.http_allow_remote and not is_loopback(host):
                raise SettingsError(
                    f"daemon.http_listen = {self.http_listen!r}: {host} is not a loopback "
                    f"address; set daemon.http_allow_remote: true to serve other hosts")


@dataclass(frozen=True)
class Paths:
    """The daemon's folders and files, absolute (:func:`resolve_paths`)."""

    inbox: Path
    done: Path
    failed: Path
    work: Path
    claimed: Path
    jobs: Path
    db: Path
    socket: Path


def resolve_paths(settings: DaemonSettings, base: str | Path | None = None) -> Paths:
    """Absolute folders from the ``daemon`` section (relative to ``base``, the
    directory the daemon runs in)."""
    base = Path(base or os.getcwd()).absolute()

    def abs_(p: str) -> Path:
        return Path(os.path.normpath(base / Path(p).expanduser()))

    work = abs_(settings.work_dir)
    return Paths(inbox=abs_(settings.inbox), done=abs_(settings.done_dir),
                 failed=abs_(settings.failed_dir), work=work, claimed=work / "claimed",
                 jobs=work / "jobs",
                 db=abs_(settings.db_path) if settings.db_path else work / "slicerd.db",
                 socket=abs_(settings.socket_path) if settings.socket_path
                 else work / "control.sock")


def http_address(text: str) -> tuple[str, int]:
    """``'127.0.0.1:5000'`` -> ``('127.0.0.1', 5000)``; ``'[::1]:5000'`` ->
    ``('::1', 5000)``; :class:`SettingsError` naming the key otherwise. Port 0
    takes a free port."""
    match = re.fullmatch(r"\[([0-9A-Fa-f:.]+)\]:(\d{1,5})|([A-Za-z0-9.-]+):(\d{1,5})", text.strip())
    port = int(match.group(2) or match.group(4)) if match else -1
    if not match or not 0 <= port <= 65535:
        raise SettingsError(f"daemon.http_listen = {text!r}: expected HOST:PORT (e.g. "
                            f"127.0.0.1:5000, [::1]:5000, 0.0.0.0:5000), or empty for off")
    return match.group(1) or match.group(3), port


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False            # a host name: it may resolve to anything


@dataclass(frozen=True)
class PrinterEntry:
    """One item of the ``printers:`` list."""

    name: str = setting("", doc="letters, digits, _ . -; also the inbox subfolder's name")
    port: str = setting("virtual", doc="'virtual' (built-in virtual printer) or a device path")
    baud: int = setting(115200, min=0, doc="0 leaves the port's speed alone (ptys)")
    profile: str = setting("", doc="profile YAML applied over the main one for this printer")
    virtual_time_scale: float = setting(
        0.01, min=0, max=10, doc="port virtual: real seconds per simulated second (0 = instant)")
    auto_start: bool = setting(
        False, doc="start the next job when a print ends, without `slicerd ready`; "
                   "unset: true for port virtual, false otherwise")
    eject_gcode: str = setting(
        "", doc="template streamed after each job that printed (a printer that clears its own "
                "bed; with auto_start: true)")
    profiles: tuple[str, ...] = setting(
        (), doc="profiles for inbox/<printer>/<profile>/ folders besides config/'s: names or "
                "YAML paths (the folder is the file's stem)")
    on_halt: str = setting(
        "wait", choices=("wait", "reset"),
        doc="after the printer halts (M112, a kill, thermal runaway): wait: its jobs wait "
            "until `slicerd ready` resets it; reset: it is reset at once (M999, "
            "FIRMWARE_RESTART or a port reopen, as its firmware needs) and its jobs go on")
    keep_heaters_on: bool = setting(
        False, doc="after a job that ended done, leave the heaters as its G-code left them "
                   "while this printer's next job is ready to start (a queue printing back "
                   "to back); false: heaters, fan and motors off after every job")

    @property
    def time_scale(self) -> float:
        """Real seconds per second of a print's estimate on this printer: the
        built-in virtual printer's ``virtual_time_scale``, 1 for a port."""
        return self.virtual_time_scale if self.port == "virtual" else 1.0

    def check(self) -> None:
        if not _SAFE_NAME.match(self.name):
            raise SettingsError(
                f"printers.name = {self.name!r}: expected 1-64 letters, digits, '_', '.', '-' "
                f"(it names the inbox subfolder)")
        for name in template_fields_checked(self.eject_gcode, "eject_gcode"):
            if name not in EJECT_VARIABLES:
                raise SettingsError(f"printers.eject_gcode: unknown variable {{{name}}}; known: "
                                    + ", ".join(EJECT_VARIABLES))
        for item in self.profiles:
            stem = profile_folder_name(item)
            if not _SAFE_NAME.match(stem):
                raise SettingsError(f"printers.profiles: {item!r}: its folder name {stem!r} must "
                                    f"be 1-64 letters, digits, '_', '.', '-'")


def check_ports(entries) -> None:
    """No two printers on one port (they would fight over it): the ports'
    real paths are compared, so ``/dev/serial/by-id/...`` and the
    ``/dev/ttyACM0`` it points to are one port. ``virtual`` is a port of its
    own for every printer. :class:`SettingsError` naming both printers."""
    seen: dict[str, str] = {}
    for index, entry in enumerate(entries):
        if entry.port == "virtual":
            continue
        real = os.path.realpath(entry.port)
        if real in seen:
            same = "" if real == entry.port else f" ({real})"
            raise SettingsError(
                f"printers[{index}].port = {entry.port!r}{same}: printer {seen[real]!r} is "
                f"on that port already; one port drives one printer")
        seen[real] = entry.name


# variables an eject_gcode template may use
EJECT_VARIABLES = ("bed_x_mm", "bed_y_mm", "max_z_mm", "print_height_mm", "printer_name",
                   "travel_speed_mm_min")


def template_fields_checked(template: str, key: str) -> list[str]:
    try:
        return template_fields(template)
    except ValueError as exc:
        raise SettingsError(f"printers.{key}: bad template: {exc}") from None


def profile_folder_name(item: str) -> str:
    """``'/etc/slicerd/fine.yaml'`` -> ``'fine'``; a bare name stays as it is."""
    base = item.rstrip("/").rsplit("/", 1)[-1]
    for suffix in (".yaml", ".yml"):
        if base.endswith(suffix):
            return base[: -len(suffix)]
    return base
