"""Issue 33 end to end: nothing a dropped file can do loses a model, wedges the
daemon, injects G-code or reads outside the inbox.

Each test runs the real daemon (``slicerd run`` as a process) on real folders
with the virtual printer on a pty, drops what a careless or hostile user
would, and checks what a user would see: one outcome per file in ``done/`` or
``failed/`` with a one-line reason, the G-code and the printer's record of
what it ran. Each ends with :func:`still_whole`: the daemon answers
``status``, stops and starts again cleanly, nothing is left in ``claimed/``
and no file has left its folders.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import asyncio

import aiohttp

from test_daemon_e2e import (MODELS, SAMPLE, _slicerd, config, daemons,  # noqa: F401 (fixture)
                             outcomes, record)
from test_http_units import png_bytes
from daemon.job_store import JobStore
from gcode.thumbnail_format import thumbnail_block

HTTP = '  http_listen: "127.0.0.1:0"\n'

# a YAML alias bomb of 9 levels (about 380 bytes): each level 9 times the one below
BOMB = ('a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]\n'
        + "".join(f"{n}: &{n} [{','.join(['*' + p] * 9)}]\n"
                  for p, n in zip("abcdefgh", "bcdefghi"))
        + "copies: *i\n")
DEEP = "[" * 15000 + "]" * 15000                        # 30 KB of nesting
GCODE = "G28\nG90\nG1 Z5 F600\nG1 X50 Y50 F3000\nG1 X60 Y50 E1\nM84\n"


# -- what every test ends with ---------------------------------------------------------

def files_under(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if not p.is_dir() or p.is_symlink()]


def still_whole(d, *, expect_outcomes: int | None = None) -> None:
    """The daemon answers status, stops with 0, starts and answers again, stops
    with 0; ``claimed/`` holds no file; every file is in the inbox, an outcome
    folder, the work folder's store and logs, or the test's own ``outside/``;
    no outcome holds a link; nothing went to a traceback."""
    assert d.status() is not None
    assert d.stop() == 0
    d.start()
    assert d.status() is not None
    assert d.stop() == 0
    root = d.root
    assert files_under(root / "work" / "claimed") == []
    assert not list((root / "work" / "jobs").iterdir())
    allowed = {"inbox", "done", "failed", "work", "outside", "staging"}
    strays = [p for p in root.iterdir() if p.name not in allowed and p.suffix not in (".log",
                                                                                      ".yaml")]
    assert strays == []
    for kind in ("done", "failed"):
        if (root / kind).is_dir():
            assert [p for p in (root / kind).rglob("*") if p.is_symlink()] == []
    if expect_outcomes is not None:
        assert len(outcomes(root)) == expect_outcomes, sorted(outcomes(root))
    assert "Traceback" not in d.logs(), d.logs()[-4000:]


def folders(root: Path) -> dict[str, Path]:
    """``'done/NAME-3'`` -> folder for every outcome folder, named after its
    job or not (a taken NAME gets ``NAME-<job id>``; its files keep NAME)."""
    return {f"{kind}/{f.name}": f for kind in ("done", "failed") if (root / kind).is_dir()
            for f in (root / kind).iterdir() if list(f.glob("*.json"))}


def json_of(folder: Path) -> dict:
    return json.loads(next(folder.glob("*.json")).read_text())


def error_line(folder: Path) -> str:
    text = next(folder.glob("*.error.txt")).read_text()
    assert text.endswith("\n") and text.count("\n") == 1, text
    return text[:-1]


def http_url(d) -> str:
    url_file = d.root / "work" / "http-url"
    d.wait_for(url_file.is_file, 30, "the HTTP face to listen")
    return url_file.read_text().strip()


def http_get(d, path: str) -> tuple[int, bytes]:
    """A GET without the API key (loopback reads need none)."""
    try:
        with urllib.request.urlopen(http_url(d) + path, timeout=30) as reply:
            return reply.status, reply.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read()


def all_jobs(d) -> list:
    """Every job in the daemon's store (read-only, beside the running daemon)."""
    store = JobStore(d.root / "work" / "slicerd.db", readonly=True)
    try:
        return store.list()
    finally:
        store.close()


def job_of(d, file: str) -> dict:
    return next(j for j in d.jobs() if j["file"] == file)


# -- 1, 3: a bad sidecar fails its job; its text is never multiplied into a message -----

def test_a_bad_sidecar_fails_its_own_job_in_one_short_line(tmp_path, daemons):
    d = daemons(tmp_path, config(HTTP)).start()
    sidecars = {"date": "copies: 2001-02-30\n", "deep": DEEP,
                "digits": "priority: " + "9" * 5000 + "\n", "bomb": BOMB,
                "huge-list": "orientation: [" + ", ".join(["1e999"] * 3000) + "]\n"}
    assert len(BOMB) < 400
    for name, text in sidecars.items():
        (d.inbox / f"{name}.yaml").write_text(text)
        shutil.copy(SAMPLE, d.inbox / f"{name}.stl")
    d.wait_outcomes(len(sidecars), 60)
    found = outcomes(tmp_path)
    assert set(found) == {f"failed/{name}" for name in sidecars}
    for name in sidecars:
        folder = found[f"failed/{name}"]
        reason = error_line(folder)
        assert reason.startswith(f"{name}.yaml: ") and len(reason) < 200, reason
        # nothing lost: the model and its sidecar are in the outcome, as dropped
        assert (folder / f"{name}.stl").read_bytes() == SAMPLE.read_bytes()
        assert (folder / f"{name}.yaml").read_text() == sidecars[name]
        assert (folder / f"{name}.json").stat().st_size < 10_000
    assert "day is out of range" in error_line(found["failed/date"])
    assert "nested deeper than" in error_line(found["failed/deep"])
    assert "more than 4300 digits" in error_line(found["failed/digits"])
    assert "aliases are expanded" in error_line(found["failed/bomb"])
    # what status and the HTTP face say of it stays small
    assert len(json.dumps(d.status())) < 20_000
    status, body = http_get(d, "/api/slicerd/status")
    assert status == 200 and len(body) < 20_000
    still_whole(d, expect_outcomes=len(sidecars))


# -- 1 (done when): the start-up recovery takes every kind of broken claim ------------------

def test_start_up_recovery_sets_aside_every_kind_of_broken_claim(tmp_path, daemons):
    d = daemons(tmp_path, config()).start()
    assert d.stop() == 0                  # the job store and the folders exist now
    outside = tmp_path / "outside"
    (outside / "dir").mkdir(parents=True)
    (outside / "out.gcode").write_text(GCODE)
    (outside / "dir" / "x.gcode").write_text(GCODE)
    claimed = tmp_path / "work" / "claimed"
    shared = claimed / "_shared"

    def holder(name: str, files: dict, under: Path = shared) -> Path:
        folder = under / name
        folder.mkdir(parents=True)
        for file, data in files.items():
            path = os.path.join(os.fsencode(folder), os.fsencode(file)) \
                if isinstance(file, bytes) else folder / file
            with open(path, "wb") as fh:
                fh.write(data if isinstance(data, bytes) else data.encode())
        return folder

    model = SAMPLE.read_bytes()
    holder("18f0-1-1", {"sd.stl": model, "sd.yaml": "copies: 2001-02-30\n"})
    holder("18f0-1-2", {"rec.stl": model, "rec.yaml": DEEP})
    holder("18f0-1-3", {"bomb.stl": model, "bomb.yaml": BOMB})
    holder("18f0-1-4", {"big.stl": model, "big.yaml": "priority: " + "9" * 5000},
           under=claimed / "vp")
    holder("18f0-1-5", {b"bad\xff\xfename.gcode": GCODE})
    holder("18f0-1-6", {"nl\nM211 S0\n.gcode": GCODE.replace("X60", "X61")})
    holder("18f0-1-7", {"lone.yaml": "copies: 2\n"})              # a sidecar alone
    holder("18f0-1-8", {"hot.gcode": "G28\nM109 S999\n"})
    holder("18f0-1-9", {"x.gcode": GCODE.replace("X60", "X62")}, under=claimed / "gone")
    (shared / "18f0-1-10").mkdir()                                  # empty
    os.mkfifo(holder("18f0-1-11", {}) / "fifo.gcode")
    (holder("18f0-1-12", {}) / "dir.stl").mkdir()
    (shared / "18f0-1-12" / "dir.stl" / "inner.stl").write_bytes(model)
    os.symlink(outside / "out.gcode", holder("18f0-1-13", {}) / "link.gcode")
    os.symlink(outside / "dir", shared / "18f0-1-14")             # a holder that is a link
    (shared / "18f0-1-15").write_text("a file where a claim folder goes\n")
    (claimed / "stray.txt").write_text("not a claim\n")

    d.start()                             # must come up and answer
    d.wait_for(lambda: files_under(claimed) == [] and not d.status()["queue"], 60,
               "every claim to be taken")
    found = outcomes(tmp_path)
    done = {k for k in found if k.startswith("done/")}
    assert done == {"done/bad__name", "done/nl_M211 S0_", "done/x"}, sorted(found)
    failed = {k for k in found if k.startswith("failed/")}
    assert failed == {f"failed/{n}" for n in ("sd", "rec", "bomb", "big", "lone", "hot", "fifo",
                                              "dir", "link", "18f0-1-14", "18f0-1-15",
                                              "stray")}, sorted(found)
    for key in failed:
        reason = error_line(found[key])
        assert len(reason) < 300, reason
    assert error_line(found["failed/sd"]).startswith("sd.yaml: ")
    assert error_line(found["failed/hot"]).startswith("hot.gcode: line 2: ")
    assert "not a regular file" in error_line(found["failed/fifo"])
    assert "symbolic link" in error_line(found["failed/link"])
    assert "lone.yaml" in error_line(found["failed/lone"])
    # what the links pointed to is where it was, untouched; the models are kept
    assert (outside / "out.gcode").read_text() == GCODE
    assert (outside / "dir" / "x.gcode").read_text() == GCODE
    assert (found["failed/sd"] / "sd.stl").read_bytes() == model
    assert (found["failed/dir"] / "dir.stl" / "inner.stl").read_bytes() == model
    assert (found["failed/stray"] / "stray.txt").exists()
    assert record(found["done/bad__name"])["file"] == "bad__name.gcode"
    # the name's newline never reached the printer
    log = (found["done/nl_M211 S0_"] / "nl_M211 S0_.printer.log").read_text()
    assert "M211" not in log
    still_whole(d, expect_outcomes=15)


# -- 2: a name that is not UTF-8 -------------------------------------------------------------

def test_names_that_are_not_utf8_are_taken_under_a_safe_name(tmp_path, daemons):
    d = daemons(tmp_path, config()).start()
    inbox = os.fsencode(d.inbox)
    shutil.copy(SAMPLE, os.path.join(inbox, b"bad\xff\xfename.stl"))       # Latin-1 bytes
    with open(os.path.join(inbox, b"caf\xe9 cr\xe8me.gcode"), "w") as fh:
        fh.write(GCODE)
    d.wait_outcomes(2, 90)
    found = outcomes(tmp_path)
    assert set(found) == {"done/bad__name", "done/caf_ cr_me"}
    assert record(found["done/bad__name"])["file"] == "bad__name.stl"
    assert (found["done/bad__name"] / "bad__name.stl").read_bytes() == SAMPLE.read_bytes()
    assert "; model: bad__name.stl" in (found["done/bad__name"] / "bad__name.gcode").read_text()
    still_whole(d, expect_outcomes=2)


# -- 4: a name cannot write G-code or forge a log line -----------------------------------

FORGED = ("M140 S111", "M211 S0", "M140 S112", "M104 S113")


def test_a_name_or_a_sidecar_string_never_becomes_a_gcode_or_log_line(tmp_path, daemons):
    d = daemons(tmp_path, config()).start()
    evil = "inj\nM140 S111\nM211 S0\n;x"
    shutil.copy(SAMPLE, d.inbox / f"{evil}.stl")
    shutil.copy(MODELS / "xyz-cube.stl", d.inbox / "named.stl")
    (d.inbox / "named.yaml").write_text('printer.name: "evil\\nM140 S112\\rM104 S113"\n')
    d.wait_outcomes(2, 120)
    found = outcomes(tmp_path)
    shown = "inj_M140 S111_M211 S0_;x"
    assert set(found) == {f"done/{shown}", "done/named"}
    for folder in found.values():
        gcode = (folder / f"{folder.name}.gcode").read_text()
        lines = {line.strip() for line in gcode.splitlines()}
        assert not lines & set(FORGED)
        assert not any(cmd in (folder / f"{folder.name}.printer.log").read_text()
                       for cmd in ("M211", "S111", "S112", "S113"))
    gcode = (found[f"done/{shown}"] / f"{shown}.gcode").read_text()
    assert f"; model: {shown}.stl (" in gcode
    assert "; printer: evil_M140 S112_M104 S113; nozzle" in \
        (found["done/named"] / "named.gcode").read_text()
    assert record(found[f"done/{shown}"])["file"] == f"{shown}.stl"
    still_whole(d, expect_outcomes=2)
    for line in d.logs().splitlines():      # no log line is the name's own
        assert not line.startswith(FORGED + (";x",)), line


# -- 6: long multi-byte names ---------------------------------------------------------------

def test_long_multibyte_names_are_cut_by_bytes_and_delivered(tmp_path, daemons):
    d = daemons(tmp_path, config()).start()
    model = "é" * 125 + ".stl"                    # 254 bytes
    gcode = "ü" * 124 + "\u20ac.gco"              # 255 bytes
    assert len(model.encode()) == 254 and len(gcode.encode()) == 255
    shutil.copy(SAMPLE, d.inbox / model)
    (d.inbox / gcode).write_text(GCODE)
    d.wait_outcomes(2, 120)
    found = outcomes(tmp_path)
    assert sorted(k.split("/")[0] for k in found) == ["done", "done"], sorted(found)
    for folder in found.values():
        assert len(folder.name.encode()) <= 200
        for item in folder.iterdir():
            assert len(item.name.encode()) <= 255
        assert record(folder)["state"] == "done"
    assert not [j for j in d.jobs() if j["state"] == "delivering"]
    names = {record(f)["file"] for f in found.values()}
    assert names == {model, gcode}
    still_whole(d, expect_outcomes=2)


# -- 7: refused links are not kept; nothing kept is read through a link -----------------------

def thumbnail_gcode(rgb) -> str:
    png = png_bytes(32, 24, rgb)
    return "; a sliced part\n" + "\n".join(thumbnail_block(png, 32, 24)) + "\n" + GCODE


def test_refused_links_are_not_kept_and_the_job_view_reads_no_link(tmp_path, daemons):
    d = daemons(tmp_path, config(HTTP)).start()
    outside = tmp_path / "outside"
    (outside / "dir").mkdir(parents=True)
    secret = thumbnail_gcode((255, 0, 0))
    (outside / "x.gcode").write_text(secret)
    (outside / "dir" / "t.gcode").write_text(secret)
    os.symlink(outside / "x.gcode", d.inbox / "t.gcode")
    (d.inbox / "ok.gcode").write_text(thumbnail_gcode((0, 0, 255)))
    d.wait_outcomes(2, 60)
    found = outcomes(tmp_path)
    assert set(found) == {"failed/t", "done/ok"}
    assert not os.path.lexists(found["failed/t"] / "t.gcode")       # not kept as a link
    assert "symbolic link" in error_line(found["failed/t"])
    t, ok = job_of(d, "t.gcode")["id"], job_of(d, "ok.gcode")["id"]
    # a regular file kept in done/ is read (the control)
    status, body = http_get(d, f"/api/slicerd/jobs/{ok}/thumbnail.png")
    assert status == 200 and body == png_bytes(32, 24, (0, 0, 255))
    status, body = http_get(d, f"/api/slicerd/jobs/{t}")
    assert status == 200 and json.loads(body)["thumbnail"] is None
    assert http_get(d, f"/api/slicerd/jobs/{t}/thumbnail.png")[0] == 404
    # links put into the outcome folders afterwards are not followed either
    os.symlink(outside / "x.gcode", found["failed/t"] / "t.gcode")
    (found["done/ok"] / "ok.gcode").unlink()
    os.symlink(outside / "x.gcode", found["done/ok"] / "ok.gcode")
    for job in (t, ok):
        assert http_get(d, f"/api/slicerd/jobs/{job}/thumbnail.png")[0] == 404
        status, body = http_get(d, f"/api/slicerd/jobs/{job}")
        assert status == 200 and json.loads(body)["thumbnail"] is None
    # nor a link in place of the outcome folder itself
    os.rename(found["failed/t"], tmp_path / "failed" / "t.moved")
    os.symlink(outside / "dir", found["failed/t"])
    assert http_get(d, f"/api/slicerd/jobs/{t}/thumbnail.png")[0] == 404
    found["failed/t"].unlink()
    os.rename(tmp_path / "failed" / "t.moved", found["failed/t"])
    (found["failed/t"] / "t.gcode").unlink()
    (found["done/ok"] / "ok.gcode").unlink()
    (found["done/ok"] / "ok.gcode").write_text(thumbnail_gcode((0, 0, 255)))
    assert (outside / "x.gcode").read_text() == secret
    still_whole(d, expect_outcomes=2)


# -- 9: a late sidecar --------------------------------------------------------------------------

def test_a_sidecar_that_comes_after_its_model_is_set_aside(tmp_path, daemons):
    d = daemons(tmp_path, config(printers="printers: []\n")).start()
    shutil.copy(SAMPLE, d.inbox / "cube.stl")
    d.wait_for(lambda: any(j["file"] == "cube.stl" for j in d.jobs()), 30, "cube.stl taken")
    (d.inbox / "cube.yaml").write_text("copies: 2\ngcode.nozzle_temp_c: 260\n")
    d.wait_for(lambda: (tmp_path / "failed" / "cube" / "cube.json").exists(), 30,
               "the late sidecar's outcome")
    assert not (d.inbox / "cube.yaml").exists()
    d.wait_outcomes(2, 60)
    shutil.copy(MODELS / "xyz-cube.stl", d.inbox / "cube.stl")     # a later, unrelated cube
    d.wait_for(lambda: len(folders(tmp_path)) >= 3, 90, "the later cube's outcome")
    time.sleep(1.0)                 # a copy 2 would be done by now
    found = folders(tmp_path)
    first = record(found["done/cube"])
    later = [k for k in found if k.startswith("done/cube-")]
    assert len(later) == 1 and set(found) == {"done/cube", "failed/cube", later[0]}, found
    reason = error_line(found["failed/cube"])
    assert reason.startswith(f"cube.yaml: came after cube.stl was taken (job {first['job']})")
    assert (found["failed/cube"] / "cube.yaml").read_text().startswith("copies: 2")
    second = json_of(found[later[0]])
    assert second["copy"] is None and second["options"] is None     # printed once, as is
    text = (found[later[0]] / "cube.gcode").read_text()
    assert "M104 S210" in text and "S260" not in text
    still_whole(d)
    assert len(folders(tmp_path)) == 3


# -- 10: the lesser ones -----------------------------------------------------------------------

def upload(d, name: str, data: bytes) -> int:
    async def go():
        form = aiohttp.FormData()
        form.add_field("file", data, filename=name)
        form.add_field("print", "true")
        async with aiohttp.ClientSession() as session:
            async with session.post(http_url(d) + "/api/files/local", data=form,
                                    headers={"X-Api-Key": key}) as reply:
                return reply.status
    key = (d.root / "work" / "api-key").read_text().strip()
    return asyncio.run(go())


def test_orientation_temperatures_and_files_the_daemon_must_not_quote(tmp_path, daemons):
    d = daemons(tmp_path, config(HTTP)).start()
    shutil.copy(SAMPLE, d.inbox / "ori.stl")
    (d.inbox / "ori.yaml").write_text("orientation: [1e200, 0, 0]\n")
    (d.inbox / "hot.gcode").write_text("G28\nM109 S999\n")
    outside = tmp_path / "outside"
    outside.mkdir()
    secret = outside / "secret.gcode"
    secret.write_text("SECRET-7f3a9 not for others\n")
    os.chmod(secret, 0o600)
    os.link(secret, d.inbox / "h.gcode")
    (d.inbox / "private.gcode").write_text("PRIVATE-81c2 text\n")
    os.chmod(d.inbox / "private.gcode", 0o600)
    (d.inbox / "public.gcode").write_text("PUBLIC-5d0e text\n")
    assert upload(d, "bed.gcode", b"G28\nM190 S200\n") == 201
    d.wait_outcomes(6, 120)
    found = outcomes(tmp_path)
    assert set(found) == {"done/ori", "failed/hot", "failed/h", "failed/private",
                          "failed/public", "failed/bed"}, sorted(found)
    assert record(found["done/ori"])["direction"] == [1.0, 0.0, 0.0]
    assert error_line(found["failed/hot"]) == (
        "hot.gcode: line 2: 'M109 S999' refused: nozzle target 999 °C is above the printer's "
        "maximum of 275 °C (printer.max_nozzle_temp_c)")
    assert error_line(found["failed/bed"]) == (
        "bed.gcode: line 2: 'M190 S200' refused: bed target 200 °C is above the printer's "
        "maximum of 120 °C (printer.max_bed_temp_c)")
    # a hard link to a file others may not read: refused unread, not kept, never quoted
    hard = error_line(found["failed/h"])
    assert "hard link" in hard and "SECRET" not in hard
    assert not (found["failed/h"] / "h.gcode").exists()
    assert secret.read_text().startswith("SECRET") and secret.stat().st_nlink == 1
    private = error_line(found["failed/private"])
    assert private.startswith("private.gcode: line 1: is not a G-code command")
    assert "PRIVATE" not in private
    assert "'PUBLIC-5d0e text' is not a G-code command" in error_line(found["failed/public"])
    for name in ("h.gcode", "private.gcode"):
        status, body = http_get(d, f"/api/slicerd/jobs/{job_of(d, name)['id']}")
        assert status == 200 and b"SECRET" not in body and b"PRIVATE" not in body
    still_whole(d, expect_outcomes=6)


def test_two_printers_on_one_port_are_refused_at_start(tmp_path):
    (tmp_path / "tty0").write_text("")
    os.symlink(tmp_path / "tty0", tmp_path / "by-id")
    (tmp_path / "slicerd.yaml").write_text(
        f"printers:\n  - name: a\n    port: {tmp_path / 'tty0'}\n"
        f"  - name: b\n    port: {tmp_path / 'by-id'}\n")
    run = subprocess.run(_slicerd() + ["run", "--config", "slicerd.yaml"], cwd=tmp_path,
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 2
    assert run.stderr.count("\n") == 1 and "Traceback" not in run.stderr
    assert "printers[1].port" in run.stderr and "printer 'a' is on that port" in run.stderr


def test_files_swapped_for_links_while_they_are_taken_all_reach_an_outcome(tmp_path, daemons):
    # stable_time_s 0: every scan claims what it sees while another writer swaps
    # each name between a file and a link as fast as it can
    d = daemons(tmp_path, config(stable_s=0.0, printers="printers: []\n")).start()
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "target.gcode").write_text(GCODE)
    staging = tmp_path / "staging"
    staging.mkdir()
    rounds = 12
    stop = threading.Event()

    def swapper(i: int) -> None:
        name = d.inbox / f"race{i}.gcode"
        n = 0
        while not stop.is_set() and n < 4000:
            n += 1
            tmp = staging / f"{i}-{n}"
            if n % 2:
                tmp.write_text(GCODE.replace("X60", f"X{i}.{n}"))
            else:
                os.symlink(outside / "target.gcode", tmp)
            try:
                os.rename(tmp, name)
            except FileNotFoundError:
                pass
            if not os.path.lexists(name) and n > 40:
                break

    threads = [threading.Thread(target=swapper, args=(i,)) for i in range(rounds)]
    for t in threads:
        t.start()
    time.sleep(3)
    stop.set()
    for t in threads:
        t.join(30)
    for path in staging.iterdir():
        path.unlink()
    # what each name last was stays for the daemon to take (a loaded machine may not
    # have claimed every name while the swappers ran); a refused claim's files leave
    # claimed/ a moment before its outcome folder is in the store: the wait covers both
    d.wait_for(lambda: not list(d.inbox.glob("race*"))
               and files_under(tmp_path / "work" / "claimed") == []
               and not d.status()["queue"] and all(j.outcome_path for j in all_jobs(d)), 60,
               "every claim to reach an outcome")
    jobs = all_jobs(d)
    assert len(jobs) >= rounds
    assert all(j.state in ("done", "failed") and j.outcome_path for j in jobs)
    assert (outside / "target.gcode").read_text() == GCODE
    still_whole(d)
