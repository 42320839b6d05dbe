"""docs/deployment.md, Security for multi-machine labs, against the code that it describes.

The commands of the docs (`colonypick secure init`, `issue`) are run as written, into a temporary
folder standing for `/etc/colonypick/secure`; the client config the docs show must be the one they
write, and each rule, subject and top-level field of the router excerpt one that `router.json5`
holds. The table of what each identity may do is `colonypick.secure.permission_markdown()`, and
the table of messages names exactly the (flow, message) pairs the generated rules use. What the
router then lets each identity do is tests/common/test_secure.py's. And the install table names
real extras.
"""

from __future__ import annotations

import json
import re
import shlex
from pathlib import Path

from colonypick import secure
from tests.conftest import ROOT, run_cli

DOCS = ROOT / "docs" / "deployment.md"
DOC_DIR = "/etc/colonypick/secure"


def _security() -> str:
    text = DOCS.read_text()
    start = text.index("## Security for multi-machine labs")
    return text[start:text.index("\n## ", start + 1) if "\n## " in text[start + 1:] else None]


def _blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", _security(), re.S)


def _json5(body: str) -> dict:
    """A docs block as data: its `//` comment lines dropped (the rest is plain JSON)."""
    return json.loads("\n".join(ln for ln in body.splitlines() if not ln.strip().startswith("//")))


def _commands() -> list[list[str]]:
    """Every `colonypick ...` command line of the section's bash blocks, continuations joined."""
    out = []
    for body in _blocks("bash"):
        for line in body.replace("\\\n", " ").splitlines():
            line = line.split(" #", 1)[0].strip().rstrip("&").strip()
            if line.startswith("colonypick "):
                out.append(shlex.split(line))
    return out


def _made(tmp_path: Path) -> Path:
    d = tmp_path / "secure"
    for argv in _commands():
        if argv[1] == "secure":
            argv = [a.replace(DOC_DIR, str(d)) for a in argv]
            r = run_cli(*argv[1:])
            assert r.returncode == 0, (argv, r.stderr)
    return d


def _as_docs(d: Path, name: str) -> dict:
    text = (d / name).read_text().replace(str(d), DOC_DIR)
    return _json5(text)


def test_the_commands_of_the_docs_write_the_files_the_docs_show(tmp_path: Path) -> None:
    d = _made(tmp_path)
    shown = {b.splitlines()[0]: _json5(b) for b in _blocks("json5")}
    assert shown["// vision.json5"] == _as_docs(d, "vision.json5")
    excerpt = shown["// router.json5, excerpt"]
    router = _as_docs(d, "router.json5")
    for key, value in excerpt.items():
        if key != "access_control":
            assert value == router[key], key
    ac, made = excerpt["access_control"], router["access_control"]
    assert ac["default_permission"] == made["default_permission"] == "deny"
    assert ac["enabled"] is made["enabled"] is True
    for part in ("rules", "subjects", "policies"):
        by_id = {x["id"]: x for x in made[part]}
        for item in ac.get(part, []):
            assert item == by_id[item["id"]], (part, item["id"])
    assert "dashboard" not in json.dumps(made["subjects"])  # issued without a role


def test_every_command_of_the_section_parses() -> None:
    from colonypick.cli import build_parser

    parser = build_parser()
    commands = _commands()
    assert {c[1] for c in commands} >= {"secure", "up", "status", "run", "stop", "router", "serve"}
    for argv in commands:
        args = parser.parse_args([a.replace("$s", "vision") for a in argv[1:]])
        assert callable(args.func), argv


def test_the_permission_table_is_the_codes() -> None:
    assert secure.permission_markdown() in _security()


def test_the_message_table_names_what_the_rules_use() -> None:
    table = _security().split("| X may ... key K |", 1)[1].split("\n\n", 1)[0]
    documented: set[tuple[str, str]] = set()
    for row in table.splitlines()[2:]:
        _what, ingress, egress = (c.strip() for c in row.strip().strip("|").split("|"))
        documented |= {("ingress", m) for m in re.findall(r"`(\w+)`", ingress)}
        documented |= {("egress", m) for m in re.findall(r"`(\w+)`", egress)}
    made = secure.acl({n: n for n in secure.ROLES})
    used = {(f, m) for r in made["rules"] for f in r["flows"] for m in r["messages"]}
    assert documented == used


def test_the_install_table_names_real_extras_and_the_torch_constraint() -> None:
    from importlib.metadata import metadata

    extras = set(metadata("colonypick").get_all("Provides-Extra") or [])
    assert {"ik", "vision", "all"} <= extras
    rows = [ln for ln in DOCS.read_text().splitlines()
            if ln.startswith("|") and "pip install" in ln]
    assert len(rows) == 4, rows  # base, the Jetson, the GPU box, all
    for row in rows:
        _role, named, size, command = (c.strip() for c in row.strip("|").split("|"))
        assert int(size) > 0, row
        asked = re.findall(r"\[([a-z,]+)\]", command)
        assert [set(a.split(",")) for a in asked] == (
            [set(named.strip("`").split(","))] if asked else []), row
        assert all(set(a.split(",")) <= extras for a in asked), row
        assert command.rstrip("`").endswith("-c constraints.txt"), row
    assert (ROOT / "constraints.txt").is_file()
