"""Issue 29: the OctoPrint clients people run around their printer, against the
real daemon (``slicerd run`` as a process) on its virtual printer (a real pty):
Home Assistant's integration (pyoctoprintapi) through its config flow and its
services, and octorest through every call it makes. One daemon for the module."""

from __future__ import annotations

import asyncio
import os
import re
import stat
import threading
import time
from urllib.parse import urlsplit

import aiohttp
import pytest
from http_daemon import Daemon

octorest = pytest.importorskip("octorest")
pyoctoprintapi = pytest.importorskip("pyoctoprintapi")

# a slow G-code job (the virtual printer at time scale 1): 0.1 s moves, about a minute
SLOW = "\n".join(["G28", "G90", "M83", "G1 Z1 F600"]
                 + [f"G1 X{10 + (i % 2)} Y20 F600" for i in range(600)]) + "\n"


@pytest.fixture(scope="module")
def d(tmp_path_factory):
    root = tmp_path_factory.mktemp("clients")
    daemon = Daemon(root, 1.0, "", manual_heat_timeout_s=3.0).wait_ready()
    yield daemon
    if daemon.proc.poll() is None:
        daemon.proc.kill()
        daemon.proc.wait(10)


def approve_next(d: Daemon, app: str, *, allow: bool = True) -> threading.Thread:
    """A person on the dashboard: waits for ``app``'s pending request and
    allows (or denies) it through the dashboard's API."""
    def run():
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline:
            _, _, listed = d.call("GET", "/api/slicerd/appkeys")
            pending = [r for r in listed["pending"] if r["app"] == app]
            if pending:
                status, _, _ = d.call(
                    "POST", f"/api/slicerd/appkeys/{pending[0]['token']}/"
                            f"{'allow' if allow else 'deny'}")
                assert status == 200
                return
            time.sleep(0.1)
    thread = threading.Thread(target=run)
    thread.start()
    return thread


def cli(d: Daemon, *args: str) -> tuple[int, str]:
    """``slicerd api-key ARGS`` where the daemon runs (in this process: the
    command's own code, without a second interpreter's start-up)."""
    from contextlib import redirect_stderr, redirect_stdout
    from io import StringIO

    from daemon.cli import main

    out, here = StringIO(), os.getcwd()
    os.chdir(d.root)
    try:
        with redirect_stdout(out), redirect_stderr(out):
            code = main(["api-key", "--config", "slicerd.yaml", *args])
    finally:
        os.chdir(here)
    return code, out.getvalue()


def printer_targets(d: Daemon) -> tuple[float, float]:
    _, _, printer = d.call("GET", "/api/printer")
    return printer["temperature"]["tool0"]["target"], printer["temperature"]["bed"]["target"]


def upload_gcode(d: Daemon, name: str, text: str, print_: bool) -> int:
    form = aiohttp.FormData()
    form.add_field("print", "true" if print_ else "false")
    form.add_field("file", text.encode(), filename=name)
    status, _, body = d.call("POST", "/api/files/local", data=form)
    assert status == 201, body
    return body["slicerd"]["job"]


def test_home_assistant_sets_up_by_appkeys_and_discovery_and_its_services_work(d):
    from pyoctoprintapi import OctoprintClient
    from pyoctoprintapi.exceptions import ApiError

    url = urlsplit(d.url)
    results: dict[str, object] = {}
    sync = asyncio.to_thread     # the test's own calls (d.call runs a loop of its own)

    async def flow():
        async with aiohttp.ClientSession() as session:
            client = OctoprintClient(url.hostname, session, url.port, False, "/")
            # the config flow: an application key, asked for and allowed on the dashboard
            person = approve_next(d, "Home Assistant")
            key = await client.request_app_key("Home Assistant", "homeassistant", 10)
            await sync(person.join)
            client.set_api_key(key)
            results["key"] = key
            results["discovery"] = (await client.get_discovery_info()).upnp_uuid
            results["server"] = (await client.get_server_info()).version
            results["printer"] = (await client.get_printer_info()).state.text
            results["job"] = (await client.get_job_info()).state
            # the services: temperatures; one above the profile's maximum is refused
            await client.set_bed_temperature(50)
            await client.set_tool_temperature("tool0", 180)
            results["targets"] = await sync(printer_targets, d)
            with pytest.raises(ApiError, match="400"):
                await client.set_bed_temperature(500)
            results["after_refusal"] = await sync(printer_targets, d)
            # pause, resume, cancel on a print
            with pytest.raises(ApiError):
                await client.pause_job()            # nothing prints: 409
            job = await sync(upload_gcode, d, "slow.gcode", SLOW, True)
            await sync(d.wait_for, lambda: d.call("GET", "/api/job")[2]["state"] == "Printing",
                       30, "the print to start")
            status, _, body = await sync(d.call, "POST", "/api/printer/command",
                                         json_body={"command": "M104 S100"})
            results["gcode_while_printing"] = status, body["error"]
            await client.pause_job()
            results["paused"] = (await client.get_printer_info()).state.flags.paused
            await client.resume_job()
            results["resumed"] = (await client.get_job_info()).state
            await client.cancel_job()
            await sync(d.wait_for, lambda: d.call("GET", f"/api/slicerd/jobs/{job}")[2]["state"]
                       == "cancelled", 30, "the cancel")
            results["after_cancel"] = (await client.get_job_info()).state
            # disconnect and connect: slicerd's printer link
            await client.disconnect()
            results["disconnected"] = (await client._api.get_connection_info())["current"]
            await client.connect()
            await sync(d.wait_for, lambda: d.call("GET", "/api/connection")[2]["current"]
                       ["state"] == "Operational", 20, "the printer to be connected again")
    asyncio.run(flow())

    key = results["key"]
    assert re.fullmatch(r"[0-9A-F]{32}", key) and key != d.key
    uuid = (d.root / "work" / "instance-uuid").read_text().strip()
    assert results["discovery"] == uuid
    assert results["server"] == "1.10.0" and results["printer"] == "Operational"
    assert results["job"] == "Operational"
    assert results["targets"] == (180.0, 50.0)
    assert results["after_refusal"] == (180.0, 50.0)        # the 500 °C never sent
    status, error = results["gcode_while_printing"]
    assert status == 409 and "printing job" in error
    assert results["paused"] is True and results["resumed"] == "Printing"
    assert results["after_cancel"] == "Operational"
    assert results["disconnected"]["state"] == "Closed"
    assert "M140 S500" not in d.logs()

    # a client's heaters are switched off after daemon.manual_heat_timeout_s (3 s here)
    assert d.call("POST", "/api/printer/bed", json_body={"command": "target", "target": 45},
                  key=key)[0] == 204
    d.wait_for(lambda: printer_targets(d)[1] == 45.0, 5, "the bed's target")
    d.wait_for(lambda: printer_targets(d) == (0.0, 0.0), 10, "the safe stop")
    assert "heaters off after a client's heater command" in d.logs()

    # discovery.xml names the same UUID, and it is kept across a restart (the file)
    status, _, body = d.call("GET", "/plugin/discovery/discovery.xml", key=None)
    assert status == 200 and f"<UDN>uuid:{uuid}</UDN>" in body["_raw"].decode()

    # the key is kept hashed, mode 0600; listed and revocable
    keys_file = d.root / "work" / "app-keys.json"
    assert stat.S_IMODE(os.stat(keys_file).st_mode) == 0o600
    assert key not in keys_file.read_text()
    code, listed = cli(d, "--list")
    assert code == 0 and "Home Assistant (user homeassistant)" in listed
    assert d.call("GET", "/api/settings", key=key)[2]["api"]["key"] is None   # not the admin's
    assert d.call("GET", "/api/settings")[2]["api"]["key"] == d.key
    code, revoked = cli(d, "--revoke", "Home Assistant")
    assert code == 0 and "revoked" in revoked
    assert d.call("GET", "/api/job", key=key)[0] == 403
    assert cli(d, "--revoke", "Home Assistant")[0] == 2


def test_octorest_every_call_gets_what_octoprint_would_answer(d):
    from octorest import OctoRest
    from octorest.client import WorkflowAppKeyRequestResult

    c = OctoRest(url=d.url)
    assert c.probe_app_keys_workflow_support()
    # denied: the poll says so (404), no key is made
    person = approve_next(d, "denied app", allow=False)
    assert c.try_get_api_key("denied app", None, 10)[0] == WorkflowAppKeyRequestResult.NOPE
    person.join()
    person = approve_next(d, "octorest")
    result, key = c.try_get_api_key("octorest", None, 10)
    person.join()
    assert result == WorkflowAppKeyRequestResult.GRANTED
    c.load_api_key(key)

    connection = c.connection_info()
    assert connection["current"]["state"] == "Operational" and c.state() == "Operational"
    assert connection["options"]["printerProfiles"][0]["id"] == "_default"
    printer = c.printer()
    assert printer["state"]["flags"]["operational"] and not printer["state"]["flags"]["printing"]
    assert set(c.tool()) == {"tool0"} and set(c.bed()) == {"bed"}
    assert c.sd() == {"ready": False}
    settings = c.settings()
    assert settings["webcam"]["webcamEnabled"] is False and settings["api"]["key"] is None
    profile = c.printer_profiles()["profiles"]["_default"]
    assert profile["volume"]["width"] == 220.0 and profile["volume"]["height"] == 250.0
    assert "slicerd" in c.slicers()
    assert c.users()["users"][0]["name"] == "octorest"
    assert c.system_commands() == {"core": [], "custom": []}
    assert c.logs()["files"] == []

    # files: an upload held (print=false), listed with its analysis, selected and printed
    job = upload_gcode(d, "held.gcode", "G90\nG1 X1 F3000\n", False)
    local = c.files("local")
    assert [f["name"] for f in c.files()["files"]] == [f["name"] for f in local["files"]]
    entry = next(f for f in local["files"] if f["name"] == "held.gcode")
    assert entry["type"] == "machinecode" and entry["refs"]["resource"].endswith("/held.gcode")
    assert c.files_info("local", "held.gcode")["name"] == "held.gcode"
    c.select("held.gcode", print=True)
    d.wait_for(lambda: d.call("GET", f"/api/slicerd/jobs/{job}")[2]["state"] == "done", 30,
               "the selected file to print")
    c.select("held.gcode")
    with pytest.raises(RuntimeError, match="only failed, cancelled or interrupted"):
        c.start()                           # a done file is not printed twice by a click
    # the print Home Assistant cancelled, selected and printed again (a retry)
    c.select("slow.gcode", print=True)
    d.wait_for(lambda: c.job_info()["state"] == "Printing", 30, "the retry to print")
    retry = c.job_info()
    assert retry["job"]["file"]["name"] == "slow.gcode"
    with pytest.raises(RuntimeError, match="409"):
        c.restart()                         # restart acts on a paused job
    c.toggle()
    d.wait_for(lambda: c.job_info()["state"] == "Paused", 10, "the pause")
    c.toggle()
    d.wait_for(lambda: c.job_info()["state"] == "Printing", 10, "the resume")
    c.cancel()
    d.wait_for(lambda: c.job_info()["state"] == "Operational", 30, "the cancel")
    assert d.call("GET", "/api/slicerd/jobs")[2]["recent"][0]["state"] == "cancelled"
    with pytest.raises(RuntimeError, match="409"):
        c.pause()                           # not printing
    with pytest.raises(RuntimeError, match="409"):
        c.cancel()
    with pytest.raises(RuntimeError, match="409"):
        c.restart()
    with pytest.raises(RuntimeError, match="409"):
        c.delete("held.gcode")              # ended: its files are in done/

    # the print head and manual G-code (the allow-list; the profile's limits)
    d.wait_for(lambda: d.call("GET", "/api/job")[2]["state"] == "Operational", 30, "idle")
    c.home(["z"])           # (the virtual printer homes in real time: z is near)
    c.jog(x=1, y=0.5)
    c.gcode("M117 hello")
    c.extrude(1)
    with pytest.raises(RuntimeError, match="manual_gcode_allow"):
        c.gcode("M500")
    with pytest.raises(RuntimeError, match="printer.max_nozzle_temp_c"):
        c.tool_target(400)
    c.tool_target(150)
    c.bed_target(40)
    d.wait_for(lambda: printer_targets(d) == (150.0, 40.0), 10, "the targets")
    history = c.printer(history=True, limit=2)["history"]
    assert len(history) == 2 and set(history[0]) == {"time", "tool0", "bed"}
    with pytest.raises(RuntimeError, match="409"):
        c.sd_init()
    with pytest.raises(RuntimeError, match="404"):
        c.execute_system_command("core", "shutdown")
    logs = d.logs()
    assert "G28 Z" in logs and "G91; G1 X1 Y0.5 F6000; G90" in logs
    assert "M83; G1 E1 F300; M82" in logs
    assert "M117 hello" in logs and "M500" not in logs.split("manual G-code")[-1]


def layered_gcode(layers: int) -> str:
    """A G-code file of ``layers`` layers, each a 10 mm square at the origin
    (0.5 s a side at time scale 1), with slicerd's layer marks."""
    lines = ["G90", "M83", "G1 X0 Y0 F6000"]
    for n in range(layers):
        lines += [";LAYER_CHANGE", f"G1 Z{0.2 * (n + 1):.1f} F600"]
        lines += [f"G1 X{x} Y{y} E0.5 F1200" for x, y in ((10, 0), (10, 10), (0, 10), (0, 0))]
    return "\n".join(lines) + "\n"


def test_the_dashboard_uploads_draws_the_chart_and_layer_and_approves_an_app(d, tmp_path):
    from http_daemon import headless_chromium
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    browser = headless_chromium("--window-size=1400,1000")
    try:
        # an application asks before the page is open: the page shows the request
        status, headers, body = d.call("POST", "/plugin/appkeys/request", key=None,
                                       json_body={"app": "OctoPod"})
        assert status == 201
        poll = urlsplit(headers["Location"]).path
        assert d.call("GET", poll, key=None)[0] == 202
        assert d.call("GET", "/api/slicerd/appkeys", key=None)[0] == 401   # tokens: keyed

        def script(text: str, *args):
            return browser.execute_script(text, *args)

        def field(name: str):
            return script("const e = document.querySelector(`[data-printer=\"sim\"] "
                          "[data-field=\"${arguments[0]}\"]`); return e && (e.dataset.layer "
                          "!== undefined ? [e.dataset.layer, e.dataset.done, e.dataset.moves] "
                          ": e.dataset.points !== undefined ? e.dataset.points : "
                          "e.textContent);", name)

        browser.get(f"{d.url}/?apikey={d.key}")
        wait = WebDriverWait(browser, 30, poll_frequency=0.1)
        wait.until(lambda b: script("return document.querySelector('#connection')"
                                    ".textContent") == "live")
        wait.until(lambda b: script("return !document.getElementById('appkeys').hidden"))
        assert "OctoPod" in script("return document.getElementById('appkeys').textContent")
        script("document.querySelector('[data-app=\"OctoPod\"] .allow').click()")
        wait.until(lambda b: d.call("GET", poll, key=None)[0] == 200)
        # the panel hides when the dashboard hears of the decision (its next event)
        wait.until(lambda b: script("return document.getElementById('appkeys').hidden"))

        # the file picker: the upload starts a job, with its progress row
        path = tmp_path / "layers.gcode"
        path.write_text(layered_gcode(12))
        browser.find_element(By.ID, "upload-input").send_keys(str(path))
        wait.until(lambda b: field("state") == "printing")
        assert "layers.gcode" in script("return document.getElementById('uploads').textContent")
        # a file dropped on the printer's card goes to that printer (its inbox folder)
        script("""
            const dt = new DataTransfer();
            dt.items.add(new File([arguments[0]], "dropped.gcode"));
            const card = document.querySelector('[data-printer="sim"]');
            card.dispatchEvent(new DragEvent("drop", {dataTransfer: dt, bubbles: true,
                                                      cancelable: true}));""",
               "G28\nG1 X5 F600\n")
        wait.until(lambda b: d.job("dropped.gcode") is not None)
        dropped = d.job("dropped.gcode")
        assert dropped["printer"] == "sim"

        # the chart has points; the layer view advances while the print goes on
        wait.until(lambda b: int(field("chart") or 0) >= 2)
        wait.until(lambda b: field("layer-view") and int(field("layer-view")[0]) >= 1)
        first = field("layer-view")
        wait.until(lambda b: (int(field("layer-view")[0]), int(field("layer-view")[1]))
                   > (int(first[0]), int(first[1])))
        later = field("layer-view")
        print("layer view: layer, moves done, moves:", first, "->", later)
        wide = tmp_path / "dashboard-1400x1000.png"
        browser.save_screenshot(str(wide))
        browser.set_window_size(390, 844)
        wait.until(lambda b: script("return document.querySelector('.printer')"
                                    ".getBoundingClientRect().width") <= 390)
        assert script("return document.documentElement.scrollWidth") <= 400   # no sideways
        narrow = tmp_path / "dashboard-390x844.png"
        browser.save_screenshot(str(narrow))
        print("screenshots:", wide, narrow)
        assert script("return document.querySelector('link[rel=icon]').href").endswith(
            "/static/favicon.svg")
        assert d.call("GET", "/static/favicon.svg", key=None)[0] == 200
    finally:
        browser.quit()
        for job in d.call("GET", "/api/slicerd/jobs")[2]["queue"]:
            d.call("POST", f"/api/slicerd/jobs/{job['id']}/cancel")
