"""Packaging: the import packages the layout promises, entry points, import hygiene."""

from __future__ import annotations

import importlib
import re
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


def _pins() -> dict[str, str]:
    """``constraints-dev.txt`` as {normalised name: version}; every entry is ``name==version``."""
    pins = {}
    for number, line in enumerate((ROOT / "constraints-dev.txt").read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        name, sep, version = line.partition("==")
        assert sep and version, f"constraints-dev.txt line {number}: {line!r} is not name==version"
        key = re.sub(r"[-_.]+", "-", name).lower()
        assert key not in pins, f"constraints-dev.txt line {number}: {name} is pinned twice"
        pins[key] = version
    return pins


@pytest.mark.skipif(
    Path(sys.prefix).resolve() != (ROOT / ".venv").resolve(),
    reason="checks the development .venv that dev.py builds from constraints-dev.txt",
)
def test_the_development_environment_is_pinned_whole():
    """Every distribution in .venv (but the project's own and pip's tools) has a pin, and the
    pin is what is installed: a clean clone builds the same environment."""
    from importlib import metadata

    pins = _pins()
    installed = {
        re.sub(r"[-_.]+", "-", d.metadata["Name"]).lower(): d.version
        for d in metadata.distributions()
    }
    own = {name for name in installed if name.startswith("bevmtl")}
    tools = {"pip", "setuptools", "wheel"}
    unpinned = sorted(set(installed) - set(pins) - own - tools)
    assert not unpinned, f"constraints-dev.txt lacks pins for {unpinned}"
    # a pin without a local label (torch==2.13.0) matches the build pip took (2.13.0+cpu)
    differ = {
        n: (pins[n], v)
        for n, v in installed.items()
        if n in pins and pins[n] not in (v, v.partition("+")[0])
    }
    assert not differ, f"constraints-dev.txt pins differ from .venv (pin, installed): {differ}"


def test_importing_heads_loads_no_training_stack():
    code = (
        "import sys, bevmtl.heads, bevmtl.tasks, bevmtl.geometry, bevmtl.data.bev;"
        "bad = [m for m in ('pytorch_lightning', 'lightning', 'hydra', 'torchmetrics')"
        " if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0, proc.stdout + proc.stderr
