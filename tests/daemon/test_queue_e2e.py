"""End to end (issue 15): the bed-clear gate, the queue from the command line,
sidecars, folder profiles, copies and on_event, on the real daemon with the
virtual printer configured to act like a real one (``auto_start: false``).
"""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
import subprocess
import time

import pytest

from test_daemon_e2e import FAST, SAMPLE, _slicerd, config, daemons, outcomes, record  # noqa: F401

GATED = ("printers:\n  - name: vp\n    port: virtual\n    virtual_time_scale: 0\n"
         "    auto_start: false\n")


def cli(d, *args, check=True) -> subprocess.CompletedProcess:
    done = subprocess.run(_slicerd() + [*args, "--config", str(d.config)], cwd=d.root,
                          capture_output=True, text=True, timeout=60)
    if check:
        assert done.returncode == 0, (args, done.stdout, done.stderr)
    return done


def boxes(folder, *sizes):
    import trimesh

    for name, size in sizes:
        trimesh.creation.box(size).export(folder / f"{name}.stl")


def printer(d) -> dict:
    return d.status()["printers"][0]


def job_by_file(d, name) -> dict:
    return next(j for j in d.jobs() if j["file"] == name)


def printed_order(root) -> list[str]:
    """Files in the order their prints started (from the job records)."""
    starts = []
    for folder in outcomes(root).values():
        rec = record(folder)
        at = [e["at"] for e in rec["events"] if e["state"] == "printing"]
        if at:
            starts.append((at[-1], rec["file"]))
    return [f for _, f in sorted(starts)]


@pytest.mark.long
def test_gate_survives_a_kill_queue_move_ready_retry_history_and_on_event(tmp_path, daemons):
    events = tmp_path / "events.txt"
    on_event = (f"  on_event: 'printf \"%s|%s|%s|%s\\\\n\" \"$SLICERD_STATE\" \"$SLICERD_JOB_ID\" "
                f"\"$SLICERD_FILE\" \"$SLICERD_PROGRESS_PERCENT\" >> {events}'\n"
                f"  progress_percent: 50\n")
    d = daemons(tmp_path, config(on_event, printers=GATED)).start()
    assert printer(d)["auto_start"] is False
    staging = tmp_path / "staging"
    staging.mkdir()
    boxes(staging, ("a", (10, 10, 10)), ("b", (12, 10, 8)), ("c", (8, 8, 14)))
    shutil.move(staging / "a.stl", d.inbox / "a.stl")
    d.wait_outcomes(1, 90)
    for name in ("b", "c"):
        shutil.move(staging / f"{name}.stl", d.inbox / f"{name}.stl")
    # the first printed; the printer now waits, the others are sliced and wait ready
    d.wait_for(lambda: {j["file"]: j["state"] for j in d.status()["queue"]}
               == {"b.stl": "ready", "c.stl": "ready"}, 90, "b and c to be ready")
    assert printer(d)["state"] == "waiting for bed clear"
    time.sleep(1.5)
    assert list(outcomes(tmp_path)) == ["done/a"]
    text = cli(d, "status").stdout
    assert "printer vp (virtual): waiting for bed clear" in text

    # killed and started again: still waiting, nothing printed
    d.kill9()
    d.start()
    assert printer(d)["state"] == "waiting for bed clear"
    time.sleep(1.5)
    assert list(outcomes(tmp_path)) == ["done/a"]

    # the queue, reordered: c goes first
    rows = json.loads(cli(d, "queue", "--json").stdout)["queue"]
    assert [(r["position"], r["file"], r["state"], r["printer"]) for r in rows] == [
        (1, "b.stl", "ready", "vp"), (2, "c.stl", "ready", "vp")]
    # an instant printer (virtual_time_scale: 0): ETAs at its scale are 0 (the sums of the
    # estimates at a scale: test_queue_units, test_http_face)
    assert [r["eta_s"] for r in rows] == [0.0, 0.0]
    c_id = job_by_file(d, "c.stl")["id"]
    moved = cli(d, "queue", "move", str(c_id), "1")
    assert "position 1" in moved.stdout
    rows = json.loads(cli(d, "queue", "--json").stdout)["queue"]
    assert [r["file"] for r in rows] == ["c.stl", "b.stl"]
    listing = cli(d, "queue").stdout
    assert "c.stl" in listing and "printer waits for bed clear" in listing
    bad = cli(d, "queue", "move", "999", "1", check=False)
    assert bad.returncode == 1 and bad.stderr.strip() == "slicerd: no job 999"

    # ready: c prints, then the printer waits again
    assert "bed clear" in cli(d, "ready").stdout
    d.wait_outcomes(2, 60)
    assert "done/c" in outcomes(tmp_path)
    d.wait_for(lambda: printer(d)["state"] == "waiting for bed clear", 20, "the gate again")
    time.sleep(1.0)
    assert len(outcomes(tmp_path)) == 2
    # b is cancelled while it waits, then retried from its own file: a new job that prints
    b_id = job_by_file(d, "b.stl")["id"]
    assert d.control("cancel", b_id)["ok"]
    d.wait_outcomes(3, 20)
    retried = json.loads(cli(d, "retry", str(b_id), "--json").stdout)
    assert retried["ok"] and retried["job"] > b_id
    again = cli(d, "retry", str(c_id), check=False)
    assert again.returncode == 1 and "is done" in again.stderr
    d.wait_for(lambda: job_by_file(d, "b.stl")["state"] == "ready"
               and job_by_file(d, "b.stl")["id"] == retried["job"], 60, "the retry to be ready")
    assert "printer vp" in cli(d, "ready", "vp").stdout
    d.wait_outcomes(4, 60)
    d.wait_for(lambda: printer(d)["state"] == "waiting for bed clear", 20, "the gate again")
    assert "bed clear" in cli(d, "ready").stdout
    assert "was not waiting" in cli(d, "ready", "vp").stdout
    assert "no printer is waiting" in cli(d, "ready").stdout
    unknown = cli(d, "ready", "mk3", check=False)
    assert unknown.returncode == 1 and "no printer 'mk3'; printers: vp" in unknown.stderr
    assert d.stop() == 0

    assert printed_order(tmp_path) == ["a.stl", "c.stl", "b.stl"]
    found = outcomes(tmp_path)
    assert {k.split("/")[0] for k in found} == {"done", "failed"}
    retry_rec = next(record(f) for f in found.values()
                     if record(f)["job"] == retried["job"])
    assert retry_rec["state"] == "done" and retry_rec["retry_of"] == b_id

    # history, as CSV, parsed back (the daemon is stopped: read from the job store)
    history = list(csv.DictReader(io.StringIO(cli(d, "history", "--csv").stdout)))
    assert [(h["file"], h["state"]) for h in history] == [
        ("a.stl", "done"), ("b.stl", "cancelled"), ("c.stl", "done"), ("b.stl", "done")]
    for h in history:
        if h["state"] == "done":
            assert float(h["print_seconds"]) >= 0 and float(h["estimated_seconds"]) > 0
            assert 0.56 <= float(h["layer_height_mm"]) <= 0.6
            assert float(h["filament_g"]) > 0 and len(h["direction"].split(",")) == 3
            assert h["printer"] == "vp" and h["started"] <= h["ended"]
    assert "cancelled before printing" in history[1]["reason"]
    assert json.loads(cli(d, "history", "--json", "--since", "2000-01-01").stdout)[0]["file"] \
        == "a.stl"
    assert cli(d, "history", "--since", "2999-01-01").stdout.startswith("history: no finished")
    bad = cli(d, "history", "--since", "yesterday", check=False)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "--since" in bad.stderr

    # on_event: every event, in the order it happened
    lines = [line.split("|") for line in events.read_text().splitlines()]
    by_job: dict[str, list[str]] = {}
    for state, job, file, percent in lines:
        by_job.setdefault(file + "#" + job, []).append(state if state != "progress"
                                                       else f"progress {percent}")
    assert by_job["a.stl#1"] == ["queued", "printing", "progress 50.0", "done",
                                 "waiting for bed clear"]
    assert by_job[f"c.stl#{c_id}"] == ["queued", "printing", "progress 50.0", "done",
                                       "waiting for bed clear"]
    assert by_job[f"b.stl#{b_id}"] == ["queued", "cancelled"]
    assert by_job[f"b.stl#{retried['job']}"][0] == "queued"
    assert by_job[f"b.stl#{retried['job']}"][-2:] == ["done", "waiting for bed clear"]


def test_sidecars_copies_and_folder_profiles(tmp_path, daemons):
    # wide enough extrusions for the paper profile's thickest layers (1.9 mm)
    wide = FAST.replace("toolpaths:\n", "toolpaths:\n  extrusion_width_factor: 3\n"
                                        "  first_layer_width_factor: 3\n")
    d = daemons(tmp_path, config("  reprocess_duplicates: true\n", profile=wide)).start()
    # copies: 3 -> three prints of one slicing
    staging = tmp_path / "staging"
    staging.mkdir()
    boxes(staging, ("three", (10, 10, 6)))
    (staging / "three.yaml").write_text("copies: 3\norientation: keep\n"
                                        "toolpaths.infill_percent: 10\n")
    shutil.move(staging / "three.yaml", d.inbox / "three.yaml")
    shutil.move(staging / "three.stl", d.inbox / "three.stl")
    # a bad key: failed, one line naming it
    shutil.copy(SAMPLE, d.inbox / "wrong.stl")
    (d.inbox / "wrong.yaml").write_text("copies: 2\ncolour: red\n")
    # a bad value of a --set key
    shutil.copy(SAMPLE, d.inbox / "hot.stl")
    (d.inbox / "hot.yml").write_text("gcode:\n  nozzle_temp_c: 900\n")
    # the paper profile, by folder
    (d.inbox / "vp" / "paper").mkdir()
    shutil.copy(SAMPLE, d.inbox / "vp" / "paper" / "cube.stl")
    d.wait_outcomes(6, 150)
    assert d.stop() == 0

    found = outcomes(tmp_path)
    threes = sorted(k for k in found if k.startswith("done/three"))
    assert threes == ["done/three", "done/three-copy2", "done/three-copy3"], sorted(found)
    recs = [record(found[k]) for k in threes]
    assert sorted(r["copy"] for r in recs) == ["1/3", "2/3", "3/3"]
    assert all(r["print"]["state"] == "done" for r in recs)
    first = next(r for r in recs if r["copy"] == "1/3")
    assert first["attempts"] == 1 and all(r["attempts"] == 0 for r in recs if r is not first)
    assert all(r["direction"] == [0.0, 0.0, 1.0] for r in recs)   # orientation: keep
    assert all(r["slicing"]["infill_percent"] == 10 for r in recs)
    gcodes = {(found[k] / f"{found[k].name}.gcode").read_bytes() for k in threes}
    assert len(gcodes) == 1                                       # sliced once
    assert all((found[k] / "three.yaml").exists() and (found[k] / "three.stl").exists()
               for k in threes)

    wrong = (found["failed/wrong"] / "wrong.error.txt").read_text()
    assert wrong.count("\n") == 1 and wrong.startswith("wrong.yaml: unknown key 'colour'")
    assert (found["failed/wrong"] / "wrong.yaml").exists()
    hot = (found["failed/hot"] / "hot.error.txt").read_text()
    assert hot.count("\n") == 1 and hot.startswith("hot.yml: gcode.nozzle_temp_c = 900")

    cube = record(found["done/cube"])
    assert cube["profile"] == "paper" and cube["state"] == "done"
    # the paper profile: h in [0.07, 1.9] with no Z snapping, GSO 200 x 20
    assert cube["layer_height_mm"] > 0.6                     # above the printer's own range
    assert cube["slicing"]["seconds"]["optimize"] > 0


def test_a_sidecars_printer_pins_its_job_as_a_printer_folder_does(tmp_path, daemons):
    """Issue 31: ``printer:`` in a sidecar pins the job to that printer, as dropping it
    in the printer's folder does; a printer that is not there, or another than the
    folder's, fails the job in one line naming the sidecar and the key."""
    printers = ("printers:\n"
                "  - name: p1\n    port: virtual\n    virtual_time_scale: 0\n"
                "  - name: p2\n    port: virtual\n    virtual_time_scale: 0\n")
    d = daemons(tmp_path, config(printers=printers)).start()
    staging = tmp_path / "staging"
    staging.mkdir()
    for i in range(6):                  # all for p2, though p1 is idle
        (staging / f"pin{i}.gcode").write_text(f"G28\nG1 X{10 + i} Y10 F3000\nG1 X{20 + i} Y10 E1\n")
        (staging / f"pin{i}.yaml").write_text("printer: p2\npriority: 1\n")
    (staging / "nowhere.gcode").write_text("G28\nG1 X5 Y5 F3000\n")
    (staging / "nowhere.yaml").write_text("printer: mk3\n")
    for path in sorted(staging.glob("*.yaml")) + sorted(staging.glob("*.gcode")):
        os.rename(path, d.inbox / path.name)
    (d.inbox / "p1" / "other.gcode").write_text("G28\nG1 X7 Y7 F3000\n")
    (d.inbox / "p1" / "other.yaml").write_text("printer: p2\n")
    d.wait_outcomes(8, 120)
    assert d.stop() == 0
    found = outcomes(tmp_path)
    for i in range(6):
        rec = record(found[f"done/pin{i}"])
        assert rec["printer"] == "p2" and rec["print"]["state"] == "done"
    nowhere = (found["failed/nowhere"] / "nowhere.error.txt").read_text()
    assert nowhere == "nowhere.yaml: printer = 'mk3': no such printer (printers: p1, p2)\n"
    other = (found["failed/other"] / "other.error.txt").read_text()
    assert other == "other.yaml: printer = 'p2': the file is in the folder of printer 'p1'\n"


def test_a_printer_that_ejects_its_parts_starts_the_next_job_itself(tmp_path, daemons):
    ejecting = ("printers:\n  - name: vp\n    port: virtual\n    virtual_time_scale: 0.05\n"
                "    auto_start: true\n"
                "    eject_gcode: \"G91\\nG1 Z{print_height_mm} F600\\nG90\\n"
                "G1 X{bed_x_mm} Y{bed_y_mm} F{travel_speed_mm_min}\\nM84\"\n")
    d = daemons(tmp_path, config(printers=ejecting)).start()
    (d.inbox / "one.gcode").write_text("G28\nG1 X10 Y10 F3000\nG1 X20 Y10 E1\n")
    (d.inbox / "two.gcode").write_text("G28\nG1 X30 Y30 F3000\nG1 X40 Y30 E1\n")
    d.wait_outcomes(2, 60)                 # both printed, no `slicerd ready` between them
    d.wait_for(lambda: printer(d)["state"] == "idle", 20, "the printer to be idle")
    ejected = [line.split(" ", 1)[1] for line in
               (tmp_path / "work" / "eject-vp.log").read_text().splitlines()
               if line.startswith("N") and not line.startswith("N0 ")]
    assert ejected[0] == ejected[-1] == "M105"   # the host's barrier (N1) and end-of-job no-op
    ejected = ejected[1:-1]
    # a .gcode file has no known height: {print_height_mm} is the printer's max_z_mm
    assert ejected == ["G91", "G1 Z250.0 F600", "G90", "G1 X220.0 Y220.0 F9000.0", "M84"]
    # a print that did not end done is not ejected: the printer waits for a person
    (d.inbox / "slow.gcode").write_text("G28\nG90\n" + "".join(
        f"G1 X{10 + 10 * (i % 2)} Y{10 + i} F600\n" for i in range(60)))
    job = d.wait_for(lambda: printer(d)["job"], 30, "the slow print to start")
    assert d.control("cancel", job)["ok"]
    d.wait_for(lambda: printer(d)["state"] == "waiting for bed clear", 30, "the gate")
    (d.inbox / "three.gcode").write_text("G28\n")
    d.wait_for(lambda: any(j["file"] == "three.gcode" and j["state"] == "ready"
                           for j in d.status()["queue"]), 30, "three to wait ready")
    time.sleep(1.0)
    assert len(outcomes(tmp_path)) == 3
    cli(d, "ready")
    d.wait_outcomes(4, 30)
    assert d.stop() == 0
    assert record(outcomes(tmp_path)["done/three"])["print"]["state"] == "done"


def test_a_kill_during_a_gated_print_leaves_the_printer_waiting(tmp_path, daemons):
    slow = GATED.replace("virtual_time_scale: 0\n", "virtual_time_scale: 0.05\n")
    d = daemons(tmp_path, config(printers=slow)).start()
    staging = tmp_path / "staging"
    staging.mkdir()
    (staging / "slow.gcode").write_text("G28\nG90\n" + "".join(
        f"G1 X{10 + 10 * (i % 2)} Y{10 + i} F600\n" for i in range(60)))
    (staging / "slow.yaml").write_text("copies: 2\n")
    shutil.move(staging / "slow.yaml", d.inbox / "slow.yaml")
    shutil.move(staging / "slow.gcode", d.inbox / "slow.gcode")
    d.wait_for(lambda: (printer(d).get("progress") or {}).get("lines_done", 0) > 5, 60,
               "the first copy to be printing")
    d.kill9()
    d.start()
    d.wait_outcomes(1, 30)
    assert printer(d)["state"] == "waiting for bed clear"
    queue = d.status()["queue"]
    assert [(j["file"], j["state"], j["copy"]) for j in queue] == [("slow.gcode", "ready", "2/2")]
    time.sleep(1.0)
    assert d.status()["queue"][0]["state"] == "ready"
    cli(d, "ready", "vp")
    d.wait_outcomes(2, 60)
    assert d.stop() == 0
    found = outcomes(tmp_path)
    assert set(found) == {"failed/slow", "done/slow-copy2"}
    assert record(found["failed/slow"])["state"] == "interrupted"
    copy = record(found["done/slow-copy2"])
    assert copy["copy"] == "2/2" and copy["print"]["state"] == "done"
    assert (found["done/slow-copy2"] / "slow-copy2.gcode").read_text().startswith("G28\n")
