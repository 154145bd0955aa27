"""The virtual printer in a user's test suite (docs/testing.md): a third-party host
(Printrun's ``printcore``) and a plain pyserial script against the ``virtual_printer``
fixture, each in a test of its own; the docs' example suite run as a user runs it (and a
failing test's report showing the exchange); and the plugin in a fresh virtual
environment where only ``pip install slicerd`` (and pytest) went in."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import serial

from conftest import REPO
from daemon.link.protocol import format_line, parse_reply
from test_serial_host import spiral_gcode

DOCS_PAGE = REPO / "docs" / "testing.md"

# A user's test that fails on purpose: its report must show what was exchanged.
FAILING_TEST = '''
import serial


def test_a_failure_shows_the_printers_last_lines(virtual_printer):
    printer = virtual_printer(time_scale=0)
    with serial.Serial(printer.path, 115200, timeout=5) as port:
        while port.readline().strip() != b"start":
            pass
        port.write(b"M104 S123\\n")
        printer.wait_for("M104")
    assert printer.temperatures["T"].target_c == 0, "deliberately failing"
'''


def docs_example() -> str:
    """The example test in docs/testing.md (the fenced block after its marker)."""
    text = DOCS_PAGE.read_text(encoding="utf-8")
    after = text.split("<!-- example: test_my_host.py", 1)[1]
    match = re.search(r"```python\n(.*?)```", after, re.DOTALL)
    assert match, "docs/testing.md: no python block after the example marker"
    return match.group(1)


def run_user_suite(python: str, folder: Path) -> subprocess.CompletedProcess:
    """The docs' example and a failing test, run by ``python -m pytest`` in ``folder``
    (its own root: no slicerd conftest, no ini file)."""
    (folder / "test_my_host.py").write_text(docs_example(), encoding="utf-8")
    (folder / "test_my_failure.py").write_text(FAILING_TEST, encoding="utf-8")
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST_")}
    return subprocess.run([python, "-m", "pytest", "-p", "no:cacheprovider", "-rfE", "-v",
                           str(folder)], cwd=folder, capture_output=True, text=True,
                          timeout=120, env=env)


def check_user_suite(done: subprocess.CompletedProcess) -> None:
    out = done.stdout
    assert done.returncode == 1, out + done.stderr          # one test fails, on purpose
    for test_id in ("test_my_start_gcode_heats_homes_and_moves[marlin2] PASSED",
                    "test_my_start_gcode_heats_homes_and_moves[prusa] PASSED",
                    "test_my_host_sees_a_halt_in_the_firmware_words PASSED"):
        assert test_id in out, out
    assert re.search(r"virtual printer 1 \(marlin2 on /dev/pts/\d+\): the last 40 lines", out), out
    section = out.split("the last 40 lines exchanged", 1)[1]
    assert re.search(r"^ +\d+\.\d{4} Recv: start$", section, re.MULTILINE), section
    assert re.search(r"^ +\d+\.\d{4} Send: M104 S123$", section, re.MULTILINE), section
    assert "1 failed, 3 passed" in out, out


@pytest.mark.timeout(120)
def test_the_docs_example_passes_and_a_failure_reports_the_exchange(tmp_path):
    check_user_suite(run_user_suite(sys.executable, tmp_path))


# ------------------------------------------------------------------ third-party hosts
@pytest.mark.timeout(120)
def test_printrun_printcore_prints_a_job_on_the_fixture(virtual_printer):
    printcore = pytest.importorskip("printrun.printcore")
    gcoder = pytest.importorskip("printrun.gcoder")
    printer = virtual_printer(time_scale=0, seed=2, corrupt_rate=0.01)
    job = spiral_gcode(600)
    core = printcore.printcore()
    try:
        core.connect(printer.path, 115200)
        deadline = time.monotonic() + 20
        while not core.online and time.monotonic() < deadline:
            time.sleep(0.02)
        assert core.online, "printcore never saw the printer answer"
        assert core.startprint(gcoder.LightGCode(job))
        deadline = time.monotonic() + 90
        while core.printing and time.monotonic() < deadline:
            time.sleep(0.02)
        assert not core.printing, "printcore did not finish in time"
        assert printer.wait_drained(5.0)
    finally:
        core.disconnect()
    ran = [e.command for e in printer.executed
           if e.number is not None and not e.command.startswith("M110")]
    assert ran == job                                   # every line once, in order
    assert printer.stats.lines_damaged > 0              # printcore answered the resends


def test_a_plain_pyserial_script_streams_with_checksums_and_resends(virtual_printer):
    printer = virtual_printer(time_scale=0, seed=9, corrupt_rate=0.05, firmware="prusa")
    job = spiral_gcode(300)
    with serial.Serial(printer.path, 115200, timeout=2) as port:
        while port.readline().decode().strip() != "start":
            pass
        lines = [format_line(0, "M110 N0")] + [format_line(i, c) for i, c in enumerate(job, 1)]
        n = 0
        while n < len(lines):
            port.write((lines[n] + "\n").encode())
            while True:
                reply = parse_reply(port.readline().decode())
                assert reply.text, f"no answer to {lines[n]}"
                if reply.kind == "resend":
                    n = reply.line_number - 1           # send that line again
                elif reply.kind == "ok":
                    n += 1
                    break
    assert printer.wait_drained(5.0)
    assert [e.command for e in printer.executed if e.number][:len(job)] == job
    assert printer.stats.lines_damaged > 3


# ------------------------------------------------------------------ a fresh venv
@pytest.mark.long
@pytest.mark.timeout(300)
def test_the_plugin_works_in_a_fresh_venv_with_only_pip_install_slicerd(tmp_path):
    """``pip install slicerd pytest`` in an empty venv (no test extras): the plugin is
    registered by the wheel's entry point and the docs' example passes. The cheapest
    faithful way: a wheel built from a copy of the sources, a venv without pip of its
    own (this pip installs into it), no bytecode compiling, the wheels from pip's cache."""
    source = tmp_path / "src"
    source.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "*.nbi", "*.nbc")
    for name in ("daemon", "gcode"):
        shutil.copytree(REPO / name, source / name, ignore=ignore)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, source / name)
    quiet = dict(capture_output=True, text=True, timeout=240)
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w",
                            str(tmp_path / "dist"), str(source)], **quiet)
    assert built.returncode == 0, built.stderr
    wheel = next((tmp_path / "dist").glob("slicerd-*.whl"))
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True,
                   timeout=60)
    try:
        check_fresh_venv(venv, wheel, tmp_path, quiet)
    finally:
        shutil.rmtree(venv, ignore_errors=True)         # ~0.5 GB: not kept with tmp_path


def check_fresh_venv(venv: Path, wheel: Path, tmp_path: Path, quiet: dict) -> None:
    """Install the wheel and pytest into the empty ``venv``; no test extra comes along;
    the docs' example suite runs there as in a user's project."""
    python = str(venv / "bin" / "python")
    installed = subprocess.run([sys.executable, "-m", "pip", "--python", python, "install", "-q",
                                "--no-compile", str(wheel), "pytest"], **quiet)
    assert installed.returncode == 0, installed.stderr
    extras = subprocess.run([python, "-c", "import importlib.util as u; print([m for m in "
                             "('xdist', 'pytest_timeout', 'hypothesis', 'printrun') "
                             "if u.find_spec(m)])"], **quiet)
    assert extras.stdout.strip() == "[]", extras.stdout + extras.stderr
    suite = tmp_path / "suite"
    suite.mkdir()
    check_user_suite(run_user_suite(python, suite))
