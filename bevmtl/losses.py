"""Segmentation losses for BEV cell labels (torch only).

* ``WeightedCrossEntropy``: class-weighted cross-entropy with an ignore label. The weights come
  from the training set's label frequencies ``f_c`` (``class_weights_from_frequencies``):
  ``"log"`` (LiMoSeg / ENet style) ``w_c = 1 / ln(f_c + eps)``, eps = 1.02; ``"inverse"`` (LMNet)
  ``w_c = 1 / (f_c + eps)``, eps = 0.001.
* ``LovaszSoftmax``: the Lovász-softmax loss of Berman, Triki and Blaschko, "The Lovász-Softmax
  loss" (CVPR 2018): a convex surrogate of the per-class Jaccard loss ``1 - IoU_c``, evaluated on
  softmax probabilities.

Both take raw logits ``(B, K, H, W)`` and integer targets ``(B, H, W)`` (``ignore_index`` = 255 by
default, the house ignore code) and return a scalar. A target with every pixel ignored gives a
loss of exactly 0 that stays connected to the graph, so a batch without labelled cells cannot
produce NaN.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "DEFAULT_EPS",
    "LovaszSoftmax",
    "WeightedCrossEntropy",
    "class_weights_from_frequencies",
    "lovasz_softmax",
]

Weighting = Literal["log", "inverse"]

#: Default ``eps`` of each weighting rule.
DEFAULT_EPS: dict[str, float] = {"log": 1.02, "inverse": 0.001}


def class_weights_from_frequencies(
    freqs: Sequence[float] | Tensor,
    weighting: Weighting = "log",
    eps: float | None = None,
) -> Tensor:
    """Per-class loss weights ``(K,) float32`` from label frequencies.

    Args:
        freqs: ``(K,)`` fraction of labelled cells (or points) of each class, each in [0, 1]
            (ignored labels not counted); e.g. ``[f_static, f_moving]``.
        weighting: ``"log"``: ``w_c = 1 / ln(f_c + eps)`` (eps default 1.02);
            ``"inverse"``: ``w_c = 1 / (f_c + eps)`` (eps default 0.001, LMNet).
        eps: smoothing constant; ``None`` takes the rule's default.

    Raises:
        ValueError: unknown ``weighting``, frequencies outside [0, 1] or not 1-D, or an ``eps``
            that makes a weight non-positive or infinite (``"log"`` needs ``eps > 1 - f_c`` for
            every class, ``"inverse"`` needs ``eps > -f_c``).
    """
    if weighting not in DEFAULT_EPS:
        raise ValueError(f"weighting must be 'log' or 'inverse', got {weighting!r}")
    f = torch.as_tensor(freqs, dtype=torch.float64).detach().cpu()
    if f.ndim != 1 or f.numel() == 0:
        raise ValueError(f"freqs must be a non-empty 1-D sequence, got shape {tuple(f.shape)}")
    if not bool(torch.isfinite(f).all()) or bool((f < 0).any()) or bool((f > 1).any()):
        raise ValueError(f"freqs must be fractions in [0, 1], got {f.tolist()}")
    e = DEFAULT_EPS[weighting] if eps is None else float(eps)
    if weighting == "log":
        arg = f + e
        bad = [c for c in range(f.numel()) if not arg[c] > 1.0]
        if bad:
            need = 1.0 - float(f.min())
            raise ValueError(
                f"log weighting needs ln(f_c + eps) > 0, i.e. eps > 1 - f_c for every class; "
                f"eps={e} fails for classes {bad} (freqs {f.tolist()}): use eps > {need:g}"
            )
        w = 1.0 / torch.log(arg)
    else:
        arg = f + e
        bad = [c for c in range(f.numel()) if not arg[c] > 0.0]
        if bad:
            raise ValueError(
                f"inverse weighting needs f_c + eps > 0; eps={e} fails for classes {bad} "
                f"(freqs {f.tolist()})"
            )
        w = 1.0 / arg
    return w.to(torch.float32)


def _zero_loss(logits: Tensor) -> Tensor:
    """A scalar 0 that keeps the graph (and so gives finite zero gradients)."""
    return logits.sum() * 0.0


def _check_shapes(logits: Tensor, target: Tensor) -> None:
    if logits.ndim != 4 or target.shape != (logits.shape[0], *logits.shape[2:]):
        raise ValueError(
            f"expected logits (B, K, H, W) and target (B, H, W), got {tuple(logits.shape)} "
            f"and {tuple(target.shape)}"
        )


class WeightedCrossEntropy(nn.Module):
    """Class-weighted cross-entropy over BEV cells, ignoring ``ignore_index``.

    The loss is the weighted mean ``sum_i w_{y_i} * nll_i / sum_i w_{y_i}`` over non-ignored
    pixels (``torch.nn.functional.cross_entropy``'s convention), and 0 when no pixel is labelled.

    Args:
        weighting: rule turning frequencies into weights (``"log"`` or ``"inverse"``).
        eps: the rule's smoothing constant (``None``: 1.02 for log, 0.001 for inverse).
        class_weights: explicit ``(K,)`` weights; they override ``set_class_frequencies``.
        ignore_index: target value that contributes nothing.
        num_classes: K (default: ``len(class_weights)``, else 2). Until frequencies arrive the
            weights are all 1.

    Attributes:
        weight: ``(K,) float32`` buffer (saved in checkpoints) with the weights in use.
    """

    weight: Tensor

    def __init__(
        self,
        weighting: Weighting = "log",
        eps: float | None = None,
        class_weights: Sequence[float] | None = None,
        ignore_index: int = 255,
        num_classes: int | None = None,
    ) -> None:
        super().__init__()
        if weighting not in DEFAULT_EPS:
            raise ValueError(f"weighting must be 'log' or 'inverse', got {weighting!r}")
        self.weighting: Weighting = weighting
        self.eps = eps
        self.ignore_index = int(ignore_index)
        self.explicit_weights = class_weights is not None
        if class_weights is not None:
            w = torch.as_tensor(list(class_weights), dtype=torch.float32)
            if w.ndim != 1 or w.numel() == 0 or bool((w < 0).any()) or not w.isfinite().all():
                raise ValueError(f"class_weights must be finite and >= 0, got {class_weights}")
            if num_classes is not None and num_classes != w.numel():
                raise ValueError(
                    f"num_classes={num_classes} but {w.numel()} class_weights were given"
                )
        else:
            w = torch.ones(2 if num_classes is None else int(num_classes))
        self.register_buffer("weight", w)

    @property
    def num_classes(self) -> int:
        return int(self.weight.numel())

    def set_class_frequencies(self, freqs: Sequence[float] | Tensor) -> None:
        """Set the weights from ``(K,)`` label frequencies; a no-op with explicit weights."""
        if self.explicit_weights:
            return
        w = class_weights_from_frequencies(freqs, self.weighting, self.eps)
        if w.numel() != self.num_classes:
            raise ValueError(f"expected {self.num_classes} frequencies, got {w.numel()}")
        self.weight.copy_(w)

    def forward(self, logits: Tensor, target: Tensor) -> Tensor:
        """Scalar loss from logits ``(B, K, H, W)`` and labels ``(B, H, W)`` (int, 255 = ignore)."""
        _check_shapes(logits, target)
        if logits.shape[1] != self.num_classes:
            raise ValueError(f"logits have {logits.shape[1]} classes, weights {self.num_classes}")
        target = target.long()
        x = logits.float()
        w = self.weight.to(x.device)
        nll = F.cross_entropy(x, target, weight=w, ignore_index=self.ignore_index, reduction="none")
        valid = target != self.ignore_index
        pixel_w = w[torch.where(valid, target, torch.zeros_like(target))] * valid
        # nll is exactly 0 on ignored pixels, so an all-ignored batch gives 0 / tiny = 0 (no NaN).
        return nll.sum() / pixel_w.sum().clamp_min(torch.finfo(x.dtype).tiny)

    def extra_repr(self) -> str:
        eps = DEFAULT_EPS[self.weighting] if self.eps is None else self.eps
        src = "explicit" if self.explicit_weights else f"{self.weighting}, eps={eps}"
        return f"weights={[round(v, 4) for v in self.weight.tolist()]} ({src})"


def _lovasz_gradient(fg_sorted: Tensor) -> Tensor:
    """Gradient of the Lovász extension of the Jaccard loss, per column.

    ``fg_sorted`` is ``(P, K)``: 1 where the pixel belongs to class k, rows sorted by decreasing
    error of class k. Row i of the result is ``Delta_J(first i+1 rows) - Delta_J(first i rows)``
    where ``Delta_J(S) = 1 - |fg \\ S| / |fg u S|`` is the Jaccard loss when the pixels S are the
    mistakes (``|fg u S| >= 1`` for every non-empty S, so no division by zero).
    """
    gts = fg_sorted.sum(0)
    intersection = gts - fg_sorted.cumsum(0)
    union = gts + (1.0 - fg_sorted).cumsum(0)
    jaccard = 1.0 - intersection / union
    return torch.cat([jaccard[:1], jaccard[1:] - jaccard[:-1]], dim=0)


def lovasz_softmax(
    probs: Tensor,
    target: Tensor,
    ignore_index: int = 255,
    classes: str | Sequence[int] = "present",
) -> Tensor:
    """Lovász-softmax loss of probabilities ``(B, K, H, W)`` against labels ``(B, H, W)``.

    Per class c: errors ``m_i = |[y_i = c] - p_i,c|`` over non-ignored pixels, sorted decreasingly,
    dotted with the Lovász-extension gradient of the Jaccard loss; the loss is the mean over the
    selected classes (``"present"``: those in the labels, ``"all"``, or a list of class ids). For
    one-hot probabilities it equals the mean of ``1 - IoU_c``.
    """
    _check_shapes(probs, target)
    k = probs.shape[1]
    flat = probs.permute(0, 2, 3, 1).reshape(-1, k)
    labels = target.reshape(-1).long()
    valid = labels != ignore_index
    flat, labels = flat[valid], labels[valid]
    if labels.numel() == 0:
        return _zero_loss(probs)
    fg = F.one_hot(labels, k).to(flat.dtype)
    errors_sorted, order = (fg - flat).abs().sort(dim=0, descending=True)
    per_class = (errors_sorted * _lovasz_gradient(fg.gather(0, order))).sum(0)
    if classes == "present":
        select = fg.sum(0) > 0
    elif classes == "all":
        select = torch.ones(k, dtype=torch.bool, device=flat.device)
    elif isinstance(classes, str):
        raise ValueError(f"classes must be 'present', 'all' or a list of ids, got {classes!r}")
    else:
        select = torch.zeros(k, dtype=torch.bool, device=flat.device)
        select[list(classes)] = True
    if not bool(select.any()):
        return _zero_loss(probs)
    return per_class[select].mean()


class LovaszSoftmax(nn.Module):
    """Lovász-softmax loss (Berman et al. 2018) on ``softmax(logits)``.

    Args:
        ignore_index: label flattened out before the loss.
        classes: ``"present"`` (classes present in the batch's labels, the paper's default),
            ``"all"``, or a list of class ids to average over.
    """

    def __init__(self, ignore_index: int = 255, classes: str | Sequence[int] = "present") -> None:
        super().__init__()
        if isinstance(classes, str) and classes not in ("present", "all"):
            raise ValueError(f"classes must be 'present', 'all' or a list of ids, got {classes!r}")
        self.ignore_index = int(ignore_index)
        self.classes = classes if isinstance(classes, str) else [int(c) for c in classes]

    def forward(self, logits: Tensor, target: Tensor) -> Tensor:
        """Scalar loss from logits ``(B, K, H, W)`` and labels ``(B, H, W)`` (int, 255 = ignore)."""
        probs = logits.float().softmax(dim=1)
        return lovasz_softmax(probs, target, self.ignore_index, self.classes)

    def extra_repr(self) -> str:
        return f"ignore_index={self.ignore_index}, classes={self.classes!r}"
