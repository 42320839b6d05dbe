"""One table of exit codes: the commands return `ExitCode` members, never bare numbers."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from colonypick.services.common.exitcodes import USAGE, ExitCode

ROOT = Path(__file__).resolve().parents[2]


def _cli_modules() -> list[Path]:
    paths = [ROOT / "colonypick" / "cli.py", ROOT / "services" / "common" / "service.py"]
    paths += sorted((ROOT / "colonypick" / "stack").glob("*.py"))
    paths += sorted((ROOT / "services").glob("*/cli.py"))
    return paths


def _int_literals(node: ast.expr | None) -> list[ast.Constant]:
    """The int literals an exit value can be: the value itself, or a branch of `if`/`or`."""
    if node is None:
        return []
    if isinstance(node, ast.IfExp):
        return _int_literals(node.body) + _int_literals(node.orelse)
    if isinstance(node, ast.BoolOp):
        return [c for v in node.values for c in _int_literals(v)]
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        return _int_literals(node.operand)
    is_int = isinstance(node, ast.Constant) and type(node.value) is int
    return [node] if is_int else []  # type: ignore[list-item]


def _is_exit_call(call: ast.Call) -> bool:
    f = call.func
    if isinstance(f, ast.Attribute):
        return f.attr == "exit" and isinstance(f.value, ast.Name) and f.value.id in {"sys", "os"}
    return isinstance(f, ast.Name) and f.id in {"SystemExit", "exit"}


def literal_exits(source: str, name: str) -> list[str]:
    """`name:line: code` for each `return N`, `sys.exit(N)` or `SystemExit(N)` with a literal N."""
    found: list[str] = []
    for node in ast.walk(ast.parse(source, name)):
        values: list[ast.expr | None] = []
        if isinstance(node, ast.Return):
            values = [node.value]
        elif isinstance(node, ast.Call) and _is_exit_call(node):
            values = list(node.args)
        for value in values:
            for lit in _int_literals(value):
                found.append(f"{name}:{lit.lineno}: {ast.unparse(node).splitlines()[0]}")
    return found


def test_the_cli_modules_return_exit_codes_not_numbers():
    modules = _cli_modules()
    names = {str(p.relative_to(ROOT)) for p in modules}
    # the scan covers every command group and the framework's run_service
    assert {"colonypick/cli.py", "colonypick/stack/cli.py", "services/common/service.py",
            "services/arm/cli.py", "services/camera/cli.py", "services/ik/cli.py",
            "services/vision/cli.py"} <= names
    found = [f for p in modules for f in literal_exits(p.read_text(), str(p.relative_to(ROOT)))]
    assert not found, "use colonypick.services.common.exitcodes.ExitCode:\n" + "\n".join(found)


@pytest.mark.parametrize(
    "planted",
    [
        "def cmd(a):\n    return 2\n",
        "def cmd(a):\n    return 0 if a else 1\n",
        "import sys\nsys.exit(130)\n",
        "def cmd(a):\n    raise SystemExit(3)\n",
        "def cmd(a):\n    return int(a) or 0\n",
    ],
)
def test_the_scan_finds_a_planted_literal(planted):
    assert literal_exits(planted, "planted.py"), planted


def test_the_scan_leaves_named_codes_and_other_values_alone():
    ok = (
        "def cmd(a):\n"
        "    if a:\n        return ExitCode.OK if a.ok else ExitCode.ERROR\n"
        "    if a.b:\n        return USAGE\n"
        "    if a.c:\n        return 0.5\n"
        "    return True\n"
    )
    assert literal_exits(ok, "ok.py") == []


def test_the_numbers_stay_what_scripts_read():
    assert [(c.name, int(c)) for c in ExitCode] == [
        ("OK", 0), ("ERROR", 1), ("NO_REPLY", 2), ("NO_CONNECT", 3), ("INTERRUPTED", 130)
    ]
    assert USAGE == 2 and USAGE is ExitCode.NO_REPLY
    assert repr(ExitCode(2)) == "<ExitCode.NO_REPLY: 2>"


def test_ctrl_c_exits_130(monkeypatch):
    from colonypick import cli

    def interrupted(_args: object) -> int:
        raise KeyboardInterrupt

    parser = cli.build_parser()
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    parser.set_defaults(func=interrupted)
    assert cli.main([]) == ExitCode.INTERRUPTED == 130
