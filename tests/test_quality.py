"""Static checks as tests: ruff on the tree, mypy --strict on workers/ and schemas/.

mypy cannot follow setuptools' package-dir mapping of an editable install,
so the test lays out ccert/{workers,schemas} as symlinks into the repo.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _tool(name: str) -> list[str]:
    exe = Path(sys.executable).with_name(name)
    if exe.exists():
        return [str(exe)]
    found = shutil.which(name)
    if found is None:
        pytest.fail(f"{name} is not installed (pip install -e '.[test]')")
    return [found]


def test_ruff_clean():
    p = subprocess.run(
        [*_tool("ruff"), "check", "--no-cache", str(ROOT)], capture_output=True, text=True, cwd=ROOT
    )
    assert p.returncode == 0, p.stdout + p.stderr


def test_mypy_strict_on_workers_and_schemas(tmp_path: Path):
    pkg = tmp_path / "ccert"
    pkg.mkdir()
    shutil.copy(ROOT / "cli" / "__init__.py", pkg / "__init__.py")
    for sub in ("workers", "schemas"):
        (pkg / sub).symlink_to(ROOT / sub, target_is_directory=True)
    p = subprocess.run(
        [
            *_tool("mypy"),
            "--config-file",
            str(ROOT / "pyproject.toml"),
            "--cache-dir",
            str(tmp_path / ".mypy_cache"),
            "-p",
            "ccert.workers",
            "-p",
            "ccert.schemas",
        ],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env={"MYPYPATH": str(tmp_path), "PATH": "/usr/bin:/bin"},
    )
    assert p.returncode == 0, p.stdout + p.stderr
