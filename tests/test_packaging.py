"""Installing the project prints no setuptools warning and ships every module and data file."""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SKIP = {"__pycache__"}
SHIPPED_SUFFIXES = {".py", ".urdf", ".json", ".yaml"}  # code and the package data pyproject names


def _setuptools_config() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]


def test_every_folder_under_a_package_is_a_listed_package():
    """setuptools warns about (and in a later release drops) a folder with files that no ``packages``
    entry names, as it did for ``configs/robots``."""
    config = _setuptools_config()
    listed = set(config["packages"])
    missing = []
    for package, folder in config["package-dir"].items():
        for sub in sorted((REPO / folder).rglob("*")):
            if not sub.is_dir() or SKIP & set(sub.relative_to(REPO).parts):
                continue
            if not any(f.is_file() for f in sub.iterdir()):
                continue
            dotted = ".".join([package, *sub.relative_to(REPO / folder).parts])
            if dotted not in listed:
                missing.append(f"{sub.relative_to(REPO)} ({dotted})")
    assert not missing, "add to [tool.setuptools] packages in pyproject.toml: " + ", ".join(missing)
    assert all(name.split(".")[0] == "lerobot_egoavflow" for name in listed)


@pytest.mark.slow
def test_building_the_wheel_prints_no_setuptools_warning(tmp_path):
    """The wheel that ``pip install .`` builds, with the build's own output shown (``-v``), from a copy
    of the checkout (a build writes ``build/`` and ``*.egg-info`` into its source)."""
    source, wheels = tmp_path / "source", tmp_path / "wheels"
    shutil.copytree(
        REPO, source, ignore=shutil.ignore_patterns(".git", "build", "*.egg-info", "__pycache__", "outputs")
    )
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "-v",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(wheels),
            str(source),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env={
            "PATH": "/usr/bin:/bin",
            "HOME": str(tmp_path),
            "PIP_CONFIG_FILE": "/dev/null",
            "PIP_DISABLE_PIP_VERSION_CHECK": "1",
        },
    )
    assert run.returncode == 0, run.stdout + run.stderr
    output = run.stdout + run.stderr
    # pip's own "byte-compiling is disabled" notes are not setuptools warnings about the project.
    warnings = [
        line
        for line in output.splitlines()
        if ("warning" in line.lower() or "!!" in line) and "byte-compiling is disabled" not in line
    ]
    assert not warnings, "\n".join(warnings)
    (wheel,) = wheels.glob("lerobot_policy_egoavflow-*.whl")
    shipped = set(zipfile.ZipFile(wheel).namelist())
    expected = {"lerobot_policy_egoavflow.py"}
    for package, folder in _setuptools_config()["package-dir"].items():
        for f in (REPO / folder).rglob("*"):
            if f.suffix in SHIPPED_SUFFIXES and not SKIP & set(f.relative_to(REPO).parts):
                expected.add("/".join([*package.split("."), *f.relative_to(REPO / folder).parts]))
    assert not expected - shipped, f"missing from the wheel: {sorted(expected - shipped)}"
