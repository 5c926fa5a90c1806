"""TensorRT engines built here, where the ``tensorrt`` package and a CUDA GPU are present.

``tensorrt_status()`` says whether that is the case; ``build_engine`` parses an ONNX file and
serialises a ``.plan`` at a precision (weakly typed builder flags on TensorRT < 11, each
precision's own ONNX on a strongly typed build), and ``TensorRTBackend`` runs a plan with torch
CUDA tensors as its buffers (no pycuda). Engines built here are for this GPU and this TensorRT;
a Jetson builds its own with ``build_engine.sh`` (``bevmtl.export.target``).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from bevmtl.errors import BEVMTLError
from bevmtl.export.graph import GraphIO
from bevmtl.export.io import InputShapeError, check_frames
from bevmtl.export.onnx import read_io
from bevmtl.fileio import atomic_write_bytes

__all__ = ["EngineError", "TensorRTBackend", "build_engine", "tensorrt_status"]


class EngineError(BEVMTLError):
    """A TensorRT engine that could not be built or does not fit the graph."""


def tensorrt_status() -> tuple[bool, str]:
    """``(usable, reason)``: whether ``import tensorrt`` works and a CUDA GPU is visible."""
    try:
        import tensorrt as trt
    except ImportError as err:
        return False, f"the tensorrt Python package is not installed ({err})"
    if not torch.cuda.is_available():
        return False, f"TensorRT {trt.__version__} is installed but no CUDA GPU is visible"
    return True, f"TensorRT {trt.__version__} on {torch.cuda.get_device_name(0)}"


def _major(trt: Any) -> int:
    return int(str(trt.__version__).split(".")[0])


def build_engine(
    onnx_path: str | os.PathLike[str],
    plan_path: str | os.PathLike[str],
    precision: str,
    workspace_mb: int = 1024,
    strongly_typed: bool = False,
) -> Path:
    """Parse ``onnx_path`` and write a serialised engine to ``plan_path``, atomically.

    Args:
        onnx_path: the ONNX to parse: the FP32 file for ``fp32``/``fp16`` on a weakly typed
            build, the INT8 QDQ file for ``int8``, the FP16 file for a strongly typed ``fp16``.
        plan_path: the ``.plan`` to write.
        precision: ``fp32``, ``fp16`` or ``int8``.
        workspace_mb: builder workspace.
        strongly_typed: build a strongly typed network (always so on TensorRT >= 11).

    Raises:
        EngineError: TensorRT missing, a parser error, or a failed build.
    """
    ok, why = tensorrt_status()
    if not ok:
        raise EngineError(f"cannot build {plan_path}: {why}")
    import tensorrt as trt

    if precision not in ("fp32", "fp16", "int8"):
        raise EngineError(f"precision={precision!r}: TensorRT engines are fp32, fp16 or int8")
    logger = trt.Logger(trt.Logger.WARNING)
    builder = trt.Builder(logger)
    typed = strongly_typed or _major(trt) >= 11
    flags = 0
    explicit = getattr(trt.NetworkDefinitionCreationFlag, "EXPLICIT_BATCH", None)
    if explicit is not None and _major(trt) < 10:
        flags |= 1 << int(explicit)
    if typed:
        flags |= 1 << int(trt.NetworkDefinitionCreationFlag.STRONGLY_TYPED)
    network = builder.create_network(flags)
    parser = trt.OnnxParser(network, logger)
    if not parser.parse(Path(onnx_path).read_bytes()):
        errors = "; ".join(str(parser.get_error(i)) for i in range(parser.num_errors))
        raise EngineError(f"{onnx_path}: TensorRT's ONNX parser failed: {errors}")
    config = builder.create_builder_config()
    config.set_memory_pool_limit(trt.MemoryPoolType.WORKSPACE, int(workspace_mb) << 20)
    if not typed:
        if hasattr(trt.BuilderFlag, "TF32"):
            config.clear_flag(trt.BuilderFlag.TF32)  # FP32 means FP32 for the parity check
        if precision in ("fp16", "int8"):
            config.set_flag(trt.BuilderFlag.FP16)
        if precision == "int8":
            config.set_flag(trt.BuilderFlag.INT8)  # explicit quantization: scales from Q/DQ
    serialized = builder.build_serialized_network(network, config)
    if serialized is None:
        raise EngineError(f"{onnx_path}: TensorRT could not build a {precision} engine")
    atomic_write_bytes(plan_path, bytes(serialized))
    return Path(plan_path)


_TORCH_DTYPES = {"FLOAT": torch.float32, "HALF": torch.float16, "INT8": torch.int8}


class TensorRTBackend:
    """A serialised engine on a CUDA GPU, called like the other backends.

    Args:
        plan: the ``.plan`` file.
        expected: the graph I/O (from the manifest or the ONNX it was built from); the engine's
            input names and shapes must match it.
        precision: label for reports.
        device: the CUDA device.
    """

    name = "tensorrt"

    def __init__(
        self,
        plan: str | os.PathLike[str],
        expected: GraphIO | str | os.PathLike[str],
        precision: str = "fp32",
        device: str = "cuda",
    ) -> None:
        ok, why = tensorrt_status()
        if not ok:
            raise EngineError(f"cannot run {plan}: {why}")
        import tensorrt as trt

        self.path = Path(plan)
        self.io = expected if isinstance(expected, GraphIO) else read_io(expected)
        self.precision = precision
        self.device = torch.device(device)
        runtime = trt.Runtime(trt.Logger(trt.Logger.WARNING))
        self.engine = runtime.deserialize_cuda_engine(self.path.read_bytes())
        if self.engine is None:
            raise EngineError(f"{self.path}: not an engine of TensorRT {trt.__version__}")
        self.context = self.engine.create_execution_context()
        self.buffers: dict[str, torch.Tensor] = {}
        names = [self.engine.get_tensor_name(i) for i in range(self.engine.num_io_tensors)]
        for spec in (*self.io.inputs, *self.io.outputs):
            if spec.name not in names:
                raise EngineError(f"{self.path}: engine has no tensor {spec.name!r} ({names})")
            shape = tuple(self.engine.get_tensor_shape(spec.name))
            if shape != spec.shape:
                raise InputShapeError(
                    f"{self.path}: tensor {spec.name!r} is {shape} in the engine, {spec.shape} "
                    "in the graph"
                )
            dtype = _TORCH_DTYPES[self.engine.get_tensor_dtype(spec.name).name]
            buf = torch.empty(shape, dtype=dtype, device=self.device)
            self.buffers[spec.name] = buf
            self.context.set_tensor_address(spec.name, buf.data_ptr())
        self.stream = torch.cuda.Stream(device=self.device)

    def run(self, frames: Any) -> dict[str, np.ndarray]:
        """``frames (T, C, H, W)`` -> ``{output: (1, K, H, W) float32}``."""
        arr = check_frames(frames, self.io, str(self.path))
        with torch.cuda.stream(self.stream):
            for k, spec in enumerate(self.io.inputs):
                buf = self.buffers[spec.name]
                buf.copy_(torch.from_numpy(arr[k][None]).to(buf.dtype), non_blocking=False)
            if not self.context.execute_async_v3(self.stream.cuda_stream):
                raise EngineError(f"{self.path}: execution failed")
        self.stream.synchronize()
        return {s.name: self.buffers[s.name].float().cpu().numpy() for s in self.io.outputs}
