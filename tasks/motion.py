"""LiMoSeg motion segmentation as a bevmtl task: head + targets + losses + metrics + decode.

Labels are per BEV cell of the current frame t: 0 static, 1 moving, 255 ignore (DESIGN.md §2).
The task reads from a collated batch (a plain dict, never modified):

* ``bev``: ``(B, T, C, H, W) float32`` frame stack, current frame first.
* ``motion``: ``(B, H, W)`` cell labels; absent when the samples carry no motion labels, and then
  the task contributes no loss and no metric. In a mixed batch a label-less sample should be
  all 255, which the losses and metrics already ignore.
* ``point_cells`` / ``point_motion`` (optional): per sample ``(N_i,) int64`` flat cell index
  ``row * W + col`` of each point of frame t (-1 outside the grid) and ``(N_i,) uint8`` per-point
  class 0/1/255, for the point-level metric; ``point_z`` (optional) ``(N_i,) float32`` each
  point's z [m] in frame t's LiDAR frame, for the ground rule of the back-projection.

Metrics (torchmetrics, states summed across DDP processes; one dataset-level confusion matrix,
as in semantic-kitti-api, never a mean over frames or batches):

* ``bev_iou``: moving IoU ``TP / (TP + FP + FN)`` over labelled BEV cells.
* ``bev_iou_skip_empty``: the same, skipping frames whose ground truth has no moving cell (the
  LiMoSeg authors' protocol; see papers-and-peers.md §6).
* ``point_iou``: moving IoU over the labelled points of frame t after back-projecting cell
  predictions (``points_from_cells``, with the task's ground rule); points outside the grid
  count as predicted static.
* ``point_iou_in_grid``: the same over points inside the grid only.

``points_from_cells``, ``grow_from_seeds`` and ``MotionSegTask.decode`` are the one decoding path
shared by training, evaluation and deployment (the metrics also take raw logits, read by argmax,
for use outside a task). Nothing here imports Lightning or Hydra.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torchmetrics import Metric, MetricCollection

from bevmtl.data.labels import IGNORE, MOVING, RAW_MOVING, RAW_STATIC, STATIC
from bevmtl.losses import WeightedCrossEntropy

from .base import STAGES, Drawing, StageMetrics, Task, cell_values, mean_softmax_logits

__all__ = [
    "STAGES",
    "MotionSegTask",
    "MovingIoU",
    "PointMovingIoU",
    "StageMetrics",
    "cell_frequencies",
    "cells_of_points",
    "grow_from_seeds",
    "height_above_floor",
    "local_floor",
    "point_predictions",
    "points_from_cells",
]

#: Backbone feature maps that replace the head's current-frame encoder.
BACKBONE_ENCODER_KEYS: tuple[str, ...] = ("enc1", "enc2", "enc3")


def _sliding_min(x: Tensor, window: int, dim: int) -> Tensor:
    """``x`` with each element the minimum of the ``window`` (odd) elements centred on it along
    ``dim`` (+inf beyond the ends), by doubling: minima over 1, 2, 4 ... elements, then two
    overlapping spans cover the window, so about log2(window) elementwise minima in all. A
    15-cell max-pooling of a 480 x 320 map takes 11 ms on one core; this takes under 1 ms."""
    r = window // 2
    pad = torch.full_like(x.narrow(dim, 0, 1), math.inf).expand(
        *[r if d == dim else n for d, n in enumerate(x.shape)]
    )
    m = torch.cat([pad, x, pad], dim=dim)  # windows of 1 element
    span = 1
    while 2 * span <= window:  # m[i] = min over elements i .. i + span - 1 of the padded x
        n = m.shape[dim] - span
        m = torch.minimum(m.narrow(dim, 0, n), m.narrow(dim, span, n))
        span *= 2
    length = x.shape[dim]  # window i .. i + window - 1 = span at i and span at i + window - span
    return torch.minimum(m.narrow(dim, 0, length), m.narrow(dim, window - span, length))


def _inside(heights: Tensor, cells: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``(z, inside, idx)``, each ``(N,)``: the heights as float32 on the cells' device, which
    points lie in the grid with a finite height, and their cells with 0 for the others (dense,
    no compaction, so every pass runs over all N points alike)."""
    if heights.shape != cells.shape:
        raise ValueError(f"heights {tuple(heights.shape)} vs cells {tuple(cells.shape)}")
    z = heights.to(device=cells.device, dtype=torch.float32)
    inside = (cells >= 0) & torch.isfinite(z)
    return z, inside, torch.where(inside, cells, 0)


def _floor(z: Tensor, inside: Tensor, idx: Tensor, shape: Sequence[int], window: int) -> Tensor:
    """``local_floor`` from ``_inside``'s three."""
    if window < 1 or window % 2 == 0:
        raise ValueError(f"the floor's window must be an odd count of cells >= 1, got {window}")
    h, w = int(shape[0]), int(shape[1])
    # points outside scatter +inf into cell 0, which lowers nothing
    floor = torch.full((h * w,), math.inf, dtype=torch.float32, device=idx.device)
    floor = floor.scatter_reduce(0, idx, torch.where(inside, z, math.inf), reduce="amin")
    if window > 1:  # a square's minimum: the minimum over rows of the minimum over columns
        floor = _sliding_min(_sliding_min(floor.view(h, w), window, 0), window, 1)
    return floor.view(h, w)


def local_floor(heights: Tensor, cells: Tensor, shape: Sequence[int], window: int) -> Tensor:
    """``(H, W) float32``: the lowest z [m] of frame t's points in the ``window x window`` cells
    centred on each cell (+inf where those cells hold no point with a finite height).

    Args:
        heights: ``(N,)`` z [m] of each point in frame t's LiDAR frame.
        cells: ``(N,) int64`` flat cell index ``row * W + col`` of each point, -1 outside.
        shape: the grid's ``(H, W)``.
        window: odd side of the neighbourhood, in cells (1: each cell alone).
    """
    return _floor(*_inside(heights, cells), shape, window)


def height_above_floor(
    heights: Tensor,
    cells: Tensor,
    shape: Sequence[int],
    window: int,
    floor: Tensor | None = None,
) -> Tensor:
    """``(N,) float32``: how far [m] each point lies above the lowest point of frame t in the
    ``window x window`` cells centred on its cell (its local floor; 0 for the lowest one), NaN
    for points outside the grid or without a finite height.

    Args:
        heights, cells, shape, window: as ``local_floor``.
        floor: ``local_floor`` of these same points and window, where the caller has it
            already (computed here otherwise).
    """
    z, inside, idx = _inside(heights, cells)
    if floor is None:
        floor = _floor(z, inside, idx, shape, window)
    return torch.where(inside, z - floor.to(idx.device).reshape(-1)[idx], math.nan)


def points_from_cells(
    moving: Tensor,
    cells: Tensor,
    heights: Tensor | None = None,
    ground_clearance: float = 0.0,
    ground_window: int = 15,
    floor: Tensor | None = None,
) -> Tensor:
    """Per-point prediction ``(N,) bool`` from a cell prediction ``moving (H, W) bool``.

    A point takes its cell's decision, except that with ``ground_clearance`` > 0 a point of a
    moving cell is moving only where it lies more than that [m] above its local floor (the
    lowest point of frame t in the ``ground_window`` x ``ground_window`` cells about its cell,
    ``height_above_floor``). Why: a BEV cell holds everything above it, so the cells of a walker
    or a car hold the road under and beside it, and back-projected alone they mark that road
    moving. The rule also drops the lowest return of a thing seen with nothing below it.

    Args:
        moving: ``(H, W)`` bool (or 0/1) moving mask of frame t.
        cells: ``(N,) int64`` flat cell index ``row * W + col`` of each point, -1 outside the grid.
        heights: ``(N,)`` z [m] of each point in frame t's LiDAR frame; needed where
            ``ground_clearance`` > 0.
        ground_clearance: metres; 0 turns the rule off.
        ground_window: odd side in cells of the neighbourhood the floor is taken over.
        floor: ``local_floor`` of these points and window, where the caller has it already.

    Returns:
        ``(N,) bool``: the prediction of each point; points outside the grid are static.
    """
    if moving.ndim != 2:
        raise ValueError(f"expected moving (H, W), got {tuple(moving.shape)}")
    pred = cell_values(moving.bool(), cells, False)
    if ground_clearance > 0.0:
        heights = _need_heights(heights)
        lift = height_above_floor(heights, cells, moving.shape, ground_window, floor)
        pred = pred & (lift.to(pred.device) > ground_clearance)  # NaN compares False: static
    return pred


def _need_heights(heights: Tensor | None) -> Tensor:
    """``heights`` itself; ``ValueError`` where the ground rule has none to read."""
    if heights is None:
        raise ValueError(
            "MotionSegTask.ground_clearance > 0 needs the points' heights (batch 'point_z')"
        )
    return heights


def cells_of_points(moving: Tensor, cells: Tensor, shape: Sequence[int]) -> Tensor:
    """``(H, W) bool``: the cells of ``shape`` that hold a point with ``moving (N,)`` true
    (``cells (N,)`` flat cell index, -1 outside the grid: such points hold no cell).

    With the ground rule the motion task's cells are those of its moving points
    (``points_from_cells``), so a cell whose every point lies on the road (the ground around
    a walker, where a car stood a scan before) is static, as its label is: a cell is labelled
    moving where it holds a moving point. The points of a moving cell are the same either way.
    """
    if moving.shape != cells.shape:
        raise ValueError(f"moving {tuple(moving.shape)} vs cells {tuple(cells.shape)}")
    h, w = int(shape[0]), int(shape[1])
    cells = cells.to(moving.device)
    out = torch.zeros(h * w, dtype=torch.bool, device=moving.device)
    out[cells[moving.bool() & (cells >= 0)]] = True
    return out.view(h, w)


def cell_frequencies(label_maps: Iterable[Any]) -> list[float]:
    """``[f_static, f_moving]``: class fractions over the labelled cells of ``label_maps``.

    Args:
        label_maps: iterable of ``(H, W)`` uint8/int arrays (or tensors) of 0/1/255 cell labels.

    Raises:
        ValueError: a value other than 0, 1, 255, or no labelled cell at all.
    """
    counts = np.zeros(2, dtype=np.int64)
    for m in label_maps:
        a = m.detach().cpu().numpy() if isinstance(m, Tensor) else np.asarray(m)
        n_static = int(np.count_nonzero(a == STATIC))
        n_moving = int(np.count_nonzero(a == MOVING))
        if n_static + n_moving + int(np.count_nonzero(a == IGNORE)) != a.size:
            raise ValueError(f"cell labels must be {STATIC}/{MOVING}/{IGNORE}")
        counts += (n_static, n_moving)
    total = int(counts.sum())
    if total == 0:
        raise ValueError("no labelled cell: cannot compute class frequencies")
    return [float(c) / total for c in counts]


def _predicted_moving(preds: Tensor) -> Tensor:
    """``(B, H, W) bool`` from a mask ``(B, H, W)`` or logits ``(B, 2, H, W)``. Logits are read
    by argmax, a convenience for the metrics used alone: no decode option (threshold, seeds)
    applies; the task always passes ``decode``'s mask."""
    if preds.ndim == 4:
        return preds.argmax(dim=1) == MOVING
    return preds.bool()


def _confusion(gt: Tensor, pred: Tensor) -> Tensor:
    """``(2, 2) int64`` confusion matrix ``[gt, pred]`` of 0/1 vectors ``gt`` and bool ``pred``."""
    if gt.numel() and bool((gt > MOVING).any()):
        raise ValueError(f"labels must be {STATIC}/{MOVING}/{IGNORE}, got {gt.unique().tolist()}")
    idx = gt.long() * 2 + pred.long()
    return torch.bincount(idx, minlength=4).reshape(2, 2)


def _moving_iou(confmat: Tensor) -> Tensor:
    """Moving IoU ``TP / (TP + FP + FN)`` of a ``[gt, pred]`` matrix; 0 when the sum is 0."""
    tp, fp, fn = confmat[1, 1], confmat[0, 1], confmat[1, 0]
    denom = (tp + fp + fn).double()
    return torch.where(denom > 0, tp.double() / denom.clamp_min(1.0), 0.0).float()


class _MovingConfusion(Metric):
    """Base: a dataset-level ``[gt, pred]`` 2x2 confusion matrix and its moving IoU."""

    is_differentiable = False
    higher_is_better = True
    full_state_update = False
    confmat: Tensor

    def __init__(self, ignore_index: int = IGNORE, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.ignore_index = ignore_index
        self.add_state("confmat", default=torch.zeros(2, 2, dtype=torch.long), dist_reduce_fx="sum")

    def compute(self) -> Tensor:
        return _moving_iou(self.confmat)


class MovingIoU(_MovingConfusion):
    """Dataset-level moving IoU over labelled BEV cells.

    ``update(preds, target)``: ``preds`` ``(B, H, W)`` bool moving mask or ``(B, 2, H, W)`` logits;
    ``target`` ``(B, H, W)`` 0/1/255. Cells labelled ``ignore_index`` are not counted; with
    ``skip_empty_frames`` a frame whose target has no moving cell is not counted at all.

    Attributes:
        confmat: ``(2, 2) int64`` counts ``[gt, pred]`` (summed across processes).
    """

    def __init__(
        self, skip_empty_frames: bool = False, ignore_index: int = IGNORE, **kwargs: Any
    ) -> None:
        super().__init__(ignore_index=ignore_index, **kwargs)
        self.skip_empty_frames = skip_empty_frames

    def update(self, preds: Tensor, target: Tensor) -> None:
        moving = _predicted_moving(preds)
        if moving.shape != target.shape or target.ndim != 3:
            raise ValueError(
                f"expected preds and target (B, H, W), got {tuple(moving.shape)}, "
                f"{tuple(target.shape)}"
            )
        valid = target != self.ignore_index
        if self.skip_empty_frames:
            has_moving = ((target == MOVING) & valid).flatten(1).any(dim=1)
            valid = valid & has_moving[:, None, None]
        self.confmat += _confusion(target[valid], moving[valid])


class PointMovingIoU(_MovingConfusion):
    """Dataset-level moving IoU over the labelled points of frame t.

    ``update(preds, point_cells, point_motion, point_z=None, ground_clearance=0,
    ground_window=15)``: ``preds`` ``(B, H, W)`` bool mask or ``(B, 2, H, W)`` logits, or B
    per-point predictions that ``point_predictions`` made already (the task shares one
    back-projection between its two point metrics); ``point_cells`` B tensors ``(N_i,) int64``
    (-1 outside the grid); ``point_motion`` B tensors ``(N_i,)`` 0/1/255 (a ``None`` entry
    skips that sample); ``point_z`` B tensors ``(N_i,)`` z [m], for ``points_from_cells``'
    ground rule (the task passes its decode options). Points outside the grid are predicted
    static, or dropped with ``in_grid_only``.

    Attributes:
        confmat: ``(2, 2) int64`` counts ``[gt, pred]`` (summed across processes).
    """

    def __init__(
        self, in_grid_only: bool = False, ignore_index: int = IGNORE, **kwargs: Any
    ) -> None:
        super().__init__(ignore_index=ignore_index, **kwargs)
        self.in_grid_only = in_grid_only

    def update(
        self,
        preds: Tensor | Sequence[Tensor | None],
        point_cells: Sequence[Tensor],
        point_motion: Sequence[Tensor | None],
        point_z: Sequence[Tensor] | None = None,
        ground_clearance: float = 0.0,
        ground_window: int = 15,
    ) -> None:
        if isinstance(preds, Tensor):
            points = point_predictions(
                preds, point_cells, point_motion, point_z, ground_clearance, ground_window
            )
        else:  # back-projected already (point_predictions), shared by several point metrics
            points = list(preds)
            if len(points) != len(point_cells) or len(points) != len(point_motion):
                raise ValueError(
                    f"{len(points)} point predictions but {len(point_cells)} point_cells and "
                    f"{len(point_motion)} point_motion entries"
                )
        for pred, cells, labels in zip(points, point_cells, point_motion, strict=True):
            if pred is None or labels is None:
                continue
            labels = labels.to(pred.device)
            valid = labels != self.ignore_index
            if self.in_grid_only:
                valid = valid & (cells.to(pred.device) >= 0)
            self.confmat += _confusion(labels[valid], pred[valid])


def point_predictions(
    preds: Tensor,
    point_cells: Sequence[Tensor],
    point_motion: Sequence[Tensor | None],
    point_z: Sequence[Tensor] | None = None,
    ground_clearance: float = 0.0,
    ground_window: int = 15,
) -> list[Tensor | None]:
    """Per sample ``(N_i,) bool`` point predictions (``points_from_cells``, with the ground rule
    where ``ground_clearance`` > 0) of ``preds`` (``(B, H, W)`` mask or ``(B, 2, H, W)``
    logits), ``None`` for a sample without labels; ``ValueError`` for lists of another length
    or cells that do not match their labels."""
    moving = _predicted_moving(preds)
    if len(point_cells) != moving.shape[0] or len(point_motion) != moving.shape[0]:
        raise ValueError(
            f"{moving.shape[0]} frames but {len(point_cells)} point_cells and "
            f"{len(point_motion)} point_motion entries"
        )
    if point_z is not None and len(point_z) != moving.shape[0]:
        raise ValueError(f"{moving.shape[0]} frames but {len(point_z)} point_z entries")
    heights: Sequence[Tensor | None] = point_z if point_z is not None else [None] * len(moving)
    out: list[Tensor | None] = []
    for mask, cells, labels, z in zip(moving, point_cells, point_motion, heights, strict=True):
        if labels is None:
            out.append(None)
            continue
        cells = cells.to(mask.device)
        if cells.shape != labels.shape:
            raise ValueError(f"point_cells {tuple(cells.shape)} vs labels {tuple(labels.shape)}")
        out.append(points_from_cells(mask, cells, z, ground_clearance, ground_window))
    return out


def _metric_collection() -> MetricCollection:
    # compute_groups=False: bev_iou and bev_iou_skip_empty have identical states until a frame
    # without moving cells arrives; torchmetrics would otherwise merge them after the first update.
    return MetricCollection(
        {
            "bev_iou": MovingIoU(),
            "bev_iou_skip_empty": MovingIoU(skip_empty_frames=True),
            "point_iou": PointMovingIoU(),
            "point_iou_in_grid": PointMovingIoU(in_grid_only=True),
        },
        compute_groups=False,
    )


def _logit(p: float) -> float:
    """``ln(p / (1 - p))``: two-class softmax ``p_moving > p`` is ``l_moving - l_static`` above
    it."""
    return math.log(p / (1.0 - p))


def _probability(name: str, value: Any, zero_allowed: bool) -> float:
    """``value`` as a float in (0, 1), or [0, 1) with ``zero_allowed``; ``ValueError`` naming
    ``MotionSegTask.<name>`` otherwise (NaN included)."""
    t = float(value)
    low_ok = t >= 0.0 if zero_allowed else t > 0.0  # both false for NaN
    if not (low_ok and t < 1.0):
        interval = "[0, 1)" if zero_allowed else "(0, 1)"
        raise ValueError(f"MotionSegTask.{name} must lie in {interval}, got {value!r}")
    return t


def _dilate8(mask: Tensor) -> Tensor:
    """``mask (B, H, W) bool`` dilated by a 3 x 3 square (each cell ORs its 8 neighbours), by
    shifted ORs: on one CPU core a tenth of a 3 x 3 max-pool's time at 480 x 320."""
    rows = mask.clone()
    rows[:, 1:] |= mask[:, :-1]
    rows[:, :-1] |= mask[:, 1:]
    out = rows.clone()
    out[:, :, 1:] |= rows[:, :, :-1]
    out[:, :, :-1] |= rows[:, :, 1:]
    return out


def grow_from_seeds(seeds: Tensor, region: Tensor, check_every: int = 8) -> Tensor:
    """``(B, H, W) bool``: the cells of ``region`` (``(B, H, W) bool``) connected to a cell of
    ``seeds & region`` through cells of ``region``, 8-neighbour, each sample alone (hysteresis,
    as in Canny's edge linking): whole connected regions are kept or dropped, never cut.

    Morphological reconstruction (dilate, then cut back to the region, until nothing changes),
    so it runs on any device without a labelling library. The number of rounds is the largest
    geodesic distance (in cells) from a seed across its region, checked for a fixed point every
    ``check_every`` rounds (one host sync per check, not per round): tens for the blobs a motion
    network marks, but a one-cell-wide serpentine filling the grid would take H x W / 2 rounds
    (about 0.2 ms each at 480 x 320 on one CPU core).
    """
    if seeds.shape != region.shape or seeds.ndim != 3:
        raise ValueError(
            f"seeds {tuple(seeds.shape)} and region {tuple(region.shape)} must both be (B, H, W)"
        )
    if check_every < 1:
        raise ValueError(f"check_every must be >= 1, got {check_every}")
    region = region.bool()
    grown = seeds.bool() & region
    if not bool(grown.any()):
        return grown
    while True:
        before = grown
        for _ in range(check_every):
            grown = _dilate8(grown) & region
        if torch.equal(grown, before):  # monotone and bounded by the region: a fixed point
            return grown


def _static_without_past(frames: Tensor, logits: Tensor) -> Tensor:
    """``logits (B, 2, H, W)`` with every cell of the windows whose past frames equal frame t
    (``frames (B, T, C, H, W)``, T >= 2, bit for bit: the padding copies the scan) set to a sure
    static (moving logit 30 below static). Reductions and a select only, so it exports."""
    change = (frames[:, 1:] - frames[:, :1]).abs().flatten(1).amax(dim=1)  # (B,)
    unseen = (change == 0)[:, None, None, None]
    static = torch.zeros_like(logits[:, :1])
    sure = torch.cat([static, static - 30.0], dim=1)  # channel order = labels: STATIC 0, MOVING 1
    return torch.where(unseen, sure, logits)


class MotionSegTask(Task):
    """Motion segmentation task: owns the head, its weighted loss terms and its metrics.

    Args:
        head: module ``head(frames (B, T, C, H, W)[, current_features=...]) -> {"logits":
            (B, 2, H, W)}`` (``bevmtl.heads.MotionSegHead``), or a factory of one (a Hydra
            ``_partial_``) that ``bind`` calls with the backbone's widths.
        losses: name -> loss module ``loss(logits, target) -> scalar``; reported as
            ``loss_<name>``. Default ``{"ce": WeightedCrossEntropy()}``.
        loss_weights: name -> weight of that term (default 1 for each); names must be in
            ``losses``.
        use_backbone_encoder: pass the backbone's ``enc1..enc3`` to the head as the current
            frame's encoder features; ``"auto"``: when the model has a backbone with them.
        metrics_on_train: whether the training loop should update the ``train`` metrics.
        threshold: a cell is moving when its softmax moving probability exceeds this, in
            (0, 1); 0.5 is argmax. The operating point: a decode option (``decode_options``),
            changeable after training, e.g. ``bevmtl-eval +decode.motion.threshold=0.8``.
        seed_threshold: hysteresis, in [0, 1): a connected region (8-neighbour) of cells above
            ``threshold`` is moving only where one of its cells' moving probability exceeds
            this (``grow_from_seeds``); a region the network is nowhere sure of is static,
            while a region it is sure of somewhere keeps its weaker edges. At or below
            ``threshold`` (0, the default) every region holds such a cell: plain
            thresholding. A decode option like ``threshold``.
        static_without_past: outside training, a window whose past frames all equal frame t
            (a sequence or stream start, where the padding repeats the scan) is decoded static
            in every cell: nothing in it can show motion, so a cell called moving there is
            called so from its look alone. For a ``T >= 2`` head only; false keeps the
            network's own answer. A decode option (``bevmtl-eval
            +decode.motion.static_without_past=false``), but applied in ``forward``, so an
            export holds the value it was exported with (its manifest records it). It tests
            the frames bit for bit rather than the windows' ``padded`` flags, which the graph
            does not see; every path builds a padded slot as a copy of the scan it repeats.
        ground_clearance: metres, >= 0: back-projected to the points (``point_outputs``, the
            point metrics, prediction files), a point of a moving cell is moving only where it
            lies more than this above the lowest point of frame t in the ``ground_window`` x
            ``ground_window`` cells about its cell, so the road a walker stands on stays
            static (``points_from_cells``); and wherever the points are at hand (metrics,
            ``refine``) a cell is moving only where it holds such a point, so the ground
            around a mover, and where it stood a scan before, is static in BEV too
            (``cells_of_points``). 0 (the default) gives every point its cell's decision and
            leaves the cells as decoded. A decode option.
        ground_window: odd side in cells (>= 1) of the neighbourhood that floor is taken over
            (15 cells: 1.5 m on a 0.1 m grid). A decode option.

    Metrics (``metric_set``): ``bev_iou``, ``bev_iou_skip_empty``, ``point_iou``,
    ``point_iou_in_grid`` (logged as ``<stage>/<task>/<name>``).
    """

    def __init__(
        self,
        head: nn.Module,
        losses: Mapping[str, nn.Module] | None = None,
        loss_weights: Mapping[str, float] | None = None,
        use_backbone_encoder: bool | str = "auto",
        metrics_on_train: bool = True,
        threshold: float = 0.5,
        static_without_past: bool = True,
        seed_threshold: float = 0.0,
        ground_clearance: float = 0.0,
        ground_window: int = 15,
    ) -> None:
        super().__init__(metrics_on_train)
        self.threshold = threshold
        self.seed_threshold = seed_threshold
        self.ground_clearance = ground_clearance
        self.ground_window = ground_window
        self.static_without_past = bool(static_without_past)
        if use_backbone_encoder not in (True, False, "auto"):
            raise ValueError(
                f"use_backbone_encoder must be true, false or auto, got {use_backbone_encoder!r}"
            )
        self._head: nn.Module | Callable[..., nn.Module] = head
        if isinstance(head, nn.Module):
            self.head = head
        self.losses = nn.ModuleDict(
            dict(losses) if losses is not None else {"ce": WeightedCrossEntropy()}
        )
        if len(self.losses) == 0:
            raise ValueError("MotionSegTask needs at least one loss term")
        weights = dict(loss_weights or {})
        unknown = sorted(set(weights) - set(self.losses))
        if unknown:
            raise ValueError(f"loss_weights {unknown} name no loss; losses: {list(self.losses)}")
        self.loss_weights: dict[str, float] = {k: float(weights.get(k, 1.0)) for k in self.losses}
        self._wants_backbone = use_backbone_encoder
        # resolved by bind(); a whole head built with current_channels expects the backbone's
        self.use_backbone_encoder = use_backbone_encoder is True or (
            use_backbone_encoder == "auto" and getattr(head, "current_channels", None) is not None
        )

    def bind(self, backbone_channels: Mapping[str, int] | None) -> None:
        """Build the head from its factory. With a backbone (and ``use_backbone_encoder`` true
        or auto) its ``enc1..enc3`` are the current frame's encoder: the head gets their widths
        as ``current_channels``, and as ``encoder_widths`` too where the config leaves those
        null (the past frames' encoders then match the backbone, no adapters)."""
        if isinstance(self._head, nn.Module):
            return  # a whole head: its current_channels decided (see __init__)
        use = self._wants_backbone is True or (
            self._wants_backbone == "auto"
            and backbone_channels is not None
            and all(k in backbone_channels for k in BACKBONE_ENCODER_KEYS)
        )
        derived: dict[str, Any] = {}
        if use:
            if backbone_channels is None or any(
                k not in backbone_channels for k in BACKBONE_ENCODER_KEYS
            ):
                raise ValueError(
                    f"use_backbone_encoder=true needs a backbone with {list(BACKBONE_ENCODER_KEYS)}"
                )
            widths = [int(backbone_channels[k]) for k in BACKBONE_ENCODER_KEYS]
            derived = {"current_channels": widths, "encoder_widths": widths}
        self.head = self.make_head(self._head, **derived)
        self._head = self.head
        self.use_backbone_encoder = use

    def build_targets(self, batch: Mapping[str, Any]) -> dict[str, Any] | None:
        """Targets of a batch, or ``None`` when it carries no motion labels.

        Returns:
            ``{"motion": (B, H, W) int64}`` plus ``point_cells`` / ``point_motion`` (lists of B
            ``(N_i,)`` tensors) when the batch has both, and ``point_z`` with them where it
            has that.
        """
        motion = batch.get("motion")
        if motion is None:
            return None
        bev = batch.get("bev")
        if bev is not None and motion.shape != (bev.shape[0], *bev.shape[-2:]):
            raise ValueError(
                f"motion labels {tuple(motion.shape)} do not match bev {tuple(bev.shape)}"
            )
        targets: dict[str, Any] = {"motion": motion.long()}
        if batch.get("point_cells") is not None and batch.get("point_motion") is not None:
            targets["point_cells"] = batch["point_cells"]
            targets["point_motion"] = batch["point_motion"]
            if batch.get("point_z") is not None:
                targets["point_z"] = batch["point_z"]
        return targets

    def forward(
        self, features: Mapping[str, Tensor] | None, batch: Mapping[str, Any]
    ) -> dict[str, Tensor]:
        """Raw head outputs ``{"logits": (B, 2, H, W)}`` for ``batch["bev"] (B, T, C, H, W)``.

        ``features`` (the backbone's named maps) are used only with ``use_backbone_encoder``.
        """
        frames = batch["bev"]
        if frames.ndim != 5:
            raise ValueError(f"batch['bev'] must be (B, T, C, H, W), got {tuple(frames.shape)}")
        if not self.use_backbone_encoder:
            out = dict(self.head(frames))
        else:
            if features is None or any(k not in features for k in BACKBONE_ENCODER_KEYS):
                raise ValueError(
                    f"use_backbone_encoder needs backbone features {list(BACKBONE_ENCODER_KEYS)}"
                )
            current = {k: features[k] for k in BACKBONE_ENCODER_KEYS}
            out = dict(self.head(frames, current_features=current))
        if self.static_without_past and not self.training and frames.shape[1] > 1:
            out["logits"] = _static_without_past(frames, out["logits"])
        return out

    def loss(self, outputs: Mapping[str, Tensor], targets: Mapping[str, Any]) -> dict[str, Tensor]:
        """Weighted loss terms ``{"loss_<name>": scalar}``; their sum is the task's loss."""
        logits, target = outputs["logits"], targets["motion"]
        return {
            f"loss_{name}": self.loss_weights[name] * fn(logits, target)
            for name, fn in self.losses.items()
        }

    def metric_set(self) -> MetricCollection:
        return _metric_collection()

    @torch.no_grad()
    def update(
        self, metrics: MetricCollection, outputs: Mapping[str, Tensor], targets: Mapping[str, Any]
    ) -> None:
        """Accumulate BEV-cell metrics, and point metrics where the targets carry points.
        With the ground rule the BEV metrics score the cells ``refine`` gives (those that hold
        a moving point) wherever a sample has its points."""
        moving = self.decode(outputs)["moving"]
        target = targets["motion"]
        points = None
        if targets.get("point_cells") is not None and targets.get("point_motion") is not None:
            cells, labels = targets["point_cells"], targets["point_motion"]
            points = point_predictions(  # once for both point metrics and the cells
                moving, cells, labels, targets.get("point_z"), *self._ground_rule()
            )
            if self.ground_clearance > 0.0:
                moving = torch.stack(
                    [
                        m if p is None else cells_of_points(p, c, m.shape)
                        for m, p, c in zip(moving, points, cells, strict=True)
                    ]
                )
        metrics["bev_iou"].update(moving, target)
        metrics["bev_iou_skip_empty"].update(moving, target)
        if points is not None:
            for key in ("point_iou", "point_iou_in_grid"):
                metrics[key].update(points, targets["point_cells"], targets["point_motion"])

    @property
    def threshold(self) -> float:
        """The moving-probability threshold of ``decode``, in (0, 1)."""
        return self._threshold

    @threshold.setter
    def threshold(self, value: float) -> None:
        self._threshold = _probability("threshold", value, zero_allowed=False)

    @property
    def seed_threshold(self) -> float:
        """The moving probability some cell of a region must exceed, in [0, 1) (hysteresis)."""
        return self._seed_threshold

    @seed_threshold.setter
    def seed_threshold(self, value: float) -> None:
        self._seed_threshold = _probability("seed_threshold", value, zero_allowed=True)

    @property
    def ground_clearance(self) -> float:
        """Metres a point of a moving cell must lie above its local floor to be moving (0: off)."""
        return self._ground_clearance

    @ground_clearance.setter
    def ground_clearance(self, value: float) -> None:
        c = float(value)
        if not (c >= 0.0 and math.isfinite(c)):  # NaN fails both
            raise ValueError(f"MotionSegTask.ground_clearance must be >= 0 metres, got {value!r}")
        self._ground_clearance = c

    @property
    def ground_window(self) -> int:
        """Odd side in cells of the neighbourhood a point's floor is the lowest point of."""
        return self._ground_window

    @ground_window.setter
    def ground_window(self, value: int) -> None:
        if isinstance(value, bool) or int(value) != value or value < 1 or int(value) % 2 == 0:
            raise ValueError(
                f"MotionSegTask.ground_window must be an odd count >= 1, got {value!r}"
            )
        self._ground_window = int(value)

    def _ground_rule(self) -> tuple[float, int]:
        """``(ground_clearance, ground_window)``, as ``points_from_cells`` takes them."""
        return self.ground_clearance, self.ground_window

    def decode_options(self) -> dict[str, Any]:
        return {
            "threshold": self.threshold,
            "seed_threshold": self.seed_threshold,
            "static_without_past": self.static_without_past,
            "ground_clearance": self.ground_clearance,
            "ground_window": self.ground_window,
        }

    def forward_decode_options(self) -> tuple[str, ...]:
        return ("static_without_past",)  # applied to the logits in forward

    @torch.no_grad()
    def decode(self, outputs: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """``{"moving": (B, H, W) bool (moving probability > threshold, argmax at 0.5, in
        regions holding a cell above seed_threshold), "prob": (B, H, W) float moving
        probability}``."""
        logits = outputs["logits"]
        if logits.ndim != 4 or logits.shape[1] != 2:
            raise ValueError(f"expected logits (B, 2, H, W), got {tuple(logits.shape)}")
        # softmax over two classes: p_moving > t  <=>  l_moving - l_static > ln(t / (1 - t)).
        # At 0.5 that is argmax's decision (ties go to static, the first index) without argmax's
        # strided reduction over a 2-long axis (24 ms vs 0.3 ms at 480 x 320 on one core)
        seeded = self.seed_threshold > self.threshold  # at or below it: every region a seed
        margin = _logit(self.threshold)
        if margin == 0.0 and not seeded:
            moving = logits[:, MOVING] > logits[:, STATIC]
        else:
            diff = logits[:, MOVING].float() - logits[:, STATIC].float()  # (B, H, W)
            moving = diff > margin
            if seeded:
                moving = grow_from_seeds(diff > _logit(self.seed_threshold), moving)
        return {"moving": moving, "prob": logits.float().softmax(dim=1)[:, MOVING]}

    def merge_mirrored(
        self, outputs: Mapping[str, Tensor], mirrored: Mapping[str, Tensor]
    ) -> dict[str, Tensor]:
        """``merge_views`` of the two (motion is a per-cell class: the mirror leaves its values
        alone)."""
        return self.merge_views([outputs, mirrored])

    def merge_shifted(
        self, outputs: Mapping[str, Tensor], shifted: Mapping[str, Tensor]
    ) -> dict[str, Tensor]:
        """``merge_views`` of the two (a per-cell class on the input's cells moves with them)."""
        return self.merge_views([outputs, shifted])

    def merge_views(self, views: Sequence[Mapping[str, Tensor]]) -> dict[str, Tensor]:
        """``{"logits": (B, 2, H, W)}`` whose softmax is the mean of the views' moving and
        static probabilities."""
        return {"logits": mean_softmax_logits(*(v["logits"] for v in views))}

    def set_class_frequencies(self, freqs: Sequence[float]) -> None:
        """Pass ``[f_static, f_moving]`` to every loss that derives weights from frequencies."""
        if len(freqs) != 2:
            raise ValueError(f"expected [f_static, f_moving], got {list(freqs)}")
        for fn in self.losses.values():
            setter = getattr(fn, "set_class_frequencies", None)
            if callable(setter):
                setter(freqs)

    def prepare_fit(self, datamodule: Any) -> None:
        """The loss weights from the training split's BEV class frequencies (after the frame
        filter), ``datamodule.class_frequencies()``."""
        self.set_class_frequencies(datamodule.class_frequencies())

    # ------------------------------------------------------------------ deployment

    def refine(
        self, decoded: Mapping[str, Tensor], cells: Tensor, heights: Tensor | None = None
    ) -> dict[str, Tensor]:
        """With the ground rule (``ground_clearance`` > 0; it needs ``heights (N,)``, z [m] in
        frame t's LiDAR frame), ``moving (H, W)`` keeps only the cells that hold a moving
        point (``cells_of_points``), and ``floor (H, W) float32`` is added: each cell's local
        floor, z [m] of the lowest point within ``ground_window`` cells (+inf where none;
        ``local_floor``), which ``point_outputs`` then reads instead of computing it again;
        a ``floor`` that ``decoded`` carries already (of these same points) is kept. ``prob``
        and, without the rule, everything stays."""
        out = dict(decoded)
        if self.ground_clearance > 0.0:
            moving = decoded["moving"]
            floor = decoded.get("floor")
            if floor is None:
                floor = local_floor(_need_heights(heights), cells, moving.shape, self.ground_window)
            points = points_from_cells(moving, cells, heights, *self._ground_rule(), floor)
            out["moving"] = cells_of_points(points, cells, moving.shape)
            out["floor"] = floor
        return out

    def point_outputs(
        self, decoded: Mapping[str, Tensor], cells: Tensor, heights: Tensor | None = None
    ) -> dict[str, Tensor]:
        """``{"moving": (N,) bool}``: each point's cell decision (static outside the grid),
        with the ground rule where ``ground_clearance`` > 0 (``points_from_cells``; it needs
        ``heights (N,)``, z [m] in frame t's LiDAR frame, and reads the ``floor`` that
        ``refine`` of these points added, where ``decoded`` has it)."""
        rule = self._ground_rule()
        floor = decoded.get("floor")  # refine's, of these points
        return {"moving": points_from_cells(decoded["moving"], cells, heights, *rule, floor)}

    def write_predictions(
        self,
        decoded: Mapping[str, Tensor],
        points: Mapping[str, Tensor],
        meta: Mapping[str, Any],
        root: Path,
    ) -> list[Path]:
        """``root/sequences/<seq>/predictions/<frame>.label``: 9 static / 251 moving per point,
        the layout and values semantic-kitti-api's ``evaluate_mos.py`` reads."""
        from bevmtl.data.semantickitti import write_predictions

        path = root / "sequences" / str(meta["sequence"]) / "predictions"
        path = path / f"{int(meta['frame']):06d}.label"
        write_predictions(path, points["moving"].cpu().numpy())
        return [path]

    def draw(self, decoded: Mapping[str, Tensor] | None, sample: Mapping[str, Any]) -> Drawing:
        """Ground-truth mask, predicted mask (drawn only where frame t has points) and the error
        overlay (true positives green, false positives red, false negatives blue)."""
        from bevmtl.viz import error_rgb, mask_rgb

        drawing = Drawing()
        truth = sample["motion"].numpy().astype(np.uint8) if "motion" in sample else None
        if truth is not None:
            drawing.panels.append(("ground truth", mask_rgb(truth)))
        if decoded is not None:
            pred = decoded["moving"].cpu().numpy()
            shown = pred.astype(np.uint8)
            if truth is not None:
                shown[truth == IGNORE] = IGNORE  # nothing to predict where the scan has no point
            drawing.panels.append(("prediction", mask_rgb(shown)))
            if truth is not None:
                drawing.panels.append(("errors: TP green, FP red, FN blue", error_rgb(pred, truth)))
        return drawing

    def report_masks(
        self, decoded: Mapping[str, Tensor], batch: Mapping[str, Any], b: int
    ) -> tuple[Tensor, Tensor] | None:
        """The moving mask and cell labels of sample ``b``, where it has motion labels."""
        labels, has = batch.get("motion"), batch.get("has_motion")
        if labels is None or (has is not None and not bool(has[b])):
            return None
        return decoded["moving"], labels[b]

    def export_info(self) -> dict[str, Any]:
        return {
            "classes": ["static", "moving"],
            "decode": (
                "moving where logit_moving - logit_static > ln(t / (1 - t)) per cell, t = "
                "decode_options.threshold (0.5: argmax), kept only in the 8-connected regions "
                "of such cells that hold a cell with p_moving > decode_options.seed_threshold "
                "(hysteresis; none at or below threshold); points take their cell's, except "
                "that with decode_options.ground_clearance c > 0 a point is moving only where "
                "its z exceeds by more than c the lowest z of frame t's points in the "
                "ground_window x ground_window cells about its cell, and a cell is then moving "
                "only where it holds such a moving point; with "
                "decode_options.static_without_past, a window whose past frames equal frame t "
                "is static everywhere (in the graph)"
            ),
            "point_labels": {"static": RAW_STATIC, "moving": RAW_MOVING},
        }
