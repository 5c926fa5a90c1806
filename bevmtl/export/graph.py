"""The deployable graph: what goes into the ONNX file, and the names of its inputs and outputs.

Only the network is exported (DESIGN.md §3): rasterisation, the temporal buffer of past scans,
ego-motion compensation and decoding stay outside, in the functions training uses. The graph
takes the T BEV frames as explicit inputs, one tensor each, current frame first:

    bev_t0 (1, C, H, W)   frame t (current)
    bev_t1 (1, C, H, W)   frame t-1, motion-compensated into frame t
    ...
    bev_t{T-1}            frame t-T+1

and returns every task's raw maps, named ``<task>_<key>`` (``motion_logits (1, 2, H, W)``), in
the model's task order. Shapes are static (batch 1, the training grid).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from bevmtl.models.multitask import MultiTaskModel

__all__ = ["DeployableGraph", "GraphIO", "TensorSpec", "input_names", "output_name"]


def input_names(num_frames: int) -> list[str]:
    """Input names of a ``num_frames``-frame graph: ``["bev_t0", "bev_t1", ...]`` (t0 current)."""
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    return [f"bev_t{k}" for k in range(num_frames)]


def output_name(task: str, key: str) -> str:
    """Graph output name of a task's raw map, e.g. ``("motion", "logits") -> "motion_logits"``."""
    return f"{task}_{key}"


@dataclass(frozen=True)
class TensorSpec:
    """Name, static shape and element type of one graph input or output.

    Attributes:
        name: tensor name in the graph.
        shape: static shape, e.g. ``(1, C, H, W)``.
        dtype: ``"float32"`` or ``"float16"``.
        task / key: for outputs, the task and the key of its raw output dict.
    """

    name: str
    shape: tuple[int, ...]
    dtype: str = "float32"
    task: str | None = None
    key: str | None = None


@dataclass(frozen=True)
class GraphIO:
    """Inputs and outputs of a deployable graph (see the module docstring)."""

    inputs: tuple[TensorSpec, ...]
    outputs: tuple[TensorSpec, ...]

    @property
    def input_names(self) -> list[str]:
        return [s.name for s in self.inputs]

    @property
    def output_names(self) -> list[str]:
        return [s.name for s in self.outputs]

    @property
    def frame_shape(self) -> tuple[int, ...]:
        """``(T, C, H, W)``: the frame stack one call consumes."""
        first = self.inputs[0].shape
        return (len(self.inputs), *first[1:])


class DeployableGraph(nn.Module):
    """``MultiTaskModel`` with the T frames as separate inputs and a flat tuple of outputs.

    ``forward(bev_t0, ..., bev_t{T-1})``, each ``(1, C, H, W)`` float32 (BEV cells, channels in
    [0, 1]), returns the tuple of raw maps named by ``io.outputs`` (``motion_logits (1, 2, H,
    W)``). The stacking to ``(1, T, C, H, W)`` happens inside, so the exported graph is the same
    network training ran.

    Args:
        model: the multi-task model (put in eval mode here).
        frame_shape: ``(T, C, H, W)`` of one window.
    """

    def __init__(self, model: MultiTaskModel, frame_shape: Sequence[int]) -> None:
        super().__init__()
        if not isinstance(model, MultiTaskModel):
            raise TypeError(f"expected a bevmtl MultiTaskModel, got {type(model).__name__}")
        t, c, h, w = (int(v) for v in frame_shape)
        self.model = model.eval()
        self.num_frames = t
        with torch.no_grad():
            raw = model({"bev": torch.zeros(1, t, c, h, w)})
        self.keys: list[tuple[str, str]] = [(name, key) for name, out in raw.items() for key in out]
        specs = [
            TensorSpec(output_name(name, key), tuple(raw[name][key].shape), task=name, key=key)
            for name, key in self.keys
        ]
        self.io = GraphIO(
            inputs=tuple(TensorSpec(n, (1, c, h, w)) for n in input_names(t)),
            outputs=tuple(specs),
        )
        self.eval()  # torch.onnx.export restores the wrapper's mode onto the whole model

    def forward(self, *frames: Tensor) -> tuple[Tensor, ...]:
        if len(frames) != self.num_frames:
            raise ValueError(f"expected {self.num_frames} frames, got {len(frames)}")
        out = self.model({"bev": torch.stack(frames, dim=1)})
        return tuple(out[name][key] for name, key in self.keys)

    def example_inputs(self) -> tuple[Tensor, ...]:
        """Random ``(1, C, H, W)`` frames in [0, 1] of the graph's shape (for tracing)."""
        gen = torch.Generator().manual_seed(0)
        return tuple(torch.rand(s.shape, generator=gen) for s in self.io.inputs)
