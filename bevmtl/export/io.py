"""Shape checks of what goes into a deployable graph, shared by every backend.

A window of the wrong grid, channel count or T is an ``InputShapeError`` naming the file and the
input before anything runs, not a crash inside onnxruntime or TensorRT. This module imports only
numpy, torch and the graph's I/O description, so the runtime backends (``runtime``,
``tensorrt``) import it without importing each other.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from bevmtl.errors import BEVMTLError
from bevmtl.export.graph import GraphIO

__all__ = ["InputShapeError", "check_feed", "check_frames"]


class InputShapeError(BEVMTLError):
    """A window or graph input whose shape does not match the exported graph."""


def check_frames(frames: Any, io: GraphIO, source: str) -> np.ndarray:
    """``frames`` as a ``(T, C, H, W)`` float32 array, or an ``InputShapeError``.

    Accepts ``(T, C, H, W)`` or ``(1, T, C, H, W)`` (numpy or torch).
    """
    arr = frames.detach().cpu().numpy() if isinstance(frames, torch.Tensor) else frames
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    want = io.frame_shape
    if arr.ndim == 5 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.shape != want:
        names = ", ".join(f"{s.name} {tuple(s.shape)}" for s in io.inputs)
        raise InputShapeError(
            f"{source}: window of shape {tuple(np.shape(frames))} does not fit the graph: it takes "
            f"(T, C, H, W) = {want}, i.e. inputs {names}"
        )
    return arr


def check_feed(name: str, value: np.ndarray, io: GraphIO, source: str) -> None:
    """An ``InputShapeError`` unless ``value`` fits the graph input ``name``."""
    specs = {s.name: s for s in io.inputs}
    if name not in specs:
        raise InputShapeError(f"{source}: no input named {name!r} (inputs {list(specs)})")
    if tuple(value.shape) != specs[name].shape:
        raise InputShapeError(
            f"{source}: input {name!r} expects shape {specs[name].shape}, got {tuple(value.shape)}"
        )
