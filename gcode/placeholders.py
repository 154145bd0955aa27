"""PrusaSlicer's macro language for custom G-code (its ``PlaceholderParser``, 2.5).

A template is text with two kinds of expansion:

- legacy ``[name]`` (a vector: the current extruder's element), ``[name_N]`` (element N)
  and ``[name[index_variable]]``, written as PrusaSlicer writes the value;
- ``{expression}``: arithmetic (``+ - * / %``, integer division of integers), comparisons
  (``== != <> < > <= >=``, regular expressions ``=~ /re/`` and ``!~``), ``and or not``
  (``&& || !``), ``cond ? a : b`` inside parentheses, ``min max int round digits zdigits``,
  ``name`` and ``name[index]``, numbers, ``"strings"``, ``true``/``false``; and
  ``{if cond}...{elsif cond}...{else}...{endif}``, nested.

As in PrusaSlicer every branch is evaluated (an error in a branch not taken is still an
error), ``{expr}`` at the top of a macro is an additive expression (a comparison there needs
parentheses), whitespace inside braces is skipped, and a ``[`` in the text must open a legacy
variable. A value is a bool, int, float or str (:mod:`gcode.prusa_options` types the
options); a number is written as C++'s ``ostream`` writes a double.

:func:`expand` takes the template and ``lookup(name) -> Option | None``; anything it cannot
expand is a :class:`PlaceholderError`, one line with the line number and what is wrong.
"""

from __future__ import annotations

import math
import re
from typing import Callable

from gcode.prusa_options import Option, OptionValueError, number_text, parse_value
from gcode.tolerances import TEMPLATE_EQUAL

Lookup = Callable[[str], "Option | None"]

_KEYWORDS = {"and", "digits", "zdigits", "if", "elsif", "else", "endif", "int", "max", "min",
             "random", "round", "not", "or", "true", "false"}
_IDENT = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")
_DOUBLE = re.compile(r"(?:\d+\.\d*|\.\d+)(?:[eE][-+]?\d+)?|\d+[eE][-+]?\d+")
_INT = re.compile(r"\d+")


class PlaceholderError(ValueError):
    """A template that cannot be expanded (one line)."""


def value_text(value) -> str:
    """An expression's value as PrusaSlicer writes it."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return number_text(value)
    return value


def _numeric(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


class _Parser:
    def __init__(self, text: str, lookup: Lookup, current_extruder: int):
        self.s, self.i, self.lookup, self.extruder = text, 0, lookup, current_extruder

    # -- errors and scanning ------------------------------------------------------------
    def fail(self, message: str, at: int | None = None) -> None:
        at = self.i if at is None else at
        line = self.s.count("\n", 0, at) + 1
        start = self.s.rfind("\n", 0, at) + 1
        end = self.s.find("\n", at)
        near = self.s[start:end if end >= 0 else len(self.s)].strip()
        raise PlaceholderError(f"line {line}: {message} (in {near[:80]!r})")

    def ws(self) -> None:
        while self.i < len(self.s) and self.s[self.i] in " \t\r\n":
            self.i += 1

    def peek(self, token: str) -> bool:
        self.ws()
        return self.s.startswith(token, self.i)

    def take(self, token: str) -> bool:
        if self.peek(token):
            self.i += len(token)
            return True
        return False

    def expect(self, token: str) -> None:
        if not self.take(token):
            self.fail(f"expected {token!r}")

    def keyword(self, word: str) -> bool:
        self.ws()
        m = _IDENT.match(self.s, self.i)
        if m and m.group() == word:
            self.i = m.end()
            return True
        return False

    def identifier(self) -> str:
        self.ws()
        m = _IDENT.match(self.s, self.i)
        if not m or m.group() in _KEYWORDS:
            self.fail("expected a variable name")
        self.i = m.end()
        return m.group()

    # -- text ---------------------------------------------------------------------------
    def text_block(self, inner: bool) -> str:
        out = []
        while self.i < len(self.s):
            c = self.s[self.i]
            if c == "{":
                mark = self.i
                self.i += 1
                self.ws()
                m = _IDENT.match(self.s, self.i)
                if m and m.group() in ("elsif", "else", "endif"):
                    if not inner:
                        self.fail(f"{{{m.group()}}} without an {{if}}", mark)
                    self.i = mark
                    return "".join(out)
                out.append(self.macro())
                self.expect("}")
            elif c == "[":
                self.i += 1
                out.append(self.legacy())
                if not self.s.startswith("]", self.i):
                    self.fail("expected ']' after a legacy variable")
                self.i += 1
            else:
                j = self.i
                while j < len(self.s) and self.s[j] not in "[{":
                    j += 1
                out.append(self.s[self.i:j])
                self.i = j
        if inner:
            self.fail("{if} without its {endif}")
        return "".join(out)

    def macro(self) -> str:
        if self.keyword("if"):
            return self.if_else()
        return value_text(self.additive())

    def if_else(self) -> str:
        chosen: str | None = None
        cond = self.boolean()
        self.expect("}")
        block = self.text_block(True)
        if cond:
            chosen = block
        self.expect("{")
        while self.keyword("elsif"):
            cond = self.boolean()
            self.expect("}")
            block = self.text_block(True)
            if cond and chosen is None:
                chosen = block
            self.expect("{")
        if self.keyword("else"):
            self.expect("}")
            block = self.text_block(True)
            if chosen is None:
                chosen = block
            self.expect("{")
        if not self.keyword("endif"):
            self.fail("expected {elsif}, {else} or {endif}")
        return chosen if chosen is not None else ""

    def boolean(self) -> bool:
        at = self.i
        value = self.conditional()
        if not isinstance(value, bool):
            self.fail("not a boolean expression", at)
        return value

    # -- legacy [name] ------------------------------------------------------------------
    def legacy(self) -> str:
        start = self.i
        m = _IDENT.match(self.s, self.i)
        if not m:
            self.fail("'[' opens no legacy variable")
        name = m.group()
        self.i = m.end()
        if self.s.startswith("[", self.i):           # [name[index_variable]]
            self.i += 1
            index_name = self.identifier()
            self.expect("]")
            opt = self.lookup(name) or self.lookup(name.rstrip("_"))
            if opt is None:
                self.fail(f"variable {name!r} does not exist", start)
            if not opt.is_vector:
                self.fail(f"{name!r} is not a vector", start)
            index = self.lookup(index_name)
            if index is None or index.kind != "coInt":
                self.fail(f"index {index_name!r} is not an integer variable", start)
            return self._element(opt, index.value, name, start)
        opt = self.lookup(name)
        index = self.extruder
        if opt is None and "_" in name:
            base, _, digits = name.rpartition("_")
            opt = self.lookup(base)
            if opt is not None:
                if not opt.is_vector:
                    self.fail(f"{base!r} is a scalar; it takes no index", start)
                if not digits.isdigit():
                    self.fail(f"invalid vector index in {name!r}", start)
                index = int(digits)
        if opt is None:
            self.fail(f"variable {name!r} does not exist", start)
        if not opt.is_vector:
            return opt.text()
        return self._element(opt, index, name, start)

    def _element(self, opt: Option, index: int, name: str, at: int) -> str:
        if not opt.value:
            self.fail(f"{name!r} is an empty vector", at)
        item = opt.value[index if 0 <= index < len(opt.value) else 0]
        if item is None:
            self.fail(f"{name!r} is nil", at)
        return opt.element_text(item)

    # -- expressions --------------------------------------------------------------------
    def conditional(self):
        at = self.i
        value = self.logical_or()
        if self.take("?"):
            yes = self.conditional()
            self.expect(":")
            no = self.conditional()
            if not isinstance(value, bool):
                self.fail("not a boolean expression before '?'", at)
            value = yes if value else no
        return value

    def _logical(self, lhs, rhs, op: str, at: int):
        if not (isinstance(lhs, bool) and isinstance(rhs, bool)):
            self.fail(f"'{op}' of a value that is not a boolean", at)
        return (lhs or rhs) if op == "or" else (lhs and rhs)

    def _chain(self, operand, word: str, symbol: str):
        """``operand (word|symbol operand)*``: a left-associative chain of and / or."""
        at = self.i
        value = operand()
        while self.keyword(word) or self.take(symbol):
            value = self._logical(value, operand(), word, at)
        return value

    def logical_or(self):
        return self._chain(self.logical_and, "or", "||")

    def logical_and(self):
        return self._chain(self.equality, "and", "&&")

    def compare(self, lhs, rhs, op: str, at: int) -> bool:
        if _numeric(lhs) and _numeric(rhs):
            if isinstance(lhs, float) or isinstance(rhs, float):
                a, b = float(lhs), float(rhs)
                equal = abs(a - b) < TEMPLATE_EQUAL
            else:
                a, b, equal = lhs, rhs, lhs == rhs
        elif isinstance(lhs, bool) and isinstance(rhs, bool):
            if op not in ("==", "!="):
                self.fail("cannot order booleans", at)
            a = b = None
            equal = lhs == rhs
        elif isinstance(lhs, str) or isinstance(rhs, str):
            a, b = value_text(lhs), value_text(rhs)
            equal = a == b
        else:
            self.fail("cannot compare these types", at)
        if op in ("==", "!="):
            return equal == (op == "==")
        return {"<": a < b, ">": a > b, "<=": not a > b, ">=": not a < b}[op]

    def regex(self) -> str:
        self.ws()
        if not self.s.startswith("/", self.i):
            self.fail("expected a regular expression /.../")
        j, out = self.i + 1, []
        while j < len(self.s) and self.s[j] != "/":
            if self.s[j] == "\\" and j + 1 < len(self.s):
                out.append(self.s[j:j + 2])
                j += 2
                continue
            out.append(self.s[j])
            j += 1
        if j >= len(self.s):
            self.fail("regular expression without its closing '/'")
        self.i = j + 1
        return "".join(out).replace("\\/", "/")

    def equality(self):
        at = self.i
        value = self.relational()
        while True:
            for op in ("==", "!=", "<>", "=~", "!~"):
                if self.take(op):
                    break
            else:
                return value
            if op in ("=~", "!~"):
                pattern = self.regex()
                if not isinstance(value, str):
                    self.fail("the left of a regular expression match must be a string", at)
                try:
                    matched = re.fullmatch(pattern, value, re.DOTALL) is not None
                except re.error as exc:
                    self.fail(f"bad regular expression /{pattern}/: {exc}", at)
                value = matched if op == "=~" else not matched
            else:
                value = self.compare(value, self.relational(), "!=" if op == "<>" else op, at)

    def relational(self):
        at = self.i
        value = self.additive()
        while True:
            for op in ("<=", ">=", "<", ">"):
                if self.peek(op) and not self.peek("<>"):
                    self.i += len(op)
                    break
            else:
                return value
            value = self.compare(value, self.additive(), op, at)

    def additive(self):
        at = self.i
        value = self.multiplicative()
        while True:
            if self.take("+"):
                rhs = self.multiplicative()
                if isinstance(value, str) or isinstance(rhs, str):
                    value = value_text(value) + value_text(rhs)
                elif _numeric(value) and _numeric(rhs):
                    value = value + rhs
                else:
                    self.fail("cannot add non-numeric values", at)
            elif self.take("-"):
                rhs = self.multiplicative()
                value = self._arith(value, rhs, "-", at)
            else:
                return value

    def _arith(self, lhs, rhs, op: str, at: int):
        if not (_numeric(lhs) and _numeric(rhs)):
            self.fail(f"'{op}' of a value that is not a number", at)
        if op == "-":
            return lhs - rhs
        if op == "*":
            return lhs * rhs
        if rhs == 0:
            self.fail("division by zero", at)
        if isinstance(lhs, float) or isinstance(rhs, float):
            return lhs / rhs if op == "/" else math.fmod(lhs, rhs)
        quotient = abs(lhs) // abs(rhs) * (1 if (lhs >= 0) == (rhs >= 0) else -1)
        return quotient if op == "/" else lhs - quotient * rhs

    def multiplicative(self):
        at = self.i
        value = self.unary()
        while True:
            for op in ("*", "/", "%"):
                if self.take(op):
                    break
            else:
                return value
            value = self._arith(value, self.unary(), op, at)

    def _call(self, count_min: int, count_max: int) -> list:
        self.expect("(")
        args = [self.conditional()]
        while len(args) < count_max and self.take(","):
            args.append(self.conditional())
        if len(args) < count_min:
            self.fail("too few arguments")
        self.expect(")")
        return args

    def unary(self):
        self.ws()
        at = self.i
        if self.take("("):
            value = self.conditional()
            self.expect(")")
            return value
        if self.take("-"):
            value = self.unary()
            if not _numeric(value):
                self.fail("unary minus of a value that is not a number", at)
            return -value
        if self.take("+"):
            return self.unary()
        if self.keyword("not") or (self.peek("!") and not self.peek("!=") and self.take("!")):
            value = self.unary()
            if not isinstance(value, bool):
                self.fail("'not' of a value that is not a boolean", at)
            return not value
        for name in ("min", "max"):
            if self.keyword(name):
                a, b = self._call(2, 2)
                if not (_numeric(a) and _numeric(b)):
                    self.fail(f"{name}() of a value that is not a number", at)
                if isinstance(a, float) or isinstance(b, float):
                    return float(min(a, b) if name == "min" else max(a, b))
                return min(a, b) if name == "min" else max(a, b)
        for name in ("digits", "zdigits"):
            if self.keyword(name):
                args = self._call(2, 3)
                if not _numeric(args[0]):
                    self.fail(f"{name}() of a value that is not a number", at)
                if not isinstance(args[1], int) or isinstance(args[1], bool):
                    self.fail(f"{name}(): the second argument must be an integer", at)
                width = min(max(args[1], 0), 64)
                zero = "0" if name == "zdigits" else ""
                if len(args) == 3:
                    if not isinstance(args[2], int) or isinstance(args[2], bool):
                        self.fail(f"{name}(): the third argument must be an integer", at)
                    return f"{float(args[0]):{zero}{width}.{min(max(args[2], 0), 64)}f}"
                rounded = int(math.floor(args[0] + 0.5)) if isinstance(args[0], float) else args[0]
                return f"{rounded:{zero}{width}d}"
        for name in ("int", "round"):
            if self.keyword(name):
                (value,) = self._call(1, 1)
                if not _numeric(value):
                    self.fail(f"{name}() of a value that is not a number", at)
                if name == "int":
                    return int(value)
                return int(math.copysign(math.floor(abs(value) + 0.5), value))
        if self.keyword("random"):
            self.fail("random() has no generator here", at)
        if self.keyword("true"):
            return True
        if self.keyword("false"):
            return False
        m = _DOUBLE.match(self.s, self.i)
        if m:
            self.i = m.end()
            return float(m.group())
        m = _INT.match(self.s, self.i)
        if m:
            self.i = m.end()
            return int(m.group())
        if self.s.startswith('"', self.i):
            j, out = self.i + 1, []
            while j < len(self.s) and self.s[j] != '"':
                if self.s[j] == "\\" and j + 1 < len(self.s):
                    j += 1
                out.append(self.s[j])
                j += 1
            if j >= len(self.s):
                self.fail("string without its closing '\"'", at)
            self.i = j + 1
            return "".join(out)
        return self.variable()

    def variable(self):
        at = self.i
        name = self.identifier()
        opt = self.lookup(name)
        if opt is None:
            self.fail(f"variable {name!r} does not exist", at)
        if self.take("["):
            index_at = self.i
            index = self.additive()
            if not isinstance(index, int) or isinstance(index, bool):
                self.fail(f"the index of {name!r} is not an integer", index_at)
            self.expect("]")
            if not opt.is_vector:
                self.fail(f"{name!r} is a scalar; it takes no index", at)
            if not opt.value:
                self.fail(f"{name!r} is an empty vector", at)
            item = opt.value[index if 0 <= index < len(opt.value) else 0]
            return self._typed(opt.kind[:-1], item, name, at)
        if opt.is_vector:
            self.fail(f"{name!r} is a vector; it takes an index ({name}[0])", at)
        return self._typed(opt.kind, opt.value, name, at)

    def _typed(self, kind: str, item, name: str, at: int):
        if item is None:
            self.fail(f"{name!r} is nil", at)
        if kind in ("coFloat", "coPercent"):
            return float(item)
        if kind == "coFloatOrPercent":
            if item[1]:
                self.fail(f"{name!r} is a percentage of another setting; write its value", at)
            return float(item[0])
        if kind in ("coInt", "coBool", "coString"):
            return item
        if kind == "coPoint":
            return f"{number_text(item[0])}x{number_text(item[1])}"
        self.fail(f"{name!r} is of a type ({kind}) an expression cannot use", at)


def expand(template: str, lookup: Lookup, current_extruder: int = 0) -> str:
    """``template`` with every macro expanded (:class:`PlaceholderError`: one that cannot)."""
    parser = _Parser(template, lookup, current_extruder)
    try:
        return parser.text_block(False)
    except RecursionError:
        raise PlaceholderError("nested too deeply to expand") from None


def variables(template: str) -> set[str]:
    """The names a template may refer to (every identifier inside ``{}`` or ``[]``; a
    superset: keywords and words inside strings are left out where they are not names)."""
    names: set[str] = set()
    for block in re.findall(r"\{([^{}]*)\}|\[([A-Za-z_][A-Za-z0-9_]*(?:\[[A-Za-z_][A-Za-z0-9_]*\])?)\]",
                            template):
        text = re.sub(r'"(?:[^"\\]|\\.)*"|/(?:[^/\\]|\\.)*/', " ", block[0]) if block[0] else block[1]
        for name in _IDENT.findall(text):
            if name not in _KEYWORDS:
                names.add(name)
                base, _, digits = name.rpartition("_")
                if digits.isdigit():
                    names.add(base)
    return names


def evaluate_boolean(text: str, lookup: Lookup) -> bool:
    """A boolean expression alone (a ``compatible_printers_condition``); anything else, or
    one that cannot be evaluated, is a :class:`PlaceholderError`."""
    parser = _Parser(text, lookup, 0)
    value = parser.conditional()
    parser.ws()
    if parser.i != len(text):
        parser.fail("unexpected text after the expression")
    if not isinstance(value, bool):
        parser.fail("not a boolean expression", 0)
    return value


def print_variables(*, bed_min_xy: tuple[float, float], bed_max_xy: tuple[float, float],
                    first_layer_min_xy: tuple[float, float],
                    first_layer_max_xy: tuple[float, float], layer_count: int,
                    input_filename: str, extruders: int = 1) -> dict[str, Option]:
    """The values PrusaSlicer sets for its custom G-code beside the config (GCode.cpp's
    ``_do_export``): the tool, the wipe tower (none), the bed's and the first layer's
    bounding boxes, the layer count, the file name."""
    def pair(xy):
        return Option("coFloats", (float(xy[0]), float(xy[1])))
    base = input_filename.rsplit(".", 1)[0]
    return {
        "initial_tool": Option("coInt", 0), "initial_extruder": Option("coInt", 0),
        "current_extruder": Option("coInt", 0), "current_object_idx": Option("coInt", 0),
        "has_wipe_tower": Option("coBool", False),
        "has_single_extruder_multi_material_priming": Option("coBool", False),
        "total_toolchanges": Option("coInt", 0), "total_layer_count": Option("coInt", layer_count),
        "num_extruders": Option("coInt", extruders),
        "print_bed_min": pair(bed_min_xy), "print_bed_max": pair(bed_max_xy),
        "print_bed_size": pair((bed_max_xy[0] - bed_min_xy[0], bed_max_xy[1] - bed_min_xy[1])),
        "first_layer_print_min": pair(first_layer_min_xy),
        "first_layer_print_max": pair(first_layer_max_xy),
        "first_layer_print_size": pair((first_layer_max_xy[0] - first_layer_min_xy[0],
                                        first_layer_max_xy[1] - first_layer_min_xy[1])),
        "input_filename": Option("coString", input_filename),
        "input_filename_base": Option("coString", base),
    }


def layer_variables(layer_num: int, layer_z: float, max_layer_z: float) -> dict[str, Option]:
    """``layer_num``, ``layer_z``, ``max_layer_z`` as PrusaSlicer sets them for a layer's
    (and the end's) G-code."""
    return {"layer_num": Option("coInt", layer_num), "layer_z": Option("coFloat", float(layer_z)),
            "max_layer_z": Option("coFloat", float(max_layer_z))}


TEMPLATE_KEYS = ("start_gcode", "end_gcode", "before_layer_gcode", "layer_gcode")


_TEMPLATE_CONFIGS: dict[tuple[str, ...], dict[str, Option]] = {}


def template_config(lines: tuple[str, ...]) -> dict[str, Option]:
    """``gcode.template_values`` (``key = value`` lines as in a PrusaSlicer INI) as typed
    options (:class:`PlaceholderError` naming a malformed line); kept for the next call."""
    lines = tuple(lines)
    if lines in _TEMPLATE_CONFIGS:
        return _TEMPLATE_CONFIGS[lines]
    config: dict[str, Option] = {}
    for line in lines:
        key, sep, text = line.partition("=")
        key = key.strip()
        if not sep or not _IDENT.fullmatch(key):
            raise PlaceholderError(f"template_values: {line[:60]!r} is not 'key = value'")
        try:
            config[key] = parse_value(key, text.strip())
        except OptionValueError as exc:
            raise PlaceholderError(f"template_values: {exc}") from None
    if len(_TEMPLATE_CONFIGS) > 64:
        _TEMPLATE_CONFIGS.clear()
    _TEMPLATE_CONFIGS[lines] = config
    return config


def check_templates(templates: dict[str, str], values: tuple[str, ...]) -> dict[str, str]:
    """Expand every template once on the values and a made-up print (a 10 mm part in the
    bed's middle, 50 layers): a name the templates need and neither has, or a macro that
    cannot be expanded, is a :class:`PlaceholderError` naming the template; the expansions."""
    config = dict(template_config(values))
    config.update(print_variables(bed_min_xy=(0, 0), bed_max_xy=(200, 200),
                                  first_layer_min_xy=(95, 95), first_layer_max_xy=(105, 105),
                                  layer_count=50, input_filename="part.stl"))
    config.update(layer_variables(49, 10.0, 10.0))
    expanded = {}
    for key, text in templates.items():
        try:
            expanded[key] = expand(text, config.get)
        except PlaceholderError as exc:
            raise PlaceholderError(f"{key}: {exc}") from None
    return expanded
