"""One table of exit codes: the commands return `ExitCode` members, never bare numbers."""

from __future__ import annotations

import argparse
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
        ("OK", 0), ("ERROR", 1), ("NO_REPLY", 2), ("NO_CONNECT", 3), ("USAGE", 64),
        ("INTERRUPTED", 130),
    ]  # fmt: skip
    assert USAGE == 64 and USAGE is ExitCode.USAGE and USAGE is not ExitCode.NO_REPLY
    assert repr(ExitCode(2)) == "<ExitCode.NO_REPLY: 2>"


@pytest.mark.parametrize(
    "argv",
    [
        ["--bogus"],  # the top parser
        ["run", "--max-colonies", "many"],  # a top-level command's type check
        ["arm"],  # a group without its required sub-command
        ["arm", "firmware", "flash", "--nope"],  # two levels down, in a service's group
        ["vision", "segment"],  # a missing positional
        ["serve", "nothing"],  # a bad choice
    ],
)
def test_argparse_errors_exit_64_not_2(argv, capsys):
    from colonypick import cli

    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == ExitCode.USAGE == 64
    err = capsys.readouterr().err
    assert "usage:" in err and "error:" in err


def test_no_command_prints_the_help_and_exits_64(capsys):
    from colonypick import cli

    assert cli.main([]) == 64
    assert "COMMAND" in capsys.readouterr().out


def test_every_parser_of_the_tree_shows_defaults_and_exits_64():
    from colonypick import cli

    parsers = cli.walk_parsers(cli.build_parser())
    assert len(parsers) > 30  # the service groups are in the tree
    progs = {p.prog for p in parsers}
    assert {"colonypick run", "colonypick arm firmware build", "colonypick ik eval",
            "colonypick vision segment", "colonypick pause", "colonypick stop"} <= progs
    for p in parsers:
        assert isinstance(p, cli.CliParser), p.prog
        assert issubclass(p.formatter_class, argparse.ArgumentDefaultsHelpFormatter), p.prog


def test_help_shows_the_defaults(capsys):
    from colonypick import cli

    with pytest.raises(SystemExit) as exc:
        cli.main(["run", "--help"])
    assert exc.value.code == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "(default: 3600.0)" in out and "(default: plate)" in out
    assert "default: inscribed" in out  # an option without a help text
    assert "(default: None)" not in out and "(default: False)" not in out


def test_version_prints_the_package_version(capsys):
    import colonypick
    from colonypick import cli

    with pytest.raises(SystemExit) as exc:
        cli.main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"colonypick {colonypick.__version__}"


def test_ctrl_c_exits_130(monkeypatch):
    from colonypick import cli

    def interrupted(_args: object) -> int:
        raise KeyboardInterrupt

    parser = cli.build_parser()
    monkeypatch.setattr(cli, "build_parser", lambda: parser)
    parser.set_defaults(func=interrupted)
    assert cli.main([]) == ExitCode.INTERRUPTED == 130
