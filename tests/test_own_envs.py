"""
``envs`` is a top-level name other projects use too: importing sb3_mistransfer with another ``envs`` first on
``sys.path`` fails at once with an error naming it, not later as a missing ``envs.vec_env`` or an unknown id.
"""

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _import_in(folder: Path, python_path: list[Path]) -> subprocess.CompletedProcess[str]:
    environment = {**os.environ, "PYTHONPATH": os.pathsep.join(str(p) for p in python_path)}
    code = "import sb3_mistransfer, envs; print(envs.__file__)"
    return subprocess.run(
        [sys.executable, "-c", code], cwd=folder, env=environment, capture_output=True, text=True, check=False
    )


def test_another_envs_package_first_on_the_path_is_named(tmp_path: Path) -> None:
    foreign = tmp_path / "other_project" / "envs"
    foreign.mkdir(parents=True)
    (foreign / "__init__.py").write_text("NAME = 'somebody else'\n")
    done = _import_in(tmp_path, [tmp_path / "other_project", REPO])
    assert done.returncode != 0
    assert "is not sb3_mistransfer's environments package" in done.stderr
    assert str(foreign) in done.stderr


def test_our_envs_package_is_accepted(tmp_path: Path) -> None:
    done = _import_in(tmp_path, [REPO])
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == str(REPO / "envs" / "__init__.py")
