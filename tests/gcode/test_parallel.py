"""The per-layer work on several processes (gcode/parallel.py): it really runs in
forked children, in layer order, and the G-code is byte-identical whatever the
number of workers."""

from __future__ import annotations

import os

import numpy as np
import pytest
import shapely
from shapely.geometry import MultiPolygon, Polygon, box

from conftest import model_path
from daemon.config import load_config
from gcode.errors import InputError
from gcode.parallel import (MIN_CHUNK_LAYERS, Background, chunks, layer_map, pack, unpack,
                            worker_count)
from gcode.pipeline import run_pipeline


def test_layer_map_runs_in_children_in_order():
    parent = os.getpid()
    got = list(layer_map(lambda i: (i, i * i, os.getpid()), 40, 2))
    assert [(i, sq) for i, sq, _ in got] == [(i, i * i) for i in range(40)]
    assert parent not in {pid for _, _, pid in got}          # all of it in the children
    # one worker, or too few layers to share: in this process
    assert {pid for _, _, pid in layer_map(lambda i: (i, 0, os.getpid()), 40, 1)} == {parent}
    small = 2 * MIN_CHUNK_LAYERS - 1
    assert {p for *_, p in layer_map(lambda i: (i, 0, os.getpid()), small, 4)} == {parent}


def test_chunks_cover_every_layer_once():
    for n, w in ((8, 2), (463, 2), (1000, 8), (9, 3)):
        parts = chunks(n, w)
        assert [i for a, b in parts for i in range(a, b)] == list(range(n))
        assert all(b - a >= MIN_CHUNK_LAYERS for a, b in parts[:-1])


def test_weighted_chunks_cover_every_layer_once_and_balance_the_cost():
    rng = np.random.default_rng(3)
    for n, w in ((8, 2), (463, 2), (1000, 8), (9, 3)):
        weights = rng.exponential(1.0, n) * np.where(np.arange(n) < n // 10, 50.0, 1.0)
        parts = chunks(n, w, weights)
        assert [i for a, b in parts for i in range(a, b)] == list(range(n))
        # no chunk but a single heavy layer weighs more than the target plus one layer
        target = (weights.sum() * 1.01) / (w * 16)
        for a, b in parts:
            assert b - a == 1 or weights[a:b - 1].sum() < target
    # the bunny's case: ten heavy layers first, then light ones; each heavy one alone
    parts = chunks(60, 2, np.r_[np.full(10, 100.0), np.ones(50)])
    assert parts[:10] == [(i, i + 1) for i in range(10)]
    assert list(layer_map(lambda i: i * i, 60, 2, np.r_[np.full(10, 100.0), np.ones(50)])) == \
        [i * i for i in range(60)]


def test_pack_keeps_values_sharing_and_precision_grids():
    """What a worker sends back: equal arrays and geometries, an object referred to
    twice still one object, and each geometry's precision grid (plain pickling
    loses it, and an overlay on the unpickled geometry then gives other coordinates)."""
    gridded = shapely.set_precision(Polygon([(0, 0), (10, 0.3), (4, 7)]), 0.001)
    plain = box(1, 1, 2, 2)
    ring = np.array([[0.1, 0.2], [0.3, 0.5], [0.7, 0.11]])
    odd = np.arange(6, dtype=np.int32).reshape(3, 2)     # not (n, 2) float64: pickled as is
    obj = {"walls": [ring, ring, np.zeros((0, 2))], "inside": gridded, "other": [plain, odd],
           "none": MultiPolygon(), "n": 3}
    back = unpack(pack(obj))
    assert back["walls"][0] is back["walls"][1]
    assert np.array_equal(back["walls"][0], ring) and back["walls"][2].shape == (0, 2)
    assert back["other"][1].dtype == np.int32 and np.array_equal(back["other"][1], odd)
    assert back["inside"].equals_exact(gridded, 0) and back["other"][0].equals_exact(plain, 0)
    assert shapely.get_precision(back["inside"]) == 0.001
    assert shapely.get_precision(back["other"][0]) == 0.0
    assert back["none"].is_empty and back["n"] == 3
    cut = Polygon([(2.00031, -1), (3.00017, 9), (2.5, 9)])
    assert back["inside"].difference(cut).equals_exact(gridded.difference(cut), 0)


def test_layer_map_raises_a_childs_error():
    def task(i):
        if i == 17:
            raise InputError("layer 17: broken")
        return i

    with pytest.raises(InputError, match="layer 17: broken"):
        list(layer_map(task, 40, 2))


def test_background_result_from_a_child_and_its_error():
    parent = os.getpid()
    job = Background(lambda: (os.getpid(), sum(range(1000))), 2)
    pid, value = job.result()
    assert pid != parent and value == 499500 and job.seconds >= 0
    here = Background(lambda: os.getpid(), 1)
    assert here.result() == parent
    failing = Background(lambda: 1 / 0, 2)
    with pytest.raises(ZeroDivisionError):
        failing.result()


def test_background_given_its_input_later():
    """A child started before its input exists: it prepares, then takes what give()
    sends (a payload far above a pipe's buffer: give() does not wait for the child
    to finish preparing), in a child with two workers and here with one."""
    import time

    big = np.arange(400_000, dtype=np.float64).reshape(-1, 2)
    for workers in (2, 1):
        prepared = []
        job = Background(lambda a, k: (os.getpid(), float(a.sum()) * k, len(prepared)), workers,
                         prepare=lambda: (time.sleep(0.3), prepared.append(1)), given=True)
        start = time.perf_counter()
        job.give(big, 2)
        assert time.perf_counter() - start < 0.25
        pid, value, ready = job.result()
        assert value == 2 * big.sum() and ready == 1
        assert (pid != os.getpid()) == (workers == 2)
    early = Background(lambda x: x, 2, given=True)
    with pytest.raises(RuntimeError, match="before give"):
        early.result()
    early.cancel()
    broken = Background(lambda x: x, 2, prepare=lambda: 1 / 0, given=True)
    broken.give(1)
    with pytest.raises(ZeroDivisionError):
        broken.result()


def test_worker_count_auto_is_the_usable_cpus(monkeypatch):
    assert worker_count(3) == 3
    monkeypatch.setattr(os, "getloadavg", lambda: (12.0, 12.0, 12.0))   # not consulted
    for cpus, expected in ((1, 1), (2, 2), (4, 4), (32, 8)):
        monkeypatch.setattr(os, "sched_getaffinity", lambda pid, n=cpus: set(range(n)))
        assert worker_count(0) == expected, cpus


def test_gcode_identical_with_one_and_two_workers(tmp_path):
    """The teapot (150 layers, supports under the spout and lid, bridges): the
    support and toolpath stages on one process and on two give the same bytes,
    and the measured volume error (in a child with two) is the same figure."""
    model = model_path("teapot.stl")
    texts, measured = [], []
    for workers in (1, 2):
        config = load_config(None, [f"toolpaths.workers={workers}"])
        out = tmp_path / f"teapot-{workers}.gcode"
        result = run_pipeline(model, config, out, optimize_direction=False,
                              layer_height_mm=0.2)
        texts.append(out.read_bytes())
        measured.append(result.volume_error_measured_mm3)
        assert result.paths.get("support", 0) > 0
    assert texts[0] == texts[1]
    assert measured[0] == measured[1] > 0


def _in_a_daemonic_child(conn) -> None:
    me = os.getpid()
    rows = list(layer_map(lambda i: (i, i + 1, os.getpid()), 40, 2))
    measured = Background(lambda: os.getpid(), 2)
    conn.send(([(i, j) for i, j, _ in rows], {p for *_, p in rows} == {me},
               measured.result() == me))


def test_a_daemonic_process_maps_in_itself():
    """The daemon's job children are daemonic, where multiprocessing refuses children:
    there the map and the background task run in the process itself (before, a job in
    ``slicerd run`` failed with 'daemonic processes are not allowed to have children')."""
    import multiprocessing
    ctx = multiprocessing.get_context("fork")
    parent_end, child_end = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_in_a_daemonic_child, args=(child_end,), daemon=True)
    proc.start()
    child_end.close()
    assert parent_end.poll(60), "the daemonic child sent nothing"
    rows, in_itself, background_here = parent_end.recv()     # EOFError if it died
    proc.join(30)
    assert rows == [(i, i + 1) for i in range(40)]
    assert in_itself and background_here
