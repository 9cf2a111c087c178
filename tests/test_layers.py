"""The import-linter contracts in pyproject.toml hold for the code, and fail on a deliberately wrong import."""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")


def _lint(project: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(LINT_IMPORTS), "--config", str(project / "pyproject.toml"), "--no-cache"],
        cwd=project,
        env={"PYTHONPATH": str(project), "PATH": "/usr/bin:/bin"},
        capture_output=True,
        text=True,
        timeout=120,
    )


def _tree(tmp_path: Path, bad: dict[str, str]) -> Path:
    """A copy of service/ and worker/ (sources only) with the files in ``bad`` added."""
    for package in ("service", "worker"):
        shutil.copytree(
            ROOT / package,
            tmp_path / package,
            ignore=shutil.ignore_patterns("__pycache__", "ui", "migrations", "*.png", "*.js", "*.css"),
        )
    shutil.copy(ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    for name, text in bad.items():
        (tmp_path / name).write_text(text)
    return tmp_path


def test_contracts_hold_for_the_code(tmp_path: Path) -> None:
    result = _lint(_tree(tmp_path, {}))
    assert result.returncode == 0, result.stdout[-3000:]


def test_contracts_are_declared_for_every_layer() -> None:
    contracts = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]
    sources = {module for contract in contracts for module in contract["source_modules"]}
    assert {
        "worker.imaging",
        "worker.kernels",
        "worker.pipelines",
        "service.store",
        "service",
        "worker.tasks",
    } <= sources


def test_a_pipeline_importing_the_store_breaks_a_contract(tmp_path: Path) -> None:
    result = _lint(_tree(tmp_path, {"worker/pipelines/leak.py": "from service.store import jobs\n"}))
    assert result.returncode != 0 and "BROKEN" in result.stdout and "worker.pipelines.leak" in result.stdout


def test_the_api_importing_the_tasks_breaks_a_contract(tmp_path: Path) -> None:
    result = _lint(_tree(tmp_path, {"service/leak.py": "import worker.tasks\n"}))
    assert result.returncode != 0 and "service.leak -> worker.tasks" in result.stdout
