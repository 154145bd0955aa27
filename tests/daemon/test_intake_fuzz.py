"""Issue 33's property: whatever the name and the sidecar, a dropped file ends
as a job outcome or a one-line refusal, and no G-code line comes from a name.

Hypothesis drives file names (raw bytes, newlines, control characters, long
multi-byte names) and sidecar texts (aliases, depth, huge numbers, dates, any
text or bytes) through the daemon's own intake in process: the inbox's scan
and claim (:class:`daemon.watcher.Inbox`), :meth:`daemon.intake.Intake.take` (the job
store, the sidecar check, outcome delivery) and, for a claim cut off before
it was recorded, the start-up recovery. A bounded number of examples keeps it
a few seconds; the real daemon runs the same kinds of input in
``tests/daemon/test_intake_e2e.py``.
"""

from __future__ import annotations

import logging
import os
import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from daemon.api import parse_request
from daemon.config import build_config
from daemon.job_store import TERMINAL, JobState, JobStore
from daemon.service import Service
from daemon.sidecar import job_config
from daemon.watcher import SHARED, Inbox
from gcode.settings import ToolpathSettings
from gcode.types import Toolpaths
from gcode.writer import HeaderInfo, build_program, render_gcode

from test_intake_e2e import BOMB, GCODE

SAMPLE = (Path(__file__).resolve().parents[2] / "gcode" / "samples" / "tilted-cube.stl"
          ).read_bytes()

_NASTY = ["\n", "\r", "\t", "\x1b[2J", "\u202e", "\u2028", "\x85", "\x00", "\x7f", ";", "*",
          "M211 S0", "é", "立", "\U0001F600", " ", "~", "%", "{", "}", "\\"]

stems = st.one_of(
    st.binary(min_size=1, max_size=120),                                   # any bytes
    st.lists(st.sampled_from(_NASTY) | st.text(max_size=4), min_size=1, max_size=30)
    .map("".join).map(lambda t: t.encode("utf-8", "surrogatepass")),       # control chars
    st.integers(60, 125).map(lambda n: ("é" * n).encode()),                 # long multi-byte
    st.integers(1, 60).map(lambda n: ("立" * n).encode()),
).map(lambda b: b.replace(b"/", b"_").replace(b"\0", b"_")).filter(
    lambda b: b and not b.startswith(b".") and len(b) <= 248)

scalars = st.one_of(st.integers(), st.floats(allow_nan=True), st.booleans(), st.none(),
                    st.text(max_size=20), st.dates().map(str),
                    st.just("2001-02-30"), st.just("9" * 5000), st.just("1e200"),
                    st.just("[1e200, 0, 0]"), st.just("*a"), st.just("&a x"))
keys = st.sampled_from(["copies", "priority", "orientation", "layer_height_mm", "hold",
                        "toolpaths.infill_percent", "gcode.nozzle_temp_c", "printer.name",
                        "printer.max_nozzle_temp_c", "gcode.end_gcode", "colour", "gcode"])
sidecars = st.one_of(
    st.dictionaries(keys, scalars, max_size=4).map(
        lambda d: "".join(f"{k}: {v}\n" for k, v in d.items()).encode()),
    st.just(BOMB.encode()), st.integers(5, 20000).map(lambda n: ("[" * n + "]" * n).encode()),
    st.just(b"copies: 2001-02-30\n"), st.just(b"priority: " + b"9" * 5000),
    st.just(b'printer.name: "x\\nM211 S0"\norientation: [1e200, 0, 0]\n'),
    st.text(max_size=200).map(str.encode), st.binary(max_size=200),
)
contents = st.sampled_from(["model", "gcode", "hot-gcode", "junk", "empty"])


def _content(kind: str) -> bytes:
    return {"model": SAMPLE, "gcode": GCODE.encode(), "hot-gcode": b"G28\nM109 S999\n",
            "junk": b"not a model\n", "empty": b""}[kind]


def _service(root: Path) -> Service:
    """The service's parts over a job store, no thread started (intake,
    recovery and the request API are what this test asks)."""
    config = build_config({"daemon": {"stable_time_s": 0, "reprocess_duplicates": True},
                           "printers": []})
    service = Service(config, base_dir=root)
    p = service.paths
    for folder in (p.work, p.claimed / SHARED, p.jobs, p.done, p.failed):
        folder.mkdir(parents=True, exist_ok=True)
    service.assemble(JobStore(p.db), worker=None)
    return service


class _Errors(logging.Handler):
    def __init__(self):
        super().__init__(logging.ERROR)
        self.records = []

    def emit(self, record):
        self.records.append(record)


def _header_lines(name: str, printer) -> set[str]:
    """The G-code header the writer makes for a model of this name."""
    program = build_program(Toolpaths(layers=()), ToolpathSettings(), printer)
    header = HeaderInfo(name, 12, (0, 0, 1), 0, 0, 0.2, 0.2, 0, "uniform", 0, 0, None, 1.0,
                        "fixed")
    config = build_config({})
    text, _ = render_gcode(program, np.zeros(0), header, printer, config.gcode,
                           ToolpathSettings())
    return {line.strip() for line in text.splitlines()}


@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
@given(stem=stems, suffix=st.sampled_from([b".stl", b".gcode", b".STL", b".gco"]),
       content=contents, sidecar=st.none() | sidecars, cut_off=st.booleans())
def test_any_name_and_sidecar_end_as_an_outcome_or_a_refusal(stem, suffix, content, sidecar,
                                                              cut_off):
    errors = _Errors()
    logging.getLogger("slicerd").addHandler(errors)
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        service = _service(root)
        try:
            inbox = Inbox(service.paths.inbox, service.paths.claimed, [], 0.0)
            inbox.prepare()
            folder = os.fsencode(inbox.inbox)
            with open(os.path.join(folder, stem + suffix), "wb") as fh:
                fh.write(_content(content))
            if sidecar is not None:
                with open(os.path.join(folder, stem + b".yaml"), "wb") as fh:
                    fh.write(sidecar)
            ready, _ = inbox.ready()
            assert len(ready) == 1
            claimed = inbox.claim(ready[0])
            assert claimed is not None
            assert list(inbox.inbox.iterdir()) == []      # a sidecar went with its model
            if cut_off:             # the daemon stopped after the claim: the next start takes it
                service.recover()
            else:
                service.intake.take(claimed)
            jobs = service.store.list()
            assert len(jobs) == 1
            job = jobs[0]
            assert job.source_name.isprintable() and job.name.isprintable()
            assert len(job.name.encode()) <= 200
            if job.state == JobState.QUEUED:
                if job.kind == "model":     # what the G-code header would say of it
                    printer = job_config(service.config, job.options, "s.yaml").printer \
                        if job.options else service.config.printer
                    name = Path(job.work_path).name
                    lines = _header_lines(name, printer)
                    assert f"; model: {name} (12 facets, 0.001 cm3)" in lines
                    assert not any(line.startswith(("M", "G", "T")) and name in line
                                   for line in lines)
                assert service.commands.reply(parse_request({"cmd": "cancel", "job": job.id}))["ok"]
                job = service.store.get(job.id)
            assert job.state in TERMINAL, job
            reason = job.reason or ""
            assert "\n" not in reason and len(reason) <= 500 and reason.isprintable()
            outcome = Path(job.outcome_path)
            assert outcome.is_dir() and outcome.parent in (service.paths.done,
                                                           service.paths.failed)
            for item in outcome.iterdir():
                assert len(item.name.encode()) <= 255
            kept = {p.name for p in outcome.iterdir()}
            assert job.source_name in kept or job.state == JobState.FAILED and not _content(content)
            claims = [p for p in service.paths.claimed.rglob("*") if not p.is_dir()]
            assert claims == []
            assert list(service.paths.jobs.iterdir()) == []
        finally:
            service.store.close()
            logging.getLogger("slicerd").removeHandler(errors)
    assert errors.records == [], [r.getMessage() for r in errors.records]
