"""One job's heavy work in a child process with a time and a memory limit.

A model goes through :func:`gcode.pipeline.run_pipeline` (load -> optimize ->
slice -> toolpaths -> G-code) in a child started from a ``forkserver`` that
has already imported numpy, trimesh and the pipeline and loaded the
optimizer's compiled kernels (``daemon.preload``; the server starts with the
worker, so that happens while the daemon waits for its first model), so a
child starts in milliseconds yet shares nothing with the daemon: a bad or
huge model can use up its own memory, crash or hang, and the daemon only sees
an outcome.

In the child: ``RLIMIT_AS`` = its start-up size + ``daemon.job_memory_mb``
(allocation beyond it raises MemoryError), ``RLIMIT_CPU`` = the time limit
plus a margin (a backstop), and it exits as soon as the daemon's end of its
pipe closes (the forkserver hands every child the server's liveness pipe, so
parent-death signals alone would not fire when the daemon is killed). In the
parent: the wall-time limit ``daemon.job_timeout_s`` (the child is killed
when it runs over) and cancellation (killed at once).

A ``.gcode`` file is only checked (:func:`check_gcode`: text, no NUL bytes,
every command line a G/M/T word, the host's own line checks); that is a
streaming text scan, so the daemon runs it in-process
(:func:`check_gcode_file`), and a child when asked (``kind='gcode'``).

The child writes the G-code to ``request.gcode_path`` through a temporary
name and a rename, and sends back only small messages: its progress
(:class:`gcode.progress.StageProgress`, a few a second at most) while it
runs, then one outcome (a JSON-able result record or a one-line reason).
"""

from __future__ import annotations

import ctypes
import dataclasses
import logging
import math
import multiprocessing
import multiprocessing.forkserver
import os
import re
import resource
import signal
import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from gcode.errors import quote
from gcode.progress import StageProgress

log = logging.getLogger("slicerd.worker")

OK = "ok"
INPUT = "input"           # the user's file is bad: InputError's one line
TIMEOUT = "timeout"
MEMORY = "memory"
CRASHED = "crashed"       # the child died without an answer (signal, OOM killer)
ERROR = "error"           # a bug: traceback logged, one line in the outcome
CANCELLED = "cancelled"

MAX_COMMAND_BYTES = 96    # Marlin's MAX_CMD_SIZE
_COMMAND = re.compile(r"^(?:N\d+\s*)?[GMTgmt]\d+(?:\.\d+)?(?:\s|$|[A-Za-z*])")


@dataclass(frozen=True)
class WorkRequest:
    job_id: int
    kind: str                  # 'model' or 'gcode'
    input_path: str            # the claimed file (ours alone)
    display_name: str          # the name as dropped, for messages
    gcode_path: str            # where the G-code goes (models)
    config: Any                # daemon.config.Config for the job's printer
    orientation: Any = "optimize"          # 'optimize' | 'keep' | [x, y, z] (a sidecar's)
    layer_height_mm: float | None = None   # a sidecar's fixed layer height
    quote_content: bool = True  # messages may quote the file's text (every user may read it)


@dataclass(frozen=True)
class WorkOutcome:
    status: str
    reason: str = ""
    result: dict | None = None
    seconds: float = 0.0


# -- the child ----------------------------------------------------------------

def _address_space_bytes() -> int:
    """This process's mapped address space (Linux ``VmSize``; 0 where unknown)."""
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("VmSize:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return 0


def _limit_self(memory_mb: float, cpu_s: float) -> None:
    # the limit is on what the job maps beyond the child's start-up size (the
    # libraries and compiled kernels it inherits are not the job's)
    limit = _address_space_bytes() + int(memory_mb * 1024 * 1024)
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    cpu = int(math.ceil(cpu_s))
    resource.setrlimit(resource.RLIMIT_CPU, (cpu, cpu + 5))
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGKILL)   # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _exit_with_parent(conn) -> None:
    """The daemon never writes to the child: anything readable is its end
    closing (the daemon died, e.g. kill -9), so the child goes too."""
    def watch():
        try:
            conn.poll(None)
        except (OSError, EOFError):
            pass
        os._exit(70)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def _child_main(conn, request: WorkRequest, memory_mb: float, cpu_s: float) -> None:
    from gcode.errors import InputError

    _limit_self(memory_mb, cpu_s)
    _exit_with_parent(conn)
    try:
        if request.kind == "gcode":
            result = check_gcode(request.input_path, request.display_name,
                                 _printer_of(request), request.quote_content)
        else:
            result = run_model(request, lambda progress: conn.send(("progress", progress)))
        conn.send((OK, "", result))
    except InputError as exc:
        conn.send((INPUT, str(exc), None))
    except MemoryError:
        conn.send((MEMORY, f"{request.display_name}: ran out of memory: above the "
                           f"{memory_mb:g} MB limit (daemon.job_memory_mb)", None))
    except Exception as exc:  # a bug: keep the traceback
        tb = traceback.format_exc()
        conn.send((ERROR, f"{request.display_name}: internal error: "
                          f"{type(exc).__name__}: {exc}", {"traceback": tb}))
    finally:
        conn.close()


def run_model(request: WorkRequest, on_progress: Callable[[StageProgress], None]) -> dict:
    """The model pipeline (in the child), its progress to ``on_progress``;
    returns the JSON-able result."""
    from gcode import pipeline

    tmp = request.gcode_path + ".tmp"
    source, direction = request.input_path, None
    if isinstance(request.orientation, (list, tuple)):
        # a given build direction: the model turned so that it points up, then
        # sliced as it stands
        direction = [float(v) for v in request.orientation]
        source = _turned_model(request, direction)
    result = pipeline.run_pipeline(source, request.config, tmp, on_progress=on_progress,
                                   optimize_direction=request.orientation == "optimize",
                                   layer_height_mm=request.layer_height_mm)
    os.replace(tmp, request.gcode_path)
    if source != request.input_path:
        os.unlink(source)
        os.rmdir(os.path.dirname(source))
    record = to_jsonable(result)
    if direction is not None:
        record["direction"] = direction
        record["method"] = "fixed (sidecar orientation)"
    record["model"] = request.display_name
    record["gcode_path"] = None
    return record


def _turned_model(request: WorkRequest, direction: list[float]) -> str:
    """The model rotated so that ``direction`` (model coordinates) is +Z, as
    a binary STL of the same name in a folder beside the G-code."""
    import numpy as np

    from daemon.outcomes import safe_stem
    from gcode.mesh import load_mesh
    from gcode.slicer import rotation_to_z

    mesh = load_mesh(request.input_path, request.config.mesh)
    rotation = rotation_to_z(direction)
    triangles = mesh.vertices[mesh.faces] @ rotation.T            # (s, 3, 3)
    normals = mesh.face_normals @ rotation.T
    folder = Path(request.gcode_path).with_suffix(".turned")
    folder.mkdir(exist_ok=True)
    out = folder / (safe_stem(os.path.splitext(request.display_name)[0]) + ".stl")
    record = np.zeros(len(triangles), dtype=[("normal", "<f4", 3), ("vertices", "<f4", (3, 3)),
                                             ("attr", "<u2")])
    record["normal"] = normals
    record["vertices"] = triangles
    with open(out, "wb") as fh:
        fh.write(b"slicerd: turned to a sidecar's orientation".ljust(80, b" "))
        fh.write(np.uint32(len(triangles)).tobytes())
        fh.write(record.tobytes())
    return str(out)


def check_gcode(path: str, display_name: str, printer=None, quote_content: bool = True) -> dict:
    """Check a ``.gcode`` file can be streamed as it is; counts what it holds.

    With ``printer`` (:class:`gcode.settings.PrinterSettings`), every
    temperature command is held to its maximum temperatures. A refusal names
    the line; it quotes the line's text only with ``quote_content`` (the
    caller says whether the file's content may be shown: a file not every
    user may read is never quoted)."""
    from gcode.errors import InputError
    from daemon.link.protocol import clean_command, temperature_problem

    from daemon.link.host import load_job_lines

    commands = moves = 0
    with open(path, "rb") as fh:
        for number, raw in enumerate(fh, 1):
            if b"\0" in raw:
                raise InputError(f"{display_name}: line {number}: NUL byte; not a G-code text file")
            try:
                text = raw.decode("utf-8")
            except UnicodeDecodeError:
                raise InputError(f"{display_name}: line {number}: not UTF-8 text; "
                                 f"not a G-code file") from None
            command = clean_command(text)
            if not command:
                continue
            shown = f"{quote(command[:40])} " if quote_content else ""
            if not _COMMAND.match(command):
                raise InputError(f"{display_name}: line {number}: {shown}is not a G-code "
                                 f"command (G, M or T word expected)")
            if len(command.encode()) > MAX_COMMAND_BYTES - 12:
                raise InputError(f"{display_name}: line {number}: command is "
                                 f"{len(command.encode())} bytes; Marlin takes at most "
                                 f"{MAX_COMMAND_BYTES - 12} with its line number and checksum")
            problem = temperature_problem(command, printer) if printer is not None else None
            if problem:
                raise InputError(f"{display_name}: line {number}: {shown}refused: {problem}")
            commands += 1
            if command[:3] in ("G0 ", "G1 ") or command in ("G0", "G1"):
                moves += 1
    if commands == 0:
        raise InputError(f"{display_name}: no G-code commands in the file")
    try:
        # what the host will send: the same checks it makes (held compactly: a list
        # of a job's commands would leave the daemon's small-object heap fragmented)
        load_job_lines(path)
    except InputError as exc:
        raise InputError(str(exc).replace(str(path), display_name)) from None
    return {"kind": "gcode", "commands": commands, "moves": moves}


def _printer_of(request: WorkRequest):
    """The printer profile a request's G-code is held to (None: no limits)."""
    return request.config.printer if request.config is not None else None


def check_gcode_file(request: WorkRequest) -> WorkOutcome:
    """:func:`check_gcode` in the calling process (a streaming text scan, with
    nothing to limit), as a :class:`WorkOutcome`."""
    from gcode.errors import InputError

    started = time.monotonic()
    try:
        result = check_gcode(request.input_path, request.display_name, _printer_of(request),
                             request.quote_content)
    except InputError as exc:
        return WorkOutcome(INPUT, str(exc), None, time.monotonic() - started)
    except OSError as exc:
        return WorkOutcome(INPUT, f"{request.display_name}: cannot read: "
                                  f"{exc.strerror or exc}", None, time.monotonic() - started)
    return WorkOutcome(OK, "", result, time.monotonic() - started)


def to_jsonable(value: Any) -> Any:
    """Dataclasses, tuples, numpy scalars and arrays as plain JSON data."""
    import numpy as np

    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return to_jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    if isinstance(value, Path):
        return str(value)
    return repr(value)


# -- the parent ---------------------------------------------------------------

KERNELS_SLOW_NOTE = ("loading the optimizer's kernels: numba compiles them on the first run "
                     "after an install or an upgrade (about 30 s, once); models wait until then")
KERNELS_SLOW_AFTER_S = 10.0     # a cached load takes ~1 s (5 s on a very busy machine)


def _report_preload(conn) -> None:
    """In a child of the forkserver: what preloading the kernels did."""
    from daemon import preload

    try:
        conn.send(dict(preload.STATE))
    except OSError:
        pass                    # the daemon is gone
    finally:
        conn.close()


_PRELOAD = ["numpy", "trimesh", "scipy.spatial", "shapely", "gcode.mesh", "gcode.pipeline",
            "gcode.thumbnails",
            "daemon.link.protocol", "daemon.link.host", "daemon.worker", "daemon.preload"]


class Worker:
    """Runs :class:`WorkRequest`s, one child each, from one forkserver."""

    def __init__(self, timeout_s: float, memory_mb: float):
        self.timeout_s = timeout_s
        self.memory_mb = memory_mb
        # One BLAS thread per child: the machine's cores are for the printers'
        # hosts and the next job, and a threaded BLAS under RLIMIT_AS can spin
        # on failed allocations instead of raising MemoryError.
        for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, "1")
        self._ctx = multiprocessing.get_context("forkserver")
        self._ctx.set_forkserver_preload(_PRELOAD)
        multiprocessing.forkserver.ensure_running()
        self._lock = threading.Lock()
        self._running: dict[int, Any] = {}
        self._cancelled: set[int] = set()

    def warm_up(self, on_slow: Callable[[], None], slow_after_s: float = KERNELS_SLOW_AFTER_S,
                timeout_s: float = 900.0) -> dict | None:
        """Wait until the forkserver has loaded the kernels (its first child
        starts only then); ``on_slow()`` once if that takes over
        ``slow_after_s``. Returns :data:`daemon.preload.STATE` (None if no
        answer came)."""
        timer = threading.Timer(slow_after_s, on_slow)
        timer.daemon = True
        timer.start()
        parent, child = self._ctx.Pipe(duplex=False)
        proc = self._ctx.Process(target=_report_preload, args=(child,), daemon=True,
                                 name="slicerd-warm-up")
        try:
            proc.start()        # blocks while the forkserver preloads
            child.close()
            state = parent.recv() if parent.poll(timeout_s) else None
        except (EOFError, OSError):
            state = None
        finally:
            timer.cancel()
            parent.close()
            if proc.is_alive():
                proc.kill()
            proc.join(5)
        return state

    def run(self, request: WorkRequest,
            on_progress: Callable[[StageProgress], None] = lambda p: None) -> WorkOutcome:
        """Run one request to its outcome (blocks; call from a worker thread);
        ``on_progress`` gets the pipeline's progress reports as they come."""
        started = time.monotonic()
        parent, child = self._ctx.Pipe(duplex=True)
        proc = self._ctx.Process(
            target=_child_main, name=f"slicerd-job-{request.job_id}",
            args=(child, request, self.memory_mb, self.timeout_s + 5), daemon=True)
        with self._lock:
            if request.job_id in self._cancelled:
                return WorkOutcome(CANCELLED, "cancelled before it started")
            proc.start()
            self._running[request.job_id] = proc
        child.close()
        deadline = started + self.timeout_s
        outcome = None
        try:
            while outcome is None:
                left = deadline - time.monotonic()
                if left <= 0:
                    outcome = WorkOutcome(TIMEOUT, f"{request.display_name}: took longer than "
                                                   f"{self.timeout_s:g} s (daemon.job_timeout_s)")
                    break
                if not parent.poll(min(left, 0.5)):
                    if not proc.is_alive() and not parent.poll(0):
                        outcome = self._died(request, proc)
                    continue
                try:
                    message = parent.recv()
                except (EOFError, OSError):
                    outcome = self._died(request, proc)
                    break
                if message[0] == "progress":
                    on_progress(message[1])
                    continue
                status, reason, result = message
                if status == ERROR and result and "traceback" in result:
                    log.error("job %d: %s", request.job_id, reason,
                              extra={"traceback": result["traceback"]})
                    result = None
                outcome = WorkOutcome(status, reason, result)
        finally:
            if proc.is_alive():
                proc.kill()
            proc.join(5)
            parent.close()
            with self._lock:
                self._running.pop(request.job_id, None)
                cancelled = request.job_id in self._cancelled
                self._cancelled.discard(request.job_id)
        if cancelled and outcome.status != OK:
            outcome = WorkOutcome(CANCELLED, "cancelled")
        return dataclasses.replace(outcome, seconds=time.monotonic() - started)

    def _died(self, request: WorkRequest, proc) -> WorkOutcome:
        proc.join(5)
        with self._lock:
            if request.job_id in self._cancelled:
                return WorkOutcome(CANCELLED, "cancelled")
        code = proc.exitcode
        if code is not None and code < 0:
            name = signal.Signals(-code).name
            if -code == signal.SIGXCPU:
                return WorkOutcome(TIMEOUT, f"{request.display_name}: used more than "
                                            f"{self.timeout_s:g} s of CPU (daemon.job_timeout_s)")
            if -code == signal.SIGKILL:
                return WorkOutcome(CRASHED, f"{request.display_name}: the slicing process was "
                                            f"killed (out of memory?); limit "
                                            f"{self.memory_mb:g} MB (daemon.job_memory_mb)")
            return WorkOutcome(CRASHED, f"{request.display_name}: the slicing process died "
                                        f"({name})")
        return WorkOutcome(CRASHED, f"{request.display_name}: the slicing process exited "
                                    f"({code}) without an answer")

    def cancel(self, job_id: int) -> bool:
        """Kill the job's child if it is running (or stop it starting)."""
        with self._lock:
            self._cancelled.add(job_id)
            proc = self._running.get(job_id)
        if proc is not None and proc.is_alive():
            proc.kill()
            return True
        return False

    def kill_all(self) -> None:
        with self._lock:
            procs = list(self._running.values())
        for proc in procs:
            if proc.is_alive():
                proc.kill()
