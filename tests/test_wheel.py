"""The wheel holds the whole package: every module, and the data the services read at run time.

The wheel is built from a copy of the packaged folders (offline: no build isolation, no index),
with build outputs planted in the copy the way a developer's checkout has them, so the package-data
globs are checked to leave them out. Installing the wheel and running the demo from it is CI's
job (.ci/wheel-demo); this test installs nothing.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import zipfile
from email.parser import Parser
from pathlib import Path, PurePosixPath

import pytest
from packaging.requirements import Requirement

from tests.conftest import ROOT

# folder in the checkout -> where it installs (pyproject.toml's package-dir)
MAPPING = {
    "colonypick": "colonypick",
    "schemas": "colonypick/schemas",
    "services": "colonypick/services",
    "firmware": "colonypick/firmware",
    "robots": "colonypick/robots",
}
MAX_FILE_BYTES = 3 * 1024 * 1024
MAX_WHEEL_BYTES = 10 * 1024 * 1024
# what a checkout holds beside the sources and must never be shipped
PLANTED = (
    "firmware/build/colonypick.elf",
    "firmware/build/armsim",
    "services/camera/__pycache__/config.cpython-311.pyc",
    "colonypick/sim/scenes/.default.yaml.swp",
    "services/vision/weights/.ipynb_checkpoints/x.json",
)
# JetPack 6.0 and 6.1/6.2 torch builds, and the CPU build CI pins
JETPACK_TORCH = ("2.3.0a0+40ec155e58.nv24.03", "2.5.0a0+872d972e41.nv24.08", "2.13.0+cpu")


def _sources() -> list[str]:
    """The packaged folders' files: git's list with new files not yet added, else a walk."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "--cached", "--others", "--exclude-standard", "--", *MAPPING],
            cwd=ROOT, capture_output=True, text=True, check=True, timeout=60,
        ).stdout.split()
    except (OSError, subprocess.CalledProcessError):
        out = [
            p.relative_to(ROOT).as_posix() for d in MAPPING for p in (ROOT / d).rglob("*")
            if p.is_file() and "__pycache__" not in p.parts and "build" not in p.parts
        ]
    # a file deleted in the work tree but not yet in git's index is not shipped
    return sorted(f for f in out if (ROOT / f).is_file())


def _installed(path: str) -> str:
    top, _, rest = path.partition("/")
    return f"{MAPPING[top]}/{rest}"


@pytest.fixture(scope="module")
def sources() -> list[str]:
    return _sources()


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory, sources: list[str]) -> Path:
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(ROOT / name, src / name)
    for f in sources:
        (src / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / f, src / f)
    for f in PLANTED:
        (src / f).parent.mkdir(parents=True, exist_ok=True)
        (src / f).write_bytes(b"built\n")
    out = tmp_path_factory.mktemp("dist")
    proc = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
         "-q", "-w", str(out), str(src)],
        capture_output=True, text=True, timeout=240, cwd=src,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (built,) = out.glob("colonypick-*-py3-none-any.whl")
    return built


def _names(wheel: Path) -> set[str]:
    with zipfile.ZipFile(wheel) as z:
        return {i.filename for i in z.infolist() if not i.is_dir()}


def _metadata(wheel: Path) -> tuple[dict[str, list[str]], str]:
    with zipfile.ZipFile(wheel) as z:
        info = next(n for n in z.namelist() if n.endswith(".dist-info/METADATA"))
        meta = Parser().parsestr(z.read(info).decode())
        entry = z.read(info.replace("METADATA", "entry_points.txt")).decode()
    fields: dict[str, list[str]] = {}
    for key, value in meta.items():
        fields.setdefault(key, []).append(value)
    return fields, entry


def test_every_package_of_the_tree_is_in_the_wheel(wheel: Path, sources: list[str]) -> None:
    names = _names(wheel)
    packages = [f for f in sources if PurePosixPath(f).name == "__init__.py"]
    # the five folders and the sub-packages under them, not an empty list
    assert len(packages) >= len(MAPPING) + 5
    missing = [f for f in packages if _installed(f) not in names]
    assert not missing, f"packages missing from the wheel (pyproject.toml packages): {missing}"


def test_every_file_of_the_packaged_folders_is_in_the_wheel(
        wheel: Path, sources: list[str]) -> None:
    names = _names(wheel)
    missing = [f for f in sources if _installed(f) not in names]
    assert not missing, f"files missing from the wheel (pyproject.toml package-data): {missing}"


@pytest.mark.parametrize("path", [
    "colonypick/firmware/Makefile",
    "colonypick/firmware/src/main.c",
    "colonypick/firmware/sim/armsim.c",
    "colonypick/robots/reference_arm.urdf",
    "colonypick/sim/scenes/default.yaml",
    "colonypick/services/vision/weights/default.pt",
    "colonypick/services/vision/weights/default.int8.onnx",
    "colonypick/services/ik/models/reference_arm/model.pt",
    "colonypick/services/ik/models/reference_arm_camera/seeds.npz",
    "colonypick/services/arm/calibration/reference_arm.yaml",
])
def test_the_run_time_data_is_in_the_wheel(wheel: Path, path: str) -> None:
    assert path in _names(wheel)


def test_no_tests_no_build_outputs_and_nothing_large(wheel: Path) -> None:
    with zipfile.ZipFile(wheel) as z:
        infos = [i for i in z.infolist() if not i.is_dir()]
    tops = {PurePosixPath(i.filename).parts[0] for i in infos}
    assert tops == {"colonypick", wheel.name.split("-py3")[0] + ".dist-info"}, tops
    for i in infos:
        parts = PurePosixPath(i.filename).parts
        assert "tests" not in parts and "build" not in parts and "__pycache__" not in parts, i
        assert not any(p.startswith(".") for p in parts), i.filename
        assert not i.filename.endswith((".pyc", ".o", ".elf", ".hex")), i.filename
        assert i.file_size < MAX_FILE_BYTES, (i.filename, i.file_size)
    assert wheel.stat().st_size < MAX_WHEEL_BYTES


def test_the_command_and_a_torch_range_that_takes_jetpacks_build(wheel: Path) -> None:
    fields, entry = _metadata(wheel)
    assert "colonypick = colonypick.cli:main" in entry
    assert fields["Requires-Python"] == [">=3.10"]
    torches = [Requirement(r) for r in fields["Requires-Dist"] if r.startswith("torch")]
    assert torches, fields["Requires-Dist"]
    for req in torches:
        # a range, not a pin: constraints.txt pins CI and make, a Jetson keeps its own build
        assert not any(s.operator == "==" for s in req.specifier), req
        for version in JETPACK_TORCH:
            assert req.specifier.contains(version, prereleases=True), (req, version)


def test_the_pinned_torch_is_inside_the_range_and_every_install_uses_the_pin(wheel: Path) -> None:
    pins = [Requirement(ln.split("#")[0]) for ln in (ROOT / "constraints.txt").read_text()
            .splitlines() if ln.split("#")[0].strip()]  # fmt: skip
    torch_pins = [str(s.version) for r in pins if r.name == "torch" for s in r.specifier]
    assert len(torch_pins) == 1, pins
    fields, _entry = _metadata(wheel)
    for req in (Requirement(r) for r in fields["Requires-Dist"] if r.startswith("torch")):
        # a pin outside an extra's range would make `pip install -c constraints.txt` fail
        assert req.specifier.contains(torch_pins[0]), (req, torch_pins[0])
    make = (ROOT / "Makefile").read_text()
    assert re.search(r"pip install [^\n]*-c constraints\.txt", make), "make ignores the pin"
    ci = (ROOT / ".ci" / "wheel-demo").read_text()
    assert re.search(r'pip install [^\n]*-c "\$REPO/constraints\.txt"', ci), "CI ignores the pin"


def test_the_image_builds_the_same_wheel_with_the_same_torch_pin() -> None:
    # no Docker engine here: read the Dockerfile for what its build needs from the checkout
    text = (ROOT / "Dockerfile").read_text()
    copied = {ln.split()[1] for ln in text.splitlines() if ln.startswith("COPY ")}
    assert set(MAPPING) <= copied, f"the image's wheel would lack {set(MAPPING) - copied}"
    assert {"pyproject.toml", "constraints.txt"} <= copied
    assert "pip wheel" in text
    assert re.search(r"pip install [^\n]*\\\n\s*-c /tmp/constraints\.txt [^\n]*colonypick-\*\.whl",
                     text), "the image installs the wheel without the torch constraint"
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert not set(MAPPING) & {p.rstrip("/") for p in ignored}
