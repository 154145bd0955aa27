"""Clean-link figures: the resends and printer errors of the shared models' default G-code
streamed by ``slicerd print`` to ``slicerd virtual-printer`` with no faults, per firmware
dialect x time scale x baud x model, with lines/s and the load average.

    python benchmarks/bench_clean_link.py [--models NAME ...] [--firmware NAME ...]
        [--scales S ...] [--bauds B ...] [--lines N] [--lines-at-1 N] [--parallel N]
        [--parallel-at-1 N] [--work DIR]

A clean link never resends (docs/serial.md, "A clean link"): every row must read 0 resends,
0 printer errors and 0 timeouts; the exit status is 1 when one does not.

Each run is what a user runs, two processes on a real pty: ``slicerd virtual-printer
--firmware F --baud B --time-scale S``, then ``slicerd print JOB --port PTY --baud B --json``.
Baud 0 is the bare pty: the printer unpaced, the host at ``serial.baud`` (115200) on a port
where the baud means nothing (the setting of the issue's report).

The jobs: each model's default G-code (``slicerd slice MODEL -o``, the default pipeline, made
once into ``--work``; a model the pipeline refuses is reported and left out), cut to its first
``--lines`` commands (default 3000; 0: the whole job) at time scales 0 and 0.01, and to its
first ``--lines-at-1`` commands (default 500: the start G-code, whose heating alone takes about
130 s at scale 1, and the first layer's first moves, among them featuretype's first 4.6 s move,
line 402, that used to leave the printer quiet with a full window at line 421) at time scale 1,
where every move takes its real time. Runs at scale 1 are mostly waiting, so ``--parallel-at-1`` of them (default 21: every
dialect x baud of a model) run at once; the others run ``--parallel`` at a time (default 1).
The output says what was run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from bench_serial import Printer, first_commands, load  # noqa: E402
from daemon.link.dialects import DIALECTS  # noqa: E402
from daemon.link.host import load_job  # noqa: E402

MODELS = REPO / "tests" / "models"
SCALES = (0.0, 0.01, 1.0)
BAUDS = (0, 115200, 250000)


def default_gcode(model: Path, work: Path) -> tuple[Path | None, str]:
    """The model's default G-code (made once into ``work``) and how it came, or None
    and the pipeline's one line when it refuses the model."""
    out = work / f"{model.stem}.gcode"
    if out.exists():
        return out, f"kept in {work}"
    part = work / f"{model.stem}.{os.getpid()}.part"
    start = time.monotonic()
    done = subprocess.run([sys.executable, "-m", "daemon.cli", "slice", str(model), "-o",
                           str(part)], cwd=REPO, capture_output=True, text=True, timeout=1800)
    if done.returncode != 0:
        return None, (done.stderr.strip().splitlines() or ["exit status %d" % done.returncode])[-1]
    part.rename(out)
    return out, f"sliced in {time.monotonic() - start:.0f} s"


def job_prefix(gcode: Path, n: int, work: Path) -> tuple[Path, int]:
    """The first ``n`` commands of ``gcode`` (0: all) as a file in ``work``; how many."""
    job = work / f"{gcode.stem}-first-{n or 'all'}.gcode"
    part = job.with_suffix(f".{os.getpid()}.part")
    sent = first_commands(gcode, n or 1 << 62, part)
    part.rename(job)            # whole, for a second benchmark run on the same folder
    return job, sent


def run_one(job: Path, firmware: str, scale: float, baud: int) -> dict:
    """One clean-link run: a virtual printer in its own process, ``slicerd print`` in
    another; the print's JSON record (and the load average around it)."""
    before = os.getloadavg()[0]
    with Printer(baud, "--firmware", firmware, "--time-scale", repr(scale)) as printer:
        baud_args = ["--baud", str(baud)] if baud else []
        done = subprocess.run([sys.executable, "-m", "daemon.cli", "print", str(job), "--port",
                               printer.port, *baud_args, "--json"], cwd=REPO,
                              capture_output=True, text=True, timeout=3600)
    try:
        record = json.loads(done.stdout.strip().splitlines()[-1])
    except (IndexError, ValueError):
        record = {"result": "no record", "message": done.stderr.strip()[-300:]}
    record["load"] = (before, os.getloadavg()[0])
    return record


def clean(record: dict) -> bool:
    return (record.get("result") == "done" and record.get("resends") == 0
            and record.get("printer_errors") == 0 and record.get("timeouts") == 0)


HEAD = (f"{'model':12s} {'commands':>15s} {'firmware':15s} {'scale':>5s} {'baud':>6s} "
        f"{'resends':>7s} {'errors':>6s} {'timeouts':>8s} {'probes':>6s} {'lines/s':>8s}  "
        f"load before -> after")


def row(model: str, sent: int, total: int, firmware: str, scale: float, baud: int,
        record: dict) -> str:
    if record.get("result") != "done":
        outcome = f"  {record.get('result')}: {record.get('message')}"
    else:
        outcome = ""
    return (f"{model:12s} {f'{sent}/{total}':>15s} {firmware:15s} {scale:5g} "
            f"{baud or 'pty':>6} {record.get('resends', '-'):>7} "
            f"{record.get('printer_errors', '-'):>6} {record.get('timeouts', '-'):>8} "
            f"{record.get('probes', '-'):>6} {record.get('lines_per_s', 0):8.0f}  "
            f"{record['load'][0]:.2f} -> {record['load'][1]:.2f}{outcome}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    shared = sorted(p.stem for p in MODELS.glob("*.stl"))
    parser.add_argument("--models", nargs="+", default=shared, metavar="NAME",
                        help="models from tests/models (default: all of them)")
    parser.add_argument("--firmware", nargs="+", default=sorted(DIALECTS), metavar="NAME",
                        choices=sorted(DIALECTS), help="dialects (default: all)")
    parser.add_argument("--scales", nargs="+", type=float, default=list(SCALES),
                        help="time scales (default: 0 0.01 1)")
    parser.add_argument("--bauds", nargs="+", type=int, default=list(BAUDS),
                        help="0 is the bare pty (default: 0 115200 250000)")
    parser.add_argument("--lines", type=int, default=3000,
                        help="commands of each job at scales below 1 (default 3000; 0: all)")
    parser.add_argument("--lines-at-1", type=int, default=500,
                        help="commands of each job at time scale 1 and above (default 500; "
                             "0: all)")
    parser.add_argument("--parallel", type=int, default=1,
                        help="runs at once at scales below 1 (default 1)")
    parser.add_argument("--parallel-at-1", type=int, default=21,
                        help="runs at once at time scale 1 and above (default 21)")
    parser.add_argument("--work", type=Path,
                        help="keep the sliced G-code here (default: a temporary folder)")
    args = parser.parse_args()
    print(f"machine: {os.cpu_count()} cores; {load()}")
    print(f"runs: models {' '.join(args.models)}; firmware {' '.join(args.firmware)}; time "
          f"scales {' '.join(f'{s:g}' for s in args.scales)}; baud "
          f"{' '.join(str(b) if b else 'pty' for b in args.bauds)}; the first "
          f"{args.lines or 'all'} commands of each job below scale 1 ({args.parallel} at once), "
          f"the first {args.lines_at_1 or 'all'} at scale 1 ({args.parallel_at_1} at once); "
          f"virtual printer: no faults, BUFSIZE 4, RX_BUFFER_SIZE 128")
    failures: list[str] = []
    runs = 0
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        for name in args.models:
            gcode, how = default_gcode(MODELS / f"{name}.stl", work)
            if gcode is None:
                print(f"\n{name}: the pipeline refuses it ({how}): left out")
                continue
            total = len(load_job(gcode))
            print(f"\n== {name}: default G-code (slicerd slice {name}.stl), {total} commands "
                  f"({how}); {load()}")
            print(HEAD)
            for scale in args.scales:
                job, sent = job_prefix(gcode, args.lines_at_1 if scale >= 1 else args.lines,
                                       work)
                plan = [(firmware, baud) for firmware in args.firmware for baud in args.bauds]
                at_once = args.parallel_at_1 if scale >= 1 else args.parallel
                with ThreadPoolExecutor(max(1, at_once)) as pool:
                    futures = [(firmware, baud, pool.submit(run_one, job, firmware, scale, baud))
                               for firmware, baud in plan]
                    for firmware, baud, future in futures:
                        record = future.result()
                        line = row(name, sent, total, firmware, scale, baud, record)
                        print(line, flush=True)
                        runs += 1
                        if not clean(record):
                            failures.append(line)
    print(f"\n{runs} runs; {'every one clean' if not failures else f'{len(failures)} not clean:'}")
    for line in failures:
        print(line)
    print(f"end: {load()}")
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
