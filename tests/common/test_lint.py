"""The tree stays ruff- and mypy-clean (pyproject.toml holds their configuration)."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent


def _tool(name: str) -> str:
    path = BIN / name
    if path.exists():
        return str(path)
    found = shutil.which(name)
    if found is None:
        pytest.skip(f"{name} is not installed (pip install -e '.[dev]')")
    return found


def test_ruff_is_clean():
    r = subprocess.run([_tool("ruff"), "check", "."], cwd=ROOT, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout[-4000:]


# The folders that install under `colonypick.` (pyproject.toml's package-dir).
MAPPED = {"schemas": "schemas", "services": "services", "firmware": "firmware", "robots": "robots"}


def _package_tree(dest: Path) -> Path:
    """The installed layout of `colonypick` as links into the checkout.

    mypy cannot follow the editable install's import hook that maps `colonypick.schemas` to
    `schemas/`: without this tree every `colonypick.` import would be an unchecked `Any`.
    """
    pkg = dest / "colonypick"
    pkg.mkdir()
    for child in (ROOT / "colonypick").iterdir():
        if child.name != "__pycache__":
            (pkg / child.name).symlink_to(child)
    for name, folder in MAPPED.items():
        (pkg / name).symlink_to(ROOT / folder)
    return dest


def test_mypy_is_clean(tmp_path: Path):
    tree = _package_tree(tmp_path)
    r = subprocess.run(
        [_tool("mypy"), "--config-file", str(ROOT / "pyproject.toml"), "-p", "colonypick"],
        cwd=tree,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stdout[-4000:]
    # the tree really was checked: a type error in a mapped folder would be found
    assert "Success" in r.stdout and int(r.stdout.split(" in ")[1].split()[0]) >= 70, r.stdout
