"""Packaging: the import packages the layout promises, entry points, import hygiene."""

from __future__ import annotations

import importlib
import subprocess
import sys
from pathlib import Path

import pytest

tomllib = pytest.importorskip("tomllib")  # Python >= 3.11

ROOT = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


def _declared() -> tuple[set[str], dict[str, str]]:
    st = PYPROJECT["tool"]["setuptools"]
    return set(st["packages"]), dict(st["package-dir"])


def test_every_python_folder_is_an_installed_package():
    packages, package_dir = _declared()
    found = set()
    for name, folder in package_dir.items():
        base = ROOT / folder
        for init in base.rglob("__init__.py"):
            rel = init.parent.relative_to(base).parts
            found.add(".".join((name, *rel)))
    assert found == packages, "pyproject [tool.setuptools] packages is out of date"


def test_heads_tasks_conf_live_under_bevmtl():
    _, package_dir = _declared()
    assert package_dir["bevmtl.heads"] == "heads"
    assert package_dir["bevmtl.tasks"] == "tasks"
    assert package_dir["bevmtl.conf"] == "conf"
    assert not any(name in {"heads", "tasks", "conf"} for name in _declared()[0])
    assert importlib.import_module("bevmtl.heads").__file__.endswith(str(Path("heads/__init__.py")))


@pytest.mark.parametrize("name", sorted(PYPROJECT["project"]["scripts"]))
def test_console_scripts_resolve(name):
    module, _, attr = PYPROJECT["project"]["scripts"][name].partition(":")
    assert callable(getattr(importlib.import_module(module), attr))


def test_core_dependencies_are_lower_bounds():
    for dep in PYPROJECT["project"]["dependencies"]:
        assert "==" not in dep, f"{dep}: pin exact versions only in constraints-dev.txt"
    pins = (ROOT / "constraints-dev.txt").read_text()
    assert "torch==2.13.0" in pins


def test_importing_heads_loads_no_training_stack():
    code = (
        "import sys, bevmtl.heads, bevmtl.tasks, bevmtl.geometry, bevmtl.data.bev;"
        "bad = [m for m in ('pytorch_lightning', 'lightning', 'hydra', 'torchmetrics')"
        " if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
