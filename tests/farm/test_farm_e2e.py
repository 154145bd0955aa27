"""End to end: a farm of three real daemons (``slicerd run``) sharing one PostgreSQL (issue 31).

Three hosts, each with two instant virtual printers, its own inbox and HTTP
port, all with ``daemon.store`` on one real PostgreSQL server
(tests/pg_server.py). 60 jobs (56 small G-code files whose every move is
unique, one file that is not G-code, and 3 models, sliced where they are
claimed) are dropped into and uploaded to random hosts; one per printer is
dropped into its printer's folder. Mid-run one host is killed with SIGKILL
while it prints; once the others have seen it silent, PostgreSQL is
restarted and the host started again; the models come in the last batch.
Checked from the database and the printers' logs only:

- every job ends exactly once (one change into done, failed, cancelled or
  interrupted) and none is active; the bad file fails alone, with its reason;
- no job was printed twice (at most one ``printing`` event; a done job one);
- no unique command was executed twice over every printer log of every host
  (the virtual printers' session logs and the jobs' logs), and a done job's
  commands all ran;
- every printer printed.
"""

from __future__ import annotations

import random
import threading
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import aiohttp
import asyncio
import psycopg
import pytest

from test_chaos import UNIQUE, executed, model_job
from test_daemon_e2e import Daemon
from profiles import QUICK

SEED = 31
HOSTS = 3
JOBS = 60
MODELS = (47, 52, 57)           # these indexes are models (the last batch); the others G-code
BAD = 33                        # not G-code: that job fails, the farm goes on
TERMINAL = ("done", "failed", "cancelled", "interrupted")

CONFIG = """
daemon:
  stable_time_s: 0.1
  poll_interval_s: 0.2
  http_listen: "127.0.0.1:0"
  store: "{url}"
  host_name: "{host}"
  heartbeat_s: 0.3
  host_timeout_s: 2.0
""" + QUICK + """printers:
  - name: {host}-a
    port: virtual
    virtual_time_scale: 0.005
  - name: {host}-b
    port: virtual
    virtual_time_scale: 0.005
"""


def gcode_job(index: int, moves: int = 12) -> str:
    """A small job whose every move is its own (X = 10 + index + k / 10^4),
    with a dwell so that prints are under way when the host is killed."""
    lines = [f"; farm job {index}", "G28", "G90", "M82", "G1 Z0.3 F600"]
    lines += [f"G1 X{10 + index}.{k:04d} Y50 F6000" for k in range(moves)]
    lines += ["G4 P30000", "M84"]
    return "\n".join(lines) + "\n"


class Host(Daemon):
    """One ``slicerd run`` of the farm in its own folder (:class:`test_daemon_e2e.Daemon`)."""

    def __init__(self, root: Path, name: str, url: str):
        root.mkdir()
        super().__init__(root, CONFIG.format(url=url, host=name))
        self.name = name
        self.kept: list[Path] = []      # the virtual printers' session logs of earlier runs

    def start(self) -> "Host":
        (self.root / "work" / "http-url").unlink(missing_ok=True)
        return super().start()

    def up(self) -> bool:
        """Running, with its HTTP face listening (its URL and key read)."""
        url = self.root / "work" / "http-url"
        if self.proc is None or self.proc.poll() is not None or not url.is_file():
            return False
        self.url = url.read_text().strip()
        self.key = (self.root / "work" / "api-key").read_text().strip()
        return True

    def keep_session_logs(self) -> None:
        for log in (self.root / "work").glob("virtual-*.log"):
            kept = self.root / f"{log.stem}.run{self.runs}.log"
            log.rename(kept)
            self.kept.append(kept)

    def kill9(self) -> None:
        super().kill9()
        self.keep_session_logs()

    def stop(self, timeout_s: float = 30) -> int:
        rc = super().stop(timeout_s)
        self.keep_session_logs()
        return rc

    def get(self, path: str) -> dict:
        async def go():
            async with aiohttp.ClientSession() as session:
                async with session.get(self.url + path,
                                       headers={"X-Api-Key": self.key}) as reply:
                    assert reply.status == 200, await reply.text()
                    return await reply.json()
        return asyncio.run(go())

    def drop(self, name: str, data: bytes, printer: str | None = None) -> None:
        folder = self.root / "inbox" / (printer or "")
        folder.mkdir(parents=True, exist_ok=True)
        part = folder / f".{name}.part"
        part.write_bytes(data)
        part.rename(folder / name)

    def upload(self, name: str, data: bytes) -> int:
        async def go():
            form = aiohttp.FormData()
            form.add_field("print", "true")
            form.add_field("file", data, filename=name,
                           content_type="application/octet-stream")
            async with aiohttp.ClientSession() as session:
                async with session.post(self.url + "/api/files/local", data=form,
                                        headers={"X-Api-Key": self.key}) as reply:
                    await reply.read()
                    return reply.status
        return asyncio.run(go())


def _wait(predicate, timeout_s: float, what: str, hosts: list[Host]):
    """``hosts[0].wait_for``, failing with every host's log."""
    try:
        return hosts[0].wait_for(predicate, timeout_s, what)
    except AssertionError as exc:
        raise AssertionError(f"{exc}\n" + "\n".join(f"--- {h.name}\n{h.logs()[-3000:]}"
                                                     for h in hosts[1:])) from None


def _each(hosts: list[Host], call) -> list:
    """``call(host)`` for every host at once (starts and stops overlap)."""
    with ThreadPoolExecutor(len(hosts)) as pool:
        return list(pool.map(call, hosts))


@pytest.mark.long
def test_a_farm_prints_every_job_once_through_a_kill_and_a_database_restart(postgres,
                                                                           tmp_path):
    rng = random.Random(SEED)
    url = postgres.new_database()
    db = psycopg.connect(url, autocommit=True)
    hosts = [Host(tmp_path / f"h{i}", f"h{i}", url) for i in range(HOSTS)]
    try:
        _each(hosts, Host.start)
        _wait(lambda: all(h.up() for h in hosts), 60, "three HTTP faces", hosts)
        printers = [f"{h.name}-{p}" for h in hosts for p in "ab"]
        jobs = []
        for i in range(JOBS):
            if i in MODELS:
                jobs.append((f"model-{i:02d}.stl", model_job(i)))
            elif i == BAD:
                jobs.append((f"job-{i:02d}.gcode", b"this is not G-code\n"))
            else:
                jobs.append((f"job-{i:02d}.gcode", gcode_job(i).encode()))
        # one job per printer dropped into its folder, and two more on h1's
        pinned = dict(enumerate(printers)) | {6: "h1-a", 7: "h1-b"}
        # and two dropped on h0 whose sidecars pin them to h2's printers
        by_sidecar = {10: "h2-a", 11: "h2-b"}

        def enter(batch):
            for i, (name, data) in batch:
                if i in by_sidecar:
                    hosts[0].drop(name.replace(".gcode", ".yaml"),
                                  f"printer: {by_sidecar[i]}\n".encode())
                    hosts[0].drop(name, data)
                    continue
                if i in pinned:
                    hosts[int(pinned[i][1])].drop(name, data, pinned[i])
                    continue
                up = [h for h in hosts if h.up()]
                if rng.random() < 0.5 or not up:
                    rng.choice(hosts).drop(name, data)      # a dead host's inbox waits
                else:
                    assert rng.choice(up).upload(name, data) in (200, 201)

        def ended() -> int:
            return db.execute("SELECT COUNT(*) FROM jobs WHERE state = ANY(%s)",
                              (list(TERMINAL),)).fetchone()[0]

        def h1_printing() -> int:
            return db.execute("SELECT COUNT(*) FROM jobs WHERE state = 'printing' AND "
                              "claimed_by = 'h1'").fetchone()[0]

        numbered = list(enumerate(jobs))
        enter(numbered[:30])
        # host h1 killed while it prints
        _wait(lambda: ended() >= 8 and h1_printing(), 40, "a print on h1", hosts)
        hosts[1].kill9()
        enter(numbered[30:45])
        # the others see it silent: its print interrupted, its other jobs released
        _wait(lambda: db.execute("SELECT down FROM hosts WHERE host = 'h1'").fetchone()[0],
              20, "h1 to be seen down", hosts)
        postgres.stop()
        time.sleep(1.0)
        postgres.start()
        db = psycopg.connect(url, autocommit=True)
        restart = threading.Thread(target=hosts[1].start)
        restart.start()
        enter(numbered[45:])
        _wait(lambda: ended() == JOBS and db.execute("SELECT COUNT(*) FROM jobs").fetchone()[0]
              == JOBS, 60, "every job to end", hosts)
        # every printer of the farm, from any host's JSON API
        farm = hosts[2].get("/api/slicerd/status")["farm"]
        assert {(p["name"], p["host"]) for p in farm["printers"]} == {
            (p, p.split("-")[0]) for p in printers}
        restart.join(60)
        assert _each(hosts, Host.stop) == [0] * HOSTS, [h.logs()[-3000:] for h in hosts]
    finally:
        for h in hosts:
            if h.proc is not None and h.proc.poll() is None:
                h.proc.kill()
                h.proc.wait(10)

    # -- from the database: every job ends once, none printed twice -----------------
    rows = db.execute("SELECT id, source_name, state, printer, reason FROM jobs "
                      "ORDER BY id").fetchall()
    assert sorted(r[1] for r in rows) == sorted(name for name, _ in jobs)
    states = Counter(r[2] for r in rows)
    assert set(states) <= set(TERMINAL), states
    bad = next(r for r in rows if r[1] == f"job-{BAD}.gcode")
    assert bad[2] == "failed" and "is not a G-code command" in bad[4], bad
    assert states["failed"] == 1, states
    assert states["done"] >= JOBS - 5, states        # a kill cuts off h1's prints at most
    by_id = {r[0]: r for r in rows}
    events: dict[int, list[str]] = {}
    for job_id, state in db.execute("SELECT job_id, state FROM events ORDER BY seq"):
        events.setdefault(job_id, []).append(state)
    for job_id, seen in events.items():
        into_end = [b for a, b in zip(["none"] + seen, seen) if b in TERMINAL and a not in TERMINAL]
        assert len(into_end) == 1, (by_id[job_id], seen)
        printed = seen.count("printing")
        assert printed <= 1, (by_id[job_id], seen)
        assert printed == 1 or by_id[job_id][2] != "done", (by_id[job_id], seen)
    assert states["interrupted"] >= 1, states        # h1's print, cut off by the kill
    assert {r[3] for r in rows if r[2] == "done"} == set(printers)
    for i, printer in by_sidecar.items():       # pinned by a sidecar on another host
        row = next(r for r in rows if r[1] == f"job-{i:02d}.gcode")
        assert row[2:4] == ("done", printer), row

    # -- from the printers' logs: no unique command twice, a done job's all ran -----
    logs = [p for h in hosts for p in h.kept] + list(tmp_path.glob("h*/**/*.printer.log"))
    counts = Counter(c for log in logs for c in executed(log) if UNIQUE.match(c))
    twice = {c: n for c, n in counts.items() if n > 1}
    assert not twice, f"executed more than once: {sorted(twice)[:5]}"
    for row in rows:
        index = int(row[1].split("-")[1].split(".")[0])
        if row[2] == "done" and index not in MODELS + (BAD,):
            expected = [c for c in gcode_job(index).splitlines() if UNIQUE.match(c)]
            assert all(counts[c] == 1 for c in expected), f"{row[1]}: done, moves missing"
