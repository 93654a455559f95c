"""
Slow: a regular (non-editable) install of the package ships the rl-zoo configs and finds them by default.

The package is built into a wheel from a copy of the checkout, installed with ``pip install --no-deps --target``
into a fresh folder, and ``python -m sb3_mistransfer.train`` runs from a folder without any ``zoo_configs/``, with
only that folder (and the test environment's dependencies) importable.
"""

import importlib.util
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SOURCES = ("setup.py", "setup.cfg", "pyproject.toml", "README.md", "sb3_mistransfer", "envs", "zoo_configs")

pytestmark = pytest.mark.slow


def _pip(*args: str, cwd: Path) -> None:
    done = subprocess.run([sys.executable, "-m", "pip", *args], cwd=cwd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"pip {' '.join(args)} failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"


def _can_build_without_isolation() -> bool:
    return importlib.util.find_spec("setuptools") is not None and importlib.util.find_spec("wheel") is not None


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The folder the wheel was installed into."""
    work = tmp_path_factory.mktemp("packaging")
    source = work / "source"
    source.mkdir()
    for name in SOURCES:
        if (REPO / name).is_dir():
            shutil.copytree(REPO / name, source / name, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        else:
            shutil.copy2(REPO / name, source / name)
    isolation = ["--no-build-isolation"] if _can_build_without_isolation() else []  # else pip fetches setuptools
    _pip("wheel", "--no-deps", *isolation, "-w", str(work), ".", cwd=source)
    (wheel,) = work.glob("sb3_mistransfer-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
    assert {"sb3_mistransfer/zoo_configs/mis_gpomdp.yml", "sb3_mistransfer/zoo_configs/gpomdp.yml"} <= names
    target = work / "site"
    _pip("install", "--no-deps", "--target", str(target), str(wheel), cwd=work)
    return target


def test_an_installed_package_trains_with_its_own_configs(installed: Path, tmp_path: Path) -> None:
    environment = {**os.environ, "PYTHONPATH": str(installed), "SB3_MISTRANSFER_CACHE": str(tmp_path / "cache")}
    check = subprocess.run(
        [sys.executable, "-c", "import sb3_mistransfer, envs; print(sb3_mistransfer.__file__); print(envs.__file__)"],
        cwd=tmp_path,
        env=environment,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert check.returncode == 0, check.stderr
    assert all(line.startswith(str(installed)) for line in check.stdout.split()), check.stdout  # not the checkout
    for algo in ("mis_gpomdp", "gpomdp"):
        args = ["--algo", algo, "--env", "mistransfer/LQG1D-v0", "-n", "200", "-f", "logs", "--eval-freq", "-1"]
        args += ["-params", "sources.n_tasks:1", "sources.episodes_per_pair:2"] if algo == "mis_gpomdp" else []
        done = subprocess.run(
            [sys.executable, "-m", "sb3_mistransfer.train", *args],
            cwd=tmp_path,
            env=environment,
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert done.returncode == 0, f"{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
        assert f"Using the default config {installed / 'sb3_mistransfer' / 'zoo_configs' / f'{algo}.yml'}" in done.stdout
        assert (tmp_path / "logs" / algo / "mistransfer-LQG1D-v0_1" / "mistransfer-LQG1D-v0.zip").is_file()
