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
