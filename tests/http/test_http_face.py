"""Issue 25 item 4 and issue 33 item 10's requests: the HTTP face's defects found
with PrusaSlicer's request sequence and real OctoPrint client libraries
(octorest on requests, pyoctoprintapi on aiohttp), each on the real daemon
(``slicerd run`` as a process) with the built-in virtual printer."""

from __future__ import annotations

import asyncio
import json
import re
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import urlsplit

import aiohttp
import pytest
from http_daemon import SAMPLE, box_stl, daemon, headless_chromium, prusaslicer_upload  # noqa: F401

WRONG_KEY = "0" * 32


def raw_http(d, head: str, body: bytes = b"", *, read_timeout_s: float = 10.0,
             reset: bool = False) -> bytes:
    """Send ``head`` (the request line and headers) and ``body`` on a socket
    of our own, then what the server answers within ``read_timeout_s`` (b""
    when it says nothing). ``reset``: close with a TCP reset instead of
    reading (a client that goes away)."""
    url = urlsplit(d.url)
    sock = socket.create_connection((url.hostname, url.port), timeout=read_timeout_s)
    try:
        sock.sendall(head.replace("\n", "\r\n").encode() + b"\r\n" + body)
        if reset:
            time.sleep(0.5)             # what was sent is read first
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            return b""
        answer = b""
        try:
            while b"\r\n\r\n" not in answer or len(answer.partition(b"\r\n\r\n")[2]) < int(
                    (re.search(rb"(?i)content-length: *(\d+)", answer) or [0, b"0"])[1]):
                chunk = sock.recv(65536)
                if not chunk:
                    break
                answer += chunk
        except socket.timeout:
            pass
        return answer
    finally:
        sock.close()


def status_line(answer: bytes) -> str:
    return answer.split(b"\r\n", 1)[0].decode("latin-1")


def quiet_log(d) -> str:
    """The daemon's log, asserted free of errors and tracebacks."""
    text = d.logs()
    assert " ERROR " not in text and "Traceback" not in text, text[-6000:]
    return text


def test_a_wrong_key_is_403_everywhere_and_no_key_reads_only_from_loopback(daemon, tmp_path):
    from octorest import OctoRest
    from pyoctoprintapi import OctoprintClient
    from pyoctoprintapi.exceptions import UnauthorizedException

    d = daemon(0)
    # PrusaSlicer's "Test" (GET /api/version with the key it was given)
    status, _, body = prusaslicer_upload(d, SAMPLE, "x.stl", key=WRONG_KEY)
    assert status == 403 and "does not match" in body["error"]
    for path in ("/api/version", "/api/printer", "/api/slicerd/status", "/",
                 "/static/app.js"):
        status, _, body = d.call("GET", path, key=WRONG_KEY)
        assert status == 403, (path, status)
        status, _, _ = d.call("GET", path, key=None)         # none: loopback reads pass
        assert status == 200, path
    assert d.call("GET", f"/api/slicerd/status?apikey={WRONG_KEY}", key=None)[0] == 403
    assert d.call("GET", f"/api/slicerd/status?apikey={d.key}", key=None)[0] == 200
    # octorest checks the key it is given with GET /api/version
    with pytest.raises(RuntimeError):
        OctoRest(url=d.url, apikey=WRONG_KEY)
    assert OctoRest(url=d.url, apikey=d.key).version["text"].startswith("OctoPrint")

    async def pyoctoprint(key: str):
        url = urlsplit(d.url)
        async with aiohttp.ClientSession() as session:
            client = OctoprintClient(url.hostname, session, url.port)
            client.set_api_key(key)
            return await client.get_server_info()
    with pytest.raises(UnauthorizedException):
        asyncio.run(pyoctoprint(WRONG_KEY))
    assert asyncio.run(pyoctoprint(d.key)).version == "1.10.0"

    # behind a name that is not loopback (a reverse proxy, a LAN name): the page and its
    # files are public, every read of data needs the key
    other_host = {"Host": "printers.example:80"}
    for path, want in (("/", 200), ("/static/style.css", 200), ("/static/app.js", 200),
                       ("/api/slicerd/status", 401), ("/api/version", 401),
                       (f"/api/slicerd/status?apikey={d.key}", 200),
                       (f"/?apikey={WRONG_KEY}", 403)):
        assert d.call("GET", path, key=None, headers=other_host)[0] == want, path
    quiet_log(d)


def test_job_ids_and_bodies_that_cannot_be_read_are_one_line_400s_on_http_and_the_socket(
        daemon):
    from daemon.control import request

    d = daemon(0)
    status, _, body = prusaslicer_upload(d, SAMPLE, "tilted-cube.stl")
    assert status == 201
    job = d.wait_for(lambda: d.job("tilted-cube.stl"), 10, "the upload's job")["id"]
    big = 2 ** 64
    for method, path, data, says in (
            ("GET", f"/api/slicerd/jobs/{big}", None, f"job {big}: expected a job id"),
            ("GET", f"/api/slicerd/jobs/{big}/thumbnail.png", None, "expected a job id"),
            ("POST", f"/api/slicerd/jobs/{big}/cancel", None, "expected a job id"),
            ("GET", "/api/slicerd/jobs/0", None, "job 0: expected a job id"),
            ("POST", f"/api/slicerd/jobs/{job}/move", b"[" * 60000, "nested too deeply"),
            ("POST", f"/api/slicerd/jobs/{job}/move", b'{"position": true}',
             "position True: expected a whole number"),
            ("POST", f"/api/slicerd/jobs/{job}/move", b"{", "the request body is not JSON")):
        status, _, reply = d.call(method, path, data=data,
                                  headers={"Content-Type": "application/json"})
        assert status == 400 and says in reply["error"], (path, reply)
        assert "\n" not in reply["error"]
    assert d.call("GET", f"/api/slicerd/jobs/{2 ** 63 - 1}")[0] == 404     # a job id; no job

    # the control socket: an error reply of one line, never a closed connection
    sock = d.root / "work" / "control.sock"
    for message, says in (({"cmd": "cancel", "job": True}, "job True: expected a job id"),
                          ({"cmd": "cancel", "job": big}, f"job {big}: expected a job id"),
                          ({"cmd": "pause", "job": True}, "job True")):
        reply = request(sock, message)
        assert reply["ok"] is False and reply["error"].startswith(f"bad request: {says}"), reply
    with socket.socket(socket.AF_UNIX) as s:
        s.settimeout(10)
        s.connect(str(sock))
        s.sendall(b"[" * 60000 + b"\n")
        reply = json.loads(s.makefile("rb").readline())
    assert reply["ok"] is False and "nested too deeply" in reply["error"]
    d.wait_for(lambda: (d.job("tilted-cube.stl") or {}).get("state") == "done", 90,
               "the upload to print")          # job 1 was not cancelled by "job": true
    assert d.stop() == 0
    quiet_log(d)


def test_a_client_that_goes_away_is_one_log_line_not_a_traceback(daemon, tmp_path):
    d = daemon(0.03)
    # an event stream reset while the status changes (a dashboard tab closed mid-print)
    url = urlsplit(d.url)
    streams = []
    for _ in range(2):
        s = socket.create_connection((url.hostname, url.port), timeout=10)
        s.sendall(f"GET /api/slicerd/events HTTP/1.1\r\nHost: {url.netloc}\r\n\r\n".encode())
        seen = b""
        while b"event: status" not in seen:
            seen += s.recv(65536)
        streams.append(s)
    status, _, body = prusaslicer_upload(d, SAMPLE, "tilted-cube.stl")
    assert status == 201
    d.wait_for(lambda: (d.job("tilted-cube.stl") or {}).get("state") == "printing", 90,
               "the print to start")
    for s in streams:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        s.close()
    d.wait_for(lambda: (d.job("tilted-cube.stl") or {}).get("state") == "done", 120,
               "the print to end")         # status events went on meanwhile
    time.sleep(1.0)
    quiet_log(d)
    # an upload cut off half way (a slicer closed, a network gone)
    boundary = "b0undary"
    part = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; "
            f"filename=\"cut.stl\"\r\nContent-Type: application/octet-stream\r\n\r\n").encode()
    raw_http(d, f"POST /api/files/local HTTP/1.1\nHost: {url.netloc}\nX-Api-Key: {d.key}\n"
                f"Content-Type: multipart/form-data; boundary={boundary}\n"
                f"Content-Length: 900000\n", part + b"x" * 300000, reset=True)
    d.wait_for(lambda: "cut.stl" in d.logs(), 20, "the cut-off upload's line")
    time.sleep(1.0)
    text = quiet_log(d)
    lines = [line for line in text.splitlines() if "cut off by the client" in line]
    assert len(lines) == 1 and " INFO " in lines[0] and "cut.stl" in lines[0], lines
    assert re.search(r"after [1-9]\d* bytes; nothing kept", lines[0]), lines
    assert not [p for p in d.inbox.iterdir() if p.name.startswith(".slicerd-upload")]
    assert d.job("cut.stl") is None
    assert d.stop() == 0


def test_a_content_length_above_the_cap_is_refused_before_the_body_is_read(daemon, tmp_path):
    d = daemon(0, http_max_upload_mb=1)
    url = urlsplit(d.url)
    head = (f"POST /api/files/local HTTP/1.1\nHost: {url.netloc}\nX-Api-Key: {d.key}\n"
            f"Content-Type: multipart/form-data; boundary=b\nContent-Length: {10 * 2 ** 30}\n")
    # the body never comes: the reply must not wait for it
    started = time.monotonic()
    answer = raw_http(d, head, b"--b\r\n", read_timeout_s=10)
    assert status_line(answer).startswith("HTTP/1.1 413"), answer[:200]
    assert time.monotonic() - started < 5
    assert b"upload larger than 1 MB (daemon.http_max_upload_mb)" in answer
    # Expect: 100-continue (libcurl's): the refusal comes instead of the 100
    for extra, want in (("", "413"), (f"X-Api-Key: {WRONG_KEY}\n", "403")):
        lines = head if not extra else head.replace(f"X-Api-Key: {d.key}\n", extra)
        answer = raw_http(d, lines + "Expect: 100-continue\n", read_timeout_s=10)
        assert status_line(answer).startswith(f"HTTP/1.1 {want}"), answer[:200]
        assert b"100 Continue" not in answer
    no_key = head.replace(f"X-Api-Key: {d.key}\n", "") + "Expect: 100-continue\n"
    assert status_line(raw_http(d, no_key)).startswith("HTTP/1.1 401")
    # under the cap, with Expect (as PrusaSlicer sends it), the upload goes through
    status, _, body = prusaslicer_upload(d, SAMPLE, "tilted-cube.stl")
    assert status == 201, body
    assert not [p for p in d.inbox.iterdir() if p.name.startswith(".slicerd-upload")]
    quiet_log(d)


def test_an_upload_is_never_a_duplicate_and_a_refused_one_is_refused_in_the_reply(
        daemon, tmp_path):
    d = daemon(0, max_file_size_mb=1)

    def newest() -> dict:
        jobs = d.call("GET", "/api/slicerd/jobs")[2]
        return max(jobs["queue"] + jobs["recent"], key=lambda j: j["id"],
                   default={"id": 0, "state": None})
    ids, replies = [], []
    for _ in range(2):      # "Upload and print" of a file printed before: another copy
        status, _, body = prusaslicer_upload(d, SAMPLE, "tilted-cube.stl")
        assert status == 201, body
        job = d.wait_for(lambda: newest()["id"] > (ids or [0])[-1] and newest()["state"] in
                         ("done", "failed") and newest(), 90, "the upload to print")
        assert job["state"] == "done", job
        ids.append(job["id"])
        replies.append(body["slicerd"].get("job"))
    assert replies == ids and ids[1] > ids[0]       # the reply names its job
    # the same file dropped into the inbox twice is still refused as a copy of a copy
    (d.inbox / "tilted-cube.stl").write_bytes(SAMPLE.read_bytes())
    dropped = d.wait_for(lambda: newest()["id"] > ids[1] and newest(), 30,
                         "the dropped file's job")
    assert dropped["state"] == "failed" and "same content as job" in dropped["reason"]
    # refused where it is taken (above max_file_size_mb): 409 with the reason, no 201
    big = tmp_path / "big.gcode"
    big.write_bytes(b"G4 P0\n" * 250_000)
    status, _, body = prusaslicer_upload(d, big, "big.gcode")
    assert status == 409 and "above the 1 MB cap (daemon.max_file_size_mb)" in body["error"]
    assert "files" not in body and "\n" not in body["error"]
    assert newest()["file"] == "big.gcode" and newest()["state"] == "failed"
    assert d.stop() == 0


def test_etas_are_at_the_virtual_printers_time_scale_and_elapsed_stops_at_the_end(
        daemon, tmp_path):
    from pyoctoprintapi import OctoprintClient

    scale = 0.05
    d = daemon(scale)
    assert prusaslicer_upload(d, SAMPLE, "tilted-cube.stl")[0] == 201
    assert prusaslicer_upload(d, box_stl(tmp_path / "box.stl", 12), "box.stl")[0] == 201
    first, second = (d.wait_for(lambda: d.job(name), 10, name)["id"]
                     for name in ("tilted-cube.stl", "box.stl"))
    d.wait_for(lambda: (d.job("tilted-cube.stl") or {}).get("state") == "printing", 90,
               "the first print")

    async def job_info():
        url = urlsplit(d.url)
        async with aiohttp.ClientSession() as session:
            client = OctoprintClient(url.hostname, session, url.port)
            client.set_api_key(d.key)
            return await client.get_job_info()
    info = asyncio.run(job_info())
    result = d.call("GET", f"/api/slicerd/jobs/{first}")[2]["result"]
    assert info.state == "Printing" and info.job.file.name == "tilted-cube.stl"
    assert info.job.estimated_print_time == pytest.approx(result["estimated_time_s"] * scale)
    # the box waits behind the cube: its ETA is the cube's time left plus its own, scaled
    d.wait_for(lambda: d.call("GET", f"/api/slicerd/jobs/{second}")[2]["state"] == "ready",
               60, "the box to be sliced")
    _, _, snap = d.call("GET", "/api/slicerd/status")
    row = next(r for r in snap["queue"] if r["id"] == second)
    box_estimate = d.call("GET", f"/api/slicerd/jobs/{second}")[2]["result"]["estimated_time_s"]
    left = snap["printers"][0]["progress"]["eta_s"]
    if snap["printers"][0]["job"] == first and left is not None:
        assert row["eta_s"] == pytest.approx(left + box_estimate * scale, rel=0.3, abs=2.0)
    assert row["eta_s"] < box_estimate * 0.5       # unscaled, it would be above it
    d.wait_for(lambda: (d.job("box.stl") or {}).get("state") == "done", 120, "both prints")
    # after the print: its elapsed time stands still, at the print's own length
    elapsed = []
    for _ in range(2):
        progress = d.call("GET", "/api/slicerd/status")[2]["printers"][0]["progress"]
        elapsed.append(progress["elapsed_s"])
        time.sleep(1.5)
    assert progress["state"] == "done" and elapsed[0] == elapsed[1] > 0
    history = {row["id"]: row for row in d.call("GET", "/api/slicerd/history")[2]["history"]}
    assert elapsed[0] == pytest.approx(history[second]["print_seconds"], abs=0.05)
    assert d.stop() == 0
    quiet_log(d)


def test_api_key_from_another_folder_fails_in_one_line_and_makes_no_key(daemon, tmp_path):
    d = daemon(0)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    config = str(d.root / "slicerd.yaml")

    def api_key(cwd: Path) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "daemon.cli", "api-key", "--config",
                               config], cwd=cwd, capture_output=True, text=True, timeout=60)
    shown = api_key(elsewhere)
    assert shown.returncode == 2 and shown.stdout == ""
    assert shown.stderr.count("\n") == 1 and str(elsewhere / "work") in shown.stderr
    assert "where `slicerd run` runs" in shown.stderr
    assert list(elsewhere.iterdir()) == []                 # no key, no folder, in passing
    shown = api_key(d.root)
    assert shown.returncode == 0 and shown.stdout.strip() == d.key and shown.stderr == ""
    assert d.stop() == 0


def test_the_dashboard_by_its_apikey_url_behind_another_host_loads_and_sends_the_key(
        daemon, tmp_path):
    # the browser names a host that is not loopback (as through a proxy or a LAN name):
    # nothing is read without the key
    browser = headless_chromium("--host-resolver-rules=MAP slicerd.test 127.0.0.1")
    from selenium.webdriver.support.ui import WebDriverWait

    d = daemon(0.05)
    port = urlsplit(d.url).port
    page = f"http://slicerd.test:{port}/"
    try:
        wait = WebDriverWait(browser, 60, poll_frequency=0.1)

        def js(script: str, *args):
            return browser.execute_script(script, *args)

        def buttons() -> dict:
            return js("const out = {};"
                      "for (const b of document.querySelectorAll('[data-printer=\"sim\"] button'))"
                      "  out[b.textContent] = !b.disabled;"
                      "return out;")

        def field(name: str) -> str | None:
            return js("const e = document.querySelector(arguments[0]);"
                      "return e && e.textContent;",
                      f'[data-printer="sim"] [data-field="{name}"]')

        # opened as /?apikey=KEY: everything it fetches carries the key
        browser.get(f"{page}?apikey={d.key}")
        wait.until(lambda b: field("state") == "idle")
        assert js("return getComputedStyle(document.querySelector('header'))"
                  ".backgroundColor") == "rgb(38, 70, 83)"
        wait.until(lambda b: js("return document.getElementById('connection').textContent")
                   == "live")
        # an idle printer: nothing to pause or resume
        assert buttons() == {"pause": False, "resume": False, "cancel": False,
                             "bed is clear": True}
        status, _, body = prusaslicer_upload(d, SAMPLE, "tilted-cube.stl")
        assert status == 201
        wait.until(lambda b: field("state") == "printing")
        wait.until(lambda b: buttons() == {"pause": True, "resume": False, "cancel": True,
                                           "bed is clear": True})
        js("for (const b of document.querySelectorAll('[data-printer=\"sim\"] button'))"
           "  if (b.textContent === 'pause') b.click();")
        wait.until(lambda b: field("state") == "paused")
        wait.until(lambda b: buttons()["resume"] and not buttons()["pause"])
        assert js("return document.getElementById('message').textContent") == "paused sim"
        js("for (const b of document.querySelectorAll('[data-printer=\"sim\"] button'))"
           "  if (b.textContent === 'resume') b.click();")
        wait.until(lambda b: field("state") == "printing")
        # the job view: its facts, the thumbnail image and the layer preview, all keyed
        js("document.querySelector('#queue tr[data-job]').click()")
        wait.until(lambda b: js("return document.querySelectorAll("
                                "'#preview svg g.layer.shown').length") == 1)
        assert js("return document.querySelectorAll('#job-facts tr').length") > 3
        thumbnail = js("const i = document.getElementById('job-thumbnail');"
                       "return i.hidden ? null : i.src;")
        assert thumbnail and f"apikey={d.key}" in thumbnail     # an <img> sends no header
        wait.until(lambda b: js("return document.getElementById('job-thumbnail')"
                                ".naturalWidth") > 0)
        assert js("return document.getElementById('message').textContent") == "resumed sim"
        # opened without the key: the page and its style load, and it says what it needs
        browser.get(page)
        wait.until(lambda b: "needs the API key" in (js(
            "return document.getElementById('message').textContent") or ""))
        assert js("return getComputedStyle(document.querySelector('header'))"
                  ".backgroundColor") == "rgb(38, 70, 83)"
    finally:
        browser.quit()
    d.wait_for(lambda: (d.job("tilted-cube.stl") or {}).get("state") == "done", 120,
               "the print to end")
    assert d.stop() == 0
    quiet_log(d)


def test_a_command_answers_alike_on_http_and_the_socket_with_the_status_of_its_kind(
        daemon, tmp_path):
    # one request path (daemon/commands.py): the socket's reply and the HTTP answer carry
    # the same words; the HTTP status is the refusal's kind's (daemon.http.server.STATUS)
    from daemon.control import request

    d = daemon(0)
    small = tmp_path / "small.gcode"
    small.write_text("G28\nG1 X5 Y5 F3000\n")
    assert prusaslicer_upload(d, small, "small.gcode")[0] == 201
    job = d.wait_for(lambda: (d.job("small.gcode") or {}).get("state") == "done"
                     and d.job("small.gcode"), 60, "the upload to print")["id"]
    sock = d.root / "work" / "control.sock"
    for method, path, body, message, status, words in (
            ("POST", f"jobs/{job}/cancel", None, {"cmd": "cancel", "job": job}, 409,
             f"job {job} is done; nothing to cancel"),
            ("POST", f"jobs/{job}/retry", None, {"cmd": "retry", "job": job}, 409,
             f"job {job} is done; only failed, cancelled or interrupted jobs can be retried"),
            ("POST", f"jobs/{job}/move", {"position": 1},
             {"cmd": "move", "job": job, "position": 1}, 409,
             f"job {job} is done; only jobs not yet printing (queued, optimizing, slicing, "
             f"ready) can be moved"),
            ("POST", "jobs/999/cancel", None, {"cmd": "cancel", "job": 999}, 404, "no job 999"),
            ("POST", "printers/nope/ready", None, {"cmd": "ready", "printer": "nope"}, 404,
             "no printer 'nope'; printers: sim"),
            ("POST", "printers/sim/ready", None, {"cmd": "ready", "printer": "sim"}, 200,
             "printer sim was not waiting for bed clear")):
        http_status, _, answer = d.call(method, f"/api/slicerd/{path}", json_body=body)
        reply = request(sock, message)
        assert http_status == status, (path, answer)
        if status == 200:
            assert answer == reply == {"ok": True, "message": words}
        else:
            assert answer == {"error": words} and reply == {"ok": False, "error": words}, path
    # what only the HTTP face refuses, in the same words and kinds
    for method, path, status, words in (
            ("POST", "printers/sim/pause", 409, "printer sim is not printing; pause acts on a "
                                                "print"),
            ("GET", f"jobs/{job}/preview.svg", 404, f"job {job}: no layer preview (a G-code "
                                                    f"file)")):
        http_status, _, answer = d.call(method, f"/api/slicerd/{path}")
        assert (http_status, answer) == (status, {"error": words}), path
    assert d.stop() == 0
    quiet_log(d)
