"""Evaluation report: per-frame BEV confusion counts, IoU tables and plots (headless, Agg).

``bevmtl-eval`` collects one ``FrameStats`` per labelled window with ``FrameStatsAccumulator``
and hands them to ``write_report``, which writes into one folder (``<output_dir>/plots``):

* ``iou_per_sequence.png``: moving IoU of each sequence (bars) and of the whole split (line);
* ``iou_per_frame.png``: moving IoU over frame index, one line per sequence;
* ``confusion_matrix.png``: the split's 2x2 ``[gt, pred]`` static/moving counts;
* ``per_frame.csv``: ``sequence,frame,tp,fp,fn,tn,iou``.

Counts are over labelled BEV cells (label != 255) of frame t, so summing them over all frames
gives exactly the confusion matrix of ``MovingIoU`` (``val/motion/bev_iou``).

IoU rule, everywhere in this module: ``TP / (TP + FP + FN)``, and **NaN** when
``TP + FP + FN == 0`` (no moving cell in truth nor prediction). NaN entries are kept, never
omitted: a sequence's bar reads "n/a", a frame is a gap in its line, the CSV says ``nan``.
(``MovingIoU`` itself returns 0 for that case; it only arises for a split without any moving
cell.)

Every file is written atomically (``bevmtl.fileio.atomic_path``). Figures are built on a bare
``matplotlib.figure.Figure`` with an Agg canvas: no pyplot state, no display needed.
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import torch

from bevmtl.data.labels import IGNORE, MOVING, STATIC
from bevmtl.fileio import atomic_path, atomic_write_text

if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = [
    "REPORT_FILES",
    "FrameStats",
    "FrameStatsAccumulator",
    "confusion_matrix",
    "dataset_iou",
    "frame_counts",
    "per_frame_iou",
    "per_sequence_iou",
    "plot_confusion_matrix",
    "plot_iou_per_frame",
    "plot_iou_per_sequence",
    "write_report",
]

#: File names ``write_report`` writes, in the order it returns them.
REPORT_FILES: tuple[str, ...] = (
    "iou_per_sequence.png",
    "iou_per_frame.png",
    "confusion_matrix.png",
    "per_frame.csv",
)

CLASS_NAMES: tuple[str, str] = ("static", "moving")

# Frames with more points than this are drawn as plain lines (markers would blur together).
_MARKER_LIMIT = 150


def _iou(tp: int, fp: int, fn: int) -> float:
    denom = tp + fp + fn
    return tp / denom if denom > 0 else math.nan


@dataclass(frozen=True)
class FrameStats:
    """BEV confusion counts of one frame over its labelled cells (label != 255).

    Attributes:
        sequence: sequence name (``"08"``).
        frame: frame id within the sequence.
        tp, fp, fn, tn: cell counts, moving as the positive class.
    """

    sequence: str
    frame: int
    tp: int
    fp: int
    fn: int
    tn: int

    @property
    def iou(self) -> float:
        """Moving IoU of the frame; NaN when ``tp + fp + fn == 0``."""
        return _iou(self.tp, self.fp, self.fn)


def frame_counts(moving: Any, labels: Any) -> npt.NDArray[np.int64]:
    """Per-frame ``[tp, fp, fn, tn]`` over labelled cells, vectorised over a batch.

    Args:
        moving: ``(H, W)`` or ``(B, H, W)`` bool (or 0/1) predicted moving mask, tensor or array.
        labels: same shape, cell labels 0 static / 1 moving / 255 ignore.

    Returns:
        ``(4,)`` int64 for one frame, ``(B, 4)`` for a batch.

    Raises:
        ValueError: shapes differ, are not 2-D/3-D, or a label is not 0/1/255.
    """
    pred = torch.as_tensor(moving).bool()
    gt = torch.as_tensor(labels).to(pred.device)
    if pred.shape != gt.shape or pred.ndim not in (2, 3):
        raise ValueError(
            f"expected moving and labels (H, W) or (B, H, W), got {tuple(pred.shape)}, "
            f"{tuple(gt.shape)}"
        )
    single = pred.ndim == 2
    if single:
        pred, gt = pred[None], gt[None]
    is_moving, is_static = gt == MOVING, gt == STATIC
    if not bool((is_moving | is_static | (gt == IGNORE)).all()):
        raise ValueError(f"labels must be {STATIC}/{MOVING}/{IGNORE}, got {gt.unique().tolist()}")
    counts = torch.stack(
        [
            (is_moving & pred).flatten(1).sum(1),
            (is_static & pred).flatten(1).sum(1),
            (is_moving & ~pred).flatten(1).sum(1),
            (is_static & ~pred).flatten(1).sum(1),
        ],
        dim=1,
    )
    out = counts.cpu().numpy().astype(np.int64)
    return out[0] if single else out


class FrameStatsAccumulator:
    """Collects one ``FrameStats`` per frame; iterable, in the order frames were added.

    A ``(sequence, frame)`` pair may be added only once (a second add is a ``ValueError``: it
    would be counted twice in every sum).
    """

    def __init__(self) -> None:
        self._frames: list[FrameStats] = []
        self._seen: set[tuple[str, int]] = set()

    def add(self, sequence: str, frame: int, moving: Any, labels: Any) -> FrameStats:
        """Add one frame: ``moving (H, W)`` bool prediction, ``labels (H, W)`` 0/1/255."""
        tp, fp, fn, tn = (int(v) for v in frame_counts(moving, labels))
        return self._append(FrameStats(str(sequence), int(frame), tp, fp, fn, tn))

    def add_batch(
        self, metas: Sequence[Mapping[str, Any]], moving: Any, labels: Any
    ) -> list[FrameStats]:
        """Add a batch: ``metas`` B dicts with ``sequence`` and ``frame``; ``moving (B, H, W)``
        bool prediction; ``labels (B, H, W)`` 0/1/255. Returns the B new entries."""
        counts = frame_counts(moving, labels)
        if counts.ndim != 2 or len(metas) != counts.shape[0]:
            raise ValueError(f"{len(metas)} metas for a batch of shape {tuple(counts.shape)}")
        return [
            self._append(FrameStats(str(m["sequence"]), int(m["frame"]), *map(int, c)))
            for m, c in zip(metas, counts, strict=True)
        ]

    def _append(self, stats: FrameStats) -> FrameStats:
        key = (stats.sequence, stats.frame)
        if key in self._seen:
            raise ValueError(f"frame {stats.frame} of sequence {stats.sequence} added twice")
        self._seen.add(key)
        self._frames.append(stats)
        return stats

    def __iter__(self) -> Iterator[FrameStats]:
        return iter(self._frames)

    def __len__(self) -> int:
        return len(self._frames)


def confusion_matrix(stats: Iterable[FrameStats]) -> npt.NDArray[np.int64]:
    """``(2, 2)`` int64 ``[gt, pred]`` counts (0 static, 1 moving) summed over ``stats``; the
    layout of ``MovingIoU.confmat``."""
    cm = np.zeros((2, 2), dtype=np.int64)
    for s in stats:
        cm += np.array([[s.tn, s.fp], [s.fn, s.tp]], dtype=np.int64)
    return cm


def dataset_iou(stats: Iterable[FrameStats]) -> float:
    """Moving IoU of the summed counts of ``stats`` (NaN when TP + FP + FN == 0)."""
    cm = confusion_matrix(stats)
    return _iou(int(cm[1, 1]), int(cm[0, 1]), int(cm[1, 0]))


def per_sequence_iou(stats: Iterable[FrameStats]) -> dict[str, float]:
    """Sequence -> dataset-level moving IoU of its frames (TP, FP, FN summed, then divided).

    Every sequence in ``stats`` is a key, sorted by name; NaN when its TP + FP + FN == 0.
    """
    sums: dict[str, list[int]] = {}
    for s in stats:
        acc = sums.setdefault(s.sequence, [0, 0, 0])
        acc[0] += s.tp
        acc[1] += s.fp
        acc[2] += s.fn
    return {seq: _iou(*sums[seq]) for seq in sorted(sums)}


def per_frame_iou(stats: Iterable[FrameStats]) -> dict[str, dict[int, float]]:
    """Sequence -> {frame id -> moving IoU of that frame}, both sorted; NaN when the frame has
    no moving cell in truth nor prediction (every frame in ``stats`` is kept)."""
    out: dict[str, dict[int, float]] = {}
    for s in stats:
        out.setdefault(s.sequence, {})[s.frame] = s.iou
    return {seq: dict(sorted(out[seq].items())) for seq in sorted(out)}


def _figure(width: float, height: float) -> Figure:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Figure, path: str | os.PathLike[str]) -> Path:
    p = Path(path)
    with atomic_path(p, suffix=".png") as tmp:
        fig.savefig(tmp, format="png")
    return p


def plot_iou_per_sequence(stats: Iterable[FrameStats], path: str | os.PathLike[str]) -> Path:
    """Bar chart of ``per_sequence_iou(stats)`` with the split's IoU as a dashed line.

    Args:
        stats: per-frame counts (any number of sequences); NaN sequences are drawn "n/a".
        path: the ``.png`` to write (atomically).

    Returns:
        ``path``.
    """
    frames = list(stats)
    ious = per_sequence_iou(frames)
    seqs = list(ious)
    values = np.array([ious[s] for s in seqs], dtype=np.float64)
    fig = _figure(max(4.0, 1.0 + 0.6 * len(seqs)), 3.5)
    ax = fig.add_subplot()
    x = np.arange(len(seqs))
    ax.bar(x, np.nan_to_num(values, nan=0.0), color="tab:red", width=0.6)
    for xi, v in zip(x, values, strict=True):
        label = "n/a" if math.isnan(v) else f"{v:.3f}"
        height = 0.0 if math.isnan(v) else v
        ax.text(float(xi), height + 0.02, label, ha="center", va="bottom", fontsize=8)
    total = dataset_iou(frames)
    if not math.isnan(total):
        ax.axhline(total, color="k", linestyle="--", linewidth=1, label=f"all: {total:.3f}")
        ax.legend(loc="upper right", fontsize=8)
    ax.set_xticks(x, seqs)
    ax.set_ylim(0.0, 1.1)
    ax.set_xlabel("sequence")
    ax.set_ylabel("moving IoU (BEV cells)")
    ax.set_title("Moving IoU per sequence")
    return _save(fig, path)


def plot_iou_per_frame(stats: Iterable[FrameStats], path: str | os.PathLike[str]) -> Path:
    """Moving IoU over frame id, one line per sequence; NaN frames (no moving cell in truth nor
    prediction) are gaps in the line.

    Args:
        stats: per-frame counts.
        path: the ``.png`` to write (atomically).

    Returns:
        ``path``.
    """
    from matplotlib.ticker import MaxNLocator

    table = per_frame_iou(stats)
    fig = _figure(8.0, 3.5)
    ax = fig.add_subplot()
    for seq, frames in table.items():
        ids = np.fromiter(frames.keys(), dtype=np.float64, count=len(frames))
        vals = np.fromiter(frames.values(), dtype=np.float64, count=len(frames))
        # a missing frame id (filtered window) is a gap too, not a straight segment across it
        if len(ids) > 1:
            breaks = np.flatnonzero(np.diff(ids) > 1) + 1
            ids = np.insert(ids, breaks, np.nan)
            vals = np.insert(vals, breaks, np.nan)
        marker = "o" if len(frames) <= _MARKER_LIMIT else None
        ax.plot(ids, vals, marker=marker, markersize=3, linewidth=1, label=seq)
    if table:
        ax.legend(title="sequence", fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("frame")
    ax.set_ylabel("moving IoU (BEV cells)")
    ax.set_title("Moving IoU per frame (gaps: no moving cell in truth nor prediction)")
    return _save(fig, path)


def plot_confusion_matrix(confmat: Any, path: str | os.PathLike[str]) -> Path:
    """2x2 confusion matrix picture, colours and percentages row-normalised (per true class).

    Args:
        confmat: ``(2, 2)`` counts ``[gt, pred]``, index 0 static, 1 moving (array or tensor,
            e.g. ``confusion_matrix(stats)`` or ``MovingIoU.confmat``).
        path: the ``.png`` to write (atomically).

    Returns:
        ``path``.
    """
    cm = np.asarray(torch.as_tensor(confmat).cpu(), dtype=np.int64)
    if cm.shape != (2, 2) or (cm < 0).any():
        raise ValueError(f"confmat must be (2, 2) non-negative counts, got {cm.shape}")
    rows = cm.sum(axis=1, keepdims=True)
    norm = np.divide(cm, rows, out=np.zeros((2, 2)), where=rows > 0)
    fig = _figure(4.2, 3.6)
    ax = fig.add_subplot()
    im = ax.imshow(norm, cmap="Blues", vmin=0.0, vmax=1.0)
    fig.colorbar(im, ax=ax, fraction=0.046, label="fraction of true class")
    for i in range(2):
        for j in range(2):
            pct = f"{100 * norm[i, j]:.1f}%" if rows[i, 0] > 0 else "n/a"
            colour = "white" if norm[i, j] > 0.5 else "black"
            text = f"{cm[i, j]:,}\n{pct}"
            ax.text(j, i, text, ha="center", va="center", fontsize=10, color=colour)
    ax.set_xticks([0, 1], CLASS_NAMES)
    ax.set_yticks([0, 1], CLASS_NAMES)
    ax.set_xlabel("prediction")
    ax.set_ylabel("ground truth")
    ax.set_title("BEV cells (labelled)")
    return _save(fig, path)


def _csv_text(stats: Iterable[FrameStats]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(["sequence", "frame", "tp", "fp", "fn", "tn", "iou"])
    for s in stats:
        writer.writerow([s.sequence, s.frame, s.tp, s.fp, s.fn, s.tn, f"{s.iou:.6f}"])
    return buf.getvalue()


def write_report(stats: Iterable[FrameStats], out_dir: str | os.PathLike[str]) -> list[Path]:
    """Write the evaluation report into ``out_dir`` (created if needed).

    Args:
        stats: per-frame counts, e.g. a ``FrameStatsAccumulator``; at least one frame.
        out_dir: destination folder.

    Returns:
        The written paths, in the order of ``REPORT_FILES``.

    Raises:
        ValueError: ``stats`` is empty.
    """
    frames = list(stats)
    if not frames:
        raise ValueError("write_report needs at least one frame's statistics")
    out = Path(out_dir)
    paths = [out / name for name in REPORT_FILES]
    plot_iou_per_sequence(frames, paths[0])
    plot_iou_per_frame(frames, paths[1])
    plot_confusion_matrix(confusion_matrix(frames), paths[2])
    atomic_write_text(paths[3], _csv_text(frames))
    # Hook: per-task figures beyond motion segmentation (detection precision-recall curves)
    # belong here, written from that task's own accumulated statistics, once such a task exists.
    return paths
