"""Export for deployment: ONNX of the deployable graph (with a parity check), FP16 and INT8 QDQ
variants, TensorRT engines where TensorRT runs and ``build_engine.sh`` for a Jetson elsewhere,
a ``manifest.json``, and every variant scored on the validation split (the paper's Table 3).

    from bevmtl.export import ExportOptions, ExportTarget, export_checkpoint
    export_checkpoint("best.ckpt", datamodule, "outputs/export", ExportTarget(name="cpu"))

``bevmtl-export`` (``conf/export.yaml``) and ``ExportCallback`` (``callbacks=export``) run the
same ``export_model``.

The names below are exported lazily (each imports its submodule on first use), so that
deployment code (``bevmtl.export.runtime``, ``bevmtl.infer``) does not load the export pipeline,
its evaluation (torchmetrics), Lightning or Hydra.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from bevmtl.export.graph import DeployableGraph, GraphIO, TensorSpec
    from bevmtl.export.io import InputShapeError
    from bevmtl.export.manifest import ManifestError, read_manifest
    from bevmtl.export.onnx import ExportError
    from bevmtl.export.pipeline import (
        ExportOptions,
        ExportResult,
        export_checkpoint,
        export_model,
    )
    from bevmtl.export.quantize import CalibrationError
    from bevmtl.export.runtime import OrtBackend, TorchBackend, open_backend
    from bevmtl.export.target import ExportTarget

__all__ = [
    "CalibrationError",
    "DeployableGraph",
    "ExportError",
    "ExportOptions",
    "ExportResult",
    "ExportTarget",
    "GraphIO",
    "InputShapeError",
    "ManifestError",
    "OrtBackend",
    "TensorSpec",
    "TorchBackend",
    "export_checkpoint",
    "export_model",
    "open_backend",
    "read_manifest",
]

#: public name -> the submodule that defines it
_LAZY: dict[str, str] = {
    "CalibrationError": ".quantize",
    "DeployableGraph": ".graph",
    "ExportError": ".onnx",
    "ExportOptions": ".pipeline",
    "ExportResult": ".pipeline",
    "ExportTarget": ".target",
    "GraphIO": ".graph",
    "InputShapeError": ".io",
    "ManifestError": ".manifest",
    "OrtBackend": ".runtime",
    "TensorSpec": ".graph",
    "TorchBackend": ".runtime",
    "export_checkpoint": ".pipeline",
    "export_model": ".pipeline",
    "open_backend": ".runtime",
    "read_manifest": ".manifest",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
