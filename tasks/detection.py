"""Keypoint (object-centre) detection task (BEVDetNet): targets, losses, decoding, AP metrics.

Shapes: B batch, M padded objects per sample, K classes, H x W cells of ``grid``, N_b yaw bins,
D decoded detections per sample (``top_k``).

Batch keys (``bevmtl.data.datamodule.collate_windows``): ``boxes (B, M, 7)`` x, y, z, l, w, h,
yaw in the LiDAR frame of frame t (metres, radians), ``box_labels (B, M)`` class index (-1 pad),
``box_mask (B, M)`` and ``has_boxes (B,)``: which samples carry detection labels at all. A
sample without them adds nothing to the loss (not even heatmap negatives) and no metric.

Targets (CenterNet-style, on the stride-1 grid): a gaussian per object on its class heatmap,
peak 1 at the centre's cell, radius from the object's BEV size in cells (``gaussian_radius``,
at least ``min_radius``); at the centre cell the sub-cell offset, the centre z, log l/w/h, the yaw
bin and the in-bin residual. Losses: penalty-reduced focal loss on the heatmap (alpha 2, beta 4)
normalised by the number of objects, L1 on offset / z / log size / residual and cross-entropy on
the yaw bin at the centres. Decoding: sigmoid, 3x3 max-pool peak picking, top-K over classes and
cells, score threshold, back to metres in the LiDAR frame.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torchmetrics import MetricCollection

from bevmtl.geometry import BEVGrid

from .base import DataRequest, Drawing, Task, mean_sigmoid_logits, mean_softmax_logits
from .detection_metrics import BEVIoUAP, CenterDistanceAP

__all__ = ["KeypointDetectionTask", "gaussian_radius", "yaw_to_bin"]

LOSS_TERMS = ("heatmap", "offset", "z", "size", "yaw_bin", "yaw_res")


def gaussian_radius(length: Tensor, width: Tensor, min_overlap: float = 0.1) -> Tensor:
    """CenterNet's radius [cells] within which a shifted box keeps IoU >= ``min_overlap``.

    Args:
        length, width: ``(N,)`` box extents in cells.
    Returns ``(N,)`` radii (float; the smallest of the three corner cases).
    """
    h, w = length.float(), width.float()
    b1 = h + w
    c1 = w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + torch.sqrt(b1**2 - 4 * c1)) / 2
    b2 = 2 * (h + w)
    c2 = (1 - min_overlap) * w * h
    r2 = (b2 + torch.sqrt(b2**2 - 16 * c2)) / 2
    a3 = 4 * min_overlap
    b3 = -2 * min_overlap * (h + w)
    c3 = (min_overlap - 1) * w * h
    r3 = (b3 + torch.sqrt(b3**2 - 4 * a3 * c3)) / 2
    return torch.minimum(torch.minimum(r1, r2), r3)


def yaw_to_bin(yaw: Tensor, num_bins: int) -> tuple[Tensor, Tensor]:
    """``(bin (N,) int64, residual (N,) in bin widths, [-0.5, 0.5))`` of yaw angles [rad].

    Bin i covers ``[-pi + i w, -pi + (i + 1) w)`` with ``w = 2 pi / num_bins``.
    """
    width = 2.0 * math.pi / num_bins
    u = torch.remainder(yaw + math.pi, 2.0 * math.pi) / width
    bins = torch.clamp(u.floor().long(), 0, num_bins - 1)
    return bins, u - bins - 0.5


def bin_to_yaw(bins: Tensor, residual: Tensor, num_bins: int) -> Tensor:
    """Inverse of ``yaw_to_bin``: yaw [rad] wrapped to ``[-pi, pi)``."""
    width = 2.0 * math.pi / num_bins
    yaw = -math.pi + (bins.to(residual.dtype) + 0.5 + residual) * width
    return torch.remainder(yaw + math.pi, 2.0 * math.pi) - math.pi


def _gather(maps: Tensor, index: Tensor) -> Tensor:
    """``maps (B, C, H, W)`` at flat cells ``index (B, M)`` -> ``(B, M, C)``."""
    b, c = maps.shape[:2]
    flat = maps.reshape(b, c, -1)
    return flat.gather(2, index[:, None, :].expand(b, c, index.shape[1])).transpose(1, 2)


class KeypointDetectionTask(Task):
    """Object-centre detection on the backbone's stride-1 features (see the module docstring).

    Args:
        head: ``bevmtl.heads.KeypointHead`` (its ``num_classes`` = ``len(classes)``), or a
            factory of one (a Hydra ``_partial_``) that ``bind`` calls with the backbone's
            ``feature_key`` width and ``len(classes)``.
        grid: the BEV grid the batch is rasterised on (cells -> metres).
        classes: class names, in heatmap order (box labels index into them).
        loss_weights: term -> weight (terms ``heatmap, offset, z, size, yaw_bin, yaw_res``).
        min_radius: smallest gaussian radius [cells]; gaussian_overlap: ``gaussian_radius``'s IoU.
        top_k, score_threshold, nms_kernel: decoding (peaks per sample, minimum score, max-pool
            window in cells).
        feature_key: which backbone map the head reads (stride 1).
        center_thresholds: centre-distance AP thresholds [m] (nuScenes style).
        iou_classes, iou_thresholds: classes and BEV IoU thresholds of the rotated-box AP.
        metrics_on_train: whether training updates the AP metrics (off: they cost a decode).

    Metrics (``metric_set``): dict-valued AP metrics, ``center_ap`` (``ap_<class>_<thr>m`` and
    means) and ``iou_ap`` (``ap_<class>_iou<thr>``), computed from the whole epoch's detections
    and logged as ``<stage>/<task>/<key>``.
    """

    def __init__(
        self,
        head: nn.Module,
        grid: BEVGrid,
        classes: Sequence[str] = ("car", "pedestrian", "cyclist"),
        loss_weights: Mapping[str, float] | None = None,
        min_radius: int = 1,
        gaussian_overlap: float = 0.1,
        top_k: int = 50,
        score_threshold: float = 0.1,
        nms_kernel: int = 3,
        feature_key: str = "out",
        center_thresholds: Sequence[float] = (0.5, 1.0, 2.0, 4.0),
        iou_classes: Sequence[str] = ("car",),
        iou_thresholds: Sequence[float] = (0.5, 0.7),
        metrics_on_train: bool = False,
    ) -> None:
        super().__init__(metrics_on_train)
        self._head: nn.Module | Callable[..., nn.Module] = head
        self.grid = grid
        self.classes = tuple(classes)
        if not self.classes:
            raise ValueError("KeypointDetectionTask.classes is empty")
        self.feature_key = feature_key
        if isinstance(head, nn.Module):
            self._set_head(head)
        weights = dict(loss_weights or {})
        unknown = sorted(set(weights) - set(LOSS_TERMS))
        if unknown:
            raise ValueError(f"loss_weights {unknown} name no loss term; terms: {LOSS_TERMS}")
        self.loss_weights = {k: float(weights.get(k, 1.0)) for k in LOSS_TERMS}
        if min_radius < 0 or not 0 < gaussian_overlap < 1 or top_k < 1 or nms_kernel % 2 != 1:
            raise ValueError(
                "KeypointDetectionTask needs min_radius >= 0, 0 < gaussian_overlap < 1, "
                f"top_k >= 1 and an odd nms_kernel; got {min_radius}, {gaussian_overlap}, "
                f"{top_k}, {nms_kernel}"
            )
        self.min_radius, self.gaussian_overlap = int(min_radius), float(gaussian_overlap)
        self.top_k, self.score_threshold = int(top_k), float(score_threshold)
        self.nms_kernel = int(nms_kernel)
        missing = [c for c in iou_classes if c not in self.classes]
        if missing:
            raise ValueError(f"iou_classes {missing} not among classes {list(self.classes)}")
        self.center_thresholds = tuple(float(t) for t in center_thresholds)
        self.iou_classes = tuple(iou_classes)
        self.iou_thresholds = tuple(float(t) for t in iou_thresholds)

    def _set_head(self, head: nn.Module) -> None:
        head_classes = getattr(head, "num_classes", len(self.classes))
        if head_classes != len(self.classes):
            raise ValueError(
                f"KeypointDetectionTask: head has {head_classes} heatmaps for {len(self.classes)} "
                f"classes {list(self.classes)}"
            )
        self.head = head
        self._head = head
        self.num_yaw_bins = int(getattr(head, "num_yaw_bins", 8))

    def bind(self, backbone_channels: Mapping[str, int] | None) -> None:
        """Build the head from its factory: ``in_channels`` from the backbone's
        ``feature_key`` map, ``num_classes`` from ``classes``."""
        if isinstance(self._head, nn.Module):
            return
        self._set_head(
            self.feature_head(
                self._head, backbone_channels, self.feature_key, num_classes=len(self.classes)
            )
        )

    def metric_set(self) -> MetricCollection:
        return MetricCollection(
            {
                "center_ap": CenterDistanceAP(self.classes, self.center_thresholds),
                "iou_ap": BEVIoUAP(self.classes, self.iou_thresholds, evaluate=self.iou_classes),
            }
        )

    def data_request(self) -> DataRequest:
        """Boxes of this task's classes in every sample that has a source of them."""
        return DataRequest(box_classes=self.classes)

    # ------------------------------------------------------------------ forward

    def forward(
        self, features: Mapping[str, Tensor] | None, batch: Mapping[str, Any]
    ) -> dict[str, Tensor]:
        """Raw head maps for the backbone's ``features[feature_key] (B, C, H, W)``."""
        if features is None or self.feature_key not in features:
            raise ValueError(
                f"the detection task needs the backbone's {self.feature_key!r} features: "
                "select a backbone (backbone=bevdetnet)"
            )
        x = features[self.feature_key]
        if tuple(x.shape[-2:]) != self.grid.shape:
            raise ValueError(
                f"backbone features {tuple(x.shape)} are not on the grid {self.grid.shape}"
            )
        return dict(self.head(x))

    # ------------------------------------------------------------------ targets

    def build_targets(self, batch: Mapping[str, Any]) -> dict[str, Any] | None:
        """Dense and per-object targets, or None when no sample of the batch has boxes.

        Returns:
            ``heatmap (B', K, H, W)`` for the B' samples with labels (``samples (B',)`` their
            positions), and per object ``index (B, M)`` flat cell, ``mask (B, M)``, ``offset
            (B, M, 2)`` [cells], ``z (B, M)`` [m], ``log_size (B, M, 3)``, ``yaw_bin (B, M)``,
            ``yaw_res (B, M)``, plus ``boxes``/``labels``/``valid`` for the metrics.
        """
        boxes = batch.get("boxes")
        if boxes is None:
            return None
        b = boxes.shape[0]
        has = batch.get("has_boxes")
        has = torch.ones(b, dtype=torch.bool, device=boxes.device) if has is None else has.bool()
        if not has.any():
            return None
        labels = batch["box_labels"].long()
        valid = batch["box_mask"].bool() & has[:, None] & (labels >= 0)
        valid &= labels < len(self.classes)
        h, w = self.grid.shape
        res = self.grid.resolution
        fx = (boxes[..., 0] - self.grid.x_range[0]) / res
        fy = (boxes[..., 1] - self.grid.y_range[0]) / res
        row, col = fx.floor().long(), fy.floor().long()
        inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
        mask = valid & inside
        index = torch.where(mask, row * w + col, torch.zeros_like(row))
        yaw_bin, yaw_res = yaw_to_bin(boxes[..., 6], self.num_yaw_bins)
        samples = torch.nonzero(has).flatten()
        heatmap = boxes.new_zeros((len(samples), len(self.classes), h, w))
        slot = torch.full((b,), -1, dtype=torch.long, device=boxes.device)
        slot[samples] = torch.arange(len(samples), device=boxes.device)
        radius = gaussian_radius(boxes[..., 3] / res, boxes[..., 4] / res, self.gaussian_overlap)
        radius = radius.floor().long().clamp_min(self.min_radius)
        for bi, mi in torch.nonzero(mask).tolist():
            self._draw(heatmap[slot[bi], labels[bi, mi]], row[bi, mi], col[bi, mi], radius[bi, mi])
        return {
            "heatmap": heatmap,
            "samples": samples,
            "index": index,
            "mask": mask,
            "offset": torch.stack([fx - row, fy - col], dim=-1),
            "z": boxes[..., 2],
            "log_size": boxes[..., 3:6].clamp_min(1e-3).log(),
            "yaw_bin": yaw_bin,
            "yaw_res": yaw_res,
            "boxes": boxes,
            "labels": labels,
            "valid": valid,
            "has_boxes": has,
        }

    @staticmethod
    def _draw(heat: Tensor, row: Tensor, col: Tensor, radius: Tensor) -> None:
        """Splat a gaussian (peak 1 at ``(row, col)``, sigma = (2r + 1) / 6) by maximum."""
        r = int(radius)
        sigma = (2 * r + 1) / 6.0
        h, w = heat.shape
        i, j = int(row), int(col)
        top, bottom = min(i, r), min(h - i, r + 1)
        left, right = min(j, r), min(w - j, r + 1)
        di = torch.arange(-top, bottom, device=heat.device, dtype=heat.dtype)
        dj = torch.arange(-left, right, device=heat.device, dtype=heat.dtype)
        g = torch.exp(-(di[:, None] ** 2 + dj[None, :] ** 2) / (2 * sigma * sigma))
        window = heat[i - top : i + bottom, j - left : j + right]
        torch.maximum(window, g, out=window)

    # ------------------------------------------------------------------ losses

    def loss(self, outputs: Mapping[str, Tensor], targets: Mapping[str, Any]) -> dict[str, Tensor]:
        """Weighted terms ``loss_<term>``; finite (zero regression terms) with no object."""
        logits = outputs["heatmap"][targets["samples"]].float()
        gt = targets["heatmap"]
        pos = gt.eq(1.0)
        num_pos = pos.sum().clamp_min(1).float()
        p = logits.sigmoid()
        pos_term = F.logsigmoid(logits) * (1 - p) ** 2
        neg_term = F.logsigmoid(-logits) * p**2 * (1 - gt) ** 4
        focal = -(pos_term[pos].sum() + neg_term[~pos].sum()) / num_pos

        mask = targets["mask"]
        index = targets["index"]
        count = mask.sum().clamp_min(1).float()

        def l1(pred: Tensor, target: Tensor) -> Tensor:
            err = (pred - target).abs().sum(-1) if pred.ndim == 3 else (pred - target).abs()
            return (err * mask).sum() / count

        at = {k: _gather(outputs[k].float(), index) for k in ("offset", "z", "size")}
        bins = _gather(outputs["yaw_bin"].float(), index)  # (B, M, N_b)
        res = _gather(outputs["yaw_res"].float(), index)
        yaw_bin = targets["yaw_bin"]
        ce = F.cross_entropy(
            bins.reshape(-1, bins.shape[-1]), yaw_bin.reshape(-1), reduction="none"
        )
        res_at_bin = res.gather(2, yaw_bin[..., None])[..., 0]
        terms = {
            "heatmap": focal,
            "offset": l1(at["offset"], targets["offset"]),
            "z": l1(at["z"][..., 0], targets["z"]),
            "size": l1(at["size"], targets["log_size"]),
            "yaw_bin": (ce.reshape(mask.shape) * mask).sum() / count,
            "yaw_res": l1(res_at_bin, targets["yaw_res"]),
        }
        return {f"loss_{k}": self.loss_weights[k] * v for k, v in terms.items()}

    # ------------------------------------------------------------------ decoding and metrics

    @torch.no_grad()
    def decode(self, outputs: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """Detections per sample: ``boxes (B, D, 7)`` (LiDAR frame, metres, radians),
        ``scores (B, D)``, ``labels (B, D)`` class index, ``valid (B, D)`` score >= threshold."""
        heat = outputs["heatmap"].float().sigmoid()
        b, k, h, w = heat.shape
        pad = self.nms_kernel // 2
        peaks = heat * (F.max_pool2d(heat, self.nms_kernel, stride=1, padding=pad) == heat)
        scores, flat = peaks.reshape(b, -1).topk(min(self.top_k, k * h * w), dim=1)
        labels = torch.div(flat, h * w, rounding_mode="floor")
        cell = flat % (h * w)
        row = torch.div(cell, w, rounding_mode="floor").float()
        col = (cell % w).float()
        offset = _gather(outputs["offset"].float(), cell)
        z = _gather(outputs["z"].float(), cell)[..., 0]
        size = _gather(outputs["size"].float(), cell).exp()
        bins = _gather(outputs["yaw_bin"].float(), cell).argmax(-1)
        res = _gather(outputs["yaw_res"].float(), cell).gather(2, bins[..., None])[..., 0]
        yaw = bin_to_yaw(bins, res, self.num_yaw_bins)
        x = self.grid.x_range[0] + (row + offset[..., 0]) * self.grid.resolution
        y = self.grid.y_range[0] + (col + offset[..., 1]) * self.grid.resolution
        boxes = torch.stack([x, y, z, size[..., 0], size[..., 1], size[..., 2], yaw], dim=-1)
        return {
            "boxes": boxes,
            "scores": scores,
            "labels": labels,
            "valid": scores >= self.score_threshold,
        }

    @staticmethod
    def as_lists(
        decoded: Mapping[str, Tensor], samples: Sequence[int] | None = None
    ) -> list[dict[str, Tensor]]:
        """Per-sample ``{"boxes" (D_i, 7), "scores" (D_i,), "labels" (D_i,)}`` (valid only)."""
        rows = range(decoded["boxes"].shape[0]) if samples is None else samples
        out = []
        for i in rows:
            keep = decoded["valid"][i]
            out.append({k: decoded[k][i][keep] for k in ("boxes", "scores", "labels")})
        return out

    @torch.no_grad()
    def update(
        self, metrics: MetricCollection, outputs: Mapping[str, Tensor], targets: Mapping[str, Any]
    ) -> None:
        """Feed the samples that have boxes to the AP metrics.

        Ground truth is what the grid can see: objects whose centre lies outside it are neither
        targets nor scored (the boxes files list objects up to 100 m away).
        """
        samples = targets["samples"].tolist()
        preds = self.as_lists(self.decode(outputs), samples)
        gts = []
        for i in samples:
            keep = targets["mask"][i]
            gts.append({"boxes": targets["boxes"][i][keep], "labels": targets["labels"][i][keep]})
        metrics.update(preds, gts)

    # ------------------------------------------------------------------ deployment

    def _valid(self, decoded: Mapping[str, Tensor]) -> dict[str, Tensor]:
        keep = decoded["valid"]
        return {k: decoded[k][keep] for k in ("boxes", "scores", "labels")}

    def write_predictions(
        self,
        decoded: Mapping[str, Tensor],
        points: Mapping[str, Tensor],
        meta: Mapping[str, Any],
        root: Path,
    ) -> list[Path]:
        """``root/sequences/<seq>/detections/<frame>.txt``: one line per detection above the
        score threshold, ``class x y z l w h yaw score`` (LiDAR frame of the scan, metres,
        radians; the ``boxes/`` file layout plus a score)."""
        from bevmtl.fileio import atomic_write_text

        found = self._valid(decoded)
        lines = [
            " ".join(
                [self.classes[int(c)], *(f"{float(v):.4f}" for v in box), f"{float(score):.4f}"]
            )
            for box, c, score in zip(found["boxes"], found["labels"], found["scores"], strict=True)
        ]
        path = root / "sequences" / str(meta["sequence"]) / "detections"
        path = path / f"{int(meta['frame']):06d}.txt"
        atomic_write_text(path, "".join(f"{line}\n" for line in lines))
        return [path]

    def draw(self, decoded: Mapping[str, Tensor] | None, sample: Mapping[str, Any]) -> Drawing:
        """The predicted boxes above the score threshold, outlined on every panel (ground-truth
        boxes come with the sample where it has them)."""
        drawing = Drawing()
        if "boxes" in sample:
            drawing.boxes["ground truth"] = sample["boxes"].numpy().astype(np.float64)
        if decoded is not None:
            drawing.boxes["predicted"] = (
                self._valid(decoded)["boxes"].cpu().numpy().astype(np.float64)
            )
        return drawing

    def decode_options(self) -> dict[str, Any]:
        return {"score_threshold": self.score_threshold}

    def merge_mirrored(
        self, outputs: Mapping[str, Tensor], mirrored: Mapping[str, Tensor]
    ) -> dict[str, Tensor]:
        """The mirror's values mapped back, then ``merge_views`` of the two.

        Mirroring across the grid's centre line puts a centre at sub-cell lateral offset ``o``
        (cells, ``[0, 1)``) of reversed column ``W - 1 - c`` at ``1 - o`` of column ``c``, and
        turns a heading ``yaw`` into ``-yaw``: yaw bin ``i`` into bin ``N_b - 1 - i`` with
        residual ``-r`` (``bin_to_yaw``: ``-pi + (i + 0.5 + r) * 2 pi / N_b``).
        """
        m = dict(mirrored)
        offset = m["offset"]
        m["offset"] = torch.cat([offset[:, :1], 1.0 - offset[:, 1:]], dim=1)
        m["yaw_bin"] = m["yaw_bin"].flip(1)
        m["yaw_res"] = -m["yaw_res"].flip(1)
        return self.merge_views([outputs, m])

    def merge_shifted(
        self, outputs: Mapping[str, Tensor], shifted: Mapping[str, Tensor]
    ) -> dict[str, Tensor]:
        """``merge_views`` of the two: every output is relative to its stride-1 cell (a centre's
        heatmap and sub-cell offset, its height, size and heading), so a whole-cell move leaves
        the values alone."""
        return self.merge_views([outputs, shifted])

    def merge_views(self, views: Sequence[Mapping[str, Tensor]]) -> dict[str, Tensor]:
        """The views averaged. Heatmaps and yaw bins average as probabilities (sigmoid,
        softmax; returned as logits). A regression is trained only where its view saw a centre
        (offsets, height, size), and a residual only in the bin it chose, so each view's value
        is weighted by its centre probability (the largest over classes), times its bin
        probability for the residuals: a view that sees nothing there adds nothing. The keys
        keep the first view's order (an export's outputs are bound in that order)."""
        centres = [v["heatmap"].float().sigmoid().amax(dim=1, keepdim=True) for v in views]
        bins = [
            c * v["yaw_bin"].float().softmax(dim=1) for c, v in zip(centres, views, strict=True)
        ]

        def weighted(key: str, weights: Sequence[Tensor]) -> Tensor:
            total = sum(w * v[key].float() for w, v in zip(weights, views, strict=True))
            return total / sum(weights).clamp_min(1e-6)  # type: ignore[union-attr]

        merged = {key: weighted(key, centres) for key in ("offset", "z", "size")}
        merged["yaw_res"] = weighted("yaw_res", bins)
        merged["heatmap"] = mean_sigmoid_logits(*(v["heatmap"] for v in views))
        merged["yaw_bin"] = mean_softmax_logits(*(v["yaw_bin"] for v in views))
        return {key: merged[key] for key in views[0]}

    def export_info(self) -> dict[str, Any]:
        return {
            "classes": list(self.classes),
            "decode": (
                f"sigmoid heatmap, {self.nms_kernel}x{self.nms_kernel} max-pool peaks, top "
                f"{self.top_k}, score >= {self.score_threshold}; boxes x y z l w h yaw in metres"
            ),
        }
