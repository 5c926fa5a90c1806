"""Deployment imports stay light: streaming inference and the export backends load neither the
training stack (Lightning, Hydra, OmegaConf) nor torchmetrics, nor the export pipeline.

Each import runs in a fresh interpreter, so what this test session already imported does not
hide a heavy import.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

#: Modules a deployment import must not load.
HEAVY = ("pytorch_lightning", "lightning", "hydra", "omegaconf", "torchmetrics")


def _loaded_after(statement: str) -> list[str]:
    """Which of ``HEAVY`` (and of bevmtl's export pipeline) are in ``sys.modules`` after
    running ``statement`` in a fresh interpreter."""
    watch = (*HEAVY, "bevmtl.export.pipeline", "bevmtl.export.evaluate")
    code = "\n".join(
        [
            "import json, sys",
            statement,
            f"print(json.dumps(sorted(m for m in {watch!r} if m in sys.modules)))",
        ]
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    loaded = json.loads(proc.stdout.strip().splitlines()[-1])
    assert isinstance(loaded, list)
    return [str(m) for m in loaded]


@pytest.mark.parametrize(
    "statement",
    [
        "import bevmtl.infer",
        "import bevmtl.export.runtime",
        "import bevmtl.export.tensorrt",
        "import bevmtl.export",
        "from bevmtl.export import InputShapeError, OrtBackend, open_backend",
    ],
)
def test_deployment_imports_do_not_load_training_or_metrics(statement: str) -> None:
    assert _loaded_after(statement) == []


def test_export_package_names_still_resolve() -> None:
    """The lazy ``bevmtl.export`` namespace gives the same objects as their submodules."""
    import bevmtl.export as export
    from bevmtl.export.io import InputShapeError
    from bevmtl.export.pipeline import export_model
    from bevmtl.export.runtime import InputShapeError as RuntimeInputShapeError

    assert export.InputShapeError is InputShapeError is RuntimeInputShapeError
    assert export.export_model is export_model
    assert set(export.__all__) <= set(dir(export))
    with pytest.raises(AttributeError, match="no attribute 'nosuch'"):
        export.nosuch  # noqa: B018
