"""Every exported variant scored with the training metrics, timed, and tabled like the paper's
Table 3 (precision, IoU, latency, size).

``evaluate_variants`` runs all backends over the same windows in one pass (the data is read and
rasterised once), with the motion task's own metrics (``MovingIoU``, ``PointMovingIoU``) and the
task's decoding (argmax), and the agreement of each variant's BEV mask with the reference's
(the first backend, FP32 PyTorch). ``measure_latency`` times batch-1 calls, interleaving the
backends round by round so that a busy machine slows all of them alike.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from bevmtl.data.labels import MOVING
from bevmtl.export.runtime import Backend
from bevmtl.tasks.motion import MovingIoU, PointMovingIoU

__all__ = [
    "PAPER_TABLE3",
    "VariantResult",
    "evaluate_variants",
    "format_table",
    "measure_latency",
]

#: LiMoSeg Table 3 on a Jetson AGX Xavier: precision -> (latency ms, size MB).
PAPER_TABLE3: dict[str, tuple[float, float]] = {
    "fp32": (8.0, 35.0),
    "fp16": (3.0, 15.3),
    "int8": (2.0, 8.0),
    "int8_cpu": (2.0, 8.0),
}


@dataclass
class VariantResult:
    """One row of the table.

    Attributes:
        name: row label, e.g. ``"INT8 onnxruntime"``.
        backend / precision: how it ran.
        size_mb: weights on disk (ONNX or plan file; FP32 parameters for PyTorch), 10^6 bytes.
        metrics: ``bev_iou``, ``bev_iou_skip_empty``, ``point_iou``, ``mask_agreement`` (fraction
            of cells whose moving/static decision equals the reference's), ``max_abs_logit_diff``
            against the reference.
        latency_ms: ``(median, p90)`` of one batch-1 call.
        windows: number of windows scored.
    """

    name: str
    backend: str
    precision: str
    size_mb: float
    metrics: dict[str, float] = field(default_factory=dict)
    latency_ms: tuple[float, float] | None = None
    windows: int = 0

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "backend": self.backend,
            "precision": self.precision,
            "size_mb": self.size_mb,
            "metrics": self.metrics,
            "latency_ms": list(self.latency_ms) if self.latency_ms else None,
            "windows": self.windows,
        }


def _moving(logits: np.ndarray) -> torch.Tensor:
    """``(1, 2, H, W)`` logits -> ``(1, H, W)`` bool, the motion task's decision (argmax)."""
    return torch.from_numpy(logits).argmax(dim=1) == MOVING


def evaluate_variants(
    backends: Mapping[str, Backend],
    dataset: Any,
    output: str = "motion_logits",
    limit: int | None = None,
) -> dict[str, dict[str, float]]:
    """Score every backend on the windows of ``dataset`` (samples of ``WindowDataset``).

    Args:
        backends: row name -> backend; the first is the reference for agreement and logit
            difference.
        dataset: samples with ``bev (T, C, H, W)``, ``motion (H, W)`` 0/1/255, ``point_cells``
            and ``point_motion``.
        output: the graph output holding the motion logits ``(1, 2, H, W)``.
        limit: score at most this many windows, evenly spaced (``None``: all).

    Returns:
        row name -> metrics (see ``VariantResult.metrics``) and ``windows``.
    """
    if not backends:
        raise ValueError("evaluate_variants: no backends")
    n = len(dataset)
    picks = range(n) if limit is None or limit >= n else np.linspace(0, n - 1, limit).round()
    metrics = {
        name: {
            "bev_iou": MovingIoU(),
            "bev_iou_skip_empty": MovingIoU(skip_empty_frames=True),
            "point_iou": PointMovingIoU(),
        }
        for name in backends
    }
    agree = dict.fromkeys(backends, 0)
    diff = dict.fromkeys(backends, 0.0)
    cells = count = 0
    ref_name = next(iter(backends))
    for k in picks:
        sample = dataset[int(k)]
        outs = {name: b.run(sample["bev"])[output] for name, b in backends.items()}
        ref = _moving(outs[ref_name])
        cells += ref.numel()
        count += 1
        for name, logits in outs.items():
            moving = _moving(logits)
            agree[name] += int((moving == ref).sum())
            diff[name] = max(diff[name], float(np.abs(logits - outs[ref_name]).max()))
            if "motion" not in sample:
                continue
            m = metrics[name]
            m["bev_iou"].update(moving, sample["motion"][None])
            m["bev_iou_skip_empty"].update(moving, sample["motion"][None])
            m["point_iou"].update(moving, [sample["point_cells"]], [sample["point_motion"]])
    if count == 0:
        raise ValueError("evaluate_variants: the evaluation split has no windows")
    result = {}
    for name in backends:
        row = {k: float(v.compute()) for k, v in metrics[name].items()}
        row["mask_agreement"] = agree[name] / max(cells, 1)
        row["max_abs_logit_diff"] = diff[name]
        row["windows"] = float(count)
        result[name] = row
    return result


def measure_latency(
    backends: Mapping[str, Backend], frames: Any, repeat: int = 20, warmup: int = 3
) -> dict[str, tuple[float, float]]:
    """``(median, p90)`` ms of one ``run(frames)`` per backend, interleaved round by round."""
    if repeat < 1 or warmup < 0:
        raise ValueError(f"need repeat >= 1 and warmup >= 0, got {repeat}, {warmup}")
    for b in backends.values():
        for _ in range(warmup):
            b.run(frames)
    samples: dict[str, list[float]] = {name: [] for name in backends}
    for _ in range(repeat):
        for name, b in backends.items():
            t0 = time.perf_counter()
            b.run(frames)
            samples[name].append((time.perf_counter() - t0) * 1e3)
    return {name: _stats(s) for name, s in samples.items()}


def _stats(samples: Sequence[float]) -> tuple[float, float]:
    ordered = sorted(samples)
    return statistics.median(ordered), ordered[min(len(ordered) - 1, int(0.9 * len(ordered)))]


def format_table(rows: Sequence[VariantResult], title: str = "") -> str:
    """Markdown table: precision, BEV moving IoU (and its change against the first row), mask
    agreement, latency median/p90, size, and the paper's Xavier figures for the precision."""
    head = [
        "| variant | precision | BEV moving IoU | ΔIoU (points) | point IoU | mask agreement | "
        "latency ms (median / p90) | size MB | paper: ms / MB (Xavier) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    base = rows[0].metrics.get("bev_iou") if rows else None
    lines = ([title, ""] if title else []) + head
    for r in rows:
        iou = r.metrics.get("bev_iou")
        delta = "" if iou is None or base is None else f"{100 * (iou - base):+.2f}"
        lat = "-" if r.latency_ms is None else f"{r.latency_ms[0]:.1f} / {r.latency_ms[1]:.1f}"
        paper = PAPER_TABLE3.get(r.precision)
        ref = "-" if paper is None else f"{paper[0]:g} / {paper[1]:g}"
        agree = r.metrics.get("mask_agreement")
        point = r.metrics.get("point_iou")
        lines.append(
            f"| {r.name} | {r.precision.upper()} | {_f(iou)} | {delta} | {_f(point)} | "
            f"{_f(agree, 5)} | {lat} | {r.size_mb:.2f} | {ref} |"
        )
    return "\n".join(lines)


def _f(value: float | None, digits: int = 4) -> str:
    return "-" if value is None else f"{value:.{digits}f}"
