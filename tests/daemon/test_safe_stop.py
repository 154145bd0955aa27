"""A printer is never left hot (issues 25 and 33), end to end: the real daemon
(``slicerd run``) on real folders, printing to ``slicerd virtual-printer`` in its
own process on a real pty, the way a user runs them. What the printer ran is
read from its own record (``--log``: every command it executed, in order).

- a bug anywhere while printing (the progress callback, the window, the
  compiled loop's caller, the printer loop itself) goes through the one stop
  path: the job fails ("internal error: ..."), its traceback is in the log, and
  the printer's record shows the safe stop right after the last job line it ran;
- a daemon killed (SIGKILL) mid-print leaves the printer hot; the restarted one
  makes it safe at once (heaters, fan, motors off; no homing, no move), retrying
  until its port is there, and says so in ``status``;
- idle printers are connected at start (temperatures before the first job);
- an M112 halts the printer, not the queue: it is shown halted, its jobs wait,
  and ``slicerd ready`` (or ``printers.on_halt: reset``) resets it;
- after every job, whatever its G-code did, the heaters go off (unless
  ``printers.keep_heaters_on`` keeps them for the next job, ready to go).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from test_daemon_e2e import (MODELS, _slicerd, config, daemons, outcomes,  # noqa: F401
                             record)
from test_serial_lossless import start_virtual_printer, stop

pytestmark = pytest.mark.timeout(240)

SAFE_STOP = ["M104 S0", "M140 S0", "M107", "M84"]       # serial.safe_stop_gcode's default
HANDSHAKE = {"M110 N0", "M115", "M155 S2", "M105"}      # what a connect (or a poll) sends


@pytest.fixture
def vprinter(tmp_path):
    """``vprinter(time_scale, *options) -> (port, log)``: a ``slicerd virtual-printer``
    process that does not reset when its port opens (as boards without DTR reset, Klipper
    and RepRapFirmware do not), recording what it runs in ``log``; stopped after."""
    started = []

    def start(time_scale: float, *options: str) -> tuple[str, Path]:
        log = tmp_path / f"printer-{len(started)}.log"
        proc, port = start_virtual_printer("--no-reset-on-open", "--time-scale",
                                           str(time_scale), "--log", str(log), *options)
        started.append(proc)
        return port, log

    yield start
    for proc in started:
        stop(proc)


def ran(log: Path) -> list[str]:
    """The commands the printer executed, in order (numbered and not)."""
    out = []
    for line in log.read_text(encoding="ascii", errors="replace").splitlines():
        number, _, command = line.partition(" ")
        if number == "-" or number.startswith("N"):
            out.append(command)
    return out


def job_gcode(tag: int, moves: int) -> tuple[str, list[str]]:
    """A job that heats and then moves, every move its own (X = 10 or 20 + tag +
    k / 10^4): its text and its moves. Each move is 10 mm at 10 mm/s: 1 s of the
    printer's time."""
    moves_ = [f"G1 X{10 + k % 2 * 10 + tag}.{k:04d} Y50 F600" for k in range(moves)]
    commands = ["M140 S60", "M104 S215", "G28", "G90", "G1 Z0.3 F600", *moves_]
    return "".join(f"{c}\n" for c in commands), moves_


def printer_config(port: str, extra: str = "", daemon: str = "", baud: int = 0) -> str:
    """One printer, mk3, on ``port``; it starts each job without `slicerd ready`."""
    return config(daemon, stable_s=0.2, printers=f"printers:\n  - name: mk3\n    port: {port}\n"
                                                 f"    baud: {baud}\n    auto_start: true\n"
                                                 f"{extra}")


def drop(inbox: Path, name: str, text: str) -> None:
    part = inbox / f".{name}.part"
    part.write_text(text)
    part.rename(inbox / name)


def assert_safe_stop_follows(commands: list[str], job: list[str]) -> list[str]:
    """The printer ran a prefix of ``job`` (a job's moves) and then, before anything
    else but a handshake, the safe stop (M108 and an M110 first); what came after it."""
    mine = set(job)
    last = max(i for i, c in enumerate(commands) if c in mine)
    assert [c for c in commands if c in mine] == job[:len([c for c in commands if c in mine])]
    after = [c for c in commands[last + 1:] if c not in HANDSHAKE]
    assert after[:2] and after[0] == "M108" and after[1].startswith("M110 N"), after[:8]
    assert after[2:6] == SAFE_STOP, after[:8]
    return after[6:]


def assert_next_job_prints(d, root: Path, log: Path, name: str) -> None:
    """The daemon carries on: a short job dropped now prints whole."""
    text, moves = job_gcode(50, 20)
    drop(d.inbox, f"{name}.gcode", text)
    d.wait_outcomes(len(outcomes(root)) + 1, 60)
    assert record(outcomes(root)[f"done/{name}"])["state"] == "done"
    assert [c for c in ran(log) if c in set(moves)] == moves


def wait_printer(d, predicate, timeout_s: float, what: str) -> dict:
    return d.wait_for(lambda: next((p for p in d.status()["printers"] if predicate(p)), None),
                      timeout_s, what)


# -- issue 25.1: a bug while printing stops the printer like a failure does -----------

# Python run in the daemon's process before it starts: a fault injected once the
# printer has run 200 lines of the long job (never in the short one after it).
INJECT = {
    "progress callback": """
import daemon.progress as P
_update = P.EtaTracker.update
def update(self, lines_done, *args, **kw):
    if lines_done > 200 and self.marks.commands > 1000:
        raise RuntimeError("injected fault in the progress callback")
    return _update(self, lines_done, *args, **kw)
P.EtaTracker.update = update
""",
    "window": """
import daemon.link.window as W
_fill = W.Window.fill
def fill(self, *args, **kw):
    if self.confirmed > 200 and self.job_total > 1000:
        raise RuntimeError("injected fault in the window")
    return _fill(self, *args, **kw)
W.Window.fill = fill
""",
    "compiled loop's caller": """
import daemon.link.host as H
_run_steady = H.PrintHost._run_steady
def run_steady(self, e, *args, **kw):
    if e.window.confirmed > 200 and e.window.job_total > 1000:
        raise RuntimeError("injected fault in the compiled loop's caller")
    return _run_steady(self, e, *args, **kw)
H.PrintHost._run_steady = run_steady
""",
}


@pytest.mark.parametrize("where", list(INJECT))
def test_a_bug_mid_print_fails_the_job_and_leaves_the_printer_safe(tmp_path, daemons, vprinter,
                                                                  where):
    # the compiled steady state runs only on a paced link (a baud)
    baud = 115200 if where == "compiled loop's caller" else 0
    port, log = vprinter(0.01, "--baud", str(baud))
    d = daemons(tmp_path, printer_config(port, baud=baud))
    d.prelude = INJECT[where]
    d.start()
    text, job = job_gcode(0, 1500)          # 15 s of moves at this time scale
    drop(d.inbox, "long.gcode", text)
    d.wait_outcomes(1, 90)
    folder = outcomes(tmp_path)["failed/long"]
    rec = record(folder)
    assert rec["state"] == "failed"
    assert rec["reason"] == (f"long.gcode: print failed: internal error: RuntimeError: "
                             f"injected fault in the {where}")
    logs = d.logs()
    assert "Traceback (most recent call last)" in logs and f"fault in the {where}" in logs
    time.sleep(1.0)                          # what was in flight has run
    after = assert_safe_stop_follows(ran(log), job)
    assert not after, after                  # and nothing but a new handshake since
    executed = [c for c in ran(log) if c in set(job)]
    assert 180 < len(executed) < len(job)      # the fault came after 200 lines
    # the daemon carries on: it answers, and prints the next job on a fresh link
    assert d.status()["printers"][0]["state"] == "idle"
    assert_next_job_prints(d, tmp_path, log, "after")
    assert d.stop() == 0


def test_a_crash_of_the_printer_loop_fails_its_job_through_the_same_stop_path(
        tmp_path, daemons, vprinter):
    port, log = vprinter(0)
    d = daemons(tmp_path, printer_config(port))
    # a bug in the printer loop outside the print (its progress display is set up
    # after the job became `printing`): Service._guard restarts the loop
    d.prelude = """
import daemon.printing as P
_progress_log = P.Printing._progress_log
def progress_log(self, slot, job):
    if job.source_name == "first.gcode":
        raise RuntimeError("injected fault in the printer loop")
    return _progress_log(self, slot, job)
P.Printing._progress_log = progress_log
"""
    d.start()
    wait_printer(d, lambda p: p.get("temperatures"), 30, "the printer to be connected")
    drop(d.inbox, "first.gcode", job_gcode(0, 30)[0])
    d.wait_outcomes(1, 60)
    rec = record(outcomes(tmp_path)["failed/first"])
    assert rec["state"] == "failed"
    assert rec["reason"] == ("first.gcode: print failed: internal error: RuntimeError: "
                             "injected fault in the printer loop")
    assert "printer-mk3: internal error; restarting the loop" in d.logs()
    commands = [c for c in ran(log) if c not in HANDSHAKE]
    assert commands[0] == "M108" and commands[2:6] == SAFE_STOP, commands
    # the loop runs again: the next job prints
    assert_next_job_prints(d, tmp_path, log, "second")
    assert d.stop() == 0


# -- issue 25.2: after a kill mid-print, the restarted daemon makes the printer safe ----

@pytest.mark.long
def test_after_a_kill9_mid_print_the_restarted_daemon_makes_the_printer_safe_at_once(
        tmp_path, daemons, vprinter):
    pty, log = vprinter(0.2)
    port = tmp_path / "ttyMK3"           # the printer's port, as udev names it
    port.symlink_to(pty)
    d = daemons(tmp_path, printer_config(str(port)))
    d.start()
    shutil.copy(MODELS / "xyz-cube.stl", d.inbox / "xyz-cube.stl")
    wait_printer(d, lambda p: p["state"] == "printing" and (
        p.get("progress") or {}).get("percent", 0) >= 3, 150, "the print to be under way")
    d.kill9()
    time.sleep(1.0)
    before = ran(log)
    # hot, and nothing told it otherwise
    assert [c for c in before if c.startswith("M104")][-1] != "M104 S0"
    assert [c for c in before if c.startswith("M140")][-1] != "M140 S0"

    # restarted while the port is not there: it says so, and keeps trying
    port.unlink()
    d.start()
    p = wait_printer(d, lambda p: "not yet made safe" in (p.get("notice") or ""), 30,
                     "the notice that the printer is not yet safe")
    assert p["notice"].startswith("mk3: not yet made safe after interrupted job 1: serial "
                                  f"port {port}: no such device; retrying every")
    assert p["state"] == "offline"
    assert ran(log) == before
    port.symlink_to(pty)
    p = wait_printer(d, lambda p: p.get("notice") ==
                     "mk3: made safe after interrupted job 1: heaters off", 30,
                     "the printer made safe")
    assert "printer mk3: made safe after interrupted job 1: heaters, fan and motors off" \
        in d.logs()
    # what it ran since: a handshake and the safe stop; no homing, no move
    since = ran(log)[len(before):]
    assert [c for c in since if c not in HANDSHAKE][0] == "M108"
    assert SAFE_STOP == [c for c in since if c in SAFE_STOP]
    assert not [c for c in since if c.split()[0] in ("G0", "G1", "G28", "G29")], since
    # its state: both heaters' targets 0 (from the printer's own reports)
    p = wait_printer(d, lambda p: all(
        (p.get("temperatures") or {}).get(h, {}).get("target_c") == 0 for h in "TB"),
        30, "targets of 0 in the printer's reports")
    assert p["temperatures"]["T"]["actual_c"] > 100     # still cooling down
    text = subprocess.run(_slicerd() + ["status", "--config", str(d.config)],
                          cwd=tmp_path, capture_output=True, text=True, timeout=30).stdout
    assert "  mk3: made safe after interrupted job 1: heaters off" in text
    assert [j["state"] for j in d.jobs()] == ["interrupted"]
    assert d.stop() == 0


def test_a_kill9_during_a_heating_wait_is_made_safe_at_once_too(tmp_path, daemons, vprinter):
    port, log = vprinter(1.0)       # the printer's own time: 95 s for the nozzle to reach 215
    d = daemons(tmp_path, printer_config(port)).start()
    text, moves = job_gcode(0, 50)
    drop(d.inbox, "warm.gcode", "M109 S215 ; wait for the nozzle\n" + text)
    wait_printer(d, lambda p: p["state"] == "printing" and (p.get("temperatures") or {}).get(
        "T", {}).get("target_c") == 215, 30, "the heating wait")
    d.kill9()
    # the printer still waits for its nozzle, deaf to anything but its emergency parser
    started = time.monotonic()
    d.start()
    # at once: not once the nozzle has reached 215 (~90 s on), under load too
    wait_printer(d, lambda p: p.get("notice") ==
                 "mk3: made safe after interrupted job 1: heaters off", 40,
                 "the printer made safe while it was heating")
    assert time.monotonic() - started < 40
    time.sleep(1.0)                 # the printer's record is written through when it idles
    commands = ran(log)
    assert commands[commands.index("M109 S215") + 1:].count("M108") >= 2   # the wait broken
    p = wait_printer(d, lambda p: all(
        (p.get("temperatures") or {}).get(h, {}).get("target_c") == 0 for h in "TB"),
        30, "targets of 0 in the printer's reports")
    assert p["temperatures"]["T"]["actual_c"] < 215
    assert d.stop() == 0


def test_an_idle_printer_is_connected_at_start_and_shows_its_temperatures(
        tmp_path, daemons, vprinter):
    port, _ = vprinter(0)
    d = daemons(tmp_path, printer_config(port, daemon='  http_listen: "127.0.0.1:0"\n'))
    d.start()
    p = wait_printer(d, lambda p: "T" in (p.get("temperatures") or {}), 30,
                     "the idle printer's temperatures")
    assert p["state"] == "idle" and p["temperatures"]["B"]["actual_c"] == 25.0
    assert p["temperatures"]["T"]["age_s"] < 5
    url_file = tmp_path / "work" / "http-url"       # the HTTP face may come up after the link
    url = d.wait_for(lambda: url_file.is_file() and url_file.read_text().strip(), 30,
                     "the HTTP face's address")
    key = (tmp_path / "work" / "api-key").read_text().strip()

    def get(path: str) -> dict:
        req = urllib.request.Request(url + path, headers={"X-Api-Key": key})
        with urllib.request.urlopen(req, timeout=10) as reply:
            return json.loads(reply.read())

    api = get("/api/printer")
    assert api["temperature"]["tool0"]["actual"] == 25.0
    assert api["temperature"]["bed"]["actual"] == 25.0
    assert api["state"]["text"] == "Operational"
    # the dashboard draws the printer card from this
    card = get("/api/slicerd/status")["printers"][0]
    assert card["temperatures"]["T"]["actual_c"] == 25.0
    assert d.stop() == 0


# -- issue 33.5: one M112 halts the printer, not the queue -----------------------------

HALT_JOB = "G28\nG1 X10 Y10 F3000\nM112\nG1 X20 Y20 F3000\n"


def test_a_halted_printer_is_shown_halted_its_jobs_wait_and_ready_resets_it(tmp_path, daemons):
    d = daemons(tmp_path, config('  http_listen: "127.0.0.1:0"\n', stable_s=0.2,
                                 time_scale=0.0)).start()
    drop(d.inbox, "halt.gcode", HALT_JOB)
    d.wait_outcomes(1, 60)
    rec = record(outcomes(tmp_path)["failed/halt"])
    assert "Printer halted" in rec["reason"]
    p = wait_printer(d, lambda p: p["state"] == "halted", 10, "the printer shown halted")
    assert "Printer halted. kill() called!" in p["halted"]["reason"]
    url = (tmp_path / "work" / "http-url").read_text().strip()
    with urllib.request.urlopen(url + "/api/slicerd/status", timeout=10) as reply:
        card = json.loads(reply.read())["printers"][0]      # what the dashboard draws
    assert card["state"] == "halted" and "kill() called" in card["halted"]["reason"]
    with pytest.raises(urllib.error.HTTPError) as refused:     # as OctoPrint: not operational
        urllib.request.urlopen(url + "/api/printer", timeout=10)
    assert refused.value.code == 409
    assert "Printer is not operational: halted: printer error: Printer halted" in \
        refused.value.read().decode()
    text = subprocess.run(_slicerd() + ["status", "--config", str(d.config)], cwd=tmp_path,
                          capture_output=True, text=True, timeout=30).stdout
    assert "printer vp (virtual): halted - " in text and "slicerd ready vp resets it" in text

    # the next job waits (it does not fail), for as long as the printer is halted
    text2, job2 = job_gcode(0, 10)
    drop(d.inbox, "next.gcode", text2)
    d.wait_for(lambda: any(j["file"] == "next.gcode" and j["state"] == "ready"
                           for j in d.jobs()), 30, "the next job ready")
    time.sleep(3.0)
    assert [j["state"] for j in d.jobs() if j["file"] == "next.gcode"] == ["ready"]
    assert len(outcomes(tmp_path)) == 1

    # a person says so: reset (Marlin's kill: the port opened again) and reconnected
    reply = d.control("ready")
    assert reply["ok"], reply
    assert reply["message"] == "printer vp: reset and connected; its jobs go on"
    d.wait_outcomes(2, 60)
    assert record(outcomes(tmp_path)["done/next"])["state"] == "done"
    assert "printer vp: reset (port opened again) and connected; its jobs go on" in d.logs()
    assert d.status()["printers"][0]["state"] == "idle"
    assert d.stop() == 0


def test_on_halt_reset_restarts_a_prusa_with_m999_and_its_jobs_go_on(tmp_path, daemons, vprinter):
    # a board that does not reset when the port opens: only M999 leaves its halt
    port, log = vprinter(0, "--firmware", "prusa")
    d = daemons(tmp_path, printer_config(port, "    on_halt: reset\n")).start()
    drop(d.inbox, "halt.gcode", HALT_JOB)
    d.wait_outcomes(1, 60)
    assert "Printer stopped due to errors" in record(outcomes(tmp_path)["failed/halt"])[
        "reason"]
    text, job = job_gcode(0, 10)
    drop(d.inbox, "next.gcode", text)
    d.wait_outcomes(2, 60)
    assert record(outcomes(tmp_path)["done/next"])["state"] == "done"
    commands = ran(log)
    assert "M999" in commands
    assert commands.index("M999") < commands.index(job[0])
    logs = d.logs()
    assert "printer mk3: halted (printer error: Printer stopped due to errors" in logs
    assert "resetting it (printers.on_halt: reset)" in logs
    assert "printer mk3: reset (M999) and connected; its jobs go on" in logs
    assert d.stop() == 0


# -- issue 33.8: a done job never leaves the printer hot -------------------------------

HOT_END = "G28\nG1 X10 Y10 F3000\nM104 S250\nM140 S100\n"


def test_a_done_job_that_leaves_its_heaters_on_is_followed_by_the_safe_stop(
        tmp_path, daemons, vprinter):
    port, log = vprinter(0)
    d = daemons(tmp_path, printer_config(port)).start()
    drop(d.inbox, "hot.gcode", HOT_END)
    d.wait_outcomes(1, 60)
    assert record(outcomes(tmp_path)["done/hot"])["state"] == "done"
    d.wait_for(lambda: "printer mk3: heaters off after job 1 (serial.safe_stop_gcode)"
               in d.logs(), 10, "the heaters-off line")
    commands = ran(log)
    last = len(commands) - 1 - commands[::-1].index("M140 S100")
    after = [c for c in commands[last + 1:] if c not in HANDSHAKE]
    assert after[0] == "M108" and after[2:] == SAFE_STOP, after
    wait_printer(d, lambda p: all(
        (p.get("temperatures") or {}).get(h, {}).get("target_c") == 0 for h in "TB"),
        30, "targets of 0 in the printer's reports")
    assert d.status()["printers"][0]["state"] == "idle"
    assert d.stop() == 0


def test_keep_heaters_on_keeps_them_only_while_the_next_job_is_ready(tmp_path, daemons, vprinter):
    port, log = vprinter(0.01)
    d = daemons(tmp_path, printer_config(port, "    keep_heaters_on: true\n")).start()
    first, job1 = job_gcode(0, 300)          # 3 s of moves: the second is ready by then
    second, job2 = job_gcode(50, 20)
    drop(d.inbox, "a.gcode", first)
    wait_printer(d, lambda p: p["state"] == "printing", 30, "the first print")
    drop(d.inbox, "b.gcode", second)
    d.wait_outcomes(2, 60)
    d.wait_for(lambda: "heaters off after job 2" in d.logs(), 10, "heaters off after job 2")
    logs = d.logs()
    assert "printer mk3: heaters kept on after job 1 for job 2 (printers.keep_heaters_on)" \
        in logs
    assert ("printer mk3: heaters off after job 2 (serial.safe_stop_gcode; no job ready to "
            "follow)") in logs
    commands = ran(log)
    between = commands[commands.index(job1[-1]):commands.index(job2[0])]
    assert "M104 S0" not in between and "M108" not in between
    assert assert_safe_stop_follows(commands, job2) == []
    assert d.stop() == 0


def test_heaters_kept_for_a_next_job_that_then_cannot_start_go_off(tmp_path, daemons, vprinter):
    port, log = vprinter(0.01)
    d = daemons(tmp_path, printer_config(port, "    keep_heaters_on: true\n"))
    # a person pauses the printer the moment job 1 has ended, its heaters kept for job 2
    d.prelude = """
import daemon.printing as P
_heaters_after = P.Printing._heaters_after
def heaters_after(self, slot, job, state):
    _heaters_after(self, slot, job, state)
    if job.id == 1:
        slot.set_paused(True)
P.Printing._heaters_after = heaters_after
"""
    d.start()
    first, job1 = job_gcode(0, 300)
    drop(d.inbox, "a.gcode", first)
    wait_printer(d, lambda p: p["state"] == "printing", 30, "the first print")
    second, job2 = job_gcode(50, 20)
    drop(d.inbox, "b.gcode", second)
    d.wait_for(lambda: "heaters off after job 1" in d.logs(), 30, "heaters off after job 1")
    logs = d.logs()
    assert "printer mk3: heaters kept on after job 1 for job 2 (printers.keep_heaters_on)" in logs
    assert ("printer mk3: heaters off after job 1 (serial.safe_stop_gcode; the next job cannot "
            "start now)") in logs
    assert assert_safe_stop_follows(ran(log), job1) == []
    assert [j["state"] for j in d.jobs() if j["file"] == "b.gcode"] == ["ready"]
    assert d.control("resume")["ok"]
    d.wait_outcomes(2, 60)
    assert assert_safe_stop_follows(ran(log), job2) == []
    assert d.stop() == 0


# -- the parts on their own ----------------------------------------------------------

def test_each_dialect_says_how_its_halt_is_left():
    from daemon.link.dialects import DIALECTS, restart_command

    assert {name: restart_command(name) for name in DIALECTS} == {
        "marlin2": "", "marlin1": "", "repetier": "",       # kill(): only a reset
        "prusa": "M999", "smoothie": "M999", "reprapfirmware": "M999",
        "klipper": "FIRMWARE_RESTART"}
    # a firmware not recognised: what its halt's words name, else a reset
    assert restart_command(None, "printer error: Printer stopped due to errors. Fix the "
                                 "error and use M999 to restart.") == "M999"
    assert restart_command("marlin2", "Printer halted. kill() called!") == ""


@pytest.mark.parametrize("gcode", ["G28", "G91\nG1 Z10 F600", "M600", "G29 ; level",
                                   "G38.2 Z-10"])
def test_a_safe_stop_that_would_move_the_printer_is_refused(gcode):
    from daemon.config import ConfigError, build_config

    with pytest.raises(ConfigError, match=r"^config: serial\.safe_stop_gcode: '.+' would move "
                                          r"the printer"):
        build_config({"serial": {"safe_stop_gcode": f"M104 S0\n{gcode}"}})
    assert build_config({"serial": {"safe_stop_gcode": "TURN_OFF_HEATERS\nM107\nM84"}})


@pytest.mark.parametrize("firmware, answers", [("marlin2", False), ("prusa", True),
                                               ("smoothie", True), ("klipper", True)])
def test_a_halted_virtual_printer_takes_only_its_restart_command(firmware, answers,
                                                                 virtual_printer):
    from daemon.link.dialects import dialect
    from daemon.link.host import HostError, PrinterHalted, PrintHost
    from daemon.link.settings import SerialSettings

    halt = dialect(firmware).halt
    settings = SerialSettings(baud=0, connect_timeout_s=1.0, response_timeout_s=0.5)
    with virtual_printer(firmware=firmware, time_scale=0.0, reset_on_open=False) as printer:
        port = printer.path
        host = PrintHost(port, settings)
        host.connect()
        result = host.stream(["G28", "M112", "G1 X5"])
        assert result.state == "failed" and result.halted, result
        host.close()
        with PrintHost(port, settings) as host:
            if not answers:     # Marlin's kill: silent until a reset
                with pytest.raises(HostError, match="no answer"):
                    host.connect()
                return
            with pytest.raises(PrinterHalted, match="printer error: "):
                host.connect()                          # every line: the halt's words
            host.close()
            info = host.connect(first=dialect(firmware).restart)     # restarted
            assert info.dialect == firmware
            assert host.stream(["G28", "G1 X5"]).state == "done"
        assert printer.accepted_log[-3:] == ["N2 G28", "N3 G1 X5", "N4 M105"]
        assert f"- {dialect(firmware).restart}" in printer.accepted_log
        assert halt not in printer.accepted_log         # refused lines never run


@pytest.mark.parametrize("firmware", ["prusa", "klipper"])
def test_a_restart_cut_short_by_an_earlier_sessions_bytes_is_sent_again(firmware,
                                                                        virtual_printer):
    """A loaded CI machine showed it: the halted board had not read the last session's
    lines, its RX buffer overran, and the restart lost its tail. The board's partial
    line (here written by hand) swallows the first restart; the host sends it again
    after a newline, and the board restarts."""
    import serial

    from daemon.link.dialects import dialect
    from daemon.link.host import PrintHost
    from daemon.link.settings import SerialSettings

    restart = dialect(firmware).restart
    settings = SerialSettings(baud=0, connect_timeout_s=1.0, response_timeout_s=0.5)
    with virtual_printer(firmware=firmware, time_scale=0.0, reset_on_open=False) as printer:
        with PrintHost(printer.path, settings) as host:
            host.connect()
            assert host.stream(["G28", "M112"]).halted
        with serial.Serial(printer.path, timeout=0) as port:
            port.write(restart[:len(restart) // 2].encode())    # a line cut short
        with PrintHost(printer.path, settings) as host:
            info = host.connect(first=restart)
            assert info.dialect == firmware
            assert host.stream(["G1 X5"]).state == "done"
        assert f"- {restart}" in printer.accepted_log
        assert printer.accepted_log[-2:] == ["N2 G1 X5", "N3 M105"]


def test_the_safe_stop_between_jobs_is_numbered_as_the_printer_expects(virtual_printer):
    from daemon.link.host import PrintHost
    from daemon.link.settings import SerialSettings

    with virtual_printer(time_scale=0.0) as printer:
        with PrintHost(printer.path, SerialSettings(baud=0)) as host:
            host.connect()
            assert not host.needs_safe_stop
            assert host.safe_stop() is True             # right after the handshake: from N1
            assert host.stream(["M104 S250", "G28"]).state == "done"
            assert host.needs_safe_stop                 # the job left its heater on
            assert host.safe_stop() is True             # after the job: from its next line
            assert not host.needs_safe_stop
        log = printer.accepted_log
        assert printer.stats.line_errors == 0           # no line refused, none run twice
        assert [e for e in log if e.endswith(("M104 S0", "M84"))] == \
            ["N3 M104 S0", "N6 M84", f"{log[-4].split()[0]} M104 S0", log[-1]]
        assert log[-1].endswith("M84")
