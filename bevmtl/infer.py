"""Streaming motion segmentation: one raw scan and its pose at a time.

``StreamingSegmenter.step(points, pose)`` keeps the past T-1 scans, builds the window
``[t, t-1, ...]`` exactly as the data pipeline does (``Window`` + ``BEVEncoder.encode_window``:
past scans compensated into frame t, padded with the earliest scan at the start of a stream, the
same rasteriser and normalisation as training), runs the network on PyTorch, onnxruntime or
TensorRT, and decodes with the motion task's rule (argmax) and ``points_from_cells``: per-point
moving flags (points outside the grid, or non-finite, static) and the BEV mask of frame t.

    seg = StreamingSegmenter.from_export("outputs/export", precision="int8_cpu", threads=2)
    for points, pose in scans:          # (N, 4) x, y, z [m], remission; (4, 4) LiDAR pose
        result = seg.step(points, pose)
        result.moving                   # (N,) bool
        result.mask                     # (H, W) bool, rows along x, columns along y
"""

from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from bevmtl.data.bev import BEVEncoder
from bevmtl.data.labels import MOVING
from bevmtl.data.semantickitti import Frame, Window
from bevmtl.export.graph import output_name
from bevmtl.export.runtime import Backend, TorchBackend, open_backend
from bevmtl.tasks.motion import points_from_cells

__all__ = ["StreamResult", "StreamingSegmenter"]


@dataclass(frozen=True)
class StreamResult:
    """The segmentation of one scan.

    Attributes:
        moving: ``(N,) bool`` per input point (static outside the grid or where non-finite).
        mask: ``(H, W) bool`` moving cells of frame t (rows along x, columns along y).
        cells: ``(N,) int64`` flat cell index of each point, ``-1`` outside the grid.
        logits: ``(2, H, W) float32`` raw motion logits of frame t.
        padded: ``(T,) bool`` which past frames repeat the earliest scan (stream start).
        timings_ms: ``preprocess``, ``model`` and ``decode`` wall times.
    """

    moving: npt.NDArray[np.bool_]
    mask: npt.NDArray[np.bool_]
    cells: npt.NDArray[np.int64]
    logits: npt.NDArray[np.float32]
    padded: tuple[bool, ...]
    timings_ms: dict[str, float] = field(default_factory=dict)


class StreamingSegmenter:
    """Per-scan motion segmentation with a rolling buffer of the past ``T - 1`` scans.

    Args:
        backend: runs the graph on ``(T, C, H, W)`` windows (``bevmtl.export.runtime``).
        encoder: the training rasteriser (grid, channels, normalisation).
        num_frames: ``T``.
        compensate: map past scans into frame t with the poses (as in training).
        task: the motion task's name (its output is ``<task>_logits``).
    """

    def __init__(
        self,
        backend: Backend,
        encoder: BEVEncoder,
        num_frames: int,
        compensate: bool = True,
        task: str = "motion",
    ) -> None:
        if num_frames < 1:
            raise ValueError(f"num_frames must be >= 1, got {num_frames}")
        want = (num_frames, encoder.num_channels, *encoder.grid.shape)
        if backend.io.frame_shape != want:
            raise ValueError(
                f"backend takes windows {backend.io.frame_shape}, the encoder and T give {want}"
            )
        self.output = output_name(task, "logits")
        if self.output not in backend.io.output_names:
            raise ValueError(f"backend has no output {self.output!r} ({backend.io.output_names})")
        self.backend = backend
        self.encoder = encoder
        self.num_frames = num_frames
        self.compensate = compensate
        self._past: deque[tuple[Frame, npt.NDArray[np.float64]]] = deque(maxlen=num_frames - 1)
        self._buffer = np.zeros(want, dtype=np.float32)

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_export(
        cls,
        export_dir: str | os.PathLike[str],
        backend: str = "onnxruntime",
        precision: str = "fp32",
        threads: int | None = None,
        device: str = "cuda",
    ) -> StreamingSegmenter:
        """A segmenter for an export folder: preprocessing from its ``manifest.json``, the
        network from its ``precision`` variant on ``backend`` (``onnxruntime`` or
        ``tensorrt``)."""
        from bevmtl.export.manifest import encoder_from_manifest, read_manifest

        manifest = read_manifest(export_dir)
        runner = open_backend(export_dir, backend, precision, threads=threads, device=device)
        return cls(runner, encoder_from_manifest(manifest), int(manifest["num_frames"]))

    @classmethod
    def from_checkpoint(
        cls,
        ckpt_path: str | os.PathLike[str],
        device: str = "cpu",
        threads: int | None = None,
        half: bool = False,
        trusted_targets: Sequence[str] = (),
    ) -> StreamingSegmenter:
        """A PyTorch segmenter from a bevmtl checkpoint; grid, channels, label rule and T come
        from the config stored in it. Only allow-listed targets are built (``bevmtl.checkpoint``;
        ``trusted_targets`` adds the caller's); raises ``CheckpointError`` for a foreign,
        untrusted or broken file."""
        from pathlib import Path

        from bevmtl.checkpoint import grid_from_config, load_model, require_model_type
        from bevmtl.models.multitask import MultiTaskModel

        where = f"ckpt_path={ckpt_path}"
        model, cfg = load_model(Path(ckpt_path), trusted=trusted_targets)
        require_model_type(model, MultiTaskModel, where)
        data = cfg.get("data", {})
        grid = grid_from_config(cfg, where)
        kwargs = {k: data[k] for k in ("channels", "label_rule") if k in data}
        encoder = BEVEncoder(grid=grid, **kwargs)
        t = int(data.get("num_frames", 3))
        shape = (t, encoder.num_channels, *grid.shape)
        runner = TorchBackend.from_model(model, shape, device=device, threads=threads, half=half)
        return cls(runner, encoder, t)

    # ------------------------------------------------------------------ streaming

    def reset(self) -> None:
        """Forget the past scans (a new sequence starts)."""
        self._past.clear()

    @property
    def history(self) -> int:
        """How many past scans are buffered (at most ``T - 1``)."""
        return len(self._past)

    def window(self, points: Any, pose: Any) -> tuple[Window, npt.NDArray[np.bool_]]:
        """The window ending at this scan (past scans from the buffer, padded at the start),
        and which input points are finite. Does not advance the stream."""
        pts = np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] < 4:
            raise ValueError(f"points must be (N, 4) x, y, z, remission; got {pts.shape}")
        tf = np.asarray(pose, dtype=np.float64)
        if tf.shape != (4, 4) or not np.isfinite(tf).all():
            raise ValueError(f"pose must be a finite (4, 4) LiDAR pose, got shape {tf.shape}")
        finite = np.isfinite(pts[:, :4]).all(axis=1)
        kept = pts[:, :4] if finite.all() else pts[finite, :4]
        current = Frame(np.ascontiguousarray(kept, dtype=np.float32), None, None)
        past = list(reversed(self._past))  # newest first
        frames, poses = [current], [tf]
        padded = [False]
        for k in range(1, self.num_frames):
            if k <= len(past):
                frame, p = past[k - 1]
                frames.append(frame)
                poses.append(p)
                padded.append(False)
            else:  # repeat the earliest scan, as load_window does at a sequence start
                frame, p = past[-1] if past else (current, tf)
                frames.append(frame)
                poses.append(p)
                padded.append(True)
        ids = tuple(range(len(frames)))
        window = Window("stream", ids, tuple(frames), np.stack(poses), tuple(padded))
        return window, finite

    def step(self, points: Any, pose: Any) -> StreamResult:
        """Segment one scan.

        Args:
            points: ``(N, 4)`` x, y, z [m] in this scan's LiDAR frame, remission in [0, 1].
            pose: ``(4, 4)`` LiDAR pose of the scan in a fixed world frame (metres), e.g.
                ``SemanticKITTISequence.poses[i]``.
        """
        t0 = time.perf_counter()
        window, finite = self.window(points, pose)
        enc = self.encoder.encode_window(window, compensate=self.compensate, out=self._buffer)
        t1 = time.perf_counter()
        logits = self.backend.run(enc.bev)[self.output]
        t2 = time.perf_counter()
        threads = torch.get_num_threads()
        try:  # a few hundred thousand elements: a thread pool only adds wake-up latency
            torch.set_num_threads(1)
            mask = (torch.from_numpy(logits).argmax(dim=1) == MOVING)[0]
            moving_in = points_from_cells(mask, torch.from_numpy(enc.cells)).numpy()
        finally:
            torch.set_num_threads(threads)
        if finite.all():
            moving, cells = moving_in, enc.cells
        else:
            moving = np.zeros(len(finite), dtype=bool)
            moving[finite] = moving_in
            cells = np.full(len(finite), -1, dtype=np.int64)
            cells[finite] = enc.cells
        self._past.append((window.frames[0], window.poses[0]))
        t3 = time.perf_counter()
        return StreamResult(
            moving=moving,
            mask=mask.numpy(),
            cells=cells,
            logits=logits[0],
            padded=window.padded,
            timings_ms={
                "preprocess": (t1 - t0) * 1e3,
                "model": (t2 - t1) * 1e3,
                "decode": (t3 - t2) * 1e3,
            },
        )
