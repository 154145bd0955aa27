"""OctoPrint's JSON shapes for what slicers and their status views read.

Pure functions from the daemon's status (``Commands.status()`` printers and
jobs) to OctoPrint's ``/api/version``, ``/api/job`` and ``/api/printer``
replies. OctoPrint drives one printer; slicerd answers for the printer that
is printing, else the first one.
"""

from __future__ import annotations

from typing import Any

from gcode import __version__

API_VERSION = "0.1"
SERVER_VERSION = "1.10.0"      # the OctoPrint API level answered (the fields below)


def version() -> dict[str, str]:
    # PrusaSlicer checks that ``text`` starts with "OctoPrint"
    return {"api": API_VERSION, "server": SERVER_VERSION,
            "text": f"OctoPrint {SERVER_VERSION} (slicerd {__version__})"}


_STATE_TEXT = {"printing": "Printing", "paused": "Paused", "idle": "Operational",
               "waiting for bed clear": "Operational", "offline": "Offline", "halted": "Error"}


def pick_printer(printers: list[dict]) -> dict | None:
    return next((p for p in printers if p.get("job") is not None), printers[0] if printers
                else None)


def state_text(printer: dict | None) -> str:
    if printer is None:
        return "Offline"
    return _STATE_TEXT.get(printer.get("state"), "Operational")


def job_reply(printer: dict | None, job: dict | None) -> dict[str, Any]:
    """``GET /api/job``: ``job`` is the printing job's summary with its
    ``result`` (or None); ``estimatedPrintTime`` is the G-code's estimate at
    the printer's ``time_scale`` (a virtual printer's)."""
    progress = (printer or {}).get("progress") or {}
    result = (job or {}).get("result") or {}
    estimate_s = result.get("estimated_time_s")
    if estimate_s is not None:
        estimate_s *= (printer or {}).get("time_scale", 1.0)
    filament_mm = result.get("filament_mm")
    printing = job is not None and printer is not None and printer.get("job") == job.get("id")
    return {
        "job": {
            "file": {"name": job["file"] if job else None, "origin": "local" if job else None,
                     "path": job["file"] if job else None,
                     "size": job.get("size_bytes") if job else None,
                     "date": int(job["created_at"]) if job else None},
            "estimatedPrintTime": estimate_s,
            "filament": ({"tool0": {"length": filament_mm,
                                    "volume": result.get("filament_cm3")}}
                         if filament_mm is not None else None),
            "user": None},
        "progress": {
            "completion": progress.get("percent") if printing else None,
            "filepos": None,
            "printTime": progress.get("elapsed_s") if printing else None,
            "printTimeLeft": progress.get("eta_s") if printing else None,
            "printTimeLeftOrigin": "estimate" if printing else None},
        "state": state_text(printer)}


def _temperature(t: dict | None) -> dict[str, Any]:
    t = t or {}
    return {"actual": t.get("actual_c"), "target": t.get("target_c"), "offset": 0}


def printer_reply(printer: dict) -> dict[str, Any]:
    """``GET /api/printer``: temperatures (``tool0``, ``bed``), state flags."""
    state = printer.get("state")
    temps = printer.get("temperatures") or {}
    temperature = {"tool0": _temperature(temps.get("T0") or temps.get("T")),
                   "bed": _temperature(temps.get("B"))}
    operational = state != "offline"
    return {
        "temperature": temperature,
        "sd": {"ready": False},
        "state": {"text": state_text(printer), "flags": {
            "operational": operational, "printing": state == "printing",
            "paused": state == "paused", "pausing": False, "cancelling": False,
            "sdReady": False, "error": state == "offline", "ready": state == "idle",
            "closedOrError": state == "offline"}}}


PROFILE_ID = "_default"


def connection_reply(printer: dict | None, profile_name: str) -> dict[str, Any]:
    """``GET /api/connection``: the printer's link as OctoPrint's serial connection."""
    port = (printer or {}).get("port")
    return {"current": {"state": state_text(printer) if printer and printer.get("state")
                        not in ("offline",) else "Closed",
                        "port": port, "baudrate": 115200 if port else None,
                        "printerProfile": PROFILE_ID},
            "options": {"ports": [port] if port else [], "baudrates": [115200],
                        "printerProfiles": [{"id": PROFILE_ID, "name": profile_name}],
                        "portPreference": port, "baudratePreference": 115200,
                        "printerProfilePreference": PROFILE_ID, "autoconnect": True}}


def printer_profile(printer_settings, printer_name: str) -> dict[str, Any]:
    """One printer profile (``/api/printerprofiles``) from the slicerd profile's
    ``printer:`` section (a :class:`gcode.settings.PrinterSettings`)."""
    p = printer_settings
    return {"id": PROFILE_ID, "name": p.name, "model": printer_name, "color": "default",
            "current": True, "default": True, "heatedBed": p.max_bed_temp_c > 0,
            "heatedChamber": False,
            "volume": {"width": p.bed_x_mm, "depth": p.bed_y_mm, "height": p.max_z_mm,
                       "formFactor": "rectangular", "origin": "lowerleft",
                       "custom_box": False},
            "extruder": {"count": 1, "nozzleDiameter": p.nozzle_diameter_mm,
                         "offsets": [[0.0, 0.0]], "sharedNozzle": False,
                         "defaultExtrusionLength": 5},
            "axes": {axis: {"speed": speed, "inverted": False}
                     for axis, speed in (("x", 6000), ("y", 6000), ("z", 200), ("e", 300))}}


def settings_reply(*, name: str, uuid: str, admin_key: str | None) -> dict[str, Any]:
    """``GET /api/settings``: the part clients read (the instance's name, no
    webcam, the feature flags, the discovery plugin's UUID); ``api.key`` only
    for the daemon's own key."""
    return {"api": {"key": admin_key, "allowCrossOrigin": False},
            "appearance": {"name": name, "color": "default", "colorTransparent": False,
                           "defaultLanguage": "_default", "showFahrenheitAlso": False},
            "feature": {"temperatureGraph": True, "sdSupport": False, "keyboardControl": False,
                        "pollWatched": False, "modelSizeDetection": True,
                        "printStartConfirmation": False, "printCancelConfirmation": True,
                        "autoUppercaseBlacklist": []},
            "folder": {"uploads": None, "timelapse": None, "watched": None},
            "serial": {"autoconnect": True, "baudrate": 115200, "port": None},
            "temperature": {"profiles": [], "cutoff": 30, "sendAutomatically": False},
            "webcam": {"webcamEnabled": False, "timelapseEnabled": False, "streamUrl": "",
                       "snapshotUrl": "", "snapshotSslValidation": True, "bitrate": "",
                       "flipH": False, "flipV": False, "rotate90": False},
            "plugins": {"discovery": {"upnpUuid": uuid, "publicHost": None,
                                      "publicPort": None, "pathPrefix": None,
                                      "httpUsername": None, "httpPassword": None,
                                      "zeroConf": [], "model": {"name": "slicerd"}},
                        "appkeys": {}}}


def file_entry(job: dict, *, resource: str, thumbnail: str | None) -> dict[str, Any]:
    """One ``/api/files`` entry for a job's file: ``job`` is its summary with
    ``result``, ``kind`` and ``size_bytes``; ``gcodeAnalysis`` from the G-code's
    own estimate (its header)."""
    result = job.get("result") or {}
    machine = job.get("kind") == "gcode" or bool(result.get("estimated_time_s"))
    entry: dict[str, Any] = {
        "name": job["file"], "path": job["file"], "display": job["file"], "origin": "local",
        "type": "machinecode" if job.get("kind") == "gcode" else "model",
        "typePath": ["machinecode", "gcode"] if job.get("kind") == "gcode" else ["model", "stl"],
        "size": job.get("size_bytes"), "date": int(job["created_at"]),
        "refs": {"resource": resource}, "slicerd": {"job": job["id"], "state": job["state"]}}
    if thumbnail:
        entry["thumbnail"] = thumbnail
        entry["refs"]["thumbnail"] = thumbnail
    if machine and result.get("estimated_time_s") is not None:
        filament = result.get("filament_mm")
        entry["gcodeAnalysis"] = {
            "estimatedPrintTime": result["estimated_time_s"],
            "filament": ({"tool0": {"length": filament, "volume": result.get("filament_cm3")}}
                         if filament is not None else {})}
    if job["state"] in ("done", "failed", "cancelled", "interrupted"):
        ok = job["state"] == "done"
        entry["prints"] = {"success": int(ok), "failure": int(not ok),
                           "last": {"date": job.get("finished_at") or job["created_at"],
                                    "success": ok}}
    return entry


def temperature_now(printer: dict) -> dict[str, dict[str, Any]]:
    temps = printer.get("temperatures") or {}
    return {"tool0": _temperature(temps.get("T0") or temps.get("T")),
            "bed": _temperature(temps.get("B"))}


def user_reply(name: str, admin: bool) -> dict[str, Any]:
    """``/api/currentuser`` and a passive ``/api/login``: the key's user."""
    groups = ["admins", "users"] if admin else ["users"]
    permissions = (["ADMIN", "STATUS", "CONNECTION", "CONTROL", "FILES_LIST", "FILES_UPLOAD",
                    "FILES_DOWNLOAD", "FILES_DELETE", "FILES_SELECT", "PRINT", "GCODE_VIEWER",
                    "SETTINGS_READ", "SLICE"] if admin else
                   ["STATUS", "CONNECTION", "CONTROL", "FILES_LIST", "FILES_UPLOAD",
                    "FILES_DOWNLOAD", "FILES_DELETE", "FILES_SELECT", "PRINT", "GCODE_VIEWER",
                    "SETTINGS_READ", "SLICE"])
    return {"name": name, "active": True, "admin": admin, "user": True, "apikey": None,
            "groups": groups, "permissions": permissions, "needs": {"group": groups,
                                                                   "role": permissions},
            "roles": permissions, "settings": {}, "_is_external_client": False}


def discovery_xml(*, uuid: str, name: str, url: str) -> str:
    """The UPnP device description the discovery plugin serves (``discovery.xml``)."""
    from xml.sax.saxutils import escape

    return f"""<?xml version="1.0"?>
<root xmlns="urn:schemas-upnp-org:device-1-0">
  <specVersion><major>1</major><minor>0</minor></specVersion>
  <URLBase>{escape(url)}</URLBase>
  <device>
    <deviceType>urn:schemas-upnp-org:device:Basic:1</deviceType>
    <friendlyName>{escape(name)}</friendlyName>
    <manufacturer>slicerd</manufacturer>
    <manufacturerURL>https://octoprint.org</manufacturerURL>
    <modelDescription>slicerd, an OctoPrint-compatible printer daemon</modelDescription>
    <modelName>OctoPrint</modelName>
    <modelNumber>{SERVER_VERSION}</modelNumber>
    <serialNumber></serialNumber>
    <UDN>uuid:{escape(uuid)}</UDN>
    <presentationURL>{escape(url)}</presentationURL>
  </device>
</root>
"""
