"""Issue 15 in parts: printer keys, sidecars, the queue and the gate in the job
store, the inbox's sidecars and profile folders, and the notifier."""

from __future__ import annotations

import csv
import io
import json
import logging
import os
import sqlite3
import threading
import time
from http.server import BaseHTTPRequestHandler, HTTPServer

import pytest

from daemon.config import ConfigError, Config, build_config, folder_profile_config, \
    folder_profiles, load_config
from daemon.job_store import JobState, JobStore, QueueError
from daemon.notify import Notifier, event_environment, Event
from daemon.settings import DaemonSettings
from daemon.sidecar import SidecarError, parse_sidecar
from daemon.watcher import Inbox, holder_profile


def one_line_error(exc_type, fn, *args):
    with pytest.raises(exc_type) as err:
        fn(*args)
    text = str(err.value)
    assert "\n" not in text
    return text


# -- printers: keys ------------------------------------------------------------------

def test_auto_start_defaults_to_true_only_for_virtual_printers():
    cfg = build_config({"printers": [{"name": "real", "port": "/dev/ttyACM0"},
                                     {"name": "sim", "port": "virtual"},
                                     {"name": "sim2", "port": "virtual", "auto_start": False},
                                     {"name": "real2", "port": "/dev/ttyUSB0",
                                      "auto_start": True}]})
    assert [p.auto_start for p in cfg.printers] == [False, True, False, True]
    assert Config().printer_entries()[0].auto_start is True          # serial.port: virtual
    real = build_config({"serial": {"port": "/dev/ttyACM0"}})
    assert real.printer_entries()[0].auto_start is False


def test_eject_gcode_profiles_and_urls_are_checked_once():
    msg = one_line_error(ConfigError, build_config, {"printers": [
        {"name": "p", "eject_gcode": "G1 Y{bed_depth}"}]})
    assert "eject_gcode: unknown variable {bed_depth}" in msg and "bed_y_mm" in msg
    msg = one_line_error(ConfigError, build_config, {"printers": [
        {"name": "p", "auto_start": "sometimes"}]})
    assert "printers[0].auto_start = 'sometimes': expected true or false" in msg
    msg = one_line_error(ConfigError, build_config, {"daemon": {"apprise_urls": [1, 2]}})
    assert "daemon.apprise_urls" in msg and "list of strings" in msg
    cfg = build_config({"daemon": {"apprise_urls": "json://localhost/"}})
    assert cfg.daemon.apprise_urls == ("json://localhost/",)
    msg = one_line_error(ConfigError, build_config, {"printers": [
        {"name": "p", "profiles": ["/etc/slicerd/fine draft.yaml"]}]})
    assert "printers.profiles" in msg and "'fine draft'" in msg


def test_folder_profiles_are_the_shipped_ones_and_the_printer_s_own(tmp_path):
    fine = tmp_path / "fine.yaml"
    fine.write_text("printer:\n  min_layer_height_mm: 0.1\n  max_layer_height_mm: 0.12\n"
                    "daemon:\n  stable_time_s: 99\n")
    cfg = build_config({"printers": [{"name": "p", "profiles": [str(fine)]}]})
    found = folder_profiles(cfg.printers[0])
    assert found["fine"] == fine and {"default", "paper"} <= set(found)
    merged = folder_profile_config(cfg, fine, ["printer.max_layer_height_mm=0.16"])
    assert merged.printer.min_layer_height_mm == 0.1
    assert merged.printer.max_layer_height_mm == 0.16          # --set wins
    assert merged.daemon == cfg.daemon                        # daemon: stays the daemon's
    paper = folder_profile_config(cfg, found["paper"])
    assert paper.printer.max_layer_height_mm == 1.9 and paper.optimizer.fit_build_volume is False


def test_default_yaml_lists_the_new_keys():
    cfg = load_config("default")
    assert cfg.daemon == DaemonSettings()


# -- sidecars ----------------------------------------------------------------------

def test_sidecar_keys_are_parsed_into_plain_options():
    base = Config()
    opts = parse_sidecar("copies: 3\npriority: 5\norientation: 0,0,2\nlayer_height_mm: 0.2\n"
                         "toolpaths.infill_percent: 40\ngcode:\n  nozzle_temp_c: 215\n",
                         "a.yaml", base)
    assert opts == {"copies": 3, "priority": 5, "orientation": [0.0, 0.0, 1.0],
                    "layer_height_mm": 0.2,
                    "set": {"toolpaths": {"infill_percent": 40}, "gcode": {"nozzle_temp_c": 215}}}
    assert json.loads(json.dumps(opts)) == opts
    assert parse_sidecar("", "e.yaml", base)["copies"] == 1
    assert parse_sidecar("orientation: keep", "k.yaml", base)["orientation"] == "keep"
    assert parse_sidecar("orientation: [1, 0, 0]", "v.yaml", base)["orientation"] == [1, 0, 0]


@pytest.mark.parametrize("text, expected", [
    ("colour: red", "a.yaml: unknown key 'colour'; a sidecar takes copies, priority"),
    ("copies: 0", "a.yaml: copies = 0: expected an integer from 1 to 100"),
    ("copies: two", "a.yaml: copies = 'two'"),
    ("priority: 1.5", "a.yaml: priority = 1.5: expected an integer"),
    ("orientation: sideways", "a.yaml: orientation = 'sideways': expected keep, optimize or"),
    ("orientation: 0,0,0", "a.yaml: orientation = '0,0,0': the zero vector"),
    ("layer_height_mm: 0.9", "a.yaml: layer_height_mm = 0.9: outside the printer's [0.08, 0.32]"),
    ("layer_height_mm: -1", "a.yaml: layer_height_mm = -1: expected a number of mm > 0"),
    ("toolpaths.infill_percent: 300",
     "a.yaml: toolpaths.infill_percent = 300: expected a number >= 0 <= 100"),
    ("toolpaths.infil: 3", "a.yaml: unknown key toolpaths.infil; toolpaths takes:"),
    ("serial.port: /dev/ttyS0", "a.yaml: serial.port: section 'serial' cannot be set per job"),
    ("daemon:\n  inbox: x", "a.yaml: unknown key 'daemon'"),
    ("[1, 2]", "a.yaml: expected a mapping of keys"),
    ("copies: [", "a.yaml: line 1: not valid YAML"),
])
def test_a_bad_sidecar_is_one_line_naming_the_key(text, expected):
    msg = one_line_error(SidecarError, parse_sidecar, text, "a.yaml", Config())
    assert msg.startswith(expected), msg


# -- the job store: queue order, move, the gate ------------------------------------------

def add(store, name, **kw):
    return store.add(name=name, source_name=f"{name}.stl", kind="model",
                     work_path=f"/w/{name}.stl", sha256=name, size_bytes=1, **kw)


def order(store):
    return [j.name for j in store.queue()]


def test_priority_places_a_job_and_move_reorders_the_waiting_ones(tmp_path):
    store = JobStore(tmp_path / "j.db")
    a, b, c = add(store, "a"), add(store, "b"), add(store, "c")
    add(store, "urgent", priority=10)
    add(store, "soon", priority=10)
    add(store, "later", priority=-1)
    assert order(store) == ["urgent", "soon", "a", "b", "c", "later"]
    assert store.move(c.id, 1) == 1
    assert order(store) == ["c", "urgent", "soon", "a", "b", "later"]
    assert store.move(c.id, 99) == 6                    # past the end: last
    assert order(store) == ["urgent", "soon", "a", "b", "later", "c"]
    store.transition(a.id, JobState.OPTIMIZING)
    store.transition(a.id, JobState.SLICING)
    store.transition(a.id, JobState.READY)
    store.transition(a.id, JobState.PRINTING)
    assert "a" not in order(store)
    assert one_line_error(QueueError, store.move, a.id, 1).startswith(
        f"job {a.id} is printing; only jobs not yet printing")
    assert one_line_error(QueueError, store.move, b.id, 0).startswith("position 0")
    assert one_line_error(QueueError, store.move, 999, 1) == "no job 999"
    add(store, "new")           # before the first waiting job of a lower priority
    assert order(store) == ["urgent", "soon", "b", "new", "later", "c"]
    assert any("moved to queue position 6" == note for _, _, note in store.events(c.id))


def test_queue_etas_add_each_jobs_estimate_at_its_printers_time_scale(tmp_path):
    from daemon.queueing import queue_rows

    store = JobStore(tmp_path / "j.db")
    printing, first, second = add(store, "p"), add(store, "f"), add(store, "s")
    for job, estimate_s in ((printing, 900.0), (first, 880.0), (second, 100.0)):
        for state in (JobState.OPTIMIZING, JobState.SLICING, JobState.READY):
            store.transition(job.id, state, printer="vp",
                             result_json=json.dumps({"estimated_time_s": estimate_s}))
    store.transition(printing.id, JobState.PRINTING)
    live = {"name": "vp", "progress": {"eta_s": 5.0}}
    etas = {row["id"]: row["eta_s"] for row in queue_rows(store, [dict(live, time_scale=0.02)])}
    assert etas == {printing.id: 5.0, first.id: pytest.approx(5.0 + 17.6),
                    second.id: pytest.approx(5.0 + 17.6 + 2.0)}
    etas = {row["id"]: row["eta_s"] for row in queue_rows(store, [live])}     # a real port
    assert etas[second.id] == pytest.approx(5.0 + 880.0 + 100.0)


def test_the_gate_survives_reopening_the_store(tmp_path):
    store = JobStore(tmp_path / "j.db")
    store.set_bed_waiting("mk3", 7, "job 7 cube.stl printed on it")
    store.close()
    store = JobStore(tmp_path / "j.db")
    assert store.beds_waiting()["mk3"]["job"] == 7
    assert store.clear_bed("mk3") is True and store.clear_bed("mk3") is False
    assert store.beds_waiting() == {}


def test_an_older_store_gains_the_new_columns(tmp_path):
    db = sqlite3.connect(tmp_path / "old.db")
    db.executescript(
        "CREATE TABLE jobs (id INTEGER PRIMARY KEY AUTOINCREMENT, name TEXT NOT NULL, "
        "source_name TEXT NOT NULL, kind TEXT NOT NULL, inbox_printer TEXT, printer TEXT, "
        "work_path TEXT NOT NULL, sha256 TEXT NOT NULL, size_bytes INTEGER NOT NULL, "
        "state TEXT NOT NULL, reason TEXT, outcome_path TEXT, gcode_path TEXT, "
        "attempts INTEGER NOT NULL DEFAULT 0, result_json TEXT, print_json TEXT, "
        "created_at REAL NOT NULL, updated_at REAL NOT NULL, finished_at REAL);"
        "INSERT INTO jobs (name, source_name, kind, work_path, sha256, size_bytes, state, "
        "created_at, updated_at) VALUES ('old', 'old.stl', 'model', '/w', 'x', 1, 'queued', 1, 1);")
    db.commit()
    db.close()
    readonly = JobStore(tmp_path / "old.db", readonly=True)      # slicerd status, offline
    assert readonly.get(1).priority == 0 and readonly.beds_waiting() == {}
    readonly.close()
    store = JobStore(tmp_path / "old.db")
    add(store, "new", priority=1)
    assert order(store) == ["new", "old"]


# -- the inbox: sidecars and profile folders -----------------------------------------

def test_a_sidecar_goes_with_its_model_and_waits_alone(tmp_path):
    inbox = Inbox(tmp_path / "inbox", tmp_path / "claimed", ["p"], 0.0,
                  profiles={"p": ["paper"]})
    inbox.prepare()
    root = tmp_path / "inbox"
    (root / "cube.stl").write_bytes(b"x")
    (root / "cube.yaml").write_text("copies: 2\n")
    (root / "lonely.yaml").write_text("copies: 2\n")
    (root / "p" / "paper").mkdir()
    (root / "p" / "paper" / "part.stl").write_bytes(b"y")
    (root / "p" / "nothing").mkdir()
    (root / "p" / "nothing" / "skip.stl").write_bytes(b"z")
    ready, _ = inbox.ready()
    assert sorted(c.path.name for c in ready) == ["cube.stl", "part.stl"]
    claimed = {c.source_name: c for c in (inbox.claim(cand) for cand in ready)}
    cube = claimed["cube.stl"]
    assert cube.sidecar == cube.work_path.parent / "cube.yaml" and cube.sidecar.exists()
    part = claimed["part.stl"]
    assert part.printer == "p" and part.profile == "paper" and part.sidecar is None
    assert holder_profile(part.work_path.parent.name) == "paper"
    assert sorted(p.name for p in root.iterdir()) == ["lonely.yaml", "p"]
    assert (root / "p" / "nothing" / "skip.stl").exists()


def test_a_model_waits_while_its_sidecar_is_still_changing(tmp_path):
    inbox = Inbox(tmp_path / "inbox", tmp_path / "claimed", [], 0.5)
    inbox.prepare()
    root = tmp_path / "inbox"
    (root / "cube.stl").write_bytes(b"x")
    inbox.ready()
    time.sleep(0.6)
    (root / "cube.yml").write_text("copies: 2\n")           # arrives later
    assert inbox.ready()[0] == []
    time.sleep(0.6)
    (ready,) = inbox.ready()[0]
    assert inbox.claim(ready).sidecar.name == "cube.yml"


# -- notifications ---------------------------------------------------------------------

def test_event_environment_names_the_job():
    env = event_environment(Event("done", {"job_id": 4, "file": "a.stl", "printer": "vp",
                                           "reason": None, "progress_percent": 50.0}))
    assert env == {"SLICERD_STATE": "done", "SLICERD_JOB_ID": "4", "SLICERD_FILE": "a.stl",
                   "SLICERD_PRINTER": "vp", "SLICERD_REASON": "", "SLICERD_PROGRESS_PERCENT": "50.0"}


def test_on_event_runs_in_order_and_a_failing_or_hanging_command_is_only_logged(tmp_path,
                                                                               caplog):
    out = tmp_path / "events.txt"
    command = (f'echo "$SLICERD_STATE $SLICERD_JOB_ID" >> {out}; '
               f'[ "$SLICERD_STATE" = failed ] && exit 3; '
               f'[ "$SLICERD_STATE" = printing ] && sleep 30; true')
    notifier = Notifier(DaemonSettings(on_event=command, on_event_timeout_s=0.5))
    notifier.start()
    caplog.set_level(logging.WARNING, "slicerd.notify")
    started = time.monotonic()
    for kind in ("queued", "printing", "failed", "done"):
        notifier.emit(kind, job_id=1, file="a.stl")
    assert time.monotonic() - started < 0.2                  # emit never waits
    notifier.close(10)
    assert out.read_text().split("\n")[:-1] == ["queued 1", "printing 1", "failed 1", "done 1"]
    text = caplog.text
    assert "printing event for job 1: killed after 0.5 s" in text
    assert "failed event for job 1: exit status 3" in text


def test_a_command_that_cannot_start_is_logged(tmp_path, caplog):
    notifier = Notifier(DaemonSettings(on_event="/nonexistent/hook"))
    notifier.start()
    caplog.set_level(logging.WARNING, "slicerd.notify")
    notifier.emit("done", job_id=2)
    notifier.close(10)
    assert "done event for job 2: exit status 127" in caplog.text


def test_apprise_urls_post_each_event_to_a_local_json_endpoint():
    import apprise  # noqa: F401 (in the test extra: the notifier really posts)
    received = []

    class Handler(BaseHTTPRequestHandler):
        def do_POST(self):
            body = self.rfile.read(int(self.headers["Content-Length"]))
            received.append(json.loads(body))
            self.send_response(200)
            self.end_headers()

        def log_message(self, *args):
            pass

    server = HTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        url = f"json://127.0.0.1:{server.server_address[1]}/"
        notifier = Notifier(DaemonSettings(apprise_urls=(url,)))
        notifier.start()
        notifier.emit("done", job_id=3, file="cube.stl", printer="vp")
        notifier.emit("waiting for bed clear", job_id=3, file="cube.stl", printer="vp")
        notifier.close(20)
    finally:
        server.shutdown()
    assert [r["title"] for r in received] == ["slicerd: cube.stl done on vp",
                                              "slicerd: vp is waiting for bed clear (after "
                                              "cube.stl)"]


def test_apprise_urls_without_the_library_warn_once(caplog, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_apprise(name, *args, **kwargs):
        if name == "apprise":
            raise ImportError(name)
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_apprise)
    caplog.set_level(logging.WARNING, "slicerd.notify")
    notifier = Notifier(DaemonSettings(apprise_urls=("json://localhost/",)))
    notifier.start()
    assert not notifier.enabled
    notifier.emit("done", job_id=1)
    notifier.close()
    assert "apprise library is not installed" in caplog.text
    assert os.environ.get("SLICERD_STATE") is None


# -- a sidecar's orientation, in the pipeline --------------------------------------------

@pytest.mark.parametrize("orientation, height_mm", [("keep", 30.0), ([1.0, 0.0, 0.0], 10.0),
                                                    ([0.0, -1.0, 0.0], 20.0)])
def test_orientation_keep_or_a_direction_stands_the_box_on_that_axis(tmp_path, orientation,
                                                                     height_mm):
    import trimesh

    from daemon.worker import WorkRequest, run_model

    trimesh.creation.box((10, 20, 30)).export(tmp_path / "box.stl")
    request = WorkRequest(job_id=1, kind="model", input_path=str(tmp_path / "box.stl"),
                          display_name="box.stl", gcode_path=str(tmp_path / "box.gcode"),
                          config=build_config({"toolpaths": {"infill_percent": 0}}),
                          orientation=orientation, layer_height_mm=0.2)
    result = run_model(request, lambda stage: None)
    assert result["height_mm"] == pytest.approx(height_mm, abs=1e-6)
    assert result["layer_height_mm"] == 0.2
    assert result["direction"] == pytest.approx([0, 0, 1] if orientation == "keep"
                                                else orientation)
    assert (tmp_path / "box.gcode").stat().st_size > 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["box.gcode", "box.stl"]


def test_a_sidecar_that_is_a_symbolic_link_is_refused_unread(tmp_path):
    from daemon.sidecar import read_sidecar

    secret = tmp_path / "secret.yaml"
    secret.write_text("copies: 2\n")
    os.symlink(secret, tmp_path / "a.yaml")
    msg = one_line_error(SidecarError, read_sidecar, tmp_path / "a.yaml", "a.yaml", Config())
    assert msg.startswith("a.yaml: symbolic link refused")
    (tmp_path / "big.yaml").write_text("# " + "x" * 70000)
    assert "larger than 64 KB" in one_line_error(SidecarError, read_sidecar,
                                                  tmp_path / "big.yaml", "big.yaml", Config())


# -- the command line with no daemon running: the job store itself ---------------------------

def test_queue_move_retry_and_history_work_on_the_store_when_no_daemon_runs(tmp_path, capsys):
    from daemon.cli import main

    work = tmp_path / "work"
    cfg = tmp_path / "slicerd.yaml"
    cfg.write_text(f"daemon:\n  work_dir: {work}\n  inbox: {tmp_path / 'inbox'}\n")
    store = JobStore(work / "slicerd.db")
    a, b = add(store, "a"), add(store, "b")
    outcome = tmp_path / "failed" / "c"
    outcome.mkdir(parents=True)
    (outcome / "c.stl").write_bytes(b"solid c\nendsolid c\n")
    c = add(store, "c", state=JobState.FAILED, reason="c.stl: broken")
    store.update(c.id, outcome_path=str(outcome))
    store.close()

    assert main(["queue", "move", str(b.id), "1", "--config", str(cfg)]) == 0
    assert "now at queue position 1" in capsys.readouterr().out
    assert main(["queue", "--json", "--config", str(cfg)]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert listed["running"] is False
    assert [(r["position"], r["file"]) for r in listed["queue"]] == [(1, "b.stl"), (2, "a.stl")]
    assert main(["retry", str(a.id), "--config", str(cfg)]) == 1
    assert "is queued; only failed, cancelled or interrupted" in capsys.readouterr().err
    assert main(["retry", str(c.id), "--json", "--config", str(cfg)]) == 0
    reply = json.loads(capsys.readouterr().out)
    store = JobStore(work / "slicerd.db")
    new = store.get(reply["job"])
    assert new.state == JobState.QUEUED and new.retry_of == c.id
    assert open(new.work_path, "rb").read() == b"solid c\nendsolid c\n"
    assert new.work_path.startswith(str(work / "claimed" / "_shared"))
    store.close()
    assert main(["history", "--csv", "--config", str(cfg)]) == 0
    rows = list(csv.DictReader(io.StringIO(capsys.readouterr().out)))
    assert [(r["file"], r["state"], r["reason"]) for r in rows] == [("c.stl", "failed",
                                                                     "c.stl: broken")]
    assert main(["ready", "--config", str(cfg)]) == 1
    assert "no slicerd is running" in capsys.readouterr().err
