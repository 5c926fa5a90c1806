"""LiMoSeg motion segmentation as a bevmtl task: head + targets + losses + metrics + decode.

Labels are per BEV cell of the current frame t: 0 static, 1 moving, 255 ignore (DESIGN.md §2).
The task reads from a collated batch (a plain dict, never modified):

* ``bev``: ``(B, T, C, H, W) float32`` frame stack, current frame first.
* ``motion``: ``(B, H, W)`` cell labels; absent when the samples carry no motion labels, and then
  the task contributes no loss and no metric. In a mixed batch a label-less sample should be
  all 255, which the losses and metrics already ignore.
* ``point_cells`` / ``point_motion`` (optional): per sample ``(N_i,) int64`` flat cell index
  ``row * W + col`` of each point of frame t (-1 outside the grid) and ``(N_i,) uint8`` per-point
  class 0/1/255, for the point-level metric.

Metrics (torchmetrics, states summed across DDP processes; one dataset-level confusion matrix,
as in semantic-kitti-api, never a mean over frames or batches):

* ``bev_iou``: moving IoU ``TP / (TP + FP + FN)`` over labelled BEV cells.
* ``bev_iou_skip_empty``: the same, skipping frames whose ground truth has no moving cell (the
  LiMoSeg authors' protocol; see papers-and-peers.md §6).
* ``point_iou``: moving IoU over the labelled points of frame t after back-projecting cell
  predictions (``points_from_cells``); points outside the grid count as predicted static.
* ``point_iou_in_grid``: the same over points inside the grid only.

``points_from_cells`` and ``MotionSegTask.decode`` are the one decoding path shared by training,
evaluation and deployment. Nothing here imports Lightning or Hydra.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from torchmetrics import Metric, MetricCollection

from bevmtl.data.labels import IGNORE, MOVING, STATIC
from bevmtl.losses import WeightedCrossEntropy

__all__ = [
    "STAGES",
    "MotionSegTask",
    "MovingIoU",
    "PointMovingIoU",
    "StageMetrics",
    "cell_frequencies",
    "points_from_cells",
]

#: Stages that get their own metric collection.
STAGES: tuple[str, ...] = ("train", "val", "test")

#: Backbone feature maps that replace the head's current-frame encoder.
BACKBONE_ENCODER_KEYS: tuple[str, ...] = ("enc1", "enc2", "enc3")


def points_from_cells(moving: Tensor, cells: Tensor) -> Tensor:
    """Per-point prediction ``(N,) bool`` from a cell prediction ``moving (H, W) bool``.

    Args:
        moving: ``(H, W)`` bool (or 0/1) moving mask of frame t.
        cells: ``(N,) int64`` flat cell index ``row * W + col`` of each point, -1 outside the grid.

    Returns:
        ``(N,) bool``: the prediction of each point's cell; points outside the grid are static.
    """
    if moving.ndim != 2 or cells.ndim != 1:
        raise ValueError(
            f"expected moving (H, W) and cells (N,), got {tuple(moving.shape)}, "
            f"{tuple(cells.shape)}"
        )
    flat = moving.reshape(-1).bool()
    cells = cells.to(device=flat.device, dtype=torch.long)
    if cells.numel() and (int(cells.max()) >= flat.numel() or int(cells.min()) < -1):
        raise ValueError(
            f"cell indices must lie in [-1, {flat.numel() - 1}] for a {tuple(moving.shape)} grid, "
            f"got [{int(cells.min())}, {int(cells.max())}]"
        )
    inside = cells >= 0
    # Gather-and-mask without boolean indexing: the same code runs in deployment.
    return flat[cells.clamp(min=0)] & inside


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
    """``(B, H, W) bool`` from a mask ``(B, H, W)`` or logits ``(B, 2, H, W)``."""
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

    ``update(preds, point_cells, point_motion)``: ``preds`` ``(B, H, W)`` bool mask or
    ``(B, 2, H, W)`` logits; ``point_cells`` B tensors ``(N_i,) int64`` (-1 outside the grid);
    ``point_motion`` B tensors ``(N_i,)`` 0/1/255 (a ``None`` entry skips that sample). Points
    outside the grid are predicted static, or dropped with ``in_grid_only``.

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
        preds: Tensor,
        point_cells: Sequence[Tensor],
        point_motion: Sequence[Tensor | None],
    ) -> None:
        moving = _predicted_moving(preds)
        if len(point_cells) != moving.shape[0] or len(point_motion) != moving.shape[0]:
            raise ValueError(
                f"{moving.shape[0]} frames but {len(point_cells)} point_cells and "
                f"{len(point_motion)} point_motion entries"
            )
        for mask, cells, labels in zip(moving, point_cells, point_motion, strict=True):
            if labels is None:
                continue
            cells = cells.to(mask.device)
            labels = labels.to(mask.device)
            if cells.shape != labels.shape:
                raise ValueError(
                    f"point_cells {tuple(cells.shape)} vs labels {tuple(labels.shape)}"
                )
            pred = points_from_cells(mask, cells)
            valid = labels != self.ignore_index
            if self.in_grid_only:
                valid = valid & (cells >= 0)
            self.confmat += _confusion(labels[valid], pred[valid])


class StageMetrics(nn.ModuleDict):
    """``nn.ModuleDict`` stage -> ``MetricCollection``, indexed by stage name.

    ``nn.Module.train`` is a method, so a plain ``ModuleDict`` refuses the key ``"train"``; the
    collections are registered as ``<stage>_metrics`` and read back as ``metrics["train"]``.
    """

    _SUFFIX = "_metrics"

    def __init__(self, collections: Mapping[str, MetricCollection]) -> None:
        super().__init__()
        for stage, collection in collections.items():
            self[stage] = collection

    def __getitem__(self, stage: str) -> MetricCollection:
        try:
            return self._modules[stage + self._SUFFIX]  # type: ignore[return-value]
        except KeyError:
            raise KeyError(f"no metrics for stage {stage!r}; stages: {list(self)}") from None

    def __setitem__(self, stage: str, module: nn.Module) -> None:
        self.add_module(stage + self._SUFFIX, module)

    def __delitem__(self, stage: str) -> None:
        del self._modules[stage + self._SUFFIX]

    def __contains__(self, stage: object) -> bool:
        return isinstance(stage, str) and stage + self._SUFFIX in self._modules

    def __iter__(self) -> Iterator[str]:
        return iter([k.removesuffix(self._SUFFIX) for k in self._modules])

    def keys(self) -> list[str]:  # type: ignore[override]
        return list(self)

    def items(self) -> list[tuple[str, MetricCollection]]:  # type: ignore[override]
        return [(stage, self[stage]) for stage in self]

    def values(self) -> list[MetricCollection]:  # type: ignore[override]
        return [self[stage] for stage in self]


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


class MotionSegTask(nn.Module):
    """Motion segmentation task: owns the head, its weighted loss terms and its metrics.

    Args:
        head: module ``head(frames (B, T, C, H, W)[, current_features=...]) -> {"logits":
            (B, 2, H, W)}`` (``bevmtl.heads.MotionSegHead``).
        losses: name -> loss module ``loss(logits, target) -> scalar``; reported as
            ``loss_<name>``. Default ``{"ce": WeightedCrossEntropy()}``.
        loss_weights: name -> weight of that term (default 1 for each); names must be in
            ``losses``.
        use_backbone_encoder: pass the backbone's ``enc1..enc3`` to the head as the current
            frame's encoder features.
        metrics_on_train: whether the training loop should update the ``train`` metrics.

    Attributes:
        metrics: ``StageMetrics`` stage (``train``/``val``/``test``) -> ``MetricCollection`` named
            ``bev_iou``, ``bev_iou_skip_empty``, ``point_iou``, ``point_iou_in_grid`` (no prefix:
            the training loop logs each as ``<stage>/<task>/<name>``).
    """

    name = "motion"

    def __init__(
        self,
        head: nn.Module,
        losses: Mapping[str, nn.Module] | None = None,
        loss_weights: Mapping[str, float] | None = None,
        use_backbone_encoder: bool = False,
        metrics_on_train: bool = True,
    ) -> None:
        super().__init__()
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
        self.use_backbone_encoder = use_backbone_encoder
        self.metrics_on_train = metrics_on_train
        self.metrics = StageMetrics({stage: _metric_collection() for stage in STAGES})

    def build_targets(self, batch: Mapping[str, Any]) -> dict[str, Any] | None:
        """Targets of a batch, or ``None`` when it carries no motion labels.

        Returns:
            ``{"motion": (B, H, W) int64}`` plus ``point_cells`` / ``point_motion`` (lists of B
            ``(N_i,)`` tensors) when the batch has both.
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
            return dict(self.head(frames))
        if features is None or any(k not in features for k in BACKBONE_ENCODER_KEYS):
            raise ValueError(
                f"use_backbone_encoder needs backbone features {list(BACKBONE_ENCODER_KEYS)}"
            )
        current = {k: features[k] for k in BACKBONE_ENCODER_KEYS}
        return dict(self.head(frames, current_features=current))

    def loss(self, outputs: Mapping[str, Tensor], targets: Mapping[str, Any]) -> dict[str, Tensor]:
        """Weighted loss terms ``{"loss_<name>": scalar}``; their sum is the task's loss."""
        logits, target = outputs["logits"], targets["motion"]
        return {
            f"loss_{name}": self.loss_weights[name] * fn(logits, target)
            for name, fn in self.losses.items()
        }

    @torch.no_grad()
    def update_metrics(
        self, stage: str, outputs: Mapping[str, Tensor], targets: Mapping[str, Any] | None
    ) -> None:
        """Accumulate the stage's metrics (a no-op without targets; point metrics need points)."""
        if targets is None:
            return
        metrics = self.metrics[stage]
        moving = self.decode(outputs)["moving"]
        target = targets["motion"]
        metrics["bev_iou"].update(moving, target)
        metrics["bev_iou_skip_empty"].update(moving, target)
        if targets.get("point_cells") is not None and targets.get("point_motion") is not None:
            for key in ("point_iou", "point_iou_in_grid"):
                metrics[key].update(moving, targets["point_cells"], targets["point_motion"])

    @torch.no_grad()
    def decode(self, outputs: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """``{"moving": (B, H, W) bool (argmax), "prob": (B, H, W) float moving probability}``."""
        logits = outputs["logits"]
        if logits.ndim != 4 or logits.shape[1] != 2:
            raise ValueError(f"expected logits (B, 2, H, W), got {tuple(logits.shape)}")
        return {
            "moving": logits.argmax(dim=1) == MOVING,
            "prob": logits.float().softmax(dim=1)[:, MOVING],
        }

    def set_class_frequencies(self, freqs: Sequence[float]) -> None:
        """Pass ``[f_static, f_moving]`` to every loss that derives weights from frequencies."""
        if len(freqs) != 2:
            raise ValueError(f"expected [f_static, f_moving], got {list(freqs)}")
        for fn in self.losses.values():
            setter = getattr(fn, "set_class_frequencies", None)
            if callable(setter):
                setter(freqs)
