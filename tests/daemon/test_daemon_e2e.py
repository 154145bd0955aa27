"""End to end: the real daemon (``slicerd run`` as a process) on real folders,
with the built-in virtual Marlin printer on a real pty.

Every test checks outcomes the way a user would: folders in ``done/`` and
``failed/``, one-line reasons, and the printer's own record of the commands
it accepted (``NAME.printer.log``) against the job's G-code.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from daemon.control import ControlError, request
from daemon.link.host import load_job
from gcode.thumbnails import read_thumbnails
from profiles import QUICK

MODELS = Path(__file__).resolve().parents[1] / "models"
SAMPLE = Path(__file__).resolve().parents[2] / "gcode" / "samples" / "tilted-cube.stl"

# the quick profile (tests/profiles.py), the objective as in the paper
FAST = """
objective:
  form: paper   # the record's Y is checked against eq. 1 below
""" + QUICK


def _slicerd() -> list[str]:
    exe = shutil.which("slicerd")
    return [exe] if exe else [sys.executable, "-c", "import sys; from daemon.cli import main; "
                                                    "sys.exit(main())"]


class Daemon:
    """One ``slicerd run`` process in a temp folder."""

    def __init__(self, root: Path, config: str):
        self.root = root
        self.config = root / "slicerd.yaml"
        self.config.write_text(config)
        self.proc: subprocess.Popen | None = None
        self.runs = 0
        self.prelude = ""       # Python run in the daemon's process before it starts

    @property
    def inbox(self) -> Path:
        return self.root / "inbox"

    def start(self) -> "Daemon":
        self.runs += 1
        env = {k: v for k, v in os.environ.items() if k != "JOURNAL_STREAM"}
        self.log = open(self.root / f"daemon-{self.runs}.log", "wb")
        command = _slicerd() if not self.prelude else [
            sys.executable, "-c", self.prelude + "\nimport sys\nfrom daemon.cli import main\n"
                                                 "sys.exit(main())"]
        self.proc = subprocess.Popen(command + ["run", "--config", str(self.config),
                                                "--log-level", "debug"],
                                     cwd=self.root, stdout=self.log, stderr=subprocess.STDOUT,
                                     env=env)
        self.wait_for(lambda: self.status() is not None, 30, "the daemon to answer")
        return self

    def status(self) -> dict | None:
        try:
            reply = request(self.root / "work" / "control.sock", {"cmd": "status"}, 5)
        except ControlError:
            if self.proc is not None and self.proc.poll() is not None:
                raise AssertionError(f"daemon exited {self.proc.returncode}:\n{self.logs()}")
            return None
        return reply["status"]

    def control(self, cmd: str, job: int | None = None) -> dict:
        return request(self.root / "work" / "control.sock", {"cmd": cmd, "job": job})

    def jobs(self) -> list[dict]:
        s = self.status()
        return s["queue"] + s["recent"]

    def wait_for(self, predicate, timeout_s: float, what: str):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            value = predicate()
            if value:
                return value
            time.sleep(0.1)
        raise AssertionError(f"timed out waiting for {what}\n{self.logs()[-6000:]}")

    def wait_outcomes(self, count: int, timeout_s: float) -> None:
        self.wait_for(lambda: len(outcomes(self.root)) >= count, timeout_s,
                      f"{count} outcomes (have {sorted(outcomes(self.root))})")

    def stop(self, timeout_s: float = 30) -> int:
        self.proc.send_signal(signal.SIGTERM)
        rc = self.proc.wait(timeout_s)
        self.log.close()
        return rc

    def kill9(self) -> None:
        self.proc.kill()
        self.proc.wait(10)
        self.log.close()

    def logs(self) -> str:
        return "\n".join(p.read_text(errors="replace") for p in sorted(self.root.glob("daemon-*.log")))


@pytest.fixture
def daemons():
    started: list[Daemon] = []

    def make(root: Path, config: str) -> Daemon:
        d = Daemon(root, config)
        started.append(d)
        return d

    yield make
    for d in started:
        if d.proc is not None and d.proc.poll() is None:
            d.proc.kill()
            d.proc.wait(10)


def processes_in(folder: Path) -> list[int]:
    """Processes whose working directory is ``folder``."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                if os.readlink(entry / "cwd") == str(folder):
                    found.append(int(entry.name))
            except OSError:
                pass
    return found


def outcomes(root: Path) -> dict[str, Path]:
    """``'done/NAME'`` -> folder, for every outcome folder."""
    found = {}
    for kind in ("done", "failed"):
        base = root / kind
        if base.is_dir():
            for d in base.iterdir():
                if (d / f"{d.name}.json").exists():
                    found[f"{kind}/{d.name}"] = d
    return found


def record(folder: Path) -> dict:
    return json.loads((folder / f"{folder.name}.json").read_text())


def accepted_commands(log_path: Path) -> list[str]:
    """The job's commands as the printer executed them: numbered lines after
    the host's ``M110 N0``, numbers stripped, in order; no gaps or repeats."""
    commands, expected = [], 1
    for line in log_path.read_text().splitlines():
        if line.startswith("- "):
            continue            # unnumbered: probes, safe-stop
        number, _, command = line.partition(" ")
        n = int(number[1:])
        if n == 0:
            continue            # M110 N0
        assert n == expected, f"line N{n} where N{expected} was due"
        expected += 1
        if command == "M105":
            continue            # the host's end-of-job no-op (the jobs have no M105)
        commands.append(command)
    return commands


def assert_printed_exactly(folder: Path) -> None:
    gcode = folder / f"{folder.name}.gcode"
    assert accepted_commands(folder / f"{folder.name}.printer.log") == load_job(gcode)


def config(extra: str = "", *, stable_s: float = 0.5, time_scale: float = 0.0,
           printers: str | None = None, profile: str = FAST) -> str:
    printers = printers if printers is not None else (
        f"printers:\n  - name: vp\n    port: virtual\n    virtual_time_scale: {time_scale}\n")
    # extra: more lines for the daemon section
    return (f"daemon:\n  stable_time_s: {stable_s}\n  poll_interval_s: 0.5\n"
            f"{extra}{printers}{profile}")


# -- the main drop -------------------------------------------------------------------

@pytest.mark.long
def test_drop_of_mixed_files_each_reaches_its_outcome(tmp_path, daemons):
    d = daemons(tmp_path, config(stable_s=1.0)).start()
    inbox = d.inbox
    assert (inbox / "vp").is_dir()
    shutil.copy(MODELS / "bunny.stl", inbox / "bunny.stl")
    shutil.copy(MODELS / "tray-oversize.stl", inbox / "tray-oversize.stl")
    (inbox / "broken.stl").write_bytes((MODELS / "teapot.stl").read_bytes()[:20_000])
    shutil.copy(SAMPLE, inbox / "vp" / "würfel ü 立方体.stl")
    moves = "; hand-written\nG28\nG90\nG1 Z5 F600\nG1 X50 Y50 F3000\nG1 X60 Y50 E1\nM84\n"
    (inbox / "moves.gcode").write_text(moves)
    os.symlink(MODELS / "xyz-cube.stl", inbox / "escape.stl")
    (inbox / "download.stl.part").write_bytes(b"still coming")
    (inbox / "notes.txt").write_text("hello")
    # the cube arrives slowly, in chunks, each gap shorter than stable_time_s
    data = (MODELS / "xyz-cube.stl").read_bytes()
    with open(inbox / "xyz-cube.stl", "wb") as fh:
        for i in range(0, len(data), len(data) // 5 + 1):
            fh.write(data[i:i + len(data) // 5 + 1])
            fh.flush()
            time.sleep(0.4)

    d.wait_outcomes(8, 300)
    text = subprocess.run(_slicerd() + ["status", "--config", str(d.config)], cwd=tmp_path,
                          capture_output=True, text=True, timeout=30)
    assert text.returncode == 0 and "printer vp (virtual): idle" in text.stdout
    assert d.stop() == 0

    found = outcomes(tmp_path)
    assert set(found) == {"done/bunny", "done/xyz-cube", "done/würfel ü 立方体", "done/moves",
                          "failed/tray-oversize", "failed/broken", "failed/escape",
                          "failed/notes"}
    for name in ("bunny", "xyz-cube", "würfel ü 立方体", "moves"):
        folder = found[f"done/{name}"]
        assert_printed_exactly(folder)
        rec = record(folder)
        assert rec["state"] == "done" and rec["print"]["state"] == "done"
        assert rec["printer"] == "vp"
    cube = record(found["done/xyz-cube"])
    assert cube["size_bytes"] == len(data)            # taken only once complete
    assert (found["done/xyz-cube"] / "xyz-cube.stl").read_bytes() == data
    assert abs(sum(c * c for c in cube["direction"]) - 1) < 1e-9
    assert 0.56 <= cube["layer_height_mm"] <= 0.6
    for key in ("volume_error_modelled_mm3", "volume_error_measured_mm3"):
        assert cube[key] >= 0, cube
    # the job record's Y is the paper's objective of its own figures (k1, k2 defaults)
    slicing = cube["slicing"]
    layers_t = slicing["height_mm"] / cube["layer_height_mm"]
    assert cube["objective_Y"] == pytest.approx(
        0.6 * cube["volume_error_modelled_mm3"] + 0.4 * layers_t, rel=1e-6), cube
    assert cube["seconds"]["total"] > 0 and cube["print"]["lines"] > 0
    assert [e["state"] for e in cube["events"]][:2] == ["queued", "optimizing"]
    assert record(found["done/bunny"])["slicing"]["facets"] == 69451
    # a sliced model's G-code carries the thumbnails; a dropped .gcode is kept as it came
    bunny_gcode = (found["done/bunny"] / "bunny.gcode").read_text()
    assert [(t.width, t.height) for t in read_thumbnails(bunny_gcode)] == [(48, 48), (300, 300)]
    assert (found["done/moves"] / "moves.gcode").read_text() == moves

    reasons = {name: (found[f"failed/{name}"] / f"{name}.error.txt").read_text()
               for name in ("tray-oversize", "broken", "escape", "notes")}
    for name, reason in reasons.items():
        assert reason.endswith("\n") and reason.count("\n") == 1, reason
        assert reason.startswith(f"{name}."), reason
    assert "does not fit" in reasons["tray-oversize"]
    assert "truncated binary STL" in reasons["broken"]
    assert "symbolic link" in reasons["escape"] and "outside the inbox" in reasons["escape"]
    assert "unsupported file type" in reasons["notes"]
    assert (inbox / "download.stl.part").exists()    # never taken
    assert (MODELS / "xyz-cube.stl").exists()        # the link's target was not touched
    assert not os.path.lexists(found["failed/escape"] / "escape.stl")   # not kept as a link


# -- crashes ----------------------------------------------------------------------

def test_kill9_during_slicing_then_restart_completes_exactly_once(tmp_path, daemons):
    # a long search over a small part: slicing takes seconds, the print is short
    slow_search = FAST.replace("  iterations: 5\n  population: 6\n",
                               "  iterations: 3000\n  population: 40\n")
    d = daemons(tmp_path, config(profile=slow_search)).start()
    shutil.copy(SAMPLE, d.inbox / "cube.stl")
    job = d.wait_for(lambda: next((j for j in d.jobs() if j["state"] in
                                   ("optimizing", "slicing")), None), 30, "slicing to start")
    time.sleep(0.3)
    d.kill9()
    # the slicing child (and the forkserver) go with the daemon
    # (the forkserver notices the daemon's end on its pipe and exits, its children with it;
    # under load 7-9 on two cores that took more than 10 s once)
    d.wait_for(lambda: not processes_in(tmp_path), 30, "the killed daemon's children to exit")
    d.start()
    d.wait_outcomes(1, 240)
    assert d.stop() == 0
    found = outcomes(tmp_path)
    assert list(found) == ["done/cube"]
    rec = record(found["done/cube"])
    assert rec["job"] == job["id"] and rec["attempts"] == 2
    assert_printed_exactly(found["done/cube"])
    states = [e["state"] for e in rec["events"]]
    assert states.count("queued") == 2 and states.count("printing") == 1
    assert not any((tmp_path / "work" / "claimed").rglob("*.stl"))


def test_kill9_during_print_then_restart_marks_it_interrupted(tmp_path, daemons):
    d = daemons(tmp_path, config(time_scale=0.05)).start()
    shutil.copy(SAMPLE, d.inbox / "part.stl")
    d.wait_for(lambda: any(p["state"] == "printing" and (p.get("progress") or {}).get(
        "lines_done", 0) > 60 for p in d.status()["printers"]), 60, "the print to be under way")
    seen = d.status()["printers"][0]["progress"]["lines_done"]
    time.sleep(1.5)                       # written down at least once since (every 1 s)
    d.kill9()
    (tmp_path / "work" / "virtual-vp.log").unlink(missing_ok=True)
    d.start()
    d.wait_outcomes(1, 30)
    time.sleep(1.5)                       # it would have started printing again by now
    assert d.stop() == 0
    found = outcomes(tmp_path)
    assert list(found) == ["failed/part"]
    rec = record(found["failed/part"])
    assert rec["state"] == "interrupted"
    reason = (found["failed/part"] / "part.error.txt").read_text()
    assert "interrupted" in reason and "not restarted" in reason
    assert reason.startswith("part.stl: ") and rec["reason"].startswith("part.stl: ")
    # what a user needs to judge the part on the bed: the G-code, the printer's
    # record and the last line it acknowledged, with its layer and Z
    folder = found["failed/part"]
    commands = load_job(folder / "part.gcode")
    executed = accepted_commands(folder / "part.printer.log")
    assert executed == commands[:len(executed)]             # a prefix of the job, in order
    stop = rec["stopped_at"]
    assert seen <= stop["line"] < stop["lines_total"] == len(commands)
    assert stop["command"] == commands[stop["line"] - 1]
    layer, z_mm, count = None, None, 0      # the slow way: the file's comments and Z words
    for raw in (folder / "part.gcode").read_text().splitlines():
        if raw.startswith(";LAYER:"):
            layer = int(raw[7:])
        command = raw.split(";")[0].strip()
        if not command:
            continue
        count += 1
        if command.startswith(("G0 ", "G1 ")) and " Z" in command:
            z_mm = float(command.split(" Z")[1].split()[0])
        elif command == "G28":
            z_mm = 0.0
        if count == stop["line"]:
            break
    assert layer is not None and (stop["layer"], stop["z_mm"]) == (layer, z_mm)
    assert f"line {stop['line']} of {stop['lines_total']}, layer {layer}, Z {z_mm:g} mm" in reason
    # the restarted daemon printed no job line: it only made the printer safe
    session = tmp_path / "work" / "virtual-vp.log"
    numbered = [line.partition(" ")[2] for line in session.read_text().splitlines()
                if line.startswith("N") and not line.startswith("N0 ")]
    assert numbered[0] == "M108" and numbered[1].startswith("M110 N")
    assert numbered[2:] == ["M104 S0", "M140 S0", "M107", "M84"]


# -- controls and SIGTERM ------------------------------------------------------------

def test_pause_resume_cancel_and_sigterm_during_a_print(tmp_path, daemons):
    d = daemons(tmp_path, config(time_scale=0.05)).start()
    shutil.copy(SAMPLE, d.inbox / "one.stl")
    printing = lambda: next((p for p in d.status()["printers"] if p["state"] == "printing"
                             and (p.get("progress") or {}).get("lines_done", 0) > 5), None)
    first = d.wait_for(printing, 60, "the first print")["job"]
    cli = subprocess.run(_slicerd() + ["pause", "--config", str(d.config)], cwd=tmp_path,
                         capture_output=True, text=True, timeout=30)
    assert cli.returncode == 0, cli.stderr
    time.sleep(0.5)
    held = d.status()["printers"][0]
    time.sleep(1.0)
    later = d.status()["printers"][0]
    assert later["state"] == "paused"
    assert later["progress"]["lines_done"] <= held["progress"]["lines_done"] + 20
    assert d.control("resume")["ok"]
    d.wait_for(lambda: d.status()["printers"][0]["progress"]["lines_done"]
               > later["progress"]["lines_done"] + 20, 20, "printing to resume")
    bad = subprocess.run(_slicerd() + ["cancel", "999", "--config", str(d.config)],
                         cwd=tmp_path, capture_output=True, text=True, timeout=30)
    assert bad.returncode == 1 and "no job 999" in bad.stderr
    assert d.control("cancel", first)["ok"]
    d.wait_outcomes(1, 20)
    # a second part, stopped by SIGTERM (daemon.on_sigterm: stop)
    (d.inbox / "two.gcode").write_text("G28\n" + "".join(
        f"G1 X{10 + i % 100} Y{10 + i // 100} F600\n" for i in range(3000)))
    d.wait_for(printing, 30, "the second print")
    assert d.stop() == 0
    found = outcomes(tmp_path)
    assert set(found) == {"failed/one", "failed/two"}
    assert record(found["failed/one"])["state"] == "cancelled"
    assert "cancelled" in (found["failed/one"] / "one.error.txt").read_text()
    two = record(found["failed/two"])
    assert two["state"] == "interrupted" and "daemon was stopped" in two["reason"]


# -- many files at once ------------------------------------------------------------------

def test_200_files_at_once_with_20_broken_each_end_in_one_outcome(tmp_path, daemons):
    import trimesh

    printers = ("printers:\n"
                "  - name: p1\n    port: virtual\n    virtual_time_scale: 0\n"
                "  - name: p2\n    port: virtual\n    virtual_time_scale: 0\n")
    d = daemons(tmp_path, config(stable_s=0.5, printers=printers)).start()
    staging = tmp_path / "staging"
    staging.mkdir()
    expected = {}
    for i in range(170):
        name = f"g{i:03d}.gcode"
        (staging / name).write_text(f"G28\nG1 X{i % 200} Y{(7 * i) % 200} F3000\n"
                                    f"G1 X{(3 * i) % 200} Y{i % 150} E{i / 10:.1f}\nM84\n")
        expected[name] = "done"
    for i in range(10):
        name = f"box{i}.stl"
        trimesh.creation.box((10 + i, 8, 6)).export(staging / name)
        expected[name] = "done"
    for i in range(10):
        name = f"bad{i}.stl"
        (staging / name).write_bytes(b"\0" * 80 + (100 + i).to_bytes(4, "little") + b"\0" * 60)
        expected[name] = "failed"
    for i in range(5):
        (staging / f"junk{i}.gcode").write_text(f"this is not G-code {i}\n")
        expected[f"junk{i}.gcode"] = "failed"
    for i in range(5):
        (staging / f"empty{i}.stl").write_bytes(b"")
        expected[f"empty{i}.stl"] = "failed"
    assert len(expected) == 200
    names = sorted(expected)
    for k, name in enumerate(names):           # drop all: a third for p2, the rest shared
        os.rename(staging / name, (d.inbox / "p2" if k % 3 == 0 else d.inbox) / name)
    d.wait_outcomes(200, 240)
    assert d.stop() == 0

    found = outcomes(tmp_path)
    assert len(found) == 200
    by_file = {}
    for key, folder in found.items():
        rec = record(folder)
        assert rec["file"] not in by_file, f"{rec['file']} has two outcomes"
        by_file[rec["file"]] = (key.split("/")[0], rec, folder)
    assert sorted(by_file) == names
    for name, (kind, rec, folder) in by_file.items():
        assert kind == expected[name], (name, rec["reason"])
        if kind == "done":
            assert_printed_exactly(folder)
        else:
            reason = (folder / f"{folder.name}.error.txt").read_text()
            assert reason.count("\n") == 1 and reason.startswith(name)
        if names.index(name) % 3 == 0 and kind == "done":
            assert rec["printer"] == "p2"
    printed_by = {rec["printer"] for kind, rec, _ in by_file.values() if kind == "done"}
    assert printed_by == {"p1", "p2"}             # the shared inbox fed both
    assert list(d.inbox.glob("*.*")) == [] and list((d.inbox / "p2").iterdir()) == []


def test_duplicates_are_refused_unless_configured(tmp_path, daemons):
    d = daemons(tmp_path, config(printers="printers: []\n")).start()
    shutil.copy(SAMPLE, d.inbox / "a.stl")
    d.wait_outcomes(1, 60)
    shutil.copy(SAMPLE, d.inbox / "b.stl")
    d.wait_outcomes(2, 60)
    assert d.stop() == 0
    found = outcomes(tmp_path)
    assert set(found) == {"done/a", "failed/b"}
    assert "same content as job 1" in (found["failed/b"] / "b.error.txt").read_text()
    assert (found["done/a"] / "a.gcode").stat().st_size > 0 and record(found["done/a"])["print"] is None
    d.config.write_text(d.config.read_text().replace(
        "daemon:\n", "daemon:\n  reprocess_duplicates: true\n"))
    d.start()
    shutil.copy(SAMPLE, d.inbox / "c.stl")
    d.wait_outcomes(3, 60)
    assert d.stop() == 0
    assert "done/c" in outcomes(tmp_path)


def test_sigterm_with_on_sigterm_finish_lets_the_print_end(tmp_path, daemons):
    d = daemons(tmp_path, config("  on_sigterm: finish\n", time_scale=0.05)).start()
    # 60 moves of 10 mm at 10 mm/s: 60 simulated seconds, 3 s at time scale 0.05
    (d.inbox / "slow.gcode").write_text("G28\nG90\n" + "".join(
        f"G1 X{10 + 10 * (i % 2)} Y{10 + i} F600\n" for i in range(60)))
    d.wait_for(lambda: any(p["state"] == "printing" for p in d.status()["printers"]), 30,
               "the print to start")
    d.proc.send_signal(signal.SIGTERM)
    time.sleep(0.3)
    (d.inbox / "late.gcode").write_text("G28\n")      # after SIGTERM: not taken
    assert d.proc.wait(60) == 0
    d.log.close()
    found = outcomes(tmp_path)
    assert list(found) == ["done/slow"]
    assert_printed_exactly(found["done/slow"])
    assert (d.inbox / "late.gcode").exists()
