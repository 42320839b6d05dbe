"""The selection grammar: what it accepts, what it refuses and where, and how it judges."""

from __future__ import annotations

import pytest

from colonypick.services.common.select import (
    COLOURS,
    FEATURES,
    SelectError,
    parse_selection,
)

WHITE = {"colour": "white", "diameter_mm": 1.5, "area_mm2": 1.77, "circularity": 0.9,
         "isolation_mm": 2.0, "rim_mm": 8.0, "score": 0.95, "hue": 50.0, "lightness": 90.0}
BLUE = {**WHITE, "colour": "blue", "hue": 215.0, "lightness": 50.0}


def test_the_lab_example_keeps_white_and_names_the_clause_that_drops_blue() -> None:
    s = parse_selection('colour == "white" and diameter_mm >= 0.8 and diameter_mm <= 3 and '
                        'isolation_mm >= 1 and rim_mm >= 5')
    assert s.explain(WHITE) is None
    assert s.explain(BLUE) == 'colour == "white" (colour is blue)'
    assert s.explain({**WHITE, "diameter_mm": 3.4}) == "diameter_mm <= 3 (diameter_mm is 3.4)"
    assert s.names() == ["colour", "diameter_mm", "isolation_mm", "rim_mm"]


@pytest.mark.parametrize(("expr", "white", "blue"), [
    ('colour == "white"', True, False),
    ('colour != "white"', False, True),
    ('colour == "cream"', True, False),  # cream is white's other name
    ("colour == 'white'", True, False),  # single quotes too (inside a shell's double ones)
    ("colour in ['blue', \"red\"]", False, True),
    ('colour in ["blue", "red"]', False, True),
    ('colour not in ["blue", "red"]', True, False),
    ("hue < 100", True, False),
    ("hue <= 50", True, False),
    ("hue > 50", False, True),
    ("hue >= 50", True, True),
    ("lightness == 90", True, False),
    ("lightness != 90", False, True),
    ("diameter_mm in [1.5, 2]", True, True),
    ("not hue > 100", True, False),
    ("not not hue > 100", False, True),
    ('hue > 100 or colour == "white"', True, True),
    ('(hue > 100 or lightness > 80) and colour == "blue"', False, True),
    ('hue > 100 or lightness > 80 and colour == "blue"', False, True),  # and binds tighter
    ("score >= -1 and circularity > 0.5 and area_mm2 >= 1e-1", True, True),
])
def test_every_operator(expr: str, white: bool, blue: bool) -> None:
    s = parse_selection(expr)
    assert (s.holds(WHITE), s.holds(BLUE)) == (white, blue)


def test_an_unknown_feature_fails_and_a_missing_neighbour_is_farthest() -> None:
    assert not parse_selection("rim_mm >= 0").holds({**WHITE, "rim_mm": None})
    assert parse_selection("isolation_mm >= 100").holds({**WHITE, "isolation_mm": None})
    # not measured at all (an old vision service, no back-projection): it fails, never passes
    unmeasured = {k: v for k, v in WHITE.items() if k != "isolation_mm"}
    assert not parse_selection("isolation_mm >= 1").holds(unmeasured)
    why = parse_selection("rim_mm >= 5").explain({**WHITE, "rim_mm": None})
    assert why == "rim_mm >= 5 (rim_mm is unknown)"
    why = parse_selection("not (hue > 1 and rim_mm > 1)").explain(WHITE)
    assert why == "not (hue > 1 and rim_mm > 1) (hue is 50, rim_mm is 8)"


@pytest.mark.parametrize(("expr", "column", "words"), [
    ("size > 3", 1, "unknown feature 'size'"),
    ("colour == 3", 11, "colour name"),
    ('diameter_mm >= "big"', 16, "is a number"),
    ('colour == "whit"', 11, "unknown colour 'whit'"),
    ('colour < "white"', 8, "== or !="),
    ("diameter_mm >", 14, "ends too soon"),
    ("diameter_mm >= 1 and", 21, "ends too soon"),
    ("(diameter_mm > 1", 17, "ends too soon"),
    ("diameter_mm > 1 )", 17, "unexpected ')'"),
    ("diameter_mm >= 1 && hue < 3", 18, "unexpected '&'"),
    ("diameter_mm = 1", 13, "unexpected"),
    ("3", 1, "unexpected '3'"),
    ("diameter_mm > 1e999", 15, "finite"),
    ('__import__("os").system("true")', 11, "unexpected '('"),
    ("colour.__class__ == 1", 7, "unexpected '.'"),
    ("diameter_mm > hue", 15, "unexpected"),
    ("lambda: 1", 7, "unexpected ':'"),
    ("colour == 'white", 11, "unexpected"),
    ("diameter_mm > 1; hue < 2", 16, "unexpected ';'"),
])
def test_bad_expressions_are_refused_at_parse_time_with_the_column(
        expr: str, column: int, words: str) -> None:
    with pytest.raises(SelectError) as err:
        parse_selection(expr)
    assert err.value.column == column, err.value
    assert words in err.value.message
    text = str(err.value)
    assert f"column {column}" in text and text.endswith(" " * (column - 1) + "^")
    assert err.value.details()["column"] == column


@pytest.mark.parametrize("expr", ["", "   ", "x" * 1025])
def test_empty_and_overlong_expressions_are_refused(expr: str) -> None:
    with pytest.raises(SelectError):
        parse_selection(expr)


def test_no_python_is_ever_run(monkeypatch: pytest.MonkeyPatch) -> None:
    import builtins

    def refuse(*_a: object, **_k: object) -> None:
        raise AssertionError("eval or exec was called")

    monkeypatch.setattr(builtins, "eval", refuse)
    monkeypatch.setattr(builtins, "exec", refuse)
    for bad in ("__import__('os')", "().__class__", "open('x')", "diameter_mm.real > 1"):
        with pytest.raises(SelectError):
            parse_selection(bad)
    assert parse_selection('colour == "blue"').holds(BLUE)


def test_the_feature_list_is_the_documented_one() -> None:
    assert set(FEATURES) == {"diameter_mm", "area_mm2", "circularity", "isolation_mm", "rim_mm",
                             "score", "colour", "hue", "lightness"}
    assert {"white", "blue", "yellow", "red", "brown"} <= set(COLOURS)


def test_the_vocabulary_is_the_schemas() -> None:
    from typing import get_args

    from colonypick.schemas import orchestrator, vision
    from colonypick.services.common import select

    assert get_args(vision.ColourClass) == COLOURS
    assert select.MAX_SELECT_LEN == orchestrator.MAX_SELECT_LEN
    with pytest.raises(ValueError):
        orchestrator.RunRequest(select="hue > 1 or " * 200)


@pytest.mark.parametrize(("rgb", "name"), [
    ((0.30, 0.45, 0.72), "blue"),  # X-gal blue (colonypick.sim.plate.XGAL_BLUE)
    ((0.18, 0.30, 0.58), "blue"),
    ((0.95, 0.93, 0.86), "white"),  # X-gal white
    ((0.94, 0.90, 0.78), "white"),  # cream
    ((0.95, 0.82, 0.20), "yellow"),
    ((0.85, 0.20, 0.20), "red"),
    ((0.45, 0.30, 0.15), "brown"),
    ((0.20, 0.70, 0.25), "other"),  # green
])
def test_colour_classes_of_known_colours(rgb: tuple[float, float, float], name: str) -> None:
    import cv2
    import numpy as np

    from colonypick.services.common.select import colour_class

    lab = cv2.cvtColor(np.float32(rgb).reshape(1, 1, 3), cv2.COLOR_RGB2Lab).reshape(3)
    assert colour_class(*(float(v) for v in lab)) == name


@pytest.mark.parametrize("command", [["run"], ["demo"], ["vision", "segment", "x.png"]])
def test_a_bad_select_is_a_usage_error_that_points_at_the_column(command: list[str]) -> None:
    from tests.conftest import run_cli

    r = run_cli(*command, "--select", 'colour == "white" and diameter > 1', timeout=120)
    assert r.returncode == 64, r.stderr
    assert "column 23: unknown feature 'diameter'" in r.stderr
    assert r.stderr.rstrip().endswith(" " * 22 + "^")
    assert r.stdout == ""
