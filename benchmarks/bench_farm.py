"""A farm's job routing through PostgreSQL against one host's SQLite store, in the same run.

3 hosts x 10 instant printers, in-process, each host with its own
:class:`daemon.farm_store.FarmStore` (its own connection) on one real
PostgreSQL server (made as the farm's tests make it: tests/pg_server.py,
but durable: fsync on, as the SQLite store's synchronous=FULL),
against one host with 30 printers on the SQLite :class:`daemon.job_store.JobStore`.
Each host runs what the daemon runs for routing: one slicer thread that takes
the next job (the farm: :meth:`FarmStore.claim` for a printer of its own with
room, ``SELECT … FOR UPDATE SKIP LOCKED``; one host: the first queued job and
the least-loaded printer, as :meth:`daemon.slicing.Slicing.pick_printer`) and
makes it ready for that printer, and one thread per printer that prints its
ready jobs (instant: ``ready -> printing -> done``). The jobs (small .gcode
files, in the store beforehand) are not sliced: the figure is the store's.

Printed: claim latency (the slicer's take of the next job and its
assignment to a printer, ``queued -> ready``, after it has counted its
printers' load; median and 95th percentile), jobs routed per second (first
claim to last done), and the load average. The three farm hosts share one
Python process here (one interpreter lock for their 33 threads, where real
hosts have one each), so the farm's figures are a floor.

    python benchmarks/bench_farm.py [--jobs 600]
"""

from __future__ import annotations

import argparse
import hashlib
import os
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from daemon.farm_store import FarmStore  # noqa: E402
from daemon.job_store import JobState, JobStore, TransitionError  # noqa: E402
from daemon.slicing import FARM_AHEAD  # noqa: E402

HOSTS = 3
PRINTERS_PER_HOST = 10


class Host:
    """One host's routing: a slicer thread and a thread per printer over ``store``."""

    def __init__(self, store: JobStore, printers: list[str], total: int, done: list):
        self.store, self.printers, self.total, self.done = store, printers, total, done
        self.cv = threading.Condition()
        self.latencies: list[float] = []
        self.stop = threading.Event()

    def _load(self) -> dict[str, int]:
        load = {p: 0 for p in self.printers}
        for job in self.store.list(states=(JobState.READY, JobState.PRINTING)):
            if job.printer in load:
                load[job.printer] += 1
        return load

    def _take(self):
        """The next job and its printer, as the daemon's slicer takes it; the
        seconds of the claim (the take and the assignment, after the printers'
        load is counted)."""
        load = self._load()
        started = time.perf_counter()
        if self.store.shared:
            job = self.store.claim([p for p in self.printers if load[p] < FARM_AHEAD])
        else:
            waiting = self.store.queue([JobState.QUEUED])
            job = waiting[0] if waiting else None
        if job is None:
            return None
        printer = min(self.printers, key=lambda p: (load[p], p))
        self.store.transition(job.id, JobState.READY, expect=[JobState.QUEUED], printer=printer)
        return time.perf_counter() - started

    def slicer(self) -> None:
        while not self.stop.is_set():
            seconds = self._take()
            if seconds is None:
                time.sleep(0.002)
                continue
            self.latencies.append(seconds)
            with self.cv:
                self.cv.notify_all()

    def printer(self, name: str) -> None:
        while not self.stop.is_set():
            job = next((j for j in self.store.queue([JobState.READY]) if j.printer == name
                        and self.store.is_local(j)), None)
            if job is None:
                with self.cv:
                    self.cv.wait(0.05)
                continue
            try:
                self.store.transition(job.id, JobState.PRINTING, expect=[JobState.READY])
            except TransitionError:
                continue
            self.store.transition(job.id, JobState.DONE, expect=[JobState.PRINTING])
            self.done.append(job.id)
            if len(self.done) >= self.total:
                self.stop.set()

    def threads(self) -> list[threading.Thread]:
        return [threading.Thread(target=self.slicer, daemon=True)] + [
            threading.Thread(target=self.printer, args=(p,), daemon=True) for p in self.printers]


def _add_jobs(store: JobStore, folder: Path, n: int) -> None:
    for i in range(n):
        path = folder / f"job{i}.gcode"
        path.write_text(f"G28\nG1 X{i % 200} Y{i // 200} F3000\n")
        store.add(name=f"job{i}", source_name=path.name, kind="gcode", work_path=str(path),
                  sha256=hashlib.sha256(path.read_bytes()).hexdigest(),
                  size_bytes=path.stat().st_size)


def run(hosts: list[Host]) -> tuple[float, list[float]]:
    threads = [t for h in hosts for t in h.threads()]
    started = time.perf_counter()
    for t in threads:
        t.start()
    while not all(h.stop.is_set() for h in hosts):
        if any(h.stop.is_set() for h in hosts):
            for h in hosts:
                h.stop.set()
        time.sleep(0.01)
    seconds = time.perf_counter() - started
    for t in threads:
        t.join(10)
    return seconds, [x for h in hosts for x in h.latencies]


def _figures(label: str, n: int, seconds: float, latencies: list[float]) -> None:
    latencies = sorted(latencies)
    p95 = latencies[int(0.95 * (len(latencies) - 1))]
    print(f"{label:<34} {n / seconds:8.0f} jobs/s   claim {statistics.median(latencies) * 1e3:6.2f} "
          f"ms median, {p95 * 1e3:6.2f} ms p95   ({n} jobs in {seconds:.2f} s)")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=600)
    args = parser.parse_args()
    from pg_server import PostgresServer

    server = PostgresServer()
    server.start(durable=True)      # every commit on disk, as SQLite's synchronous=FULL
    try:
        with tempfile.TemporaryDirectory() as tmp:
            folder = Path(tmp)
            url = server.new_database()
            stores = [FarmStore(url, f"host{h}", folder / f"host{h}") for h in range(HOSTS)]
            _add_jobs(stores[0], folder, args.jobs)
            done: list[int] = []
            farm = [Host(s, [f"{s.host}-p{p}" for p in range(PRINTERS_PER_HOST)], args.jobs,
                         done) for s in stores]
            seconds, latencies = run(farm)
            assert sorted(done) == sorted(set(done)) and len(done) >= args.jobs, len(done)
            load_farm = os.getloadavg()
            for s in stores:
                s.close()

            sqlite = JobStore(folder / "one-host.db")
            _add_jobs(sqlite, folder, args.jobs)
            done1: list[int] = []
            one = [Host(sqlite, [f"p{p}" for p in range(HOSTS * PRINTERS_PER_HOST)],
                        args.jobs, done1)]
            seconds1, latencies1 = run(one)
            assert len(done1) >= args.jobs
            load_one = os.getloadavg()
            sqlite.close()
    finally:
        server.close()
    print(f"{args.jobs} jobs, {HOSTS} hosts x {PRINTERS_PER_HOST} instant printers "
          f"against 1 host x {HOSTS * PRINTERS_PER_HOST}")
    _figures(f"farm: PostgreSQL, {HOSTS} hosts", args.jobs, seconds, latencies)
    _figures("one host: SQLite", args.jobs, seconds1, latencies1)
    print(f"load average: {load_farm[0]:.2f} {load_farm[1]:.2f} {load_farm[2]:.2f} (after the "
          f"farm), {load_one[0]:.2f} {load_one[1]:.2f} {load_one[2]:.2f} (after SQLite); "
          f"{os.cpu_count()} cores")
    return 0


if __name__ == "__main__":
    sys.exit(main())
