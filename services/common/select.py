"""Selection in the lab's words: a small, safe expression over colony features in physical units.

`colour == "white" and diameter_mm >= 0.8 and diameter_mm <= 3 and isolation_mm >= 1` is parsed
by a real grammar (lark, LALR), never `eval`: the only names are the features of `FEATURES`, the
only values numbers and strings (in double or single quotes), the only operators `or`, `and`,
`not`, parentheses, `==`, `!=`, `<`, `<=`, `>`, `>=` and `in [..]` / `not in [..]`. An unknown
name, a string compared with a number feature, an unknown colour class or an order comparison of
a colour is refused when the expression is parsed, with the column (1-based) where it is wrong:
`SelectError`, a usage error (exit 64 on the command line, `invalid_request` on the bus).
docs/architecture.md, Selection.

A parsed `Selection` judges one colony's features (a dict of name to number, string or None):
`explain(features)` is None when the colony is selected, else the reason naming the clause that
failed in the user's own words, e.g. ``colour == "white" (colour is blue)``. A feature that is
None (a rim without a dish) fails any comparison that needs it; `isolation_mm` None means no
neighbour at all, farther than any gap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

# lark and the schemas are imported when an expression is first parsed: `--select`'s argparse
# type lives here, and `colonypick --help` must stay fast

__all__ = ["COLOURS", "FEATURES", "MAX_SELECT_LEN", "SelectError", "Selection", "colony_features",
           "parse_selection"]

COLOURS: tuple[str, ...] = ("white", "blue", "yellow", "red", "brown", "other")
"""The colour classes a colony's mean colour is named by (`colour_class`); the same as
`schemas.vision.ColourClass` (tests/common/test_select.py checks)."""
COLOUR_ALIASES: dict[str, str] = {"cream": "white", "beige": "white"}
"""Other names a selection may use for a class: X-gal's "white" colonies look cream on LB."""

FEATURES: dict[str, str] = {
    "diameter_mm": "number",
    "area_mm2": "number",
    "circularity": "number",
    "isolation_mm": "number",
    "rim_mm": "number",
    "score": "number",
    "hue": "number",
    "lightness": "number",
    "colour": "colour",
}
"""Every feature a selection may name, with its type (`number` or `colour`)."""

FEATURE_HELP: dict[str, str] = {
    "diameter_mm": "equivalent diameter of the colony [mm]",
    "area_mm2": "area of the colony [mm^2]",
    "circularity": "4*pi*area/perimeter^2, 1 for a disc",
    "isolation_mm": "gap from its edge to the nearest other colony's edge [mm]",
    "rim_mm": "gap from its edge to the dish's edge [mm]",
    "score": "the model's mean probability inside the colony, 0-1",
    "hue": "hue of its mean colour [deg, 0-360]",
    "lightness": "CIE L* of its mean colour, 0 (black) - 100 (white)",
    "colour": "named class of its mean colour: " + ", ".join(COLOURS) + " (cream = white)",
}
"""One line per feature, for `--help` and error messages."""


MAX_SELECT_LEN = 1024
"""Longest expression [characters]: `schemas.orchestrator.MAX_SELECT_LEN` (the tests check)."""

_GRAMMAR = r"""
?start: or_expr
?or_expr: and_expr (_OR and_expr)*
?and_expr: not_expr (_AND not_expr)*
?not_expr: _NOT not_expr -> negation
         | atom
?atom: comparison
     | membership
     | "(" or_expr ")"
comparison: NAME OP value
membership: NAME IN "[" value ("," value)* "]"
          | NAME NOTIN "[" value ("," value)* "]"
?value: SIGNED_NUMBER -> number
      | ESCAPED_STRING -> string
      | SQ_STRING -> string

_OR.2: /or\b/
_AND.2: /and\b/
_NOT.2: /not\b/
NOTIN.3: /not\s+in\b/
IN.2: /in\b/
OP: "==" | "!=" | "<=" | ">=" | "<" | ">"
NAME: /[A-Za-z_][A-Za-z0-9_]*/
SQ_STRING: /'(?:[^'\\]|\\.)*'/

%import common.SIGNED_NUMBER
%import common.ESCAPED_STRING
%import common.WS
%ignore WS
"""


Value = float | str


class SelectError(ValueError):
    """A selection expression that cannot be parsed or would compare unlike things.

    `column` is 1-based in the expression (None when it has no place); `str()` is the message
    with the expression and a caret under the column.
    """

    def __init__(self, message: str, expression: str, column: int | None) -> None:
        self.message = message
        self.expression = expression
        self.column = column
        text = f"bad selection at column {column}: {message}" if column else (
            f"bad selection: {message}")
        if column:
            text += f"\n  {expression}\n  {' ' * (column - 1)}^"
        super().__init__(text)

    def details(self) -> dict[str, Any]:
        """The structured context of the error (for `invalid_request` details)."""
        return {"reason": "bad_select", "column": self.column, "expression": self.expression,
                "message": self.message}


# ------------------------------------------------------------------------------- the tree


@dataclass(frozen=True)
class Clause:
    """One comparison of a feature with a value, or a membership test."""

    name: str
    op: str  # ==, !=, <, <=, >, >=, in, not in
    values: tuple[Value, ...]
    text: str

    def holds(self, features: dict[str, Any]) -> bool:
        """Whether the clause is true of `features` (a None feature makes it false)."""
        v = features.get(self.name)
        if v is None:
            # isolation_mm present and None: measured, and no neighbour (farther than any gap);
            # absent: not measured (an old vision service, no back-projection), which fails
            if self.name != "isolation_mm" or self.name not in features:
                return False
            v = math.inf
        if self.op == "in":
            return v in self.values
        if self.op == "not in":
            return v not in self.values
        w = self.values[0]
        if self.op == "==":
            return bool(v == w)
        if self.op == "!=":
            return bool(v != w)
        if isinstance(v, str) or isinstance(w, str):
            return False  # refused at parse time; never reached from a parsed expression
        if self.op == "<":
            return bool(v < w)
        if self.op == "<=":
            return bool(v <= w)
        if self.op == ">":
            return bool(v > w)
        return bool(v >= w)

    def names(self) -> list[str]:
        """The features the clause reads."""
        return [self.name]


@dataclass(frozen=True)
class Not:
    """`not X`."""

    inner: Node
    text: str

    def holds(self, features: dict[str, Any]) -> bool:
        """Whether `inner` is false."""
        return not self.inner.holds(features)

    def names(self) -> list[str]:
        """The features the clause reads."""
        return self.inner.names()


@dataclass(frozen=True)
class Bool:
    """`a and b and ...` or `a or b or ...`."""

    op: str  # and, or
    parts: tuple[Node, ...]
    text: str

    def holds(self, features: dict[str, Any]) -> bool:
        """Whether all (and) or any (or) of the parts hold."""
        if self.op == "and":
            return all(p.holds(features) for p in self.parts)
        return any(p.holds(features) for p in self.parts)

    def names(self) -> list[str]:
        """The features the clause reads, in order, once each."""
        out: list[str] = []
        for p in self.parts:
            out += [n for n in p.names() if n not in out]
        return out


Node = Clause | Not | Bool


def _show(name: str, v: Any) -> str:
    if v is None:
        return f"{name} is unknown" if name != "isolation_mm" else f"{name} is none (no neighbour)"
    if isinstance(v, float):
        return f"{name} is {v:.3g}"
    return f"{name} is {v}"


@dataclass(frozen=True)
class Selection:
    """A parsed selection: which colonies it keeps, and why it drops the others."""

    expression: str
    root: Node

    def holds(self, features: dict[str, Any]) -> bool:
        """Whether a colony with `features` is selected."""
        return self.root.holds(features)

    def failing(self, features: dict[str, Any]) -> Node | None:
        """The clause that drops the colony: the first false part of a top-level `and`."""
        if self.root.holds(features):
            return None
        if isinstance(self.root, Bool) and self.root.op == "and":
            for p in self.root.parts:
                if not p.holds(features):
                    return p
        return self.root

    def explain(self, features: dict[str, Any]) -> str | None:
        """None when selected, else e.g. ``colour == "white" (colour is blue)``."""
        bad = self.failing(features)
        if bad is None:
            return None
        seen = ", ".join(_show(n, features.get(n)) for n in bad.names())
        return f"{bad.text} ({seen})"

    def names(self) -> list[str]:
        """Every feature the selection reads."""
        return self.root.names()


# ------------------------------------------------------------------------------- the parser


@lru_cache(maxsize=1)
def _machinery() -> tuple[Any, Any]:
    """The LALR parser of the grammar and the tree builder class (built once, on first use)."""
    from lark import Lark, Token, Transformer, v_args

    parser = Lark(_GRAMMAR, parser="lalr", propagate_positions=True, maybe_placeholders=False)

    class _Build(Transformer[Token, Node]):
        """Tree -> `Node`, checking names and types with the columns of the source."""

        def __init__(self, text: str) -> None:
            super().__init__()
            self.text = text

        def _src(self, meta: Any) -> str:
            return self.text[meta.start_pos:meta.end_pos]

        def _fail(self, message: str, column: int | None) -> SelectError:
            return SelectError(message, self.text, column)

        def number(self, items: list[Token]) -> Token:
            return items[0]

        def string(self, items: list[Token]) -> Token:
            return items[0]

        def _name(self, tok: Token) -> str:
            name = str(tok)
            if name not in FEATURES:
                raise self._fail(
                    f"unknown feature {name!r}; known: {', '.join(FEATURES)}", tok.column)
            return name

        def _value(self, name: str, tok: Token, op: str) -> Value:
            kind = FEATURES[name]
            if tok.type == "SIGNED_NUMBER":
                if kind != "number":
                    raise self._fail(f"{name} is a colour name, compared with the number {tok}; "
                                     f"write e.g. {name} == \"white\"", tok.column)
                val = float(tok)
                if not math.isfinite(val):
                    raise self._fail(f"{tok} is not a finite number", tok.column)
                return val
            s = _unquote(str(tok))
            if kind != "colour":
                raise self._fail(f"{name} is a number, compared with the string {tok}", tok.column)
            s = COLOUR_ALIASES.get(s, s)
            if s not in COLOURS:
                known = ", ".join([*COLOURS, *COLOUR_ALIASES])
                raise self._fail(f"unknown colour {s!r}; known: {known}", tok.column)
            return s

        @v_args(meta=True)
        def comparison(self, meta: Any, items: list[Token]) -> Clause:
            name_tok, op_tok, val_tok = items
            name = self._name(name_tok)
            op = str(op_tok)
            if FEATURES[name] == "colour" and op not in ("==", "!="):
                raise self._fail(f"a colour is compared with == or != (or in [..]), not {op}",
                                 op_tok.column)
            return Clause(name, op, (self._value(name, val_tok, op),), self._src(meta))

        @v_args(meta=True)
        def membership(self, meta: Any, items: list[Token]) -> Clause:
            name_tok, op_tok, *vals = items
            name = self._name(name_tok)
            op = "not in" if op_tok.type == "NOTIN" else "in"
            values = tuple(self._value(name, v, op) for v in vals)
            return Clause(name, op, values, self._src(meta))

        @v_args(meta=True)
        def negation(self, meta: Any, items: list[Node]) -> Not:
            return Not(items[0], self._src(meta))

        @v_args(meta=True)
        def and_expr(self, meta: Any, items: list[Node]) -> Bool:
            return Bool("and", tuple(items), self._src(meta))

        @v_args(meta=True)
        def or_expr(self, meta: Any, items: list[Node]) -> Bool:
            return Bool("or", tuple(items), self._src(meta))

    return parser, _Build


def _unquote(s: str) -> str:
    body = s[1:-1]
    out, i = [], 0
    while i < len(body):
        ch = body[i]
        if ch == "\\" and i + 1 < len(body):
            i += 1
            ch = body[i]
        out.append(ch)
        i += 1
    return "".join(out)


def _expected(exc: Any) -> str:
    want = sorted(getattr(exc, "expected", None) or getattr(exc, "allowed", None) or [])
    nice = {
        "NAME": "a feature name", "OP": "a comparison (==, !=, <, <=, >, >=)",
        "SIGNED_NUMBER": "a number", "ESCAPED_STRING": "a \"string\"", "SQ_STRING": "a 'string'",
        "LPAR": "(",
        "RPAR": ")", "LSQB": "[", "RSQB": "]", "COMMA": ",", "IN": "in", "NOTIN": "not in",
        "_AND": "and", "_OR": "or", "_NOT": "not", "$END": "the end",
    }
    names = sorted({nice.get(w, w) for w in want})
    return ", ".join(names[:8])


def parse_selection(text: str) -> Selection:
    """Parse a selection expression; raises `SelectError` (with the column) if it is bad."""
    if not isinstance(text, str) or not text.strip():
        raise SelectError("the selection is empty", str(text), None)
    if len(text) > MAX_SELECT_LEN:
        raise SelectError(f"longer than {MAX_SELECT_LEN} characters", text[:80] + "...", None)
    from lark import Token
    from lark.exceptions import UnexpectedCharacters, UnexpectedEOF, UnexpectedInput, VisitError

    parser, build = _machinery()
    try:
        tree = parser.parse(text)
    except UnexpectedCharacters as exc:
        pos = int(exc.pos_in_stream or 0)
        ch = text[pos] if pos < len(text) else ""
        raise SelectError(f"unexpected {ch!r}", text, exc.column) from None
    except UnexpectedEOF as exc:
        raise SelectError(f"the expression ends too soon; expected {_expected(exc)}", text,
                          len(text) + 1) from None
    except UnexpectedInput as exc:
        tok = getattr(exc, "token", None)
        if tok is not None and tok.type == "$END":
            raise SelectError(f"the expression ends too soon; expected {_expected(exc)}", text,
                              len(text) + 1) from None
        col = exc.column if isinstance(exc.column, int) and exc.column > 0 else None
        what = f"unexpected {str(tok)!r}" if tok is not None else "unexpected input"
        raise SelectError(f"{what}; expected {_expected(exc)}", text, col) from None
    try:
        root = build(text).transform(tree)
    except VisitError as exc:
        if isinstance(exc.orig_exc, SelectError):
            raise exc.orig_exc from None
        raise
    if isinstance(root, Token):  # a bare value: `3` or `"white"`
        raise SelectError("a selection compares a feature with a value, e.g. diameter_mm >= 1",
                          text, root.column)
    return Selection(text, root)


# ------------------------------------------------------------------------------- the features


def colour_class(lightness: float, a_star: float, b_star: float) -> str:
    """The named class of a mean colour in CIE L*a*b* (L* 0-100, a* and b* about -128..127).

    - `blue`: b* below -4 (blue is the one colony colour on the blue side of b*: X-gal's blue,
      also teal and violet colonies);
    - `red`: chroma 40 or more with a hue under 45 deg or over 330 (red, deep pink, orange-red);
    - `brown`: dark (L* under 45), or under 60 with a warm hue (20-110 deg) and some chroma;
    - `yellow`: chroma 35 or more with a hue of 40-110 deg;
    - `white`: light (L* 60 or more) with chroma under 35: white, cream and beige (the "white"
      of blue/white screening, which on LB agar looks cream; `cream` names the same class);
    - else `other`.

    The hue here is the angle of (a*, b*) in degrees.
    """
    chroma = math.hypot(a_star, b_star)
    hue = math.degrees(math.atan2(b_star, a_star)) % 360
    if b_star < -4:
        return "blue"
    if chroma >= 40 and (hue < 45 or hue > 330):
        return "red"
    if lightness < 45:
        return "brown"
    if lightness < 60 and chroma >= 10 and 20 <= hue <= 110:
        return "brown"
    if chroma >= 35 and 40 <= hue <= 110:
        return "yellow"
    if lightness >= 60 and chroma < 35:
        return "white"
    return "other"



def colony_features(colony: Any, mm_per_px: float) -> dict[str, Any]:
    """The selection features of a `vision.Colony` whose pixels are `mm_per_px` mm wide.

    Any object with its `area_px`, `circularity`, `score` and `features` (vision's
    `ColonyProps` too).

    Numbers rounded to 4 significant digits (a journal's reader needs no more); features vision
    did not measure (an old service) are None, and a selection naming them drops the colony.
    """
    f = colony.features

    def mm(px: float | None) -> float | None:
        return None if px is None else _round(px * mm_per_px)

    out = {
        "diameter_mm": mm(f.diameter_px) if f else None,
        "area_mm2": _round(colony.area_px * mm_per_px * mm_per_px),
        "circularity": _round(colony.circularity),
        "isolation_mm": mm(f.gap_px) if f else None,
        "rim_mm": mm(f.rim_px) if f else None,
        "score": _round(colony.score),
        "hue": _round(f.hue_deg) if f else None,
        "lightness": _round(f.lightness) if f else None,
        "colour": f.colour if f else None,
    }
    if f is None:
        del out["isolation_mm"]  # not measured: unlike None (measured, no neighbour), it fails
    return out


def _round(v: float) -> float:
    return float(f"{v:.4g}")


SELECT_HELP = (
    "pick only the colonies that meet this expression over their features in physical units: "
    + ", ".join(FEATURES) + "; with or, and, not, ( ), ==, !=, <, <=, >, >=, in [..]; e.g. "
    '\'colour == "white" and diameter_mm >= 0.8 and isolation_mm >= 1 and rim_mm >= 5\''
)
"""The `--help` of every `--select` flag."""


def selection_arg(text: str) -> str:
    """The argparse `type` of `--select`: the expression, checked; a bad one is a usage error.

    Raises:
        argparse.ArgumentTypeError: the `SelectError` text (the column and a caret).
    """
    import argparse

    try:
        parse_selection(text)
    except SelectError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text
