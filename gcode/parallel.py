"""Per-layer work on several cores: forked worker processes, results in layer order.

The toolpath and support stages do most of their work one layer at a time,
given read-only data that already exists (the sliced layers, the support
plan). :func:`layer_map` runs such a per-layer function over ``range(n)`` in
``workers`` processes forked from this one, so the children inherit that data
(nothing is pickled on the way in; only the results come back) and run it in
parallel, GIL or not. Results are yielded in layer order as contiguous
chunks complete, so the caller can do its sequential part (ordering, travel)
on the early layers while the workers compute the later ones.

The result of layer i is ``task(i)`` whatever the number of workers, so the
output of a stage built on it does not depend on the worker count. With one
worker (or few layers) nothing is forked. :func:`thread_map` is the same for
work that releases the GIL (shapely's array functions) where forking would
cost more than it saves.

Results travel back as :func:`pack` makes them: the point arrays and shapely
geometries in bulk (a layer's results are many small ones, which plain
pickling makes slow), each geometry with its precision grid.

Children ignore SIGINT (the parent handles Ctrl-C and ends them) and die
with the parent (``PR_SET_PDEATHSIG``), so a killed job leaves none behind.
"""

from __future__ import annotations

import ctypes
import io
import multiprocessing
import os
import pickle
import signal
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Iterator, Sequence, TypeVar

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from gcode import progress
from gcode.tolerances import ZERO_COST

T = TypeVar("T")

MAX_AUTO_WORKERS = 8       # ``workers: 0`` (auto) uses at most this many processes
MIN_CHUNK_LAYERS = 4       # a chunk (one task sent to a worker) has at least this many layers
CHUNKS_PER_WORKER = 6      # smaller chunks balance uneven layers; larger ones cost less
WEIGHTED_CHUNKS_PER_WORKER = 16   # chunks of about equal estimated cost (``weights``)

_TASK: Callable[[int], object] | None = None     # the per-layer function, seen by forked children


def worker_count(setting: int) -> int:
    """Processes for a ``workers`` setting: the setting itself, or for 0 (auto) the
    CPUs this process may run on, at most :data:`MAX_AUTO_WORKERS` (as PrusaSlicer
    and Cura use every core).

    Auto does not look at the load average: a slicing run's own previous stages
    raise it to about one on an idle 2-core machine, so a load-based rule halved
    the workers there (measured: 10.7 s on one worker against 7.4-8.2 s on two,
    bunny at 0.2 mm, load 1.2). The output does not depend on the count."""
    if setting > 0:
        return int(setting)
    try:
        cpus = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cpus = os.cpu_count() or 1
    return max(1, min(cpus, MAX_AUTO_WORKERS))


class _Packer(pickle.Pickler):
    """Pickles an object graph with its (n, 2) float64 arrays and its shapely
    geometries set aside (each once, however often it is referred to), so they
    travel in bulk: the points as one array, the geometries as one array of WKB."""

    def __init__(self, file):
        super().__init__(file, protocol=pickle.HIGHEST_PROTOCOL)
        self.arrays: list[np.ndarray] = []
        self.geoms: list = []
        self._seen: dict[int, tuple[str, int]] = {}

    def persistent_id(self, obj):
        if type(obj) is np.ndarray:
            if obj.dtype != np.float64 or obj.ndim != 2 or obj.shape[1] != 2:
                return None
            store, tag = self.arrays, "a"
        elif isinstance(obj, BaseGeometry):
            store, tag = self.geoms, "g"
        else:
            return None
        key = self._seen.get(id(obj))
        if key is None:
            key = self._seen[id(obj)] = (tag, len(store))
            store.append(obj)
        return key


class _Unpacker(pickle.Unpickler):
    def __init__(self, file, arrays, geoms):
        super().__init__(file)
        self._stores = {"a": arrays, "g": geoms}

    def persistent_load(self, key):
        tag, i = key
        return self._stores[tag][i]


def pack(obj) -> tuple:
    """``obj`` as (pickle bytes, points, rows per array, WKB per geometry, each
    geometry's precision grid): :func:`unpack` gives an equal object back, its
    arrays with the same values and its geometries with the same coordinates
    and precision grid (plain pickling drops the grid, and GEOS's overlay
    operations snap to it, so a layer's work would change with where it ran)."""
    buf = io.BytesIO()
    packer = _Packer(buf)
    packer.dump(obj)
    arrays, geoms = packer.arrays, np.array(packer.geoms + [None], dtype=object)[:-1]
    lengths = np.array([len(a) for a in arrays], dtype=np.int64)
    points = np.concatenate(arrays) if arrays else np.zeros((0, 2))
    return (buf.getvalue(), points, lengths, shapely.to_wkb(geoms, include_srid=True),
            shapely.get_precision(geoms))


def unpack(packed: tuple):
    data, points, lengths, wkb, grids = packed
    arrays = np.split(points, np.cumsum(lengths)[:-1]) if len(lengths) else []
    geoms = shapely.from_wkb(wkb)
    gridded = np.flatnonzero(grids > 0)
    if len(gridded):
        # the coordinates are on their grids already (GEOS put them there): only the
        # grid is set again
        geoms[gridded] = shapely.set_precision(geoms[gridded], grids[gridded], mode="pointwise")
    return _Unpacker(io.BytesIO(data), arrays, geoms).load()


def _fork_available() -> bool:
    """Whether workers can be forked here: the platform forks, and this process is not
    a daemonic multiprocessing child (multiprocessing refuses children there: the
    daemon's job children are daemonic, so a job in ``slicerd run`` slices in one
    process and leaves the other cores to the printer links and the next job)."""
    return ("fork" in multiprocessing.get_all_start_methods()
            and not multiprocessing.current_process().daemon)


def _child_init() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)   # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _run_chunk(bounds: tuple[int, int]) -> list:
    start, stop = bounds
    return pack([_TASK(i) for i in range(start, stop)])


def chunks(n: int, workers: int,
           weights: Sequence[float] | None = None) -> list[tuple[int, int]]:
    """Contiguous (start, stop) layer ranges covering range(n): of
    :data:`MIN_CHUNK_LAYERS` layers or more, or with ``weights`` (an estimate of
    each layer's cost) of about equal total weight, :data:`WEIGHTED_CHUNKS_PER_WORKER`
    per worker, a heavy layer alone. (The bunny's lowest 39 layers, many support
    islands each, were a third of the toolpath stage's second pass: one worker
    had them all while the other ran out of work, and nothing came back in
    order until they were done.)"""
    if weights is None:
        size = max(MIN_CHUNK_LAYERS, -(-n // (workers * CHUNKS_PER_WORKER)))
        return [(a, min(a + size, n)) for a in range(0, n, size)]
    w = np.asarray(weights, dtype=np.float64)[:n].clip(min=0.0)
    if len(w) != n:
        raise ValueError(f"{len(w)} weights for {n} layers")
    w = w + max(float(w.mean()), ZERO_COST) * 0.01        # an empty layer still costs a little
    target = float(w.sum()) / (workers * WEIGHTED_CHUNKS_PER_WORKER)
    out, start, acc = [], 0, 0.0
    for i, x in enumerate(w.tolist()):
        acc += x
        if acc >= target:
            out.append((start, i + 1))
            start, acc = i + 1, 0.0
    if start < n:
        out.append((start, n))
    return out


def layer_map(task: Callable[[int], T], n: int, workers: int,
              weights: Sequence[float] | None = None) -> Iterator[T]:
    """``task(0), task(1), ... task(n - 1)``, computed in ``workers`` forked
    processes (in this one when ``workers <= 1`` or there are too few layers to
    share), yielded in order. ``task`` may be a closure: children inherit it.
    ``weights``: each layer's estimated cost, for chunks of about equal cost
    (:func:`chunks`); the results do not depend on them. The run's progress
    tracker (:func:`gcode.progress.active`), if any, is told the layers done as
    each chunk comes back."""
    global _TASK
    tracker = progress.active()
    if tracker is not None:
        tracker.begin_pass(n)
    if workers <= 1 or n < 2 * MIN_CHUNK_LAYERS or not _fork_available():
        for i in range(n):
            result = task(i)
            if tracker is not None:
                tracker.layers_done(1)
            yield result
        return
    parts = chunks(n, workers, weights)
    _TASK = task
    try:
        with multiprocessing.get_context("fork").Pool(min(workers, len(parts)),
                                                      initializer=_child_init) as pool:
            for (start, stop), results in zip(parts, pool.imap(_run_chunk, parts)):
                if tracker is not None:         # a chunk of layers back from a worker
                    tracker.layers_done(stop - start)
                yield from unpack(results)
    finally:
        _TASK = None


def thread_map(task: Callable[[T], object], items: Sequence[T], workers: int) -> list:
    """``[task(x) for x in items]`` on ``workers`` threads (for GIL-releasing work)."""
    if workers <= 1 or len(items) < 2:
        return [task(x) for x in items]
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(task, items))


def _received(conn):
    """One object from ``conn``, or None when the other end closed first."""
    try:
        return conn.recv()
    except EOFError:
        return None


class Background:
    """``task()`` run in a forked child while this process carries on (the child
    inherits everything ``task`` reads); :meth:`result` waits for it. With
    ``workers <= 1`` (or no fork) ``task`` runs in this process when
    :meth:`result` is first called, i.e. after whatever came in between.
    ``seconds`` is the task's own wall time (in the child, or here). ``niceness``
    lowers the child's CPU priority (a report that should not slow the main work).

    ``given=True``: the child is started before its input exists; it runs
    ``prepare()`` (its imports, say) and waits for :meth:`give`'s arguments, then
    runs ``task(*args)``. So a child's start-up is spent while this process is
    busy on one core (reading the model) instead of beside the workers later."""

    def __init__(self, task: Callable[..., T], workers: int, niceness: int = 0,
                 prepare: Callable[[], object] | None = None, given: bool = False):
        self._task = task
        self._niceness = niceness
        self._prepare = prepare
        self._given = given
        self._args: tuple | None = None if given else ()
        self._done = False
        self._value = None
        self.seconds = 0.0
        self._conn = self._proc = self._feed = None
        if workers > 1 and _fork_available():
            ctx = multiprocessing.get_context("fork")
            self._conn, child_end = ctx.Pipe(duplex=False)
            feed = None
            if given:
                feed, self._feed = ctx.Pipe(duplex=False)
            self._proc = ctx.Process(target=self._child, args=(child_end, feed), daemon=True)
            self._proc.start()
            child_end.close()
            if feed is not None:
                feed.close()

    def give(self, *args) -> None:
        """The task's arguments (``given=True`` only; once)."""
        if not self._given or self._args is not None:
            raise RuntimeError("give(): the task takes no arguments, or has them already")
        self._args = args
        if self._feed is not None:
            try:
                self._feed.send(args)
            except (BrokenPipeError, ConnectionResetError):
                pass                        # the child died: result() says so
            self._feed.close()

    def _child(self, conn, feed=None) -> None:
        import time

        _child_init()
        if self._niceness:
            try:
                os.nice(self._niceness)     # the parent's work comes first on a busy machine
            except OSError:
                pass
        given: list = []
        reader = None
        if feed is not None:                # drained while preparing: give() never blocks
            reader = threading.Thread(target=lambda: given.append(_received(feed)), daemon=True)
            reader.start()
        try:
            if self._prepare is not None:
                self._prepare()
        except BaseException as exc:
            conn.send(((False, exc), 0.0))
            conn.close()
            return
        if reader is not None:
            reader.join()
        args = given[0] if reader is not None else ()
        if args is None:                    # the parent gave nothing: it has given up
            conn.close()
            return
        start = time.perf_counter()
        try:
            value = (True, pack(self._task(*args)))
        except BaseException as exc:       # handed to the parent, raised there
            value = (False, exc)
        conn.send((value, time.perf_counter() - start))
        conn.close()

    def result(self):
        import time

        if not self._done:
            if self._args is None:
                raise RuntimeError("result() before give()")
            if self._proc is None:
                start = time.perf_counter()
                if self._prepare is not None:
                    self._prepare()
                self._value = (True, self._task(*self._args))
                self.seconds = time.perf_counter() - start
            else:
                try:
                    (ok, value), self.seconds = self._conn.recv()
                    self._value = (ok, unpack(value) if ok else value)
                except EOFError:
                    self._value = (False, RuntimeError(
                        f"background task died (exit code {self._proc.exitcode})"))
                finally:
                    self._conn.close()
                    self._proc.join()
            self._done = True
        ok, value = self._value
        if not ok:
            raise value
        return value

    def cancel(self) -> None:
        """End the child without waiting for its result."""
        if self._proc is not None and not self._done:
            self._proc.kill()
            self._proc.join()
            self._conn.close()
            if self._feed is not None:
                self._feed.close()
            self._done, self._value = True, (False, RuntimeError("cancelled"))
