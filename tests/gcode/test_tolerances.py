"""The pipeline's tolerances are named once, in gcode/tolerances.py.

A tolerance written as a bare ``1e-9`` in a stage cannot be told from another ``1e-9`` that
means something else, nor found when it has to change; so no module of ``gcode/`` but
``gcode/tolerances.py`` writes a number with a negative exponent, and every name there is used.
"""

import ast
import io
import re
import tokenize

import gcode.tolerances as tolerances
from conftest import REPO

GCODE = REPO / "gcode"
NEGATIVE_EXPONENT = re.compile(r"^[0-9_.]+[eE]-[0-9_]+$")


def setting_defaults(tree):
    """Positions (line, column) of the numbers that are a ``setting(...)``'s default: a
    profile key's value, not a tolerance."""
    return {(arg.lineno, arg.col_offset) for node in ast.walk(tree)
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "setting"
            for arg in node.args[:1] if isinstance(arg, ast.Constant)}


def literals(path):
    """(line, text) of every number token with a negative exponent in ``path``."""
    source = path.read_text(encoding="utf-8")
    defaults = setting_defaults(ast.parse(source))
    for token in tokenize.generate_tokens(io.StringIO(source).readline):
        if token.type == tokenize.NUMBER and NEGATIVE_EXPONENT.match(token.string) \
                and token.start not in defaults:
            yield token.start[0], token.string


def test_no_module_but_the_tolerances_writes_one():
    found = [f"{path.relative_to(REPO)}:{line}: {text}"
             for path in sorted(GCODE.rglob("*.py"))
             if path.name != "tolerances.py"
             for line, text in literals(path)]
    assert not found, found


def test_the_check_sees_a_bare_tolerance(tmp_path):
    path = tmp_path / "stage.py"
    path.write_text("x = setting(1e-5, min=0)\nif a < b + 1e-9:\n    pass\ny = 2.5e-3 * z\n")
    assert list(literals(path)) == [(2, "1e-9"), (4, "2.5e-3")]


def test_every_tolerance_is_used():
    names = [n for n in vars(tolerances) if n.isupper() and not n.startswith("_")]
    sources = "\n".join(p.read_text(encoding="utf-8") for p in GCODE.rglob("*.py")
                        if p.name != "tolerances.py")
    unused = [n for n in names if not re.search(rf"\b{n}\b", sources)]
    assert names and not unused, unused
