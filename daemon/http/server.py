"""The HTTP server: dashboard, native JSON API, OctoPrint-compatible subset.

Runs in the daemon's process, on a thread of its own with an asyncio loop
(aiohttp); every request that reads or changes the daemon's state goes from a
worker thread (``asyncio.to_thread``) through the request API,
:class:`daemon.commands.Commands` (the one path the Unix control socket's
requests take too), and reads nothing of the daemon around it; so the loop
never waits on the job store's lock.

Access: a key that is given (``X-Api-Key``, or ``?apikey=`` on a ``GET``: the
browser's ``EventSource`` and ``<img>`` cannot set headers) and wrong is 403
on every path. Without a key: the dashboard's page and its static files are
served to anyone (they hold no data); a request that changes anything is 401;
a read is 401 too unless ``daemon.http_read_without_key`` is on and the
request comes from loopback and names a loopback host (a page from elsewhere
that a browser points at ``127.0.0.1`` by DNS rebinding names its own host).
Every error is a JSON object ``{"error": "..."}``. A refusal's status code
comes from its kind (:class:`daemon.api.ErrorKind`, :data:`STATUS`): a request
that cannot be read (a job id out of range, a body that is not JSON) is a 400
of one line, an unknown job or printer a 404, what the job's or printer's
state does not allow now (or the daemon does not take) a 409. A client that
goes away is one log line; a bug is logged with its traceback and the client
gets one line.
"""

from __future__ import annotations

import asyncio
import hmac
import io
import json
import logging
import os
import socket
import threading
import time
from pathlib import Path
from urllib.parse import quote, unquote

from aiohttp import web
from aiohttp.web_middlewares import normalize_path_middleware
from aiohttp.web_urldispatcher import _default_expect_handler
from aiohttp_sse import sse_response

from daemon.api import ApiError, ErrorKind, Request, job_id, queue_position, read_json
from daemon.http import octoprint
from daemon.http.announce import announce, withdraw
from daemon.http.gcode_info import LayerIndex, largest_thumbnail, layer_index, layer_moves
from daemon.http.clients import OctoPrintClients
from daemon.http.keys import (ApiKeyError, AppKey, app_keys_path, find_app_key, instance_uuid,
                              key_path, load_app_keys, load_or_create)
from daemon.http.preview import cached_svg
from daemon.http.uploads import Upload, UploadError, inbox_folder, safe_name, too_large
from daemon.intake import GCODE_SUFFIXES, MODEL_SUFFIXES
from daemon.job_store import TERMINAL, Job, JobState
from daemon.settings import http_address, is_loopback
from daemon.sidecar import SidecarError
from gcode.errors import InputError

log = logging.getLogger("slicerd.http")

STATIC = Path(__file__).with_name("static")
URL_FILE = "http-url"           # WORK/http-url: the address the server listens on
SNAPSHOT_PERIOD_S = 0.5         # the event stream's status is looked at this often
MAX_FIELD_BYTES = 4096          # a multipart field other than the file
MAX_JSON_BYTES = 64 * 1024
FORM_ALLOWANCE_BYTES = 64 * 1024    # an upload's form around its file (boundaries, fields)
SUFFIXES = MODEL_SUFFIXES + GCODE_SUFFIXES
# the status code of each kind of refusal the request API gives
STATUS = {ErrorKind.BAD_INPUT: 400, ErrorKind.NOT_FOUND: 404, ErrorKind.CONFLICT: 409,
          ErrorKind.REFUSED: 409}


def _text(fh):
    """A binary file as lines of text (UTF-8, undecodable bytes replaced)."""
    return io.TextIOWrapper(fh, encoding="utf-8", errors="replace")


class HttpError(Exception):
    """A request the HTTP side refuses itself (the key, the body): its
    status and one line."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


class ClientGone(ConnectionResetError):
    """The client went away mid-request: one line for the log."""


def _error(status: int, message: str) -> web.Response:
    return web.json_response({"error": message}, status=status)


def _truthy(text: str | None) -> bool:
    return (text or "").strip().lower() in ("true", "yes", "y", "1", "on")


class HttpFace(OctoPrintClients):
    """The HTTP face over the request API (``start``/``close``); ``api`` is a
    :class:`daemon.commands.Commands`; the OctoPrint clients' routes come from
    :class:`daemon.http.clients.OctoPrintClients`."""

    def __init__(self, api):
        self.api = api
        self.settings = api.settings
        self.url: str | None = None
        self.key: str | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._clients: set[asyncio.Queue] = set()
        self._last_status: str | None = None
        self._layers: dict[str, tuple[float, LayerIndex]] = {}
        self._preview_lock = threading.Lock()
        self.uuid: str | None = None
        self._app_keys: tuple[float | None, list[AppKey]] = (None, [])
        self._clients_init()

    # -- start and stop ----------------------------------------------------------

    def start(self) -> None:
        host, port = http_address(self.settings.http_listen)
        work = self.api.work
        try:
            self.key, created = load_or_create(work)
            self.uuid = instance_uuid(work)
        except (ApiKeyError, OSError) as exc:
            log.warning("http: %s; the daemon runs without its HTTP face", exc)
            return
        if created:
            log.info("http: API key %s (made now, kept in %s; `slicerd api-key` shows it again)",
                     self.key, key_path(work))
        self.api.add_listener(self._on_event)
        self._thread = threading.Thread(target=asyncio.run, args=(self._main(host, port),),
                                        name="http", daemon=True)
        self._thread.start()
        self._ready.wait(15)

    async def _main(self, host: str, port: int) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        runner = web.AppRunner(self.make_app(), access_log=None, shutdown_timeout=1.0)
        await runner.setup()
        site = web.TCPSite(runner, host, port)
        try:
            await site.start()
        except OSError as exc:
            log.warning("http: cannot listen on %s: %s; the daemon runs without its HTTP face "
                        "(daemon.http_listen)", self.settings.http_listen,
                        exc.strerror or exc)
            await runner.cleanup()
            self._ready.set()
            return
        bound = runner.addresses[0]
        shown = f"[{bound[0]}]" if ":" in bound[0] else bound[0]
        self.url = f"http://{shown}:{bound[1]}"
        url_file = self.api.work / URL_FILE
        tmp = url_file.with_name(URL_FILE + ".tmp")
        tmp.write_text(self.url + "\n", encoding="utf-8")
        os.replace(tmp, url_file)           # whole or not there, for a reader
        log.info("http: dashboard and API on %s/", self.url)
        zeroconf = None
        if self.settings.http_zeroconf:
            zeroconf = await announce(bound[0], bound[1], self.uuid,
                                      f"slicerd on {socket.gethostname()}")
        self._ready.set()
        ticker = asyncio.create_task(self._broadcast())
        sampler = asyncio.create_task(self.sample_temperatures())
        try:
            await self._stop.wait()
        finally:
            ticker.cancel()
            sampler.cancel()
            await withdraw(zeroconf)
            for queue in list(self._clients):
                queue.put_nowait(None)
            await runner.cleanup()
            url_file.unlink(missing_ok=True)

    def close(self) -> None:
        if self._loop is not None and self._stop is not None:
            try:
                self._loop.call_soon_threadsafe(self._stop.set)
            except RuntimeError:
                pass            # the loop has ended already
        if self._thread is not None:
            self._thread.join(5)

    # -- the application -----------------------------------------------------------

    def make_app(self) -> web.Application:
        app = web.Application(middlewares=[
            # a path with doubled slashes (pyoctoprintapi's ``//api/printer/bed``): a 308
            # to the path with single ones (a client follows it with its body)
            normalize_path_middleware(append_slash=False, merge_slashes=True,
                                      redirect_class=web.HTTPPermanentRedirect),
            self._errors, self._auth],
                              client_max_size=MAX_JSON_BYTES)
        r = app.router
        # the page and its files: public (no data in them; the page asks for the key)
        self._public = {r.add_get("/", self.index).resource, r.add_static("/static/", STATIC)}
        # the OctoPrint clients' calls; the appkeys flow and discovery are public
        # (the appkeys flow's request is a POST anyone may make: a person decides)
        self._open = self.add_client_routes(r)
        self._public |= self._open
        # OctoPrint's subset
        r.add_get("/api/version", self.op_version)
        r.add_get("/api/server", self.op_server)
        r.add_post("/api/files/local", self.op_upload, expect_handler=self._expect_upload)
        r.add_get("/api/files/local/{path:.+}", self.op_file)
        r.add_get("/api/job", self.op_job)
        r.add_get("/api/printer", self.op_printer)
        # native
        n = "/api/slicerd"
        r.add_get(f"{n}/status", self.status)
        r.add_get(f"{n}/events", self.events)
        r.add_get(f"{n}/jobs", self.jobs)
        r.add_get(f"{n}/jobs/{{id}}", self.job)
        r.add_get(f"{n}/jobs/{{id}}/thumbnail.png", self.thumbnail)
        r.add_get(f"{n}/jobs/{{id}}/preview.svg", self.preview)
        r.add_get(f"{n}/jobs/{{id}}/layers/{{layer:[0-9]{{1,7}}}}", self.layer_moves)
        r.add_post(f"{n}/jobs/{{id}}/{{action:cancel|retry|move}}", self.job_action)
        r.add_get(f"{n}/printers", self.printers)
        r.add_post(f"{n}/printers/{{name}}/{{action:pause|resume|ready}}", self.printer_action)
        r.add_get(f"{n}/history", self.history)
        return app

    @web.middleware
    async def _errors(self, request: web.Request, handler):
        try:
            return await handler(request)
        except ApiError as exc:         # a bad request (RequestError) too
            return _error(STATUS[exc.kind], str(exc))
        except (HttpError, UploadError) as exc:
            return _error(exc.status, str(exc))
        except ClientGone as exc:
            log.info("http: %s %s: %s", request.method, request.path, exc)
            return web.Response(status=499)     # never seen: there is nobody to send it to
        except ConnectionResetError as exc:     # aiohttp's ClientConnectionResetError too
            log.info("http: %s %s: the client went away (%s)", request.method, request.path,
                     exc)
            return web.Response(status=499)
        except web.HTTPException as exc:
            if exc.status < 400:
                raise
            text = {404: f"no such resource: {request.method} {request.path}",
                    405: f"{request.method} is not allowed on {request.path}",
                    413: f"request body larger than {MAX_JSON_BYTES // 1024} KB"}.get(
                        exc.status, exc.reason)
            return _error(exc.status, text)
        except asyncio.CancelledError:
            raise
        except Exception as exc:   # a bug: logged whole, one line to the client
            log.exception("http: %s %s failed", request.method, request.path)
            return _error(500, f"internal error: {type(exc).__name__}: {exc}")

    def _read_free(self, request: web.Request) -> bool:
        if not self.settings.http_read_without_key:
            return False
        return is_loopback(request.remote or "") and is_loopback(request.url.host or "")

    def _refusal(self, request: web.Request) -> HttpError | None:
        """Why ``request`` may not go on (401, 403), or None. A key that is
        given is checked whatever the path and the peer."""
        reading = request.method in ("GET", "HEAD")
        given = request.headers.get("X-Api-Key") or (request.query.get("apikey")
                                                     if reading else None)
        if given:
            if hmac.compare_digest(given.encode("utf-8", "replace"), self.key.encode()):
                request["key_kind"] = "admin"
                return None
            app = find_app_key(self.app_keys(), given)
            if app is not None:
                request["key_kind"], request["app_key"] = "app", app
                return None
            return HttpError(403, "the API key given (X-Api-Key or ?apikey=) does not match "
                                 "this daemon's (`slicerd api-key` shows it) nor an "
                                 "application's (`slicerd api-key --list`)")
        resource = request.match_info.route.resource
        if resource in self._open or (reading and (resource in self._public
                                                   or self._read_free(request))):
            return None
        return HttpError(401, f"{request.method} {request.path} needs the API key in an "
                             f"X-Api-Key header (`slicerd api-key` shows it)")

    def app_keys(self) -> list[AppKey]:
        """The application keys, read again whenever the file changed (a
        ``slicerd api-key --revoke`` holds at once); none when it cannot be read
        (said in the log)."""
        path = app_keys_path(self.api.work)
        try:
            mtime = os.stat(path).st_mtime_ns
        except OSError:
            mtime = None
        if mtime != self._app_keys[0]:
            try:
                self._app_keys = (mtime, load_app_keys(self.api.work))
            except ApiKeyError as exc:
                log.warning("http: %s; no application key is accepted", exc)
                self._app_keys = (mtime, [])
        return self._app_keys[1]

    @web.middleware
    async def _auth(self, request: web.Request, handler):
        refusal = self._refusal(request)
        if refusal is not None:
            raise refusal
        return await handler(request)

    # -- calls into the request API (off the loop) ------------------------------------

    async def _call(self, fn, *args):
        return await asyncio.to_thread(fn, *args)

    async def _control(self, request_: Request) -> web.Response:
        """A command; its answer is the control socket's reply, a refusal
        goes to :meth:`_errors` with its kind."""
        answer = await self._call(self.api.handle, request_)
        return web.json_response(answer.as_dict())

    async def _job(self, request: web.Request) -> Job:
        text = request.match_info["id"]
        ident = job_id(int(text) if text.isascii() and text.isdigit() and len(text) <= 40
                       else text)
        return await self._call(self.api.job, ident)

    # -- OctoPrint -------------------------------------------------------------------

    async def op_version(self, request: web.Request) -> web.Response:
        return web.json_response(octoprint.version())

    async def op_server(self, request: web.Request) -> web.Response:
        return web.json_response({"version": octoprint.SERVER_VERSION, "safemode": None})

    async def op_job(self, request: web.Request) -> web.Response:
        def build():
            printer = octoprint.pick_printer(self.api.status()["printers"])
            job = None
            if printer is not None and printer.get("job") is not None:
                record = self.api.job(printer["job"])
                job = dict(record.summary(), result=record.result,
                           size_bytes=record.size_bytes)
            return octoprint.job_reply(printer, job)
        return web.json_response(await self._call(build))

    async def op_printer(self, request: web.Request) -> web.Response:
        printer = octoprint.pick_printer((await self._call(self.api.status))["printers"])
        if printer is None or printer.get("state") in ("offline", "halted"):
            halted = (printer or {}).get("halted")
            raise ApiError(ErrorKind.CONFLICT, "Printer is not operational"
                           + (f": halted: {halted['reason']}" if halted else
                              f": {printer.get('offline_reason')}" if printer else
                              " (no printer configured)"))
        reply = self._with_history(request, printer, octoprint.printer_reply(printer),
                                   ("tool0", "bed"))
        for part in request.query.get("exclude", "").split(","):
            reply.pop(part.strip(), None)       # temperature, sd, state
        return web.json_response(reply)

    async def op_file(self, request: web.Request) -> web.Response:
        path = request.match_info["path"]
        name = path.rsplit("/", 1)[-1]

        def find():
            return next((j for j in self.api.recent(200) if j.source_name == name), None)
        job = await self._call(find)
        if job is None:
            if not await self._call(self.api.in_inbox, path):
                raise ApiError(ErrorKind.NOT_FOUND, f"no file {path!r}")
            return web.json_response({"name": name, "path": path, "origin": "local",
                                      "slicerd": {"state": "in the inbox"}})
        return web.json_response({"name": name, "path": path, "origin": "local",
                                  "slicerd": job.summary()})

    def _upload_limit(self, request: web.Request) -> UploadError | None:
        """413 when the request says (Content-Length) it is larger than an
        upload may be, before a byte of its body is read."""
        max_bytes = int(self.settings.http_max_upload_mb * 1048576)
        length = request.content_length
        if length is not None and length > max_bytes + FORM_ALLOWANCE_BYTES:
            return too_large(max_bytes)
        return None

    async def _expect_upload(self, request: web.Request) -> web.Response | None:
        """``Expect: 100-continue`` (libcurl's, for larger bodies): a refusal is
        the answer instead of the 100, so the client never sends the body."""
        refusal = self._refusal(request) or self._upload_limit(request)
        if refusal is not None:
            return _error(refusal.status, str(refusal))
        return await _default_expect_handler(request)

    async def op_upload(self, request: web.Request) -> web.Response:
        refusal = self._upload_limit(request)
        if refusal is not None:
            raise refusal
        if request.content_type != "multipart/form-data":
            raise ApiError(ErrorKind.BAD_INPUT,
                           "expected multipart/form-data with a file field named 'file'")
        api = self.api
        reader = await request.multipart()
        fields: dict[str, str] = {}
        upload: Upload | None = None
        name = None
        try:
            async for part in reader:
                if part.name == "file":
                    if upload is not None:
                        raise ApiError(ErrorKind.BAD_INPUT, "more than one 'file' field")
                    # some clients (aiohttp's) percent-encode the name: decoded first
                    name = safe_name(unquote(part.filename or ""), SUFFIXES)
                    await self._call(self._refuse_printing, name)
                    upload = await self._call(Upload, api.inbox,
                                              int(self.settings.http_max_upload_mb * 1048576))
                    while chunk := await part.read_chunk(256 * 1024):
                        await self._call(upload.write, chunk)
                else:
                    data = bytearray()
                    while chunk := await part.read_chunk(MAX_FIELD_BYTES):
                        data += chunk
                        if len(data) > MAX_FIELD_BYTES:
                            raise ApiError(ErrorKind.BAD_INPUT,
                                           f"field {part.name!r}: longer than "
                                           f"{MAX_FIELD_BYTES} bytes")
                    fields[part.name or ""] = data.decode("utf-8", "replace")
            if upload is None:
                raise ApiError(ErrorKind.BAD_INPUT,
                               "no file included (expected a multipart field named 'file')")
            folder = inbox_folder(fields.get("path", ""), api.folders())
            hold = not _truthy(fields.get("print"))
            await self._call(self._refuse_printing, name)
            claimed = await self._call(upload.claim, api.claimed, folder, name, hold)
        except ConnectionResetError as exc:
            if upload is not None:
                upload.discard()
            raise ClientGone(f"{name or 'an upload'}: cut off by the client after "
                             f"{upload.size_bytes if upload else 0} bytes; nothing kept "
                             f"({exc})") from None
        except BaseException:
            if upload is not None:
                upload.discard()
            raise
        job = await self._call(api.take, claimed)
        relative = "/".join((*folder, name))
        if job is None:                 # a bug while recording it: the claim was set aside
            raise HttpError(500, f"{relative}: internal error while taking it; the daemon's "
                                f"log has the traceback")
        if job.state == JobState.FAILED:       # refused as a dropped file would be: said here
            raise ApiError(ErrorKind.REFUSED, f"{job.reason} (job {job.id})")
        log.info("http: %s uploaded (%d bytes): job %d%s", relative, upload.size_bytes, job.id,
                 ", held for slicerd ready (print=false)" if hold else "")
        location = f"{request.scheme}://{request.host}/api/files/local/{quote(relative)}"
        entry = {"name": name, "path": relative, "display": name,
                 "origin": "local", "size": upload.size_bytes, "date": int(time.time()),
                 "refs": {"resource": location}}
        return web.json_response({"files": {"local": entry}, "done": True,
                                  "slicerd": {"job": job.id, "path": relative, "hold": hold}},
                                 status=201, headers={"Location": location})

    def _refuse_printing(self, name: str) -> None:
        for job in self.api.jobs(states=[JobState.PRINTING]):
            if job.source_name == name:
                raise ApiError(ErrorKind.CONFLICT,
                               f"{name} is being printed (job {job.id} on {job.printer}); "
                               f"upload it under another name or after the print")

    # -- native: reads -----------------------------------------------------------------

    def snapshot(self) -> dict:
        """What the dashboard shows: printers (with the layer printing), the
        queue, recent jobs."""
        api = self.api
        status = api.status()
        for printer in status["printers"]:
            printer["file"] = printer["layer"] = printer["layers"] = None
            if printer.get("job") is None:
                continue
            job = api.job(printer["job"])
            printer["file"] = job.source_name
            index = self._layer_index(job.gcode_path)
            if index is not None and index.layers:
                done = (printer.get("progress") or {}).get("lines_done") or 0
                printer["layer"], printer["layers"] = index.layer_at(done), index.layers
        queue = api.queue(status["printers"])
        for row in queue:
            row["hold"] = bool(api.job(row["id"]).options.get("hold"))
        return {"printers": status["printers"], "queue": queue, "recent": status["recent"],
                "counts": status["counts"], "stopping": status["stopping"],
                "farm": status.get("farm")}

    def _layer_index(self, path: str | None) -> LayerIndex | None:
        if not path:
            return None
        try:
            mtime = os.stat(path).st_mtime
        except OSError:
            return None
        cached = self._layers.get(path)
        if cached is None or cached[0] != mtime:
            try:
                fh = self.api.open_file(path)
            except OSError:
                return None
            with _text(fh) as lines:
                cached = (mtime, layer_index(lines))
            self._layers = {path: cached}       # the printing files only
        return cached[1]

    async def index(self, request: web.Request) -> web.Response:
        return web.FileResponse(STATIC / "index.html")

    async def status(self, request: web.Request) -> web.Response:
        return web.json_response(await self._call(self.snapshot))

    async def jobs(self, request: web.Request) -> web.Response:
        def build():
            return {"queue": self.api.queue(),
                    "recent": [j.summary() for j in self.api.recent(50) if j.state in TERMINAL]}
        return web.json_response(await self._call(build))

    async def job(self, request: web.Request) -> web.Response:
        job = await self._job(request)
        base = f"/api/slicerd/jobs/{job.id}"

        def build():
            result = job.result or {}
            events = [{"at": at, "state": state, "note": note}
                      for at, state, note in self.api.events(job.id)]
            return dict(job.summary(), options=job.options, result=result, events=events,
                        orientation_terms=result.get("orientation_terms"),
                        thumbnail=(f"{base}/thumbnail.png" if self._thumbnail_of(job)
                                   else None),
                        preview=(f"{base}/preview.svg" if job.kind == "model" and
                                 result.get("direction") else None))
        return web.json_response(await self._call(build))

    def _open_gcode(self, job: Job):
        """The job's G-code file, opened as text without following a link
        (:meth:`daemon.commands.Commands.open_gcode`), or None."""
        fh = self.api.open_gcode(job)
        return _text(fh) if fh is not None else None

    def _thumbnail_of(self, job: Job):
        lines = self._open_gcode(job)
        if lines is None:
            return None
        with lines:
            return largest_thumbnail(lines)

    async def thumbnail(self, request: web.Request) -> web.Response:
        job = await self._job(request)
        thumb = await self._call(self._thumbnail_of, job)
        if thumb is None:
            raise ApiError(ErrorKind.NOT_FOUND, f"job {job.id}: its G-code has no thumbnail")
        return web.Response(body=thumb.png, content_type="image/png",
                            headers={"X-Thumbnail-Size": f"{thumb.width_px}x{thumb.height_px}"})

    async def layer_moves(self, request: web.Request) -> web.Response:
        """One layer's moves from the job's G-code (the printer card's live layer
        view): segments ``[x0, y0, x1, y1, command, extruding]`` and the bed."""
        job = await self._job(request)
        layer = int(request.match_info["layer"])

        def build():
            lines = self._open_gcode(job)
            if lines is None:
                raise ApiError(ErrorKind.NOT_FOUND, f"job {job.id}: no G-code (yet)")
            with lines:
                moves = layer_moves(lines, layer)
            if not 1 <= layer <= moves.layers:
                raise ApiError(ErrorKind.NOT_FOUND, f"job {job.id}: no layer {layer} (it has "
                                                    f"{moves.layers})")
            printer = self.api.printer_settings(job.printer) if job.printer else None
            return {"job": job.id, "layer": layer, "layers": moves.layers,
                    "bed": ({"x_mm": printer.bed_x_mm, "y_mm": printer.bed_y_mm}
                            if printer else None),
                    "segments": [list(s) for s in moves.segments]}
        return web.json_response(await self._call(build))

    async def preview(self, request: web.Request) -> web.Response:
        job = await self._job(request)
        result = job.result or {}
        if job.kind != "model" or not result.get("direction"):
            raise ApiError(ErrorKind.NOT_FOUND, f"job {job.id}: no layer preview ("
                           + ("a G-code file" if job.kind == "gcode" else "not sliced yet")
                           + ")")
        model = await self._call(self.api.open_model, job)

        def build():
            with self._preview_lock, model:     # one at a time: it slices
                return cached_svg(self.api.preview_path(job), Path(job.source_name),
                                  self.api.slicing_config(job), result["direction"],
                                  result["layer_height_mm"], model)
        try:
            text = await self._call(build)
        except (InputError, SidecarError) as exc:
            raise HttpError(422, f"job {job.id}: no layer preview: {exc}") from None
        return web.Response(text=text, content_type="image/svg+xml")

    async def printers(self, request: web.Request) -> web.Response:
        return web.json_response({"printers": (await self._call(self.snapshot))["printers"]})

    async def history(self, request: web.Request) -> web.Response:
        return web.json_response({"history": await self._call(self.api.history)})

    async def events(self, request: web.Request) -> web.StreamResponse:
        """Server-Sent Events: ``status`` (the dashboard's snapshot, whenever it
        changed) and ``job`` (each job event as ``daemon.on_event`` gets it)."""
        queue: asyncio.Queue = asyncio.Queue(maxsize=256)
        first = json.dumps(await self._call(self.snapshot))
        async with sse_response(request) as stream:
            self._clients.add(queue)
            try:
                await stream.send(first, event="status")
                while stream.is_connected():
                    try:    # a client gone is seen within a ping's time (aiohttp-sse pings)
                        item = await asyncio.wait_for(queue.get(), 15)
                    except asyncio.TimeoutError:
                        continue
                    if item is None:
                        break
                    await stream.send(item[1], event=item[0])
            except (ConnectionResetError, TimeoutError) as exc:
                # a tab closed (reset), or a client that stopped reading (aiohttp-sse's
                # send timeout): routine
                log.debug("http: event stream to %s closed (%s)", request.remote,
                          type(exc).__name__)
            finally:
                self._clients.discard(queue)
        return stream

    def _push(self, kind: str, data: str) -> None:
        for queue in list(self._clients):
            if queue.full():
                self._clients.discard(queue)   # a client that stopped reading: dropped
            else:
                queue.put_nowait((kind, data))

    def _on_event(self, kind: str, fields: dict) -> None:
        """A listener of the daemon's job events (any thread): hand the event to the loop."""
        loop = self._loop
        if loop is None or not self._clients:
            return
        data = json.dumps(dict(fields, event=kind), default=str)
        try:
            loop.call_soon_threadsafe(self._push, "job", data)
        except RuntimeError:
            pass

    async def _broadcast(self) -> None:
        while True:
            await asyncio.sleep(SNAPSHOT_PERIOD_S)
            if not self._clients:
                self._last_status = None
                continue
            try:
                text = json.dumps(await self._call(self.snapshot))
            except Exception:
                log.exception("http: status for the event stream failed")
                continue
            if text != self._last_status:
                self._last_status = text
                self._push("status", text)

    # -- native: changes ---------------------------------------------------------------

    async def _json_body(self, request: web.Request) -> dict:
        if not request.can_read_body:
            return {}
        body = read_json(await request.read(), "the request body")
        if not isinstance(body, dict):
            raise ApiError(ErrorKind.BAD_INPUT, "expected a JSON object")
        return body

    async def job_action(self, request: web.Request) -> web.Response:
        job = await self._job(request)
        action = request.match_info["action"]
        position = None
        if action == "move":
            position = queue_position((await self._json_body(request)).get("position"))
        return await self._control(Request(action, job=job.id, position=position))

    async def printer_action(self, request: web.Request) -> web.Response:
        name = request.match_info["name"]
        action = request.match_info["action"]
        printer = await self._call(self.api.printer, name)      # 404 for no such printer
        if action == "ready":
            return await self._control(Request("ready", printer=name))
        if printer["job"] is None:
            raise ApiError(ErrorKind.CONFLICT,
                           f"printer {name} is not printing; {action} acts on a print")
        return await self._control(Request(action, job=printer["job"]))
