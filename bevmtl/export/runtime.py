"""Backends that run the deployable graph on one window: PyTorch, ONNX Runtime, TensorRT.

Every backend has the same call: ``backend.run(frames)`` with ``frames (T, C, H, W) float32``
(BEV channels in [0, 1], frame t first, past frames compensated into frame t) returns
``{output name: (1, K, H, W) float32}``, every task's raw maps named ``<task>_<key>``
(``bevmtl.export.graph``). Inputs are checked against the graph's static shapes before anything
runs (``bevmtl.export.io``), so a window of the wrong grid, channel count or T is an
``InputShapeError`` naming the file and the input, not a runtime crash.

Importing this module loads torch, numpy and the graph description only; onnxruntime is
imported by ``OrtBackend`` and TensorRT by ``open_backend(..., "tensorrt")`` when used.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from bevmtl.export.graph import DeployableGraph, GraphIO
from bevmtl.export.io import InputShapeError, check_feed, check_frames
from bevmtl.export.onnx import read_io, with_owners

__all__ = [
    "BACKENDS",
    "Backend",
    "InputShapeError",
    "OrtBackend",
    "TorchBackend",
    "check_frames",
    "open_backend",
]

BACKENDS: tuple[str, ...] = ("torch", "onnxruntime", "tensorrt")


class Backend(Protocol):
    """What every backend offers (see the module docstring)."""

    name: str
    precision: str
    io: GraphIO

    def run(self, frames: Any) -> dict[str, np.ndarray]: ...


class TorchBackend:
    """The PyTorch model behind the deployable graph.

    Args:
        graph: the deployable graph (or build one with ``TorchBackend.from_model``).
        device: ``"cpu"`` or a CUDA device.
        half: run in float16 (CUDA only; the inputs are cast).
        threads: ``torch.set_num_threads`` for each call on CPU (``None``: unchanged).
    """

    name = "torch"

    def __init__(
        self,
        graph: DeployableGraph,
        device: str = "cpu",
        half: bool = False,
        threads: int | None = None,
    ) -> None:
        if half and not str(device).startswith("cuda"):
            raise ValueError("TorchBackend: half=True needs a CUDA device")
        self.graph = graph.to(device)
        if half:
            self.graph = self.graph.half()
        self.device = torch.device(device)
        self.dtype = torch.float16 if half else torch.float32
        self.precision = "fp16" if half else "fp32"
        self.threads = threads
        self.io = graph.io

    @classmethod
    def from_model(cls, model: Any, frame_shape: Any, **kwargs: Any) -> TorchBackend:
        """Wrap a ``MultiTaskModel`` for windows of ``frame_shape (T, C, H, W)``."""
        return cls(DeployableGraph(model, frame_shape), **kwargs)

    def run(self, frames: Any) -> dict[str, np.ndarray]:
        """``frames (T, C, H, W)`` -> ``{output: (1, K, H, W) float32}``."""
        arr = check_frames(frames, self.io, "torch model")
        x = torch.from_numpy(arr).to(self.device, self.dtype)
        old = torch.get_num_threads()
        try:
            if self.threads is not None:
                torch.set_num_threads(self.threads)
            with torch.inference_mode():
                outs = self.graph(*x[:, None].unbind(0))
        finally:
            torch.set_num_threads(old)
        return {s.name: o.float().cpu().numpy() for s, o in zip(self.io.outputs, outs, strict=True)}


class OrtBackend:
    """An ONNX file on onnxruntime (CPU provider by default).

    Args:
        path: the ``.onnx`` file.
        expected: the graph I/O the caller expects (e.g. from the manifest); the file's inputs
            must match it, else ``InputShapeError``.
        threads: intra-op threads (``None``: onnxruntime's default).
        precision: label for reports (``fp32``, ``int8``, ...).
        providers: onnxruntime execution providers.
    """

    name = "onnxruntime"

    def __init__(
        self,
        path: str | os.PathLike[str],
        expected: GraphIO | None = None,
        threads: int | None = None,
        precision: str = "fp32",
        providers: tuple[str, ...] = ("CPUExecutionProvider",),
    ) -> None:
        import onnxruntime as ort

        self.path = Path(path)
        self.io = read_io(self.path)
        self.precision = precision
        if expected is not None:
            got = [(s.name, s.shape) for s in self.io.inputs]
            want = [(s.name, s.shape) for s in expected.inputs]
            if got != want:
                raise InputShapeError(
                    f"{self.path}: graph inputs {got} differ from the expected {want} "
                    "(an ONNX file of another grid, channel count or T?)"
                )
            self.io = with_owners(self.io, expected)
        opts = ort.SessionOptions()
        opts.log_severity_level = 3
        if threads is not None:
            opts.intra_op_num_threads = int(threads)
            opts.inter_op_num_threads = 1
        # No spin-waiting between calls: idle threads of one session (or of the other variants
        # a benchmark keeps open) would otherwise steal the cores that preprocessing and the
        # next call need; on 2 cores that made 2-thread INT8 slower than 1 thread.
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.session = ort.InferenceSession(str(self.path), opts, providers=list(providers))

    def run(self, frames: Any) -> dict[str, np.ndarray]:
        """``frames (T, C, H, W)`` -> ``{output: (1, K, H, W) float32}``."""
        arr = check_frames(frames, self.io, str(self.path))
        return self.run_feeds({s.name: arr[k][None] for k, s in enumerate(self.io.inputs)})

    def run_feeds(self, feeds: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Run with named inputs ``{"bev_t0": (1, C, H, W), ...}``, each checked first."""
        for name, value in feeds.items():
            check_feed(name, np.asarray(value), self.io, str(self.path))
        missing = [n for n in self.io.input_names if n not in feeds]
        if missing:
            raise InputShapeError(f"{self.path}: missing inputs {missing}")
        outs = self.session.run(self.io.output_names, dict(feeds))
        return {
            n: np.asarray(o, dtype=np.float32)
            for n, o in zip(self.io.output_names, outs, strict=True)
        }


def open_backend(
    export_dir: str | os.PathLike[str],
    backend: str = "onnxruntime",
    precision: str = "fp32",
    threads: int | None = None,
    device: str = "cuda",
) -> Backend:
    """A backend for one variant of an export folder (the one ``manifest.json`` describes).

    Args:
        export_dir: the folder ``bevmtl-export`` wrote.
        backend: ``"onnxruntime"`` (the ``.onnx`` of ``precision``) or ``"tensorrt"`` (its
            ``.plan``); the PyTorch model comes from a checkpoint instead
            (``bevmtl.infer.StreamingSegmenter.from_checkpoint``).
        precision: a variant listed in the manifest (``fp32``, ``fp16``, ``int8``, ``int8_cpu``).
        threads: onnxruntime intra-op threads.
        device: CUDA device for TensorRT.

    Raises:
        ManifestError: no manifest, an unfinished export (``check_complete``), no such
            variant, or a variant file that is missing or differs in size or sha256 from the
            manifest's record (``verified_file``).
    """
    from bevmtl.export.manifest import (
        ManifestError,
        io_from_manifest,
        read_manifest,
        verified_file,
    )

    manifest = read_manifest(export_dir)
    variants = manifest["variants"]
    if precision not in variants:
        raise ManifestError(
            f"{manifest['_path']}: no {precision!r} variant (has {sorted(variants)})"
        )
    variant = variants[precision]
    expected = io_from_manifest(manifest)
    if backend == "onnxruntime":
        onnx_file = verified_file(manifest, precision, "file")  # there, whole, the same bytes
        return OrtBackend(onnx_file, expected, threads=threads, precision=precision)
    if backend == "tensorrt":
        from bevmtl.export.tensorrt import TensorRTBackend

        plan = variant.get("engine")
        if not plan:
            raise ManifestError(
                f"{manifest['_path']}: the {precision} variant has no TensorRT engine; build it "
                "on the device with build_engine.sh and pass the .plan to TensorRTBackend"
            )
        plan_file = verified_file(manifest, precision, "engine")
        return TensorRTBackend(plan_file, expected, precision=precision, device=device)
    raise ValueError(f"backend={backend!r}: choose onnxruntime or tensorrt for an export folder")
