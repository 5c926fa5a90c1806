"""Detection average precision as torchmetrics ``Metric`` subclasses that sync under DDP.

Two metrics share one machinery (``_DetectionAP``): detections are matched to ground truth in
``update`` (per frame and class, greedily in descending score order), and only per-detection
rows (score, class, one true-positive flag per threshold) and per-class ground-truth counts are
kept. Rows are ``cat`` states and counts ``sum`` states, so gathering them across processes
gives exactly the single-process result; ``compute`` ranks all rows of a class by score.

* ``CenterDistanceAP``: nuScenes-style matching by BEV centre distance (a detection is a true
  positive when the closest still unmatched ground truth of its class is nearer than the
  threshold, strictly, as in the nuScenes devkit).
* ``BEVIoUAP``: matching by rotated BEV IoU (the unmatched ground truth with the highest IoU; a
  true positive when that IoU is >= the threshold).

AP is the 101-point interpolated average precision: precision is made monotone non-increasing
(each value replaced by the best precision at that or a higher recall), read at recall
``0, 0.01, ..., 1`` (0 past the highest recall reached) and averaged. The nuScenes clipping
(drop recall < 0.1, subtract precision 0.1 and rescale) is off by default and available as
``min_recall`` / ``min_precision``. A class without ground truth has AP NaN and is left out of
the means.

Boxes are ``(K, 7)`` x, y, z (centre), l, w, h [m], yaw [rad about z from x] in the LiDAR frame.
"""

from __future__ import annotations

from abc import abstractmethod
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor
from torchmetrics import Metric

__all__ = ["BEVIoUAP", "CenterDistanceAP", "average_precision", "rotated_iou_bev"]

F64 = npt.NDArray[np.float64]

_RECALL_POINTS = np.linspace(0.0, 1.0, 101)


# ----------------------------------------------------------------------------- rotated IoU


def _corners(boxes: Tensor) -> Tensor:
    """``(N, 4, 2)`` counter-clockwise BEV corners of ``(N, 5)`` x, y, l, w, yaw boxes."""
    half_l, half_w = boxes[:, 2] / 2, boxes[:, 3] / 2
    local = torch.stack(
        [
            torch.stack([half_l, -half_w], dim=1),
            torch.stack([half_l, half_w], dim=1),
            torch.stack([-half_l, half_w], dim=1),
            torch.stack([-half_l, -half_w], dim=1),
        ],
        dim=1,
    )  # (N, 4, 2), counter-clockwise in a right-handed x-y plane
    c, s = torch.cos(boxes[:, 4])[:, None], torch.sin(boxes[:, 4])[:, None]
    x = local[..., 0] * c - local[..., 1] * s + boxes[:, None, 0]
    y = local[..., 0] * s + local[..., 1] * c + boxes[:, None, 1]
    return torch.stack([x, y], dim=-1)


def _polygon_area(poly: Tensor, count: Tensor) -> Tensor:
    """Shoelace area ``(P,)`` of polygons ``(P, K, 2)``; the first ``count (P,)`` rows are valid."""
    k = poly.shape[1]
    idx = torch.arange(k, device=poly.device)[None, :]
    valid = idx < count[:, None]
    nxt = torch.where(valid, (idx + 1) % count.clamp_min(1)[:, None], idx)
    q = torch.gather(poly, 1, nxt[..., None].expand(-1, -1, 2))
    cross = poly[..., 0] * q[..., 1] - poly[..., 1] * q[..., 0]
    return 0.5 * torch.where(valid, cross, torch.zeros_like(cross)).sum(dim=1).abs()


def _clip_convex(subject: Tensor, count: Tensor, clip: Tensor) -> tuple[Tensor, Tensor]:
    """Sutherland–Hodgman clipping of convex polygons by convex counter-clockwise polygons.

    Args:
        subject: ``(P, K, 2)`` polygons, the first ``count (P,)`` vertices valid, in order.
        clip: ``(P, 4, 2)`` counter-clockwise clip polygons (one per subject).

    Returns:
        ``(P, K', 2)`` clipped polygons and their vertex counts ``(P,)``.
    """
    for e in range(clip.shape[1]):
        a, b = clip[:, e], clip[:, (e + 1) % clip.shape[1]]  # (P, 2) edge a -> b
        k = subject.shape[1]
        idx = torch.arange(k, device=subject.device)[None, :]
        valid = idx < count[:, None]
        nxt_idx = torch.where(valid, (idx + 1) % count.clamp_min(1)[:, None], idx)
        nxt = torch.gather(subject, 1, nxt_idx[..., None].expand(-1, -1, 2))
        edge = (b - a)[:, None, :]

        def side(p: Tensor, a: Tensor = a, edge: Tensor = edge) -> Tensor:
            # > 0 left of a -> b (inside a counter-clockwise polygon)
            return edge[..., 0] * (p[..., 1] - a[:, None, 1]) - edge[..., 1] * (
                p[..., 0] - a[:, None, 0]
            )

        s_cur, s_nxt = side(subject), side(nxt)
        in_cur, in_nxt = s_cur >= 0, s_nxt >= 0
        t = (s_cur / torch.where(s_cur == s_nxt, torch.ones_like(s_cur), s_cur - s_nxt))[..., None]
        cross_pt = subject + t * (nxt - subject)
        # Vertex i emits itself (if inside) then the crossing of edge i -> i+1 (if any).
        out = torch.stack([subject, cross_pt], dim=2).reshape(len(subject), 2 * k, 2)
        keep = torch.stack([valid & in_cur, valid & (in_cur != in_nxt)], dim=2).reshape(-1, 2 * k)
        order = torch.argsort((~keep).to(torch.int8), dim=1, stable=True)
        # A convex polygon cut by a line gains at most one vertex; 16 leaves room for round-off.
        width = min(2 * k, 16)
        order = order[:, :width]
        subject = torch.gather(out, 1, order[..., None].expand(-1, -1, 2))
        count = keep.sum(dim=1).clamp_max(width)
    return subject, count


def rotated_iou_bev(a: Any, b: Any) -> Any:
    """BEV IoU of rotated rectangles, by Sutherland–Hodgman clipping of each pair.

    Args:
        a: ``(N, 7)`` x, y, z, l, w, h, yaw or ``(N, 5)`` x, y, l, w, yaw boxes (metres, radians),
            a tensor or an array.
        b: ``(M, 7)`` or ``(M, 5)`` boxes in the same frame.

    Returns:
        ``(N, M)`` IoU in [0, 1]: a tensor (dtype and device of ``a``) for tensor input, else a
        ``float64`` array. Pairs too far apart to touch are 0 without clipping; a pair of
        zero-area boxes is 0.
    """
    as_numpy = not isinstance(a, Tensor)
    ta, tb = torch.as_tensor(a), torch.as_tensor(b)
    device = ta.device
    out_dtype = ta.dtype if ta.is_floating_point() and not as_numpy else torch.float64
    ba, bb = _bev5(ta, "a").to(device, torch.float64), _bev5(tb, "b").to(device, torch.float64)
    iou = torch.zeros(len(ba), len(bb), dtype=torch.float64, device=device)
    if len(ba) and len(bb):
        # Circumscribed circles that do not meet bound out most pairs cheaply.
        radius_a = 0.5 * torch.hypot(ba[:, 2], ba[:, 3])
        radius_b = 0.5 * torch.hypot(bb[:, 2], bb[:, 3])
        dist = torch.cdist(ba[:, :2], bb[:, :2])
        ia, ib = torch.nonzero(dist <= radius_a[:, None] + radius_b[None, :], as_tuple=True)
        if len(ia):
            pa, pb = _corners(ba)[ia], _corners(bb)[ib]
            count = torch.full((len(ia),), 4, dtype=torch.long, device=device)
            poly, count = _clip_convex(pa, count, pb)
            inter = _polygon_area(poly, count)
            area_a = ba[ia, 2] * ba[ia, 3]
            area_b = bb[ib, 2] * bb[ib, 3]
            union = area_a + area_b - inter
            iou[ia, ib] = torch.where(
                union > 0, inter / union.clamp_min(1e-12), torch.zeros_like(inter)
            ).clamp(0.0, 1.0)
    if as_numpy:
        return iou.cpu().numpy()
    return iou.to(out_dtype)


def _bev5(boxes: Tensor, name: str) -> Tensor:
    """``(N, 5)`` x, y, l, w, yaw from ``(N, 7)`` or ``(N, 5)`` boxes."""
    if boxes.ndim != 2 or boxes.shape[1] not in (5, 7):
        raise ValueError(
            f"{name}: boxes must have shape (N, 7) or (N, 5), got {tuple(boxes.shape)}"
        )
    return boxes[:, [0, 1, 3, 4, 6]] if boxes.shape[1] == 7 else boxes


# ----------------------------------------------------------------------------- AP machinery


def average_precision(
    scores: npt.ArrayLike,
    tp: npt.ArrayLike,
    num_gt: int,
    min_recall: float = 0.0,
    min_precision: float = 0.0,
) -> float:
    """101-point interpolated AP of one class (see the module docstring).

    Args:
        scores: ``(K,)`` detection scores (any order; ranked here, highest first, stable).
        tp: ``(K,)`` bool, whether each detection matched a ground truth.
        num_gt: ground-truth objects of the class; 0 gives NaN.
        min_recall / min_precision: nuScenes clipping (0.1 / 0.1 there); 0 disables it.

    Returns:
        AP in [0, 1], or NaN without ground truth.
    """
    if num_gt <= 0:
        return float("nan")
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    hits = np.asarray(tp, dtype=bool).reshape(-1)
    if len(s) == 0:
        return 0.0
    order = np.argsort(-s, kind="stable")
    ctp = np.cumsum(hits[order])
    recall = ctp / num_gt
    precision = ctp / np.arange(1, len(s) + 1)
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    # First ranked detection reaching each recall level (a tiny tolerance for round-off).
    pos = np.searchsorted(recall, _RECALL_POINTS - 1e-12, side="left")
    interp = np.where(pos < len(s), envelope[np.minimum(pos, len(s) - 1)], 0.0)
    if min_recall > 0:  # nuScenes keeps the recall points above min_recall
        interp = interp[round(100 * min_recall) + 1 :]
    interp = np.clip(interp - min_precision, 0.0, None)
    return float(interp.mean() / (1.0 - min_precision))


def _greedy_match(cost: F64, limits: F64, strict: bool) -> npt.NDArray[np.bool_]:
    """Greedy matching of score-ranked detections to ground truth, for several limits at once.

    Args:
        cost: ``(K, M)`` matching cost (lower is better), rows in descending score order.
        limits: ``(T,)`` largest accepted cost per threshold.
        strict: accept ``cost < limit`` (else ``cost <= limit``).

    Returns:
        ``(K, T) bool`` true-positive flags: each detection takes the cheapest ground truth not
        yet taken (under that threshold) when its cost is within the limit.
    """
    k, m = cost.shape
    tp = np.zeros((k, len(limits)), dtype=bool)
    if k == 0 or m == 0:
        return tp
    taken = np.zeros((len(limits), m), dtype=bool)
    rows = np.arange(len(limits))
    for i in range(k):
        c = np.where(taken, np.inf, cost[i][None, :])  # (T, M)
        j = np.argmin(c, axis=1)
        best = c[rows, j]
        ok = best < limits if strict else best <= limits
        tp[i] = ok
        taken[rows[ok], j[ok]] = True
    return tp


def _cat(state: Tensor | list[Tensor]) -> Tensor:
    """A ``cat`` state as one tensor (empty when nothing was added)."""
    if isinstance(state, Tensor):
        return state
    return torch.cat(state) if state else torch.zeros(0)


class _DetectionAP(Metric):
    """Shared state and AP computation; subclasses define the matching cost and key names.

    Args:
        classes: class names; by default ``labels`` in ``preds``/``targets`` index them and all
            are reported.
        thresholds: ``(T,)`` matching thresholds.
        class_index: label value of each of ``classes`` (default ``0..C-1``); labels not listed
            are ignored.
        evaluate: report only these names of ``classes`` (``labels`` still index ``classes``);
            e.g. ``classes=("car", "pedestrian", "cyclist"), evaluate=("car",)``. Not together
            with ``class_index``.
        min_recall / min_precision: nuScenes AP clipping (off by default).

    Attributes:
        classes: the reported class names; class_index: their label values.

    States (lists concatenated / sums across processes):
        det_scores ``(K,)``, det_labels ``(K,)`` (position in ``classes``), det_tp ``(K*T,)``
        (row-major ``(K, T)`` 0/1 flags), all floating point so that an empty process syncs;
        gt_counts ``(C,) int64``.
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False
    #: strict (``<``) or inclusive (``<=``) acceptance of ``cost`` against the limit.
    _strict = False

    det_scores: list[Tensor] | Tensor
    det_labels: list[Tensor] | Tensor
    det_tp: list[Tensor] | Tensor
    gt_counts: Tensor

    def __init__(
        self,
        classes: Sequence[str],
        thresholds: Sequence[float],
        *,
        class_index: Sequence[int] | None = None,
        evaluate: Sequence[str] | None = None,
        min_recall: float = 0.0,
        min_precision: float = 0.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        names = tuple(classes)
        self.thresholds = tuple(float(t) for t in thresholds)
        if not names or not self.thresholds:
            raise ValueError("need at least one class and one threshold")
        if evaluate is not None:
            if class_index is not None:
                raise ValueError("give class_index or evaluate, not both")
            unknown = [c for c in evaluate if c not in names]
            if unknown or not evaluate:
                raise ValueError(f"evaluate {list(evaluate)} must name classes of {names}")
            class_index = [names.index(c) for c in evaluate]
            names = tuple(evaluate)
        self.classes = names
        index = tuple(range(len(self.classes))) if class_index is None else tuple(class_index)
        if len(index) != len(self.classes) or len(set(index)) != len(index):
            raise ValueError(
                f"class_index {index} must give one distinct label per class {self.classes}"
            )
        self.class_index = index
        if not (0.0 <= min_recall < 1.0 and 0.0 <= min_precision < 1.0):
            raise ValueError("min_recall and min_precision must lie in [0, 1)")
        self.min_recall, self.min_precision = float(min_recall), float(min_precision)
        self.add_state("det_scores", default=[], dist_reduce_fx="cat")
        self.add_state("det_labels", default=[], dist_reduce_fx="cat")
        self.add_state("det_tp", default=[], dist_reduce_fx="cat")
        self.add_state(
            "gt_counts",
            default=torch.zeros(len(self.classes), dtype=torch.long),
            dist_reduce_fx="sum",
        )

    @abstractmethod
    def _cost(self, pred_boxes: Tensor, gt_boxes: Tensor) -> tuple[F64, F64]:
        """``(cost (K, M), limits (T,))`` for one frame and class (lower cost is better)."""

    @abstractmethod
    def _key(self, cls: str, thr: float) -> str:
        """The result key of class ``cls`` at threshold ``thr``."""

    @abstractmethod
    def _mean_key(self, thr: float) -> str:
        """The result key of the class mean at threshold ``thr``."""

    _overall_key = "map"

    def update(
        self, preds: Sequence[Mapping[str, Tensor]], targets: Sequence[Mapping[str, Tensor]]
    ) -> None:
        """Match one batch of frames.

        Args:
            preds: per frame ``{"boxes": (K, 7), "scores": (K,), "labels": (K,) int}``.
            targets: per frame ``{"boxes": (M, 7), "labels": (M,) int}``.
        """
        if len(preds) != len(targets):
            raise ValueError(f"{len(preds)} prediction frames but {len(targets)} target frames")
        scores_out, labels_out, tp_out = [], [], []
        counts = torch.zeros(len(self.classes), dtype=torch.long)
        for frame, (pred, target) in enumerate(zip(preds, targets, strict=True)):
            p_boxes, p_scores, p_labels = _frame(pred, ("boxes", "scores", "labels"), frame)
            g_boxes, g_labels = _frame(target, ("boxes", "labels"), frame)
            if len(p_scores) != len(p_boxes) or len(p_labels) != len(p_boxes):
                raise ValueError(f"preds[{frame}]: boxes, scores and labels differ in length")
            if len(g_labels) != len(g_boxes):
                raise ValueError(f"targets[{frame}]: boxes and labels differ in length")
            for c, label in enumerate(self.class_index):
                gt = g_boxes[g_labels == label]
                counts[c] += len(gt)
                sel = torch.nonzero(p_labels == label).reshape(-1)
                if len(sel) == 0:
                    continue
                sel = sel[torch.argsort(-p_scores[sel], stable=True)]
                if len(gt):
                    cost, limits = self._cost(p_boxes[sel], gt)
                    tp = _greedy_match(cost, limits, self._strict)
                else:
                    tp = np.zeros((len(sel), len(self.thresholds)), dtype=bool)
                scores_out.append(p_scores[sel])
                labels_out.append(torch.full((len(sel),), c))
                tp_out.append(torch.from_numpy(tp.reshape(-1)))
        self.gt_counts += counts.to(self.gt_counts.device)
        if scores_out:
            dev, dt = self.gt_counts.device, self.dtype
            self.det_scores.append(torch.cat(scores_out).to(dev, dt))  # type: ignore[union-attr]
            self.det_labels.append(torch.cat(labels_out).to(dev, dt))  # type: ignore[union-attr]
            self.det_tp.append(torch.cat(tp_out).to(dev, dt))  # type: ignore[union-attr]

    def compute(self) -> dict[str, Tensor]:
        """``{per-class-and-threshold AP, per-threshold mean, overall mean}`` scalar tensors."""
        scores = _cat(self.det_scores).double().cpu().numpy()
        labels = _cat(self.det_labels).cpu().numpy().round().astype(np.int64)
        tp = _cat(self.det_tp).cpu().numpy().reshape(len(scores), len(self.thresholds)) > 0.5
        gt = self.gt_counts.cpu().numpy()
        ap = np.full((len(self.classes), len(self.thresholds)), np.nan)
        for c in range(len(self.classes)):
            mask = labels == c
            for t in range(len(self.thresholds)):
                ap[c, t] = average_precision(
                    scores[mask], tp[mask, t], int(gt[c]), self.min_recall, self.min_precision
                )
        out: dict[str, Tensor] = {}
        for c, name in enumerate(self.classes):
            for t, thr in enumerate(self.thresholds):
                out[self._key(name, thr)] = torch.tensor(ap[c, t], dtype=torch.float32)
        has_gt = gt > 0
        for t, thr in enumerate(self.thresholds):
            out[self._mean_key(thr)] = torch.tensor(_nanmean(ap[has_gt, t]), dtype=torch.float32)
        out[self._overall_key] = torch.tensor(_nanmean(ap[has_gt]), dtype=torch.float32)
        return out


def _nanmean(values: F64) -> float:
    return float(values.mean()) if values.size else float("nan")


def _frame(d: Mapping[str, Tensor], keys: tuple[str, ...], frame: int) -> list[Tensor]:
    missing = [k for k in keys if k not in d]
    if missing:
        raise KeyError(f"frame {frame}: missing {missing}; got {sorted(d)}")
    out = [torch.as_tensor(d[k]).detach() for k in keys]
    if out[0].ndim != 2 or out[0].shape[1] != 7:
        raise ValueError(f"frame {frame}: boxes must be (K, 7), got {tuple(out[0].shape)}")
    return out


class CenterDistanceAP(_DetectionAP):
    """nuScenes-style BEV centre-distance AP per class and distance threshold.

    Args:
        classes: class names (``labels`` index them, or see ``class_index``).
        thresholds: centre distances [m]; a match needs distance < threshold.
        class_index / evaluate / min_recall / min_precision: see ``_DetectionAP``.

    ``update(preds, targets)``: per frame ``preds`` ``{"boxes": (K, 7), "scores": (K,),
    "labels": (K,)}`` and ``targets`` ``{"boxes": (M, 7), "labels": (M,)}`` (LiDAR frame).
    ``compute()``: ``ap_<class>_<thr>m`` (e.g. ``ap_car_2.0m``), ``map_<thr>m`` (mean over the
    classes with ground truth) and ``map`` (mean over classes and thresholds).
    """

    _strict = True

    def __init__(
        self,
        classes: Sequence[str],
        thresholds: Sequence[float] = (0.5, 1.0, 2.0, 4.0),
        *,
        class_index: Sequence[int] | None = None,
        evaluate: Sequence[str] | None = None,
        min_recall: float = 0.0,
        min_precision: float = 0.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(
            classes,
            thresholds,
            class_index=class_index,
            evaluate=evaluate,
            min_recall=min_recall,
            min_precision=min_precision,
            **kwargs,
        )

    def _cost(self, pred_boxes: Tensor, gt_boxes: Tensor) -> tuple[F64, F64]:
        p = pred_boxes[:, :2].double().cpu().numpy()
        g = gt_boxes[:, :2].double().cpu().numpy()
        dist = np.hypot(p[:, None, 0] - g[None, :, 0], p[:, None, 1] - g[None, :, 1])
        return dist, np.asarray(self.thresholds)

    def _key(self, cls: str, thr: float) -> str:
        return f"ap_{cls}_{thr}m"

    def _mean_key(self, thr: float) -> str:
        return f"map_{thr}m"


class BEVIoUAP(_DetectionAP):
    """Rotated BEV IoU AP per class and IoU threshold (default: cars at 0.5 and 0.7).

    Args:
        classes: class names (``labels`` index them, or see ``class_index``).
        iou_thresholds: a match needs IoU >= threshold.
        class_index: label value of each class (default ``0..C-1``), e.g. ``classes=("car",),
            class_index=(0,)``; or ``evaluate``: the reported subset of ``classes``, e.g.
            ``classes=("car", "pedestrian", "cyclist"), evaluate=("car",)``.
        min_recall / min_precision: see ``_DetectionAP``.

    ``update`` as ``CenterDistanceAP``. ``compute()``: ``ap_<class>_iou<thr>`` (e.g.
    ``ap_car_iou0.7``), ``map_iou<thr>`` and ``map_iou`` (means over classes with ground truth).
    """

    _overall_key = "map_iou"

    def __init__(
        self,
        classes: Sequence[str] = ("car",),
        iou_thresholds: Sequence[float] = (0.5, 0.7),
        *,
        class_index: Sequence[int] | None = None,
        evaluate: Sequence[str] | None = None,
        min_recall: float = 0.0,
        min_precision: float = 0.0,
        **kwargs: Any,
    ) -> None:
        super().__init__(
            classes,
            iou_thresholds,
            class_index=class_index,
            evaluate=evaluate,
            min_recall=min_recall,
            min_precision=min_precision,
            **kwargs,
        )

    def _cost(self, pred_boxes: Tensor, gt_boxes: Tensor) -> tuple[F64, F64]:
        iou = rotated_iou_bev(pred_boxes.double().cpu(), gt_boxes.double().cpu()).numpy()
        return -iou, -np.asarray(self.thresholds)

    def _key(self, cls: str, thr: float) -> str:
        return f"ap_{cls}_iou{thr}"

    def _mean_key(self, thr: float) -> str:
        return f"map_iou{thr}"
