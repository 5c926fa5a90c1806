"""Every exported variant scored with its tasks' own metrics, timed, and tabled like the paper's
Table 3 (precision, task figures, latency, size).

``evaluate_variants`` runs all backends over the same windows in one pass (each window is read
and rasterised once). A backend's flat outputs ``<task>_<key>`` are regrouped into each task's
raw output dict (``group_outputs``), and every task scores them through the Task contract
(``tasks/base.py``): the window collated into a batch of 1, ``task.build_targets(batch)``,
``task.update`` into a fresh ``task.metric_set()`` per task and backend, then
``task.summarize``; so the figures are the ones training logs as ``val/<task>/<name>``. The
agreement of each variant with the reference (the first backend, FP32 PyTorch) is per task too:
the fraction of equal elements of the boolean and integer tensors of ``task.decode`` (for
motion segmentation the moving mask; for detection the class and above-threshold flag of each
top-K peak) and the max abs difference of the task's raw outputs. ``measure_latency`` times
batch-1 calls, interleaving the backends round by round so that a busy machine slows all of
them alike.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from bevmtl.export.graph import GraphIO
from bevmtl.export.runtime import Backend

if TYPE_CHECKING:
    from bevmtl.models.multitask import MultiTaskModel
    from bevmtl.tasks.base import Task

__all__ = [
    "AGREEMENT",
    "MAX_ABS_DIFF",
    "PAPER_TABLE3",
    "VariantResult",
    "decode_agreement",
    "evaluate_variants",
    "format_table",
    "group_outputs",
    "max_abs_diff",
    "measure_latency",
]

#: LiMoSeg Table 3 on a Jetson AGX Xavier: precision -> (latency ms, size MB).
PAPER_TABLE3: dict[str, tuple[float, float]] = {
    "fp32": (8.0, 35.0),
    "fp16": (3.0, 15.3),
    "int8": (2.0, 8.0),
    "int8_cpu": (2.0, 8.0),
}

#: Per-task figures of agreement with the reference: ``<task>/agreement``,
#: ``<task>/max_abs_diff``.
AGREEMENT = "agreement"
MAX_ABS_DIFF = "max_abs_diff"


@dataclass
class VariantResult:
    """One row of the table.

    Attributes:
        name: row label, e.g. ``"INT8 onnxruntime"``.
        backend / precision: how it ran.
        size_mb: weights on disk (ONNX or plan file; FP32 parameters for PyTorch), 10^6 bytes.
        metrics: per task ``<task>/<name>`` of ``Task.summarize`` (e.g. ``motion/bev_iou``,
            ``detection/map_2.0m``; absent for a task without labelled windows),
            ``<task>/agreement`` (fraction of equal boolean/integer ``decode`` elements against
            the reference; absent where ``decode`` has none), ``<task>/max_abs_diff`` (of its
            raw outputs against the reference), and ``windows``.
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


def group_outputs(flat: Mapping[str, np.ndarray], io: GraphIO) -> dict[str, dict[str, Tensor]]:
    """Each task's raw output dict from a backend's flat outputs.

    Args:
        flat: output name -> ``(1, ...)`` array, as ``Backend.run`` returns it.
        io: the graph's I/O; each output spec names its ``task`` and ``key``.

    Returns:
        ``{task: {key: (1, ...) tensor}}`` in the graph's output order.

    Raises:
        KeyError: an output of ``io`` missing from ``flat``.
        ValueError: an output spec without a task or key.
    """
    out: dict[str, dict[str, Tensor]] = {}
    for spec in io.outputs:
        if spec.task is None or spec.key is None:
            raise ValueError(f"graph output {spec.name!r} names no task and key")
        if spec.name not in flat:
            raise KeyError(f"the backend returned no output {spec.name!r} (got {sorted(flat)})")
        out.setdefault(spec.task, {})[spec.key] = torch.from_numpy(np.asarray(flat[spec.name]))
    return out


def _discrete(value: Tensor) -> bool:
    return value.dtype == torch.bool or not (value.is_floating_point() or value.is_complex())


def decode_agreement(
    decoded: Mapping[str, Tensor], reference: Mapping[str, Tensor]
) -> tuple[int, int]:
    """``(equal, total)`` elements over the boolean and integer tensors of two ``decode``
    outputs of one task (float tensors, such as scores or boxes, are not counted)."""
    equal = total = 0
    for key, ref in reference.items():
        if not _discrete(ref) or key not in decoded:
            continue
        got = decoded[key]
        total += ref.numel()
        if got.shape == ref.shape:
            equal += int((got == ref).sum())
    return equal, total


def max_abs_diff(a: np.ndarray | Tensor, b: np.ndarray | Tensor) -> float:
    """Max abs difference of two arrays; ``inf`` for differing shapes or a NaN anywhere (a NaN
    would otherwise compare as no difference at all)."""
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if x.shape != y.shape:
        return float("inf")
    if x.size == 0:
        return 0.0
    d = np.abs(x - y)
    return float("inf") if np.isnan(d).any() else float(d.max())


def _tasks(model: MultiTaskModel) -> dict[str, Task]:
    return dict(model.named_tasks())


def _scalars(task: str, values: Mapping[str, Tensor]) -> dict[str, float]:
    """``{"<task>/<name>": float}``; a vector-valued figure becomes ``<name>_<i>`` entries."""
    out: dict[str, float] = {}
    for name, value in values.items():
        v = torch.as_tensor(value).detach().cpu().double().reshape(-1)
        if v.numel() == 1:
            out[f"{task}/{name}"] = float(v[0])
        else:
            out.update({f"{task}/{name}_{i}": float(x) for i, x in enumerate(v)})
    return out


def evaluate_variants(
    backends: Mapping[str, Backend],
    dataset: Any,
    model: MultiTaskModel,
    limit: int | None = None,
    collate: Callable[[Sequence[Mapping[str, Any]]], Mapping[str, Any]] | None = None,
    io: GraphIO | None = None,
) -> dict[str, dict[str, float]]:
    """Score every backend on the windows of ``dataset`` with the tasks of ``model``.

    Args:
        backends: row name -> backend; the first is the reference for agreement and
            difference.
        dataset: samples of ``WindowDataset`` (``bev (T, C, H, W)`` and whatever labels the
            tasks read; a task whose labels a sample lacks scores nothing on it).
        model: the exported ``MultiTaskModel``: its tasks build the targets, score, decode (its
            weights are not used).
        limit: score at most this many windows, evenly spaced (``None``: all).
        collate: samples -> batch (default ``collate_windows``; pass the data module's
            ``WindowCollate(datamodule.fields)`` for tasks that ask for sample fields).
        io: the graph's I/O, whose output specs name each output's task and key (default:
            the reference backend's).

    Returns:
        row name -> metrics (see ``VariantResult.metrics``) and ``windows``.
    """
    if not backends:
        raise ValueError("evaluate_variants: no backends")
    if collate is None:
        from bevmtl.data.datamodule import collate_windows

        collate = collate_windows
    tasks = _tasks(model)
    ref_name = next(iter(backends))
    graph_io = io or backends[ref_name].io
    n = len(dataset)
    picks = range(n) if limit is None or limit >= n else np.linspace(0, n - 1, limit).round()
    metrics = {name: {t: task.metric_set() for t, task in tasks.items()} for name in backends}
    updated = dict.fromkeys(tasks, 0)
    equal = {name: dict.fromkeys(tasks, 0) for name in backends}
    total = {name: dict.fromkeys(tasks, 0) for name in backends}
    diff = {name: dict.fromkeys(tasks, 0.0) for name in backends}
    count = 0
    with torch.no_grad():
        for k in picks:
            sample = dataset[int(k)]
            batch = collate([sample])
            targets = {t: task.build_targets(batch) for t, task in tasks.items()}
            flat = {name: b.run(sample["bev"]) for name, b in backends.items()}
            outs = {name: group_outputs(f, graph_io) for name, f in flat.items()}
            ref = {t: task.decode(outs[ref_name][t]) for t, task in tasks.items()}
            count += 1
            for t in tasks:
                updated[t] += targets[t] is not None
            for name, out in outs.items():
                for t, task in tasks.items():
                    decoded = ref[t] if name == ref_name else task.decode(out[t])
                    e, m = decode_agreement(decoded, ref[t])
                    equal[name][t] += e
                    total[name][t] += m
                    for key, value in out[t].items():
                        d = max_abs_diff(value, outs[ref_name][t][key])
                        diff[name][t] = max(diff[name][t], d)
                    target = targets[t]
                    if target is not None:
                        task.update(metrics[name][t], out[t], target)
    if count == 0:
        raise ValueError("evaluate_variants: the evaluation split has no windows")
    result = {}
    for name in backends:
        row: dict[str, float] = {}
        for t, task in tasks.items():
            if updated[t]:
                row.update(_scalars(t, task.summarize(metrics[name][t])))
            if total[name][t]:
                row[f"{t}/{AGREEMENT}"] = equal[name][t] / total[name][t]
            row[f"{t}/{MAX_ABS_DIFF}"] = diff[name][t]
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


def _columns(rows: Sequence[VariantResult]) -> list[tuple[str, list[str]]]:
    """``[(task, [metric keys])]`` in first-seen order over the rows (agreement and difference
    excluded)."""
    tasks: dict[str, list[str]] = {}
    for r in rows:
        for key in r.metrics:
            if "/" not in key:
                continue
            task, name = key.split("/", 1)
            keys = tasks.setdefault(task, [])
            if name not in (AGREEMENT, MAX_ABS_DIFF) and key not in keys:
                keys.append(key)
    return list(tasks.items())


def format_table(rows: Sequence[VariantResult], title: str = "") -> str:
    """Markdown table: per row the precision; per task every ``<task>/<metric>``, the change of
    its first metric against the first row (in points, i.e. x100), and its agreement with the
    reference; then latency median/p90, size, and the paper's Xavier figures for the
    precision."""
    columns = _columns(rows)
    head = ["variant", "precision"]
    for task, keys in columns:
        for j, key in enumerate(keys):
            head.append(key)
            if j == 0:
                head.append(f"Δ {key} (points)")
        head.append(f"{task}/{AGREEMENT}")
    head += ["latency ms (median / p90)", "size MB", "paper: ms / MB (Xavier)"]
    lines = [*([title, ""] if title else []), _line(head), _line(["---"] * len(head))]
    base = rows[0].metrics if rows else {}
    for r in rows:
        cells = [r.name, r.precision.upper()]
        for task, keys in columns:
            for j, key in enumerate(keys):
                value = r.metrics.get(key)
                cells.append(_f(value))
                if j == 0:
                    ref = base.get(key)
                    delta = "" if value is None or ref is None else f"{100 * (value - ref):+.2f}"
                    cells.append(delta)
            cells.append(_f(r.metrics.get(f"{task}/{AGREEMENT}"), 5))
        lat = "-" if r.latency_ms is None else f"{r.latency_ms[0]:.1f} / {r.latency_ms[1]:.1f}"
        paper = PAPER_TABLE3.get(r.precision)
        cells += [lat, f"{r.size_mb:.2f}", "-" if paper is None else f"{paper[0]:g} / {paper[1]:g}"]
        lines.append(_line(cells))
    return "\n".join(lines)


def _line(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _f(value: float | None, digits: int = 4) -> str:
    return "-" if value is None else f"{value:.{digits}f}"
