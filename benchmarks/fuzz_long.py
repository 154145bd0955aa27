"""Long fuzzing runs of the model readers and the G-code file check.

    python benchmarks/fuzz_long.py [--examples 20000] [-k obj]

Runs the targets of ``tests/gcode/test_fuzz_readers.py`` under its ``long`` hypothesis
profile (random, not derandomized: every run tries new inputs; a failure is
shrunk and printed by hypothesis), with ``--examples`` examples per target
instead of the CI's few hundred. The only exception a target may let out is
the one-line input error, within the profile's deadline per example and the
test's address-space budget. Prints, per run, the examples, the wall time, the
examples per second and the load average.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--examples", type=int, default=20000, help="examples per target")
    parser.add_argument("-k", default="", help="only the targets matching this pytest -k")
    args = parser.parse_args()
    env = dict(os.environ, SLICERD_FUZZ_PROFILE="long", SLICERD_FUZZ_EXAMPLES=str(args.examples),
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    command = [sys.executable, "-m", "pytest", "-n", "0", "-q", "-p", "no:cacheprovider",
               "--timeout=0", str(ROOT / "tests" / "test_fuzz_readers.py")]
    if args.k:
        command += ["-k", args.k]
    load_before = os.getloadavg()
    start = time.perf_counter()
    done = subprocess.run(command, cwd=ROOT, env=env)
    seconds = time.perf_counter() - start
    load = os.getloadavg()
    targets = 8 if not args.k else None
    total = f"{args.examples * targets} examples ({targets} targets)" if targets else \
        f"{args.examples} examples per selected target"
    print(f"fuzz_long: {total} in {seconds:.0f} s"
          + (f" ({args.examples * targets / seconds:.0f} examples/s)" if targets else "")
          + f"; exit {done.returncode}; load average {load_before[0]:.2f} before, "
            f"{load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} after")
    return done.returncode


if __name__ == "__main__":
    sys.exit(main())
