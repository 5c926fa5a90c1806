"""INT8 by explicit quantization: a QDQ ONNX calibrated on training BEV windows.

``quantize_int8`` runs ``onnxruntime.quantization.quantize_static`` in the form TensorRT's
explicit quantization needs (QuantizeLinear/DequantizeLinear pairs, symmetric int8 activations
and weights, zero points 0, weights per output channel) and onnxruntime's CPU provider runs, so
the INT8 model can be scored here. Biases stay float (TensorRT's parser rejects int32
DequantizeLinear inputs; onnxruntime folds the float bias into its int8 kernels itself).

``keep_float`` leaves chosen convolutions unquantized: ``"first"`` the convolutions that see the
raw BEV channels and residuals (no convolution before them), ``"output"`` those whose result
reaches a graph output without another convolution (the classifier). Their share of the compute
is small and they carry the most quantization error (sparse [0, 1] inputs, logits whose sign is
the decision).

``op_types`` chooses which operators get quantizers at all. The TensorRT file quantizes only
``TENSORRT_OP_TYPES`` (convolutions, pooling and the concatenations between them) and calibrates
by percentile by default: with onnxruntime's full set and min-max ranges, the residual layer's
normalisation (``R / (max R + eps)``, an Add and a Div) got one per-tensor int8 scale for
channels whose peaks differ by orders of magnitude, and the five-channel main-job model lost
46 points of BEV moving IoU (0.689 -> 0.229 on half the synthetic validation windows); with
these op types and percentile ranges it keeps 0.690. The CPU file keeps onnxruntime's full set
and min-max ranges (0.689), which its uint8 kernels run fastest.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bevmtl.errors import BEVMTLError
from bevmtl.export.graph import GraphIO
from bevmtl.export.onnx import check_onnx
from bevmtl.fileio import atomic_path

__all__ = [
    "CALIBRATION_METHODS",
    "KEEP_FLOAT",
    "TENSORRT_OP_TYPES",
    "CalibrationError",
    "QuantReport",
    "float_kept_nodes",
    "quantize_int8",
]

KEEP_FLOAT: tuple[str, ...] = ("first", "output")
CALIBRATION_METHODS: tuple[str, ...] = ("minmax", "entropy", "percentile")
_CONV_OPS = ("Conv", "ConvTranspose")
#: Operators the symmetric (TensorRT) INT8 file quantizes; the others run in float between a
#: DequantizeLinear and the next QuantizeLinear.
TENSORRT_OP_TYPES: tuple[str, ...] = (*_CONV_OPS, "MaxPool", "Concat")


class CalibrationError(BEVMTLError):
    """A calibration set that is missing, empty or does not fit the graph's inputs."""


@dataclass(frozen=True)
class QuantReport:
    """What ``quantize_int8`` did.

    Attributes:
        num_windows: calibration windows seen.
        method: calibration method.
        kept_float: names of the convolution nodes left in float.
        quantized: number of convolution nodes quantized to int8.
        activations: ``"int8 symmetric"`` or ``"uint8 asymmetric"``.
    """

    num_windows: int
    method: str
    kept_float: tuple[str, ...]
    quantized: int
    activations: str = "int8 symmetric"
    op_types: tuple[str, ...] | None = None

    def to_dict(self) -> dict[str, object]:
        return {
            "calibration_windows": self.num_windows,
            "method": self.method,
            "kept_float": list(self.kept_float),
            "quantized_convolutions": self.quantized,
            "activations": self.activations,
            "weights": "int8 symmetric",
            "op_types": "onnxruntime default" if self.op_types is None else list(self.op_types),
        }


def float_kept_nodes(model: Any, keep: Sequence[str]) -> list[str]:
    """Names of the convolution nodes of an ONNX ``model`` that ``keep`` selects (see above).

    Args:
        model: an ``onnx.ModelProto``.
        keep: any of ``"first"`` (no convolution upstream) and ``"output"`` (no convolution
            downstream).
    """
    unknown = sorted(set(keep) - set(KEEP_FLOAT))
    if unknown:
        raise ValueError(f"keep_float: unknown {unknown}; choose from {KEEP_FLOAT}")
    nodes = list(model.graph.node)
    producer = {out: n for n in nodes for out in n.output}
    consumers: dict[str, list[Any]] = {}
    for n in nodes:
        for i in n.input:
            consumers.setdefault(i, []).append(n)

    def reaches_conv(start: Any, upstream: bool) -> bool:
        seen: set[int] = set()
        stack = [start]
        while stack:
            node = stack.pop()
            if id(node) in seen:
                continue
            seen.add(id(node))
            if upstream:
                nxt = [producer[i] for i in node.input if i in producer]
            else:
                nxt = [c for o in node.output for c in consumers.get(o, [])]
            for m in nxt:
                if m.op_type in _CONV_OPS:
                    return True
                stack.append(m)
        return False

    picked = []
    for n in nodes:
        if n.op_type != "Conv":
            continue
        if ("first" in keep and not reaches_conv(n, upstream=True)) or (
            "output" in keep and not reaches_conv(n, upstream=False)
        ):
            picked.append(n.name)
    return picked


class _Reader:
    """``onnxruntime.quantization.CalibrationDataReader`` over windows ``(T, C, H, W)``."""

    def __init__(self, first: np.ndarray, rest: Iterator[np.ndarray], io: GraphIO) -> None:
        self._items = _chain(first, rest)
        self._io = io
        self.count = 0

    def get_next(self) -> dict[str, np.ndarray] | None:
        window = next(self._items, None)
        if window is None:
            return None
        window = _check_window(window, self._io, self.count)
        self.count += 1
        return {s.name: window[k][None] for k, s in enumerate(self._io.inputs)}

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:  # quantize_static may iterate
        while (item := self.get_next()) is not None:
            yield item


def _chain(first: np.ndarray, rest: Iterator[np.ndarray]) -> Iterator[np.ndarray]:
    yield first
    yield from rest


def _check_window(window: Any, io: GraphIO, k: int) -> np.ndarray:
    arr = np.ascontiguousarray(window, dtype=np.float32)
    if arr.shape != io.frame_shape:
        raise CalibrationError(
            f"calibration window {k} has shape {arr.shape}; the graph takes (T, C, H, W) = "
            f"{io.frame_shape} (inputs {io.input_names})"
        )
    return arr


def quantize_int8(
    src: str | os.PathLike[str],
    dst: str | os.PathLike[str],
    calibration: Iterable[Any],
    io: GraphIO,
    keep_float: Sequence[str] = KEEP_FLOAT,
    per_channel: bool = True,
    method: str = "minmax",
    symmetric_activations: bool = True,
    op_types: Sequence[str] | None = None,
    source: str = "calibration set",
) -> QuantReport:
    """Write the INT8 QDQ version of the FP32 ONNX ``src`` to ``dst``, atomically.

    Args:
        src: FP32 ONNX of the deployable graph.
        dst: the ``.onnx`` file to write.
        calibration: windows ``(T, C, H, W) float32`` (BEV channels in [0, 1], frame t first),
            e.g. training-split samples' ``bev``; read once, lazily.
        io: the graph's inputs/outputs (``read_io(src)``).
        keep_float: convolutions left in float (see the module docstring); ``()`` for none.
        per_channel: per-output-channel weight scales (per-tensor otherwise).
        method: ``"minmax"``, ``"entropy"`` or ``"percentile"`` activation ranges.
        symmetric_activations: int8 activations with zero point 0 (what TensorRT requires).
            ``False`` writes uint8 activations with a zero point instead, which onnxruntime's
            CPU kernels run faster: every ReLU folds into its quantizer (a symmetric scale keeps
            the ReLU between a DequantizeLinear and a QuantizeLinear). Weights stay symmetric
            int8 either way.
        op_types: the operator types to quantize (e.g. ``TENSORRT_OP_TYPES``); ``None``:
            every type onnxruntime's quantizer knows.
        source: what ``calibration`` is, for error messages (e.g. the split and data root).

    Raises:
        CalibrationError: an empty calibration set, or windows of the wrong shape.
    """
    import onnx
    from onnxruntime.quantization import (
        CalibrationMethod,
        QuantFormat,
        QuantType,
        quant_pre_process,
        quantize_static,
    )

    if method not in CALIBRATION_METHODS:
        raise ValueError(f"calibration method {method!r}: choose from {CALIBRATION_METHODS}")
    items = iter(calibration)
    first = next(items, None)
    if first is None:
        raise CalibrationError(
            f"{source}: no calibration windows; INT8 needs training BEV windows to calibrate on"
        )
    reader = _Reader(first, items, io)
    methods = {
        "minmax": CalibrationMethod.MinMax,
        "entropy": CalibrationMethod.Entropy,
        "percentile": CalibrationMethod.Percentile,
    }
    final = Path(dst)
    with tempfile.TemporaryDirectory(prefix="bevmtl-quant-") as tmp_dir:
        pre = Path(tmp_dir) / "preprocessed.onnx"
        # Shape inference + graph optimisation first, as onnxruntime recommends for QDQ.
        quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
        pre_model = onnx.load(str(pre))
        excluded = float_kept_nodes(pre_model, keep_float)
        convs = [n.name for n in pre_model.graph.node if n.op_type in _CONV_OPS]
        with atomic_path(final, suffix=".onnx") as tmp:
            quantize_static(
                str(pre),
                str(tmp),
                calibration_data_reader=reader,
                quant_format=QuantFormat.QDQ,
                activation_type=QuantType.QInt8 if symmetric_activations else QuantType.QUInt8,
                weight_type=QuantType.QInt8,
                per_channel=per_channel,
                nodes_to_exclude=excluded,
                op_types_to_quantize=None if op_types is None else list(op_types),
                calibrate_method=methods[method],
                extra_options={
                    "ActivationSymmetric": symmetric_activations,
                    "WeightSymmetric": True,
                    "QuantizeBias": not symmetric_activations,
                },
            )
            model = onnx.load(str(tmp))
            model.ir_version = onnx.load(str(src), load_external_data=False).ir_version
            model.producer_name = "bevmtl"
            onnx.save_model(model, str(tmp))
            check_onnx(tmp, name=final)
    acts = "int8 symmetric" if symmetric_activations else "uint8 asymmetric"
    kinds = None if op_types is None else tuple(op_types)
    quantized = len(convs) - len(excluded)
    return QuantReport(reader.count, method, tuple(excluded), quantized, acts, kinds)


def calibration_windows(dataset: Any, limit: int, stride: int | None = None) -> Iterator[Any]:
    """Up to ``limit`` evenly spaced ``bev (T, C, H, W)`` arrays of a dataset of samples.

    Args:
        dataset: indexable samples with a ``"bev"`` tensor (``WindowDataset``).
        limit: most windows to yield (``<= 0`` yields none).
        stride: take every ``stride``-th sample (default: spread ``limit`` over the dataset).
    """
    n = len(dataset)
    if limit <= 0 or n == 0:
        return
    picks: Sequence[int]
    if stride is not None:
        picks = range(0, n, max(1, stride))[:limit]
    else:
        picks = np.unique(np.linspace(0, n - 1, min(limit, n)).round().astype(int)).tolist()
    for k in picks:
        sample = dataset[int(k)]
        yield _as_array(sample["bev"] if isinstance(sample, Mapping) else sample)


def _as_array(x: Any) -> np.ndarray:
    return x.numpy() if hasattr(x, "numpy") else np.asarray(x)
