#!/usr/bin/env python3
"""Set up a local virtual environment and run bevmtl's main job or its test suite.

    python3 dev.py run    # .venv + the main job on the built-in synthetic default
    python3 dev.py test   # .venv + ruff (lint, format) + mypy + pytest (bevmtl, example plugins)
    python3 dev.py bench  # .venv + the data and model benchmarks (bevmtl-bench data, model)

Extra arguments after the verb go to the job (``run``) or to pytest (``test``). Only the standard
library is used here, so this works on a machine that has nothing but Python >= 3.10 and pip.
The environment is (re)installed only when pyproject.toml or constraints-dev.txt change.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parent
VENV = Path(os.environ.get("BEVMTL_VENV", ROOT / ".venv"))
STAMP = VENV / ".bevmtl-install-stamp"
INPUTS = ("pyproject.toml", "constraints-dev.txt")
#: Example plugin packages (examples/<name>/pyproject.toml), installed too: the tests run them.
EXAMPLES = sorted(p.parent for p in (ROOT / "examples").glob("*/pyproject.toml"))


def _bin(name: str) -> Path:
    sub = "Scripts" if os.name == "nt" else "bin"
    return VENV / sub / name


def _run(*cmd: str | os.PathLike[str]) -> None:
    print("+", " ".join(str(c) for c in cmd), flush=True)
    subprocess.run([str(c) for c in cmd], cwd=ROOT, check=True)


def ensure_env() -> None:
    """Create .venv if missing; install bevmtl (editable, dev extras) when the inputs changed."""
    files = [ROOT / f for f in INPUTS] + [e / "pyproject.toml" for e in EXAMPLES]
    digest = hashlib.sha256(b"".join(f.read_bytes() for f in files)).hexdigest()
    if not _bin("python").exists():
        print(f"creating virtual environment in {VENV}", flush=True)
        venv.EnvBuilder(with_pip=True, clear=True).create(VENV)
    if STAMP.exists() and STAMP.read_text().strip() == digest:
        return
    py = _bin("python")
    # torch is pinned by the constraints file; an unpinned torch would pull a large CUDA build.
    _run(py, "-m", "pip", "install", "--quiet", "--upgrade", "pip", "setuptools", "wheel")
    _run(py, "-m", "pip", "install", "--quiet", "-c", "constraints-dev.txt", "-e", ".[dev]")
    for example in EXAMPLES:  # plugins depend on bevmtl only, which is installed above
        _run(py, "-m", "pip", "install", "--quiet", "--no-deps", "-e", example.relative_to(ROOT))
    STAMP.write_text(digest + "\n")


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in {"run", "test", "bench"}:
        print(__doc__)
        return 2
    verb, rest = argv[0], argv[1:]
    ensure_env()
    py = str(_bin("python"))
    try:
        if verb == "run":
            _run(py, "-m", "bevmtl.cli.main", *rest)
        elif verb == "bench":
            if rest:
                _run(py, "-m", "bevmtl.cli.bench", *rest)
            else:
                _run(py, "-m", "bevmtl.cli.bench", "data")
                _run(py, "-m", "bevmtl.cli.bench", "model")
        else:
            _run(py, "-m", "ruff", "check", ".")
            _run(py, "-m", "ruff", "format", "--check", ".")
            _run(py, "-m", "mypy")
            _run(py, "-m", "pytest", *rest)
            # each example plugin's own suite, in its own pytest run (its own conftest and
            # settings), unless the arguments name test paths
            if not any(Path(a.split("::")[0]).exists() for a in rest):
                for example in EXAMPLES:
                    _run(py, "-m", "pytest", example.relative_to(ROOT) / "tests", *rest)
    except subprocess.CalledProcessError as err:
        return err.returncode or 1
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
