"""Issue 16 end to end: the real daemon (``slicerd run`` as a process) with its
HTTP face on a free port, the virtual printer on a real pty, and clients that
behave as PrusaSlicer's OctoPrint upload and a browser do."""

from __future__ import annotations

import json
import subprocess
import sys
import time

from http_daemon import (SAMPLE, EventStream, box_stl, daemon, headless_chromium,  # noqa: F401
                         prusaslicer_upload)

from gcode.progress import STAGES


def test_a_prusaslicer_upload_runs_to_done_and_bad_requests_get_json_errors(daemon, tmp_path):
    d = daemon(0)           # the instant virtual printer
    stream = EventStream(d)
    d.wait_for(lambda: stream.events, 10, "the event stream's first status")
    status, headers, body = prusaslicer_upload(d, SAMPLE, "tilted-cube.stl")
    assert status == 201, body
    assert headers["Location"].endswith("/api/files/local/tilted-cube.stl")
    assert body["done"] is True and body["files"]["local"]["name"] == "tilted-cube.stl"

    # without the key, or with a wrong one: refused before anything is stored
    other = box_stl(tmp_path / "other.stl", 12)
    assert prusaslicer_upload(d, other, "nokey.stl", key=None)[0] == 401
    status, _, body = prusaslicer_upload(d, other, "badkey.stl", key="0" * 32)
    assert status == 403 and "api-key" in body["error"]
    # a name that climbs out of the inbox is stored inside it
    status, _, body = prusaslicer_upload(d, other, "../../x.stl")
    assert status == 201 and body["files"]["local"]["path"] == "x.stl"
    # unsupported type; a path that is no inbox folder
    status, _, body = prusaslicer_upload(d, other, "notes.txt")
    assert status == 415 and "unsupported file type '.txt'" in body["error"]
    status, _, body = prusaslicer_upload(d, other, "y.stl", folder="../elsewhere")
    assert status == 400 and "not an inbox folder" in body["error"]

    d.wait_for(lambda: all((d.job(f"{name}.stl") or {}).get("state") == "done"
                           and (d.root / "done" / name / f"{name}.json").is_file()
                           for name in ("tilted-cube", "x")), 90, "both uploads to print")
    for name in ("tilted-cube", "x"):
        assert (d.root / "done" / name / f"{name}.gcode").is_file()
    # while it sliced, the event stream had its stages in order, each fraction rising
    stages = stream.jobs("slicing", "tilted-cube.stl")
    stream.close()
    names = [e["stage"] for e in stages]
    assert [s for s in STAGES if s in names] == list(dict.fromkeys(names)), names
    assert {"loading", "optimizing", "supports", "toolpaths", "writing"} <= set(names), names
    assert {e["job_state"] for e in stages} == {"optimizing", "slicing"}
    for stage in ("supports", "toolpaths"):
        fractions = [e["fraction"] for e in stages if e["stage"] == stage]
        assert fractions == sorted(fractions) and fractions[0] < fractions[-1] == 1.0, stage
    overall = [e["overall"] for e in stages]
    assert overall == sorted(overall) and 0.5 < overall[-1] <= 1.0
    assert any(e["eta_s"] is not None for e in stages)
    for leaked in (d.root / "x.stl", d.root.parent / "x.stl", d.root / "nokey.stl",
                   d.root / "done" / "nokey", d.root / "done" / "badkey"):
        assert not leaked.exists(), leaked
    assert not [p for p in d.inbox.rglob("*") if p.is_file()]     # nothing left behind

    job = d.job("tilted-cube.stl")
    _, _, detail = d.call("GET", f"/api/slicerd/jobs/{job['id']}")
    terms = detail["orientation_terms"]
    record = json.loads((d.root / "done" / "tilted-cube" / "tilted-cube.json").read_text())
    assert terms and terms == record["slicing"]["orientation_terms"]
    status, headers, svg = d.call("GET", detail["preview"])
    text = svg["_raw"].decode()
    assert status == 200 and text.count('class="layer"') == record["slicing"]["layers"]
    status, headers, body = d.call("GET", f"/api/slicerd/jobs/{job['id']}/thumbnail.png")
    assert (status == 200) == bool(detail["thumbnail"])
    if status == 200:       # a PNG of the size its block states (IHDR: width, height)
        png = body["_raw"]
        width, height = int.from_bytes(png[16:20], "big"), int.from_bytes(png[20:24], "big")
        assert png.startswith(b"\x89PNG") and headers["X-Thumbnail-Size"] == f"{width}x{height}"
    _, _, history = d.call("GET", "/api/slicerd/history")
    assert {"tilted-cube.stl", "x.stl"} <= {row["file"] for row in history["history"]}

    # print=false: sliced, then held until "bed is clear"
    held = box_stl(tmp_path / "held.stl", 14)
    status, _, body = prusaslicer_upload(d, held, "held.stl", print_=False)
    assert status == 201 and body["slicerd"]["hold"] is True
    d.wait_for(lambda: (d.job("held.stl") or {}).get("state") == "ready", 60, "held.stl ready")
    time.sleep(1.0)
    assert d.job("held.stl")["state"] == "ready"        # not started by itself
    _, _, snap = d.call("GET", "/api/slicerd/status")
    assert [row["hold"] for row in snap["queue"] if row["file"] == "held.stl"] == [True]
    assert d.call("POST", "/api/slicerd/printers/sim/ready", key=None)[0] == 401
    status, _, body = d.call("POST", "/api/slicerd/printers/sim/ready")
    assert status == 200 and "released" in body["message"], body
    d.wait_for(lambda: d.job("held.stl")["state"] == "done", 60, "held.stl to print")

    # JSON errors, never a traceback
    for method, path, body_, want in (
            ("GET", "/api/slicerd/jobs/abc", None, 400),
            ("GET", "/api/slicerd/jobs/999", None, 404),
            ("GET", "/no/such/page", None, 404),
            ("POST", f"/api/slicerd/jobs/{job['id']}/move", {"position": "first"}, 400),
            ("POST", f"/api/slicerd/jobs/{job['id']}/cancel", None, 409),
            ("POST", "/api/slicerd/printers/nope/pause", None, 404),
            ("POST", "/api/slicerd/printers/sim/pause", None, 409),
            ("DELETE", "/api/version", None, 405)):
        status, _, reply = d.call(method, path, json_body=body_)
        assert status == want and "\n" not in reply["error"] and "Traceback" not in reply[
            "error"], (path, status, reply)
    status, _, body = d.call("POST", "/api/files/local", data=b"x",
                             headers={"Content-Type": "text/plain"})
    assert status == 400 and "multipart/form-data" in body["error"]
    # the key: printed once in the log, shown by `slicerd api-key`
    shown = subprocess.run([sys.executable, "-m", "daemon.cli", "api-key", "--config",
                            "slicerd.yaml"], cwd=d.root, capture_output=True, text=True)
    assert shown.returncode == 0 and shown.stdout.strip() == d.key
    assert d.stop() == 0
    assert d.logs().count(d.key) == 1 and "Traceback" not in d.logs()


def test_the_dashboard_in_a_headless_browser_shows_a_print_moving(daemon, tmp_path):
    browser = headless_chromium()
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    d = daemon(0.06)            # the tilted cube prints in ~10 s
    try:
        def text(css: str) -> str | None:
            # read in one script: the page redraws its printers on every status event,
            # so an element found in one call may be gone by the next
            return browser.execute_script(
                "const e = document.querySelector(arguments[0]); return e && e.textContent;",
                css)

        browser.get(d.url + "/")
        wait = WebDriverWait(browser, 60, poll_frequency=0.1)
        wait.until(lambda b: text("#connection") == "live")
        # every stage text the page shows while the model slices (the queue row's and
        # the printer card's), as the page draws it
        browser.execute_script("""
            window.stagesSeen = [];
            new MutationObserver(() => {
              for (const e of document.querySelectorAll(
                  '#queue [data-field="stage"], [data-printer="sim"] [data-field="slicing"]'))
                window.stagesSeen.push(e.textContent);
            }).observe(document.body, {childList: true, subtree: true});""")
        status, _, _ = prusaslicer_upload(d, SAMPLE, "tilted-cube.stl")
        assert status == 201

        def field(name: str) -> str | None:
            return text(f'[data-printer="sim"] [data-field="{name}"]')

        state = lambda: field("state")  # noqa: E731
        percent = lambda: field("percent") or ""  # noqa: E731
        wait.until(lambda b: state() == "printing")
        seen_stages = browser.execute_script("return window.stagesSeen")
        stage_words = {s.strip(" ()").split()[0] for s in seen_stages}
        print("stages seen on the page:", sorted(set(seen_stages)))
        assert {"loading", "toolpaths", "writing"} <= stage_words <= set(STAGES), seen_stages
        # while it prints: a second upload of the same name is refused in the reply
        status, _, body = prusaslicer_upload(d, SAMPLE, "tilted-cube.stl")
        assert status == 409 and "being printed" in body["error"]
        # the buttons, with the key typed in: pause holds the progress, resume goes on
        key = browser.find_element(By.ID, "api-key")
        key.send_keys(d.key)
        key.send_keys("\t")

        def press(label: str) -> None:
            browser.execute_script(
                "for (const b of document.querySelectorAll('[data-printer=\"sim\"] button'))"
                "  if (b.textContent === arguments[0]) { b.click(); return; }", label)

        press("pause")
        wait.until(lambda b: state() == "paused")
        assert text("#message") == "paused sim"
        # the lines already sent drain; then the progress stands still
        held_at, deadline = percent(), time.monotonic() + 20
        while True:
            time.sleep(1.5)
            now = percent()
            if now == held_at:
                break
            assert time.monotonic() < deadline, f"progress still moving while paused: {now}"
            held_at = now
        press("resume")
        wait.until(lambda b: state() == "printing")
        # past the heat-up: the progress and the layer move
        seen: set[tuple[str, str]] = set()

        def moving(_) -> bool:
            layer = field("layer") or ""
            if layer.startswith("layer ") and "%" in percent():
                seen.add((percent(), layer))
            return len({s[0] for s in seen}) >= 3 and len({s[1] for s in seen}) >= 2
        wait.until(moving)
        values = sorted(float(p.split()[0]) for p, _ in seen)
        assert 0 < values[0] < values[-1] < 100 and values[-1] > float(held_at.split()[0])
        assert "°C" in field("nozzle")
        # the job view: terms and the layer preview
        browser.execute_script("document.querySelector('#queue tr[data-job]').click()")
        wait.until(lambda b: b.find_elements(By.CSS_SELECTOR, "#preview svg g.layer.shown"))
        assert browser.find_elements(By.CSS_SELECTOR, "#job-terms tr")
        shot = tmp_path / "dashboard.png"
        browser.save_screenshot(str(shot))
        print(f"dashboard screenshot: {shot}")
        assert shot.stat().st_size > 10_000
        wait.until(lambda b: b.find_elements(By.CSS_SELECTOR, "#recent tr[data-job]"))
    finally:
        browser.quit()
    assert d.stop() == 0
