"""Release hygiene: one version, a changelog entry for it, a licence, and a wheel that carries the
package data (presets, shipped weights) and the command. The wheel is built from a copy of the
sources in a temporary folder (nothing is written into the checkout), without network access:
``python -m build --wheel --no-isolation`` when ``build`` is installed, else ``pip wheel
--no-build-isolation``; skipped when setuptools >= 77 is not installed."""

import importlib.metadata
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import pointenet

ROOT = Path(__file__).resolve().parents[1]


def _installed(dist: str) -> bool:
    try:
        importlib.metadata.version(dist)
    except importlib.metadata.PackageNotFoundError:
        return False
    return True


def _setuptools_ok() -> bool:
    try:
        major = int(importlib.metadata.version("setuptools").split(".")[0])
    except importlib.metadata.PackageNotFoundError:
        return False
    return major >= 77


def test_version_is_defined_once_and_has_a_changelog_entry():
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "version" in meta["project"]["dynamic"] and "version" not in meta["project"]  # no second copy
    assert meta["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "pointenet.__version__"}
    assert re.fullmatch(r"\d+\.\d+\.\d+([.-]?(a|b|rc|dev)\d*)?", pointenet.__version__)
    changelog = (ROOT / "CHANGELOG.md").read_text()
    assert f"## [{pointenet.__version__}]" in changelog


def test_licence_matches_the_metadata():
    assert (ROOT / "LICENSE").read_text().startswith("MIT License")
    text = (ROOT / "pyproject.toml").read_text()
    assert re.search(r'^license = "MIT"$', text, re.MULTILINE) and "LICENSE" in text


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    if not _setuptools_ok():
        pytest.skip("building the wheel offline needs setuptools >= 77 in this environment")
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md", "LICENSE", "MANIFEST.in"):
        shutil.copy(ROOT / name, src / name)
    shutil.copytree(ROOT / "src", src / "src", ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    out = tmp_path_factory.mktemp("dist")
    if _installed("build"):  # (not find_spec: a stray build/ folder on sys.path would pass it)
        cmd = [sys.executable, "-m", "build", "--wheel", "--no-isolation", "--outdir", str(out), str(src)]
    else:
        cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
               "--wheel-dir", str(out), str(src)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=src)
    assert res.returncode == 0, f"{' '.join(cmd)} failed:\n{res.stdout}\n{res.stderr}"
    wheels = list(out.glob("pointenet-*.whl"))
    assert len(wheels) == 1, list(out.iterdir())
    return wheels[0]


def test_wheel_carries_package_data_licence_and_command(wheel):
    assert wheel.name == f"pointenet-{pointenet.__version__}-py3-none-any.whl"
    with zipfile.ZipFile(wheel) as zf:
        names = set(zf.namelist())
        info = f"pointenet-{pointenet.__version__}.dist-info"
        metadata = zf.read(f"{info}/METADATA").decode()
        entry_points = zf.read(f"{info}/entry_points.txt").decode()
    pkg = ROOT / "src" / "pointenet"
    for sub, pattern in (("configs", "*.yaml"), ("weights", "*.pt")):
        files = sorted((pkg / sub).glob(pattern))
        assert files, f"no {sub}/{pattern} in the source tree"
        for f in files:
            assert f"pointenet/{sub}/{f.name}" in names
    assert "pointenet/cli/main.py" in names and "pointenet/ops/fps.py" in names
    assert any(n.startswith(f"{info}/licenses/LICENSE") for n in names)
    assert "pointenet = pointenet.cli.main:main" in entry_points
    assert f"Version: {pointenet.__version__}" in metadata and "License-Expression: MIT" in metadata
    assert not any(n.startswith(("tests/", "examples/", "docs/")) for n in names)
