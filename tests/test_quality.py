"""Static checks as tests: ruff lint and ``ruff format --check`` on the tree, and strict mypy
on every package (the CLI root ``ccert``, workers, schemas, service and the migrations).

mypy cannot follow setuptools' package-dir mapping of an editable install, so the test lays
out ``ccert/`` with symlinks into the repository: the CLI modules at its top, the folders as
its sub-packages.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"workers": "workers", "schemas": "schemas", "service": "service"}


def _tool(name: str) -> list[str]:
    exe = Path(sys.executable).with_name(name)
    if exe.exists():
        return [str(exe)]
    found = shutil.which(name)
    if found is None:
        pytest.fail(f"{name} is not installed (pip install -e '.[test]')")
    return [found]


def _run(*args: str, cwd: Path = ROOT, env: dict[str, str] | None = None) -> None:
    p = subprocess.run(list(args), capture_output=True, text=True, cwd=cwd, env=env)
    assert p.returncode == 0, p.stdout + p.stderr


def test_ruff_clean() -> None:
    _run(*_tool("ruff"), "check", "--no-cache", str(ROOT))


def test_ruff_format_clean() -> None:
    _run(*_tool("ruff"), "format", "--check", "--no-cache", str(ROOT))


def test_mypy_strict_on_every_package(tmp_path: Path) -> None:
    pkg = tmp_path / "ccert"
    pkg.mkdir()
    for f in (ROOT / "cli").glob("*.py"):
        (pkg / f.name).symlink_to(f)
    for name, folder in {**PACKAGES, "migrations": "migrations"}.items():
        (pkg / name).symlink_to(ROOT / folder, target_is_directory=True)
    _run(
        *_tool("mypy"),
        "--config-file",
        str(ROOT / "pyproject.toml"),
        "--cache-dir",
        str(tmp_path / ".mypy_cache"),
        "-p",
        "ccert",
        cwd=tmp_path,
        env={"MYPYPATH": str(tmp_path), "PATH": "/usr/bin:/bin"},
    )


def test_pre_commit_runs_the_pinned_ruff() -> None:
    import re

    config = (ROOT / ".pre-commit-config.yaml").read_text()
    pinned = re.search(r'"ruff==([0-9.]+)"', (ROOT / "pyproject.toml").read_text())
    rev = re.search(r"ruff-pre-commit\s*\n\s*rev:\s*v([0-9.]+)", config)
    assert pinned is not None and rev is not None
    assert rev.group(1) == pinned.group(1), "pre-commit's ruff differs from pyproject's pin"
    for hook in ("ruff-check", "ruff-format", "tests/test_quality.py", "tests/test_imports.py"):
        assert hook in config
