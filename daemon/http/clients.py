"""The OctoPrint API the clients around a printer call (Home Assistant's
integration, phone apps, Cura's OctoPrint Connection, octorest), and the
appkeys and discovery plugins, as routes of :class:`daemon.http.server.HttpFace`.

OctoPrint drives one printer: these calls act on the printer that is printing,
else the first one (:func:`daemon.http.octoprint.pick_printer`). Every call
that changes something takes the request API's one path
(:meth:`daemon.commands.Commands.handle`: ``pause``, ``resume``, ``cancel``,
``retry``, ``ready``, and a client's manual ``gcode``, ``connect`` and
``disconnect``); a success is OctoPrint's ``204 No Content``.

Application keys (the appkeys plugin's flow): a client probes
(``/plugin/appkeys/probe``, 204), asks (``POST /plugin/appkeys/request``,
201 with the polling URL in ``Location``) and polls
(``/plugin/appkeys/request/<token>``: 202 while nobody has decided, 200 with
``api_key`` once a person allowed it on the dashboard, 404 once denied or
timed out). A key is made per application, shown once, and kept hashed
(:mod:`daemon.http.keys`); ``slicerd api-key --list`` / ``--revoke`` manage
them.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import secrets
import shutil
import time
from dataclasses import dataclass, field

from aiohttp import web

from daemon.api import ApiError, ErrorKind, Request
from daemon.http import octoprint
from daemon.http.keys import add_app_key
from daemon.job_store import TERMINAL, JobState

log = logging.getLogger("slicerd.http")

APPKEY_REQUEST_TIMEOUT_S = 60.0     # a request nobody polled for this long is dropped
APPKEY_DECIDE_TIMEOUT_S = 600.0     # a request nobody decided on this long is dropped
TEMPERATURE_SAMPLE_S = 2.0          # the temperature history's period
TEMPERATURE_HISTORY = 900           # samples kept: 30 minutes
MAX_JOG_MM = 1000.0
RESTART_WAIT_S = 20.0               # a restart waits this long for the cancel to end the job


@dataclass
class AppKeyRequest:
    """One application's pending request for a key."""

    token: str
    app: str
    user: str
    asked_at: float
    polled_at: float
    decision: bool | None = None
    key: str | None = field(default=None, repr=False)

    def shown(self) -> dict:
        return {"token": self.token, "app": self.app, "user": self.user,
                "asked_at": self.asked_at}


def _number(body: dict, name: str, *, low: float | None = None, high: float | None = None
            ) -> float:
    value = body.get(name)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ApiError(ErrorKind.BAD_INPUT, f"{name} {value!r}: expected a number")
    if (low is not None and value < low) or (high is not None and value > high):
        raise ApiError(ErrorKind.BAD_INPUT, f"{name} {value!r}: expected {low:g} to {high:g}")
    return float(value)


class OctoPrintClients:
    """The routes (a mixin of :class:`daemon.http.server.HttpFace`, which gives
    ``api``, ``settings``, ``work``, ``_call``, ``_json_body``, ``_thumbnail_of``)."""

    def _clients_init(self) -> None:
        self._appkey_requests: dict[str, AppKeyRequest] = {}
        self._selected: dict[str, int] = {}     # printer -> the job of the file selected
        self.temperature_history: collections.deque = collections.deque(
            maxlen=TEMPERATURE_HISTORY)

    def add_client_routes(self, r: web.UrlDispatcher) -> set:
        """The routes; the open ones (the appkeys flow, discovery: any method,
        no key) returned."""
        public = {
            r.add_get("/plugin/appkeys/probe", self.appkeys_probe).resource,
            r.add_post("/plugin/appkeys/request", self.appkeys_request).resource,
            r.add_get("/plugin/appkeys/request/{token}", self.appkeys_poll).resource,
            r.add_get("/plugin/discovery/discovery.xml", self.discovery_xml).resource,
        }
        r.add_post("/api/job", self.op_job_command)
        r.add_get("/api/printer/tool", self.op_tool)
        r.add_post("/api/printer/tool", self.op_tool_command)
        r.add_get("/api/printer/bed", self.op_bed)
        r.add_post("/api/printer/bed", self.op_bed_command)
        r.add_post("/api/printer/printhead", self.op_printhead)
        r.add_post("/api/printer/command", self.op_command)
        r.add_get("/api/printer/sd", self.op_sd)
        r.add_post("/api/printer/sd", self.op_sd_command)
        r.add_get("/api/connection", self.op_connection)
        r.add_post("/api/connection", self.op_connection_command)
        r.add_get("/api/printerprofiles", self.op_profiles)
        r.add_get("/api/printerprofiles/{id}", self.op_profile)
        r.add_get("/api/settings", self.op_settings)
        r.add_get("/api/files", self.op_files)
        r.add_get("/api/files/local", self.op_files)
        r.add_delete("/api/files/local/{path:.+}", self.op_file_delete)
        r.add_post("/api/files/local/{path:.+}", self.op_file_command)
        r.add_get("/api/currentuser", self.op_currentuser)
        r.add_post("/api/login", self.op_login)
        r.add_get("/api/system/commands", self.op_system_commands)
        r.add_get("/api/system/commands/{source}", self.op_system_source)
        r.add_post("/api/system/commands/{source}/{action}", self.op_system_run)
        r.add_get("/api/slicing", self.op_slicing)
        r.add_get("/api/users", self.op_users)
        r.add_get("/plugin/logging/logs", self.op_logs)
        n = "/api/slicerd"
        r.add_get(f"{n}/appkeys", self.appkeys_list)
        r.add_post(f"{n}/appkeys/{{token}}/{{decision:allow|deny}}", self.appkeys_decide)
        r.add_get(f"{n}/temperatures", self.temperatures)
        return public

    # -- helpers ---------------------------------------------------------------------

    def _printer(self) -> dict | None:
        return octoprint.pick_printer(self.api.status()["printers"])

    async def _printer_or_409(self) -> dict:
        printer = await self._call(self._printer)
        if printer is None:
            raise ApiError(ErrorKind.CONFLICT, "Printer is not operational (no printer "
                                               "configured)")
        return printer

    async def _run(self, request_: Request) -> web.Response:
        """A command through the request API; OctoPrint's 204 when it is done."""
        answer = await self._call(self.api.handle, request_)
        log.info("http: %s: %s", request_.cmd, answer.message)
        return web.Response(status=204)

    async def _gcode(self, lines: list[str], printer: str | None = None) -> web.Response:
        if printer is None:
            printer = (await self._printer_or_409())["name"]
        return await self._run(Request("gcode", printer=printer, lines=tuple(lines)))

    def _command(self, body: dict, *choices: str) -> str:
        command = body.get("command")
        if command not in choices:
            raise ApiError(ErrorKind.BAD_INPUT,
                           f"command {command!r}: expected one of {', '.join(choices)}")
        return command

    # -- temperature history (the dashboard's chart, /api/printer?history) ------------

    async def sample_temperatures(self) -> None:
        """Every TEMPERATURE_SAMPLE_S: each printer's temperatures, kept for
        TEMPERATURE_HISTORY samples."""
        while True:
            await asyncio.sleep(TEMPERATURE_SAMPLE_S)
            try:
                printers = (await self._call(self.api.status))["printers"]
            except Exception:
                log.exception("http: temperature sample failed")
                continue
            sample = {"time": int(time.time()), "printers": {
                p["name"]: octoprint.temperature_now(p) for p in printers
                if p.get("temperatures")}}
            if sample["printers"]:
                self.temperature_history.append(sample)

    def _history(self, printer: str, limit: int | None) -> list[dict]:
        rows = [dict(s["printers"][printer], time=s["time"]) for s in self.temperature_history
                if printer in s["printers"]]
        return rows[-limit:] if limit else rows

    async def temperatures(self, request: web.Request) -> web.Response:
        """The native history: ``{"printers": {name: [{time, tool0, bed}, ...]}}``."""
        names = {n for s in self.temperature_history for n in s["printers"]}
        return web.json_response({"period_s": TEMPERATURE_SAMPLE_S, "printers": {
            n: self._history(n, None) for n in sorted(names)}})

    def _limit(self, request: web.Request) -> int | None:
        text = request.query.get("limit")
        if text is None:
            return None
        if not text.isdigit() or int(text) < 1:
            raise ApiError(ErrorKind.BAD_INPUT, f"limit {text!r}: expected a whole number, "
                                                f"1 or more")
        return int(text)

    def _with_history(self, request: web.Request, printer: dict, reply: dict,
                      parts: tuple[str, ...]) -> dict:
        if request.query.get("history", "").lower() in ("true", "1", "yes"):
            reply["history"] = [{"time": row["time"], **{p: row[p] for p in parts}}
                                for row in self._history(printer["name"], self._limit(request))]
        return reply

    # -- /api/job ------------------------------------------------------------------------

    async def op_job_command(self, request: web.Request) -> web.Response:
        body = await self._json_body(request)
        command = self._command(body, "start", "cancel", "restart", "pause")
        printer = await self._printer_or_409()
        job = printer.get("job")
        if command == "pause":
            action = body.get("action", "toggle")
            if action not in ("pause", "resume", "toggle"):
                raise ApiError(ErrorKind.BAD_INPUT, f"action {action!r}: expected pause, "
                                                    f"resume or toggle")
            if job is None:
                raise ApiError(ErrorKind.CONFLICT, "Printer is not operational or not printing")
            if action == "toggle":
                action = "resume" if printer["state"] == "paused" else "pause"
            return await self._run(Request(action, job=job))
        if command == "cancel":
            if job is None:
                raise ApiError(ErrorKind.CONFLICT, "Printer is not operational or not printing")
            return await self._run(Request("cancel", job=job))
        if command == "restart":
            if job is None or printer["state"] != "paused":
                raise ApiError(ErrorKind.CONFLICT, "Printer is not paused; restart starts a "
                                                   "paused job from its beginning")
            await self._call(self.api.handle, Request("cancel", job=job))
            deadline = time.monotonic() + RESTART_WAIT_S
            while (await self._call(self.api.job, job)).state not in TERMINAL:
                if time.monotonic() > deadline:
                    raise ApiError(ErrorKind.CONFLICT, f"job {job}: cancelled, not yet "
                                                       f"ended; start it again once it has")
                await asyncio.sleep(0.2)
            return await self._run(Request("retry", job=job))
        # start: the file selected
        if job is not None:
            raise ApiError(ErrorKind.CONFLICT, f"Printer is printing job {job} already")
        selected = self._selected.get(printer["name"])
        if selected is None:
            raise ApiError(ErrorKind.CONFLICT, "no file is selected (POST /api/files/local/"
                                               "NAME with command select first)")
        return await self._start(await self._call(self.api.job, selected), printer["name"])

    async def _start(self, job, printer: str) -> web.Response:
        """Print a job's file: a held job is released (``ready``), a finished
        one is queued again (``retry``)."""
        if job.state == JobState.READY and job.options.get("hold"):
            return await self._run(Request("ready", printer=job.printer or printer, job=job.id))
        if job.state in TERMINAL:
            return await self._run(Request("retry", job=job.id))
        raise ApiError(ErrorKind.CONFLICT, f"{job.source_name} is job {job.id}, {job.state}: "
                                           f"it prints when its turn comes")

    # -- /api/printer/* ------------------------------------------------------------------

    async def op_tool(self, request: web.Request) -> web.Response:
        printer = await self._printer_or_409()
        now = octoprint.temperature_now(printer)
        return web.json_response(self._with_history(request, printer, {"tool0": now["tool0"]},
                                                    ("tool0",)))

    async def op_bed(self, request: web.Request) -> web.Response:
        printer = await self._printer_or_409()
        now = octoprint.temperature_now(printer)
        return web.json_response(self._with_history(request, printer, {"bed": now["bed"]},
                                                    ("bed",)))

    async def op_tool_command(self, request: web.Request) -> web.Response:
        body = await self._json_body(request)
        command = self._command(body, "target", "offset", "select", "extrude", "flowrate")
        if command == "target":
            targets = body.get("targets")
            if not isinstance(targets, dict) or not targets:
                raise ApiError(ErrorKind.BAD_INPUT, "targets: expected {\"tool0\": °C}")
            lines = []
            for tool, value in targets.items():
                if tool != "tool0":
                    raise ApiError(ErrorKind.BAD_INPUT, f"targets: no tool {tool!r} (this "
                                                        f"printer has tool0)")
                lines.append(f"M104 S{_number(targets, tool, low=0, high=1000):g}")
            return await self._gcode(lines)
        if command == "offset":
            offsets = body.get("offsets") or {}
            if any(v != 0 for v in offsets.values()):
                raise ApiError(ErrorKind.BAD_INPUT, "offsets: slicerd keeps no temperature "
                                                    "offsets (the profile's are used)")
            return web.Response(status=204)
        if command == "select":
            if body.get("tool") != "tool0":
                raise ApiError(ErrorKind.BAD_INPUT, f"tool {body.get('tool')!r}: this printer "
                                                    f"has tool0")
            return web.Response(status=204)
        if command == "extrude":
            amount = _number(body, "amount", low=-100, high=100)
            return await self._gcode(["M83", f"G1 E{amount:g} F300", "M82"])
        factor = _number(body, "factor", low=75, high=125)
        return await self._gcode([f"M221 S{factor:g}"])

    async def op_bed_command(self, request: web.Request) -> web.Response:
        body = await self._json_body(request)
        command = self._command(body, "target", "offset")
        if command == "offset":
            if body.get("offset", 0) != 0:
                raise ApiError(ErrorKind.BAD_INPUT, "offset: slicerd keeps no temperature "
                                                    "offsets")
            return web.Response(status=204)
        return await self._gcode([f"M140 S{_number(body, 'target', low=0, high=1000):g}"])

    async def op_printhead(self, request: web.Request) -> web.Response:
        body = await self._json_body(request)
        command = self._command(body, "jog", "home", "feedrate")
        if command == "home":
            axes = body.get("axes") or ["x", "y", "z"]
            if not isinstance(axes, list) or not set(axes) <= {"x", "y", "z"}:
                raise ApiError(ErrorKind.BAD_INPUT, f"axes {axes!r}: expected some of x, y, z")
            return await self._gcode(["G28 " + " ".join(a.upper() for a in axes)])
        if command == "feedrate":
            return await self._gcode([f"M220 S{_number(body, 'factor', low=10, high=500):g}"])
        words = [f"{a.upper()}{_number(body, a, low=-MAX_JOG_MM, high=MAX_JOG_MM):g}"
                 for a in ("x", "y", "z") if body.get(a) is not None]
        if not words:
            raise ApiError(ErrorKind.BAD_INPUT, "jog: give x, y or z (mm)")
        speed = body.get("speed")
        feed = f" F{_number(body, 'speed', low=1, high=30000):g}" if speed else " F6000"
        absolute = body.get("absolute") is True
        return await self._gcode(["G90" if absolute else "G91",
                                  "G1 " + " ".join(words) + feed, "G90"])

    async def op_command(self, request: web.Request) -> web.Response:
        body = await self._json_body(request)
        commands = body.get("commands", body.get("command"))
        if isinstance(commands, str):
            commands = [commands]
        if not isinstance(commands, list) or not commands:
            raise ApiError(ErrorKind.BAD_INPUT, "expected command (a G-code line) or commands "
                                                "(a list of them)")
        return await self._gcode(commands)

    async def op_sd(self, request: web.Request) -> web.Response:
        return web.json_response({"ready": False})

    async def op_sd_command(self, request: web.Request) -> web.Response:
        raise ApiError(ErrorKind.CONFLICT, "SD support is disabled (slicerd streams every "
                                           "print over the serial link)")

    # -- /api/connection, printer profiles, settings ------------------------------------

    async def op_connection(self, request: web.Request) -> web.Response:
        printer = await self._call(self._printer)
        name = self.api.printer_settings(printer["name"]).name if printer else "none"
        return web.json_response(octoprint.connection_reply(printer, name))

    async def op_connection_command(self, request: web.Request) -> web.Response:
        body = await self._json_body(request)
        command = self._command(body, "connect", "disconnect", "fake_ack")
        printer = await self._printer_or_409()
        if command == "fake_ack":
            raise ApiError(ErrorKind.CONFLICT, "fake_ack: slicerd's link resends what the "
                                               "printer asks for; nothing to acknowledge")
        return await self._run(Request(command, printer=printer["name"]))

    def _profiles(self) -> dict:
        printer = self._printer()
        if printer is None:
            return {}
        profile = octoprint.printer_profile(self.api.printer_settings(printer["name"]),
                                            printer["name"])
        return {profile["id"]: profile}

    async def op_profiles(self, request: web.Request) -> web.Response:
        return web.json_response({"profiles": await self._call(self._profiles)})

    async def op_profile(self, request: web.Request) -> web.Response:
        profiles = await self._call(self._profiles)
        ident = request.match_info["id"]
        if ident not in profiles:
            raise ApiError(ErrorKind.NOT_FOUND, f"no printer profile {ident!r}")
        return web.json_response(profiles[ident])

    async def op_settings(self, request: web.Request) -> web.Response:
        printer = await self._call(self._printer)
        admin = request.get("key_kind") == "admin"
        return web.json_response(octoprint.settings_reply(
            name=f"slicerd {printer['name']}" if printer else "slicerd", uuid=self.uuid,
            admin_key=self.key if admin else None))

    # -- files ---------------------------------------------------------------------------

    def _file_entries(self, base: str) -> list[dict]:
        entries, seen = [], set()
        for job in self.api.recent(200):
            if job.source_name in seen:
                continue
            seen.add(job.source_name)
            thumb = (f"api/slicerd/jobs/{job.id}/thumbnail.png"
                     if self._thumbnail_of(job) is not None else None)
            entries.append(octoprint.file_entry(
                dict(job.summary(), result=job.result, size_bytes=job.size_bytes),
                resource=f"{base}/api/files/local/{job.source_name}", thumbnail=thumb))
        return entries

    async def op_files(self, request: web.Request) -> web.Response:
        base = f"{request.scheme}://{request.host}"
        entries = await self._call(self._file_entries, base)
        usage = shutil.disk_usage(self.api.inbox)
        return web.json_response({"files": entries, "free": usage.free, "total": usage.total})

    def _file_job(self, path: str):
        name = path.rsplit("/", 1)[-1]
        job = next((j for j in self.api.recent(200) if j.source_name == name), None)
        if job is None:
            raise ApiError(ErrorKind.NOT_FOUND, f"no file {path!r}")
        return job

    async def op_file_command(self, request: web.Request) -> web.Response:
        body = await self._json_body(request)
        command = self._command(body, "select", "slice")
        job = await self._call(self._file_job, request.match_info["path"])
        printer = await self._printer_or_409()
        if command == "slice":
            if job.kind != "model":
                raise ApiError(ErrorKind.BAD_INPUT, f"{job.source_name} is G-code; only a "
                                                    f"model is sliced")
            profile = body.get("profile")
            if profile not in (None, "", job.profile or "_default", "_default"):
                raise ApiError(ErrorKind.BAD_INPUT,
                               f"profile {profile!r}: a slice here uses the job's own profile "
                               f"({job.profile or 'the printer default'}); drop the model "
                               f"into inbox/<printer>/{profile}/ to use another")
            if job.state not in TERMINAL:
                raise ApiError(ErrorKind.CONFLICT, f"{job.source_name} is job {job.id}, "
                                                   f"{job.state}: being sliced already")
            return await self._run(Request("retry", job=job.id))
        self._selected[printer["name"]] = job.id
        if body.get("print") is True:
            return await self._start(job, printer["name"])
        return web.Response(status=204)

    async def op_file_delete(self, request: web.Request) -> web.Response:
        job = await self._call(self._file_job, request.match_info["path"])
        if job.state == JobState.PRINTING:
            raise ApiError(ErrorKind.CONFLICT, f"{job.source_name} is being printed (job "
                                               f"{job.id}); cancel it first")
        if job.state in TERMINAL:
            raise ApiError(ErrorKind.CONFLICT,
                           f"{job.source_name} (job {job.id}) has ended; its files are kept in "
                           f"{job.outcome_path or 'its outcome folder'}: remove them there")
        return await self._run(Request("cancel", job=job.id))

    # -- user, system, the rest octorest reads -------------------------------------------

    def _user(self, request: web.Request) -> dict:
        admin = request.get("key_kind") == "admin"
        app = request.get("app_key")
        return octoprint.user_reply(app.user or app.app if app else "_api", admin)

    async def op_currentuser(self, request: web.Request) -> web.Response:
        return web.json_response(self._user(request))

    async def op_login(self, request: web.Request) -> web.Response:
        body = await self._json_body(request)
        if body.get("passive") is not True:
            raise ApiError(ErrorKind.BAD_INPUT, "login: slicerd has no user accounts; log in "
                                                "passively with the API key (passive: true)")
        return web.json_response(dict(self._user(request), session=None))

    async def op_system_commands(self, request: web.Request) -> web.Response:
        return web.json_response({"core": [], "custom": []})

    async def op_system_source(self, request: web.Request) -> web.Response:
        source = request.match_info["source"]
        if source not in ("core", "custom"):
            raise ApiError(ErrorKind.NOT_FOUND, f"no system command source {source!r}")
        return web.json_response([])

    async def op_system_run(self, request: web.Request) -> web.Response:
        raise ApiError(ErrorKind.NOT_FOUND,
                       f"no system command {request.match_info['source']}/"
                       f"{request.match_info['action']} (slicerd runs none)")

    async def op_slicing(self, request: web.Request) -> web.Response:
        return web.json_response({"slicerd": {
            "key": "slicerd", "displayName": "slicerd", "default": True, "configured": True,
            "sameDevice": True, "profiles": {"_default": {
                "key": "_default", "displayName": "the printer's profile", "default": True,
                "resource": None}}, "extensions": {"source": ["stl", "3mf", "obj"],
                                                   "destination": ["gcode"]}}})

    async def op_users(self, request: web.Request) -> web.Response:
        return web.json_response({"users": [self._user(request)]})

    async def op_logs(self, request: web.Request) -> web.Response:
        usage = shutil.disk_usage(self.api.work)
        return web.json_response({"files": [], "free": usage.free, "total": usage.total})

    # -- appkeys ----------------------------------------------------------------------------

    def _expire_appkey_requests(self) -> None:
        now = time.time()
        for token, req in list(self._appkey_requests.items()):
            if (now - req.polled_at > APPKEY_REQUEST_TIMEOUT_S
                    or now - req.asked_at > APPKEY_DECIDE_TIMEOUT_S):
                del self._appkey_requests[token]

    async def appkeys_probe(self, request: web.Request) -> web.Response:
        return web.Response(status=204)

    async def appkeys_request(self, request: web.Request) -> web.Response:
        body = await self._json_body(request)
        app, user = body.get("app"), body.get("user") or ""
        if not isinstance(app, str) or not app.strip() or len(app) > 100:
            raise ApiError(ErrorKind.BAD_INPUT, "app: expected the application's name (1 to "
                                                "100 characters)")
        if not isinstance(user, str) or len(user) > 100:
            raise ApiError(ErrorKind.BAD_INPUT, "user: expected a user name")
        self._expire_appkey_requests()
        if len(self._appkey_requests) >= 20:
            raise ApiError(ErrorKind.CONFLICT, "too many pending application key requests; "
                                               "decide on those on the dashboard first")
        token = secrets.token_urlsafe(16)
        now = time.time()
        self._appkey_requests[token] = AppKeyRequest(token, app.strip(), user, now, now)
        log.info("http: application %r asks for an API key (allow or deny it on the "
                 "dashboard)", app)
        location = f"{request.scheme}://{request.host}/plugin/appkeys/request/{token}"
        self._push_appkeys()
        return web.json_response({"app_token": token}, status=201,
                                 headers={"Location": location})

    async def appkeys_poll(self, request: web.Request) -> web.Response:
        self._expire_appkey_requests()
        req = self._appkey_requests.get(request.match_info["token"])
        if req is None or req.decision is False:
            if req is not None:
                del self._appkey_requests[req.token]
            raise ApiError(ErrorKind.NOT_FOUND, "no such request (denied, timed out, or "
                                                "never made)")
        req.polled_at = time.time()
        if req.decision is None:
            return web.json_response({}, status=202)
        del self._appkey_requests[req.token]        # the key is handed out once
        return web.json_response({"api_key": req.key})

    async def appkeys_list(self, request: web.Request) -> web.Response:
        if request.get("key_kind") is None:
            # not among the reads loopback may make without a key: a pending token is
            # what the polling client gets its key with once a person allows it
            raise web.HTTPUnauthorized(reason="the application keys need the API key "
                                              "(X-Api-Key)")
        self._expire_appkey_requests()
        keys = await self._call(self.app_keys)
        return web.json_response({
            "pending": [r.shown() for r in self._appkey_requests.values()
                        if r.decision is None],
            "keys": [{"id": k.id, "app": k.app, "user": k.user, "created_at": k.created_at}
                     for k in keys]})

    async def appkeys_decide(self, request: web.Request) -> web.Response:
        if request.get("key_kind") != "admin":
            raise ApiError(ErrorKind.REFUSED, "only the daemon's own key (slicerd api-key) "
                                              "allows or denies an application")
        req = self._appkey_requests.get(request.match_info["token"])
        if req is None or req.decision is not None:
            raise ApiError(ErrorKind.NOT_FOUND, "no pending request of that token (decided, "
                                                "or timed out)")
        allow = request.match_info["decision"] == "allow"
        if allow:
            req.key, record = await self._call(add_app_key, self.api.work, req.app, req.user)
            log.info("http: application %r allowed: key %s (slicerd api-key --list)", req.app,
                     record.id)
        else:
            log.info("http: application %r denied an API key", req.app)
        req.decision = allow
        self._push_appkeys()
        return web.json_response({"app": req.app, "allowed": allow})

    def _push_appkeys(self) -> None:
        """Tell the dashboards a request came or was decided (an ``appkeys`` event)."""
        self._push("appkeys", "{}")

    # -- discovery -------------------------------------------------------------------------

    async def discovery_xml(self, request: web.Request) -> web.Response:
        printer = await self._call(self._printer)
        name = f"slicerd {printer['name']}" if printer else "slicerd"
        return web.Response(text=octoprint.discovery_xml(
            uuid=self.uuid, name=name, url=f"{request.scheme}://{request.host}/"),
            content_type="text/xml")
