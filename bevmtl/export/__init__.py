"""Export for deployment: ONNX of the deployable graph (with a parity check), FP16 and INT8 QDQ
variants, TensorRT engines where TensorRT runs and ``build_engine.sh`` for a Jetson elsewhere,
a ``manifest.json``, and every variant scored on the validation split (the paper's Table 3).

    from bevmtl.export import ExportOptions, ExportTarget, export_checkpoint
    export_checkpoint("best.ckpt", datamodule, "outputs/export", ExportTarget(name="cpu"))

``bevmtl-export`` (``conf/export.yaml``) and ``ExportCallback`` (``callbacks=export``) run the
same ``export_model``.
"""

from bevmtl.export.graph import DeployableGraph, GraphIO, TensorSpec
from bevmtl.export.manifest import ManifestError, read_manifest
from bevmtl.export.onnx import ExportError
from bevmtl.export.pipeline import ExportOptions, ExportResult, export_checkpoint, export_model
from bevmtl.export.quantize import CalibrationError
from bevmtl.export.runtime import InputShapeError, OrtBackend, TorchBackend, open_backend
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
