"""Dataset-level semantic segmentation metrics from one confusion matrix (torchmetrics).

One ``(K, K)`` confusion matrix ``[ground truth, prediction]`` is summed over every labelled
cell of the epoch (and across DDP processes, ``dist_reduce_fx="sum"``), as semantic-kitti-api
does; IoUs are computed from it once, never averaged over frames or batches.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor
from torchmetrics import Metric

__all__ = ["SemSegIoU", "iou_from_confusion"]


def iou_from_confusion(confmat: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``(iou (K,), present (K,) bool, accuracy ())`` of a ``[gt, pred]`` matrix ``(K, K)``.

    ``iou_c = TP / (TP + FP + FN)``; NaN for a class absent from the ground truth (``present``
    False), whose IoU is undefined (its false positives still lower the other classes' IoU).
    ``accuracy``: correctly labelled cells over labelled cells (0 when there is none).
    """
    cm = confmat.double()
    tp = cm.diagonal()
    gt = cm.sum(dim=1)
    pred = cm.sum(dim=0)
    present = gt > 0
    iou = torch.where(present, tp / (gt + pred - tp).clamp_min(1.0), torch.nan)
    total = cm.sum()
    acc = torch.where(total > 0, tp.sum() / total.clamp_min(1.0), 0.0)
    return iou.float(), present, acc.float()


class SemSegIoU(Metric):
    """Per-class IoU, mIoU and cell accuracy over labelled BEV cells.

    Args:
        classes: K class names (``iou_<name>`` keys).
        ignore_index: target label that is not counted.

    ``update(preds, target)``: ``preds (B, H, W)`` class indices (or ``(B, K, H, W)`` logits),
    ``target (B, H, W)`` class indices with ``ignore_index``. ``compute()`` returns
    ``{"miou": mean IoU over the classes present in the ground truth (0 when none is),
    "acc": cell accuracy, "iou_<class>": IoU (NaN when absent from the ground truth)}``.

    Attributes:
        confmat: ``(K, K) int64`` counts ``[gt, pred]`` (summed across processes).
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False
    confmat: Tensor

    def __init__(self, classes: Sequence[str], ignore_index: int = 255, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.classes = tuple(str(c) for c in classes)
        if not self.classes:
            raise ValueError("SemSegIoU needs at least one class")
        self.ignore_index = int(ignore_index)
        k = len(self.classes)
        self.add_state("confmat", default=torch.zeros(k, k, dtype=torch.long), dist_reduce_fx="sum")

    def update(self, preds: Tensor, target: Tensor) -> None:
        if preds.ndim == 4:
            preds = preds.argmax(dim=1)
        if preds.shape != target.shape or target.ndim != 3:
            raise ValueError(
                f"expected preds and target (B, H, W), got {tuple(preds.shape)}, "
                f"{tuple(target.shape)}"
            )
        k = len(self.classes)
        valid = target != self.ignore_index
        gt = target[valid].long()
        pr = preds[valid].long().to(gt.device)
        if gt.numel() and (int(gt.min()) < 0 or int(gt.max()) >= k):
            raise ValueError(f"target classes must lie in [0, {k}) or be {self.ignore_index}")
        if pr.numel() and (int(pr.min()) < 0 or int(pr.max()) >= k):
            raise ValueError(f"predicted classes must lie in [0, {k})")
        self.confmat += torch.bincount(gt * k + pr, minlength=k * k).reshape(k, k)

    def compute(self) -> dict[str, Tensor]:
        iou, present, acc = iou_from_confusion(self.confmat)
        miou = iou[present].mean() if bool(present.any()) else iou.new_zeros(())
        out = {"miou": miou, "acc": acc}
        out.update({f"iou_{name}": iou[c] for c, name in enumerate(self.classes)})
        return out
