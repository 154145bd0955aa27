"""The real daemon (``slicerd run`` as a process) with its HTTP face on a free
port and the built-in virtual printer, and clients that behave as PrusaSlicer's
OctoPrint upload and a browser do: shared by the HTTP end-to-end tests."""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import aiohttp
import pytest
import trimesh
from profiles import QUICK

SAMPLE = Path(__file__).resolve().parents[1] / "gcode" / "samples" / "tilted-cube.stl"

FAST = """
daemon:
  stable_time_s: 0.2
  poll_interval_s: 0.2
  http_listen: "127.0.0.1:0"
{daemon}""" + QUICK + """printers:
  - name: sim
    port: virtual
    virtual_time_scale: {scale}
"""


class Daemon:
    """One ``slicerd run`` in a temp folder; its HTTP address from WORK/http-url."""

    def __init__(self, root: Path, time_scale: float, sections: str = "", **daemon):
        """``sections``: more of the config file (YAML sections besides ``daemon:``)."""
        self.root = root
        (root / "slicerd.yaml").write_text(FAST.format(
            scale=time_scale, daemon="".join(f"  {k}: {json.dumps(v)}\n"
                                             for k, v in daemon.items())) + sections)
        env = {k: v for k, v in os.environ.items() if k != "JOURNAL_STREAM"}
        self.log = open(root / "daemon.log", "wb")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "daemon.cli", "run", "--config", "slicerd.yaml"],
            cwd=root, stdout=self.log, stderr=subprocess.STDOUT, env=env)

    def wait_ready(self) -> "Daemon":
        url_file = self.root / "work" / "http-url"
        self.wait_for(url_file.is_file, 60, "the HTTP face to listen")
        self.url = url_file.read_text().strip()
        self.key = (self.root / "work" / "api-key").read_text().strip()
        return self

    @property
    def inbox(self) -> Path:
        return self.root / "inbox"

    def logs(self) -> str:
        return (self.root / "daemon.log").read_text(errors="replace")

    def wait_for(self, predicate, timeout_s: float, what: str):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(f"daemon exited {self.proc.returncode}:\n{self.logs()}")
            value = predicate()
            if value:
                return value
            time.sleep(0.1)
        raise AssertionError(f"timed out waiting for {what}\n{self.logs()[-5000:]}")

    def call(self, method: str, path: str, *, key: str | None = "", data=None,
             json_body=None, headers: dict | None = None, **options
             ) -> tuple[int, dict, dict]:
        """One request; ``key=""`` sends this daemon's key, None none;
        ``options`` go to aiohttp's ``request`` (``expect100=True``)."""
        headers = dict(headers or {})
        if key is not None:
            headers["X-Api-Key"] = key or self.key

        async def go():
            async with aiohttp.ClientSession() as session:
                async with session.request(method, self.url + path, data=data,
                                           json=json_body, headers=headers,
                                           **options) as reply:
                    body = await reply.read()
                    try:
                        parsed = json.loads(body)
                    except ValueError:
                        parsed = {"_raw": body}
                    return reply.status, dict(reply.headers), parsed
        return asyncio.run(go())

    def job(self, name: str) -> dict | None:
        _, _, jobs = self.call("GET", "/api/slicerd/jobs")
        found = [j for j in jobs["queue"] + jobs["recent"] if j["file"] == name]
        return found[-1] if found else None

    def stop(self) -> int:
        self.proc.send_signal(signal.SIGTERM)
        rc = self.proc.wait(30)
        self.log.close()
        return rc


@pytest.fixture
def daemon(tmp_path):
    started = []

    def make(time_scale: float, **daemon_settings) -> Daemon:
        """A daemon whose printer runs at ``time_scale``, with these
        ``daemon:`` settings besides the quick ones."""
        root = tmp_path / f"d{len(started)}"
        root.mkdir()
        started.append(Daemon(root, time_scale, **daemon_settings))
        return started[-1].wait_ready()

    yield make
    for d in started:
        if d.proc.poll() is None:
            d.proc.kill()
            d.proc.wait(10)


def box_stl(path: Path, size_mm: float) -> Path:
    trimesh.creation.box(extents=(size_mm, size_mm, size_mm / 2)).export(path)
    return path


def prusaslicer_upload(d: Daemon, path: Path, filename: str, *, key: str | None = "",
                       print_: bool = True, folder: str = "") -> tuple[int, dict, dict]:
    """What PrusaSlicer's OctoPrint host does on "Upload and Print": the
    version check, then one multipart POST (fields print, path, file), with
    ``Expect: 100-continue`` as libcurl sends it before a larger body."""
    status, _, version = d.call("GET", "/api/version", key=key,
                                headers={"User-Agent": "PrusaSlicer/2.7.1"})
    if status != 200:
        return status, {}, version
    assert version["text"].startswith("OctoPrint")
    # libcurl's form (curl_mime) as PrusaSlicer fills it: the fields in this order, the
    # file name as given (not percent-encoded, as aiohttp's FormData would)
    form = aiohttp.MultipartWriter("form-data")
    for name, value in (("print", "true" if print_ else "false"), ("path", folder)):
        form.append(value, {"Content-Type": "text/plain"}).set_content_disposition(
            "form-data", name=name)
    form.append(path.read_bytes(), {"Content-Type": "application/octet-stream"}) \
        .set_content_disposition("form-data", quote_fields=False, name="file",
                                 filename=filename)
    return d.call("POST", "/api/files/local", key=key, data=form,
                  headers={"User-Agent": "PrusaSlicer/2.7.1"}, expect100=True)


def headless_chromium(*arguments: str):
    """Debian's chromium under selenium (its chromedriver given by path:
    nothing is downloaded); skips saying what to install when it is absent."""
    chromium, driver_path = shutil.which("chromium"), shutil.which("chromedriver")
    if not chromium or not driver_path:
        pytest.skip("no browser: install Debian's chromium and chromium-driver "
                    "(.ci/run does)")
    webdriver = pytest.importorskip("selenium.webdriver")
    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--window-size=1280,1700", *arguments):
        options.add_argument(arg)
    return webdriver.Chrome(service=webdriver.ChromeService(executable_path=driver_path),
                            options=options)


class EventStream:
    """The daemon's event stream (``GET /api/slicerd/events``) read on a thread
    of its own from a plain socket, as ``(event, data)`` pairs as they come."""

    def __init__(self, d: Daemon):
        import socket
        import threading
        from urllib.parse import urlsplit

        url = urlsplit(d.url)
        self._sock = socket.create_connection((url.hostname, url.port), timeout=120)
        self._sock.sendall(f"GET /api/slicerd/events HTTP/1.1\r\nHost: {url.netloc}\r\n"
                           f"X-Api-Key: {d.key}\r\n\r\n".encode())
        self.events: list[tuple[str, dict]] = []
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        buffer = b""
        try:
            while chunk := self._sock.recv(65536):
                buffer += chunk
                while b"\r\n\r\n" in buffer or b"\n\n" in buffer:
                    cut = min(i for i in (buffer.find(b"\r\n\r\n"), buffer.find(b"\n\n"))
                              if i >= 0)
                    block, buffer = buffer[:cut], buffer[cut:].lstrip(b"\r\n")
                    fields = dict(line.split(": ", 1) for line in
                                  block.decode().replace("\r\n", "\n").split("\n")
                                  if line.startswith(("event: ", "data: ")))
                    if "event" in fields and "data" in fields:
                        self.events.append((fields["event"], json.loads(fields["data"])))
        except OSError:
            pass

    def jobs(self, kind: str, file: str) -> list[dict]:
        """The ``job`` events of one kind for one file, in order."""
        return [data for event, data in list(self.events)
                if event == "job" and data.get("event") == kind and data.get("file") == file]

    def close(self) -> None:
        self._sock.close()
        self._thread.join(5)
