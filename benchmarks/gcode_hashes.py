"""One SHA-256 of the G-code per model and profile: the check that a refactor changed nothing.

    python benchmarks/gcode_hashes.py [--tree DIR] [--jobs 1] [--models bunny teapot ...]
                                      [--profiles default paper]

Every model in ``tests/models/*.stl`` (or those named) is sliced by
``slicerd slice MODEL [--config PROFILE] -o OUT.gcode`` in a fresh process, with the
optimizer choosing the build direction as it does by default, at each profile
(``default``: the built-in default profile; ``paper``: ``--config paper``). One line is
printed per model and profile, ``SHA-256  model  profile``, so that two runs (one per
checkout) compare with ``diff``. A model that is refused prints ``refused: MESSAGE`` (its
last line of standard error, the checkout's path taken out) in place of the hash: the
oversize tray must stay refused with the same message.

``--tree DIR`` runs the ``slicerd`` of another checkout (``PYTHONPATH=DIR``, from that
directory), e.g. a ``git worktree add /tmp/base COMMIT`` of the commit before a change.
``--jobs N`` runs N slices at a time (default 1: each slice already uses the cores its
profile gives it). The load average is printed to standard error at the start and end.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MODELS = REPO / "tests" / "models"
PROFILES = ("default", "paper")


def slice_command(model: Path, profile: str, out: Path) -> list[str]:
    """The ``slicerd slice`` command line for ``model`` at ``profile`` writing ``out``."""
    cmd = [sys.executable, "-m", "daemon.cli", "slice", str(model), "-o", str(out)]
    if profile != "default":
        cmd += ["--config", profile]
    return cmd


def digest(tree: Path, model: Path, profile: str) -> str:
    """The SHA-256 of the G-code ``tree``'s slicerd writes for ``model`` at ``profile``,
    or ``refused: MESSAGE`` when it writes none."""
    with tempfile.TemporaryDirectory(prefix="gcode-hashes-") as tmp:
        out = Path(tmp) / f"{model.stem}.gcode"
        env = dict(os.environ, PYTHONPATH=str(tree))
        # run from the checkout: ``python -m`` puts the working directory first on the path
        proc = subprocess.run(slice_command(model, profile, out), cwd=tree, env=env,
                              capture_output=True, text=True)
        if proc.returncode != 0 or not out.exists():
            lines = [line for line in proc.stderr.splitlines() if line.strip()]
            last = lines[-1] if lines else f"exit {proc.returncode}, no message"
            return "refused: " + last.replace(str(MODELS) + os.sep, "").replace(str(tree), "TREE")
        return hashlib.sha256(out.read_bytes()).hexdigest()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tree", type=Path, default=REPO,
                        help="checkout whose slicerd runs (default: this one)")
    parser.add_argument("--jobs", type=int, default=1, help="slices at a time (default 1)")
    parser.add_argument("--models", nargs="+", default=None,
                        help="model names in tests/models (default: every *.stl there)")
    parser.add_argument("--profiles", nargs="+", default=list(PROFILES), choices=PROFILES)
    args = parser.parse_args(argv)
    tree = args.tree.resolve()
    if args.models:
        models = [MODELS / (name if name.endswith(".stl") else f"{name}.stl")
                  for name in args.models]
    else:
        models = sorted(MODELS.glob("*.stl"))
    missing = [str(m) for m in models if not m.exists()]
    if missing:
        parser.error("no such model: " + ", ".join(missing))
    cases = [(model, profile) for model in models for profile in args.profiles]
    print(f"gcode_hashes: tree {tree}, load average {os.getloadavg()[0]:.2f}", file=sys.stderr)
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        results = pool.map(lambda case: digest(tree, *case), cases)
        for (model, profile), result in zip(cases, results):
            print(f"{result}  {model.stem}  {profile}", flush=True)
    print(f"gcode_hashes: load average {os.getloadavg()[0]:.2f}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
