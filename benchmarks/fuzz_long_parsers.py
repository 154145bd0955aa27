"""A long fuzzing run of the printer link's parsers and the config loader.

    python benchmarks/fuzz_long_parsers.py [--examples 20000] [--seed N] [--target NAME ...]

Runs the targets of ``tests/link/test_fuzz_parsers.py`` (the same checks and input
strategies: the reply parser, the numbered-line parser and its round trip, the
virtual printer's line checker, the config loader from data, ``--set`` text and
file bytes) with many more examples than CI does, from a random seed (printed,
so a run can be repeated), and a 10 s deadline per example. Each target prints
its examples, seconds and result with the load average (``os.getloadavg()``);
a failure prints hypothesis's smallest failing input and the script exits 1.

This is a robustness run, not a speed figure: the seconds only say how long
the run took on this machine.
"""

from __future__ import annotations

import argparse
import os
import random
import sys
import time
import traceback
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "tests")]

from hypothesis import HealthCheck, given, seed, settings  # noqa: E402

import test_fuzz_parsers as targets  # noqa: E402


def load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f}"


def run(name: str, examples: int, run_seed: int) -> bool:
    check, strategy = targets.TARGETS[name]
    test = seed(run_seed)(settings(max_examples=examples, deadline=10_000, database=None,
                                   derandomize=False, print_blob=True,
                                   suppress_health_check=list(HealthCheck))(
        given(strategy)(check)))
    started = time.perf_counter()
    try:
        test()
        ok = True
    except Exception:  # noqa: BLE001 - hypothesis re-raises the smallest failing example
        traceback.print_exc()
        ok = False
    seconds = time.perf_counter() - started
    print(f"{name:<14} {examples:>7} examples  {seconds:8.1f} s  "
          f"{'ok' if ok else 'FAILED'}  ({load()})", flush=True)
    return ok


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--examples", type=int, default=20_000, help="per target")
    parser.add_argument("--seed", type=int, default=None, help="default: a random one")
    parser.add_argument("--target", action="append", choices=sorted(targets.TARGETS),
                        help="repeatable; default: all")
    args = parser.parse_args(argv)
    run_seed = args.seed if args.seed is not None else random.SystemRandom().randrange(2 ** 32)
    print(f"seed {run_seed} ({load()})", flush=True)
    results = [run(name, args.examples, run_seed) for name in (args.target or targets.TARGETS)]
    return 0 if all(results) else 1


if __name__ == "__main__":
    sys.exit(main())
