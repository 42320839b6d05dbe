"""Every installed module runs on Python 3.10, the Python JetPack 6 ships for the Jetson's role.

vermin reads the source and names the first Python version each construct and standard-library
name needs; the suite itself may run on a newer Python, so only a static check catches a 3.11-only
feature before a Jetson does.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

from tests.conftest import ROOT

# the folders that install under colonypick. (pyproject.toml's package-dir)
PACKAGED = ("colonypick", "schemas", "services", "firmware", "robots")
TARGET = "3.10"


def _vermin(*paths: Path | str) -> subprocess.CompletedProcess[str]:
    exe = Path(sys.executable).parent / "vermin"
    found = str(exe) if exe.exists() else shutil.which("vermin")
    # vermin is in the dev extra: without it the check would pass by not running
    assert found is not None, "vermin is not installed: pip install -e '.[dev]'"
    return subprocess.run(
        [found, f"-t={TARGET}-", "--no-tips", "--violations", "--eval-annotations",
         *map(str, paths)],
        capture_output=True, text=True, timeout=120, cwd=ROOT,
    )


def test_every_installed_module_runs_on_python_3_10() -> None:
    proc = _vermin(*PACKAGED)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Analyzing" in proc.stdout  # it did read files, not an empty list


def test_the_check_catches_a_python_3_11_feature(tmp_path: Path) -> None:
    (tmp_path / "newer.py").write_text(
        "import tomllib\n\n\ndef f():\n    try:\n        pass\n    except* ValueError:\n"
        "        pass\n"
    )
    proc = _vermin(tmp_path)
    assert proc.returncode != 0
    assert "tomllib" in proc.stdout and "except*" in proc.stdout
