"""The link's pacing rules are written once: the two drivers cannot disagree on a constant.

The rules (the wire model and the coalesced wake-ups, the silence watch, what fits the
RX buffer) are functions of ``daemon.link.wire``, ``silence`` and ``window`` named in
their ``RULES``, with their constants beside them. The general driver (``engine.py``,
``host.py``) calls them as Python, the compiled steady state (``steady.py``) the same
functions compiled. These tests fail when a copy comes back: a rule's number written
into a driver, a driver's own version of a rule, or the compiled loop's cached machine
code outliving a change of a rule module (numba looks at the compiled function's own
file only).
"""

from __future__ import annotations

import ast
import inspect
import json
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from daemon.link import engine, host, silence, steady, window, wire

REPO = Path(__file__).resolve().parents[2]
RULE_MODULES = (silence, window, wire)
# The drivers' logic: every function of the compiled loop but the port's primitives
# (pollfd layouts, timespecs), the engine, and the host's loop.
DRIVERS = {
    steady: {"_run", "_fits_up_to", "_plain_oks"},
    engine: None,                                   # all of it
    host: {"_stream_loop", "_run_steady"},
}
# numbers that are no rule: indexing, counting, "none"
PLAIN_NUMBERS = {0, 1, 2, -1, 0.0}


def functions(module, names):
    tree = ast.parse(Path(module.__file__).read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef) and (names is None or node.name in names):
            yield node


def test_no_driver_writes_a_number_of_its_own():
    found = []
    for module, names in DRIVERS.items():
        seen = set()
        for fn in functions(module, names):
            seen.add(fn.name)
            for node in ast.walk(fn):
                if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub) and \
                        isinstance(node.operand, ast.Constant):
                    value = -node.operand.value
                elif isinstance(node, ast.Constant) and not isinstance(node.value, bool):
                    value = node.value
                else:
                    continue
                if isinstance(value, (int, float)) and value not in PLAIN_NUMBERS and \
                        -value not in PLAIN_NUMBERS:
                    found.append(f"{module.__name__}.{fn.name} line {node.lineno}: {value}")
        assert names is None or seen == names, f"{module.__name__}: {names - seen} gone?"
    assert not found, "numbers that belong in a rule module, by name: " + "; ".join(found)


def rule_constants() -> dict[str, object]:
    """Every number a rule module names (its upper-case names): the module."""
    names = {}
    for module in RULE_MODULES:
        for node in ast.parse(Path(module.__file__).read_text()).body:
            targets = node.targets if isinstance(node, ast.Assign) else \
                [node.target] if isinstance(node, ast.AnnAssign) else []
            for target in targets:
                for name in ast.walk(target):
                    value = getattr(module, getattr(name, "id", ""), None)
                    if isinstance(name, ast.Name) and name.id.lstrip("_").isupper() and \
                            isinstance(value, (int, float)) and not isinstance(value, bool):
                        names[name.id] = module
    return names


def test_no_driver_defines_a_rule_modules_constant_again():
    rules = rule_constants()
    assert {"BATCH_MARGIN_S", "BATCH_SLACK_S", "LATE_STEP_S", "STALL_MIN_S",
            "OK_GAP_GAIN", "_FRESH_BYTES"} <= set(rules)
    again = []
    for module in DRIVERS:
        for node in ast.walk(ast.parse(Path(module.__file__).read_text())):
            targets = node.targets if isinstance(node, ast.Assign) else []
            for target in targets:
                for name in ast.walk(target):
                    if isinstance(name, ast.Name) and name.id in rules:
                        again.append(f"{module.__name__}: {name.id} (of "
                                     f"{rules[name.id].__name__})")
        # and what a driver imports of them is the rule module's own object
        for name, module_of in rules.items():
            if hasattr(module, name):
                assert getattr(module, name) is getattr(module_of, name), name
    assert not again, again


def called_names(fn) -> set[str]:
    return {node.func.id for node in ast.walk(ast.parse(textwrap.dedent(inspect.getsource(fn))))
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name)}


def test_the_compiled_loop_calls_the_rule_modules_own_functions():
    rules = {rule for module in RULE_MODULES for rule in module.RULES}
    own = {name for name, value in vars(steady).items()
           if inspect.isfunction(getattr(value, "py_func", value)) and
           getattr(getattr(value, "py_func", value), "__module__", "") == steady.__name__}
    calls = called_names(steady._run)
    for name in calls:
        value = steady._run.__globals__.get(name)
        if value is None or name in own or not inspect.isfunction(value):
            continue                # a builtin (min, range), its own helpers
        assert value in rules, f"steady._run calls {name}, which no rule module lists"
        # the very function of its module (not a copy under the same name)
        assert getattr(sys.modules[value.__module__], value.__name__) is value
    used = {name for name in calls if steady._run.__globals__.get(name) in rules}
    assert {"note_write", "wait_plan", "late_after_sleep", "late_after_answer", "heard_at",
            "deadline_of", "can_sync_at"} <= used
    # the engine calls the same objects
    for name in used:
        assert getattr(engine, name, None) in (None, steady._run.__globals__[name])
    # every rule is one the compiled loop may call, and none is defined twice
    for module in RULE_MODULES:
        for rule in module.RULES:
            assert rule.__module__ == module.__name__
            assert not hasattr(steady, rule.__name__) or \
                getattr(steady, rule.__name__) is rule


CHILD = """
import json, os, socket, sys, time
sys.path.insert(0, sys.argv[1])
import numpy as np
from daemon.link import steady, wire
from daemon.link.engine import SteadyRun, record_view
from daemon.link.silence import Silence
assert steady.__file__.startswith(sys.argv[1]), steady.__file__
steady.warm_up()
host, printer = socket.socketpair()
host.setblocking(False)
wake_r, wake_w = os.pipe()
lines = [b"N%d G1 X101.234 Y98.765 E0.01234*71\\n" % (1000 + i) for i in range(20)]
ends = np.concatenate([[0], np.cumsum([len(x) for x in lines])]).astype(np.int64)
now = time.monotonic()
run, w, s = SteadyRun(), wire.Wire(115200), Silence(0.2, 1800.0, now)
run.stop, run.limit, run.holds, run.first_number = 20, 128, 200, 1000
run.callback_due = run.slice_end = now + 5.0
status = steady.run(steady.port_io(host.fileno(), wake_r),
                    np.frombuffer(b"".join(lines), dtype=np.uint8), ends,
                    np.zeros(wire.RING), record_view(w), record_view(s), record_view(run),
                    steady.rx_buffer())
print(json.dumps({"late_s": w.late_s, "quiet": status == steady.QUIET,
                  "cached": sum(steady.run.stats.cache_hits.values())}))
"""


def child(copy: Path) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, str(copy)], capture_output=True,
                         text=True, timeout=300, cwd=copy)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.timeout(600)
def test_a_changed_rule_module_drops_the_compiled_loops_cached_machine_code(tmp_path):
    # A copy of the packages, its own numba cache beside it. One late coalesced wake-up
    # (no ok comes) leaves the lateness at exactly wire.LATE_STEP_S (a step no longer
    # than MIN_SLEEP_S: the wake-up after it is overdue, so there is one).
    copy = tmp_path / "tree"
    for package in ("daemon", "gcode"):
        shutil.copytree(REPO / package, copy / package,
                        ignore=shutil.ignore_patterns("__pycache__", "*.nbi", "*.nbc"))
    first = child(copy)
    assert first["quiet"] and first["late_s"] == pytest.approx(wire.LATE_STEP_S)
    again = child(copy)
    assert again["cached"] > 0, again       # the machine code came from the cache...
    # ...so a rule module's constant changed (not steady.py) would run in the old copy,
    # unless the cache is dropped
    source = copy / "daemon" / "link" / "wire.py"
    text = source.read_text()
    assert f"LATE_STEP_S = {wire.LATE_STEP_S!r}" in text
    source.write_text(text.replace(f"LATE_STEP_S = {wire.LATE_STEP_S!r}",
                                   f"LATE_STEP_S = {wire.LATE_STEP_S * 0.5!r}"))
    changed = child(copy)
    assert changed["late_s"] == pytest.approx(wire.LATE_STEP_S * 0.5), changed
