"""BEV semantic segmentation as a bevmtl task: head + targets + loss + metrics + decode.

Labels are per BEV cell of the current frame t: a class index ``0..K-1`` by majority vote of the
labelled points in the cell, 255 where the cell has none (``bev_semseg.fields.SemanticCells``,
computed in the data workers because the task asks for it in ``data_request``). The task reads
from a collated batch (a plain dict, never modified):

* ``bev_semseg``: ``(B, H, W) uint8`` cell classes, with ``has_bev_semseg (B,) bool`` saying
  which samples carry them (the others are all 255); absent when no sample does, and then the
  task contributes no loss and no metric (``build_targets`` returns None).

Shapes: B batch, C backbone channels, K classes, H x W cells (rows along x, columns along y),
N points of frame t.

Loss ``loss_ce``: cross-entropy over the labelled cells (255 ignored), optionally class-weighted
(the weighted mean, as ``F.cross_entropy(weight=...)``; 0 for a batch without a labelled cell).
Metrics (``SemSegIoU``, one dataset-level confusion matrix): ``miou`` over the classes present in
the ground truth, ``acc``, and ``iou_<class>``. Decoding: argmax per cell; points take their cell's
class, 255 outside the grid.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F
from bevmtl.tasks.base import DataRequest, Drawing, Task, cell_values, mean_softmax_logits
from torch import Tensor, nn
from torchmetrics import MetricCollection

from .fields import DEFAULT_CLASSES, FIELD_KEY, IGNORE_INDEX, SemanticCells
from .metrics import SemSegIoU

__all__ = ["PALETTE", "BEVSemSegTask", "class_colours", "colour_map"]

#: RGB colours of the default classes (semantic-kitti.yaml's colour map, BGR turned to RGB).
PALETTE: dict[str, tuple[int, int, int]] = {
    "road": (255, 0, 255),
    "sidewalk": (75, 0, 75),
    "terrain": (150, 240, 80),
    "building": (255, 200, 0),
    "vegetation": (0, 175, 0),
    "vehicle": (100, 150, 245),
    "person": (255, 30, 30),
}
#: Colours of classes the palette does not name (in turn).
_SPARE = ((255, 150, 255), (0, 60, 135), (255, 240, 150), (170, 120, 50), (80, 240, 255))


def class_colours(classes: Sequence[str]) -> npt.NDArray[np.uint8]:
    """``(256, 3) uint8`` colour of every label value: class k its colour, others black."""
    lut = np.zeros((256, 3), dtype=np.uint8)
    spare = 0
    for k, name in enumerate(classes):
        if name in PALETTE:
            lut[k] = PALETTE[name]
        else:
            lut[k] = _SPARE[spare % len(_SPARE)]
            spare += 1
    return lut


def colour_map(labels: npt.ArrayLike, classes: Sequence[str]) -> npt.NDArray[np.uint8]:
    """``(H, W)`` class indices (255 ignore: black) -> ``(H, W, 3) uint8`` RGB, in grid
    orientation (rows along x, columns along y)."""
    a = np.asarray(labels)
    return class_colours(classes)[np.clip(a, 0, 255).astype(np.uint8)]


class BEVSemSegTask(Task):
    """Semantic segmentation of BEV cells on the backbone's stride-1 features.

    Args:
        head: ``bev_semseg.head.BEVSemSegHead`` (``num_classes = len(classes)``), or a factory
            of one (a Hydra ``_partial_``) that ``bind`` calls with ``in_channels`` (the
            backbone's ``feature_key`` width) and ``num_classes``.
        classes: K class names, in logit order.
        learning_map: class -> raw SemanticKITTI ids (``bev_semseg.fields``); None: the default
            map. Entries of names not in ``classes`` are left out (their ids are ignored).
        ignore_index: label of cells without a class (255).
        class_weights: K cross-entropy weights, or None (all 1).
        feature_key: which backbone map the head reads (stride 1).
        metrics_on_train: whether training updates the ``train`` metrics.

    Metrics (``metric_set``): ``miou``, ``acc`` and ``iou_<class>``, logged as
    ``<stage>/<task>/<name>``.
    """

    def __init__(
        self,
        head: nn.Module | Callable[..., nn.Module],
        classes: Sequence[str] = DEFAULT_CLASSES,
        learning_map: Mapping[str, Sequence[int]] | None = None,
        ignore_index: int = IGNORE_INDEX,
        class_weights: Sequence[float] | None = None,
        feature_key: str = "out",
        metrics_on_train: bool = True,
    ) -> None:
        super().__init__(metrics_on_train)
        self.fields = SemanticCells(classes, learning_map, ignore_index)  # validates the map
        self.classes = self.fields.classes
        self.learning_map = self.fields.learning_map
        self.ignore_index = self.fields.ignore_index
        self.feature_key = str(feature_key)
        k = len(self.classes)
        weights = torch.ones(k) if class_weights is None else torch.tensor(class_weights)
        if weights.shape != (k,) or not bool(torch.isfinite(weights).all()) or (weights < 0).any():
            raise ValueError(
                f"bev_semseg: class_weights must be {k} finite non-negative numbers (one per "
                f"class {list(self.classes)}), got {class_weights}"
            )
        self.register_buffer("class_weights", weights.float(), persistent=False)
        # raw id written back for each label value: a class's first raw id, 0 (unlabeled) else
        raw = np.zeros(256, dtype=np.uint32)
        for c, name in enumerate(self.classes):
            raw[c] = self.learning_map[name][0]
        self._raw_ids = raw
        self._head: nn.Module | Callable[..., nn.Module] = head
        if isinstance(head, nn.Module):
            self._set_head(head)

    def _set_head(self, head: nn.Module) -> None:
        n = getattr(head, "num_classes", len(self.classes))
        if n != len(self.classes):
            raise ValueError(
                f"bev_semseg: head has {n} classes for {len(self.classes)} classes "
                f"{list(self.classes)}"
            )
        self.head = head
        self._head = head

    # ------------------------------------------------------------------ construction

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

    def data_request(self) -> DataRequest:
        """Per-cell class labels of frame t in every labelled sample (``SemanticCells``)."""
        return DataRequest(fields=(self.fields,))

    # ------------------------------------------------------------------ training

    def build_targets(self, batch: Mapping[str, Any]) -> dict[str, Any] | None:
        """``{"labels": (B, H, W) int64}`` (255 ignore), or None when no sample of the batch
        carries ``bev_semseg`` labels."""
        labels = batch.get(FIELD_KEY)
        if labels is None:
            return None
        has = batch.get(f"has_{FIELD_KEY}")
        if has is not None and not bool(torch.as_tensor(has).any()):
            return None
        bev = batch.get("bev")
        if bev is not None and tuple(labels.shape) != (bev.shape[0], *bev.shape[-2:]):
            raise ValueError(
                f"bev_semseg labels {tuple(labels.shape)} do not match bev {tuple(bev.shape)}"
            )
        return {"labels": labels.long()}

    def forward(
        self, features: Mapping[str, Tensor] | None, batch: Mapping[str, Any]
    ) -> dict[str, Tensor]:
        """``{"logits": (B, K, H, W)}`` from ``features[feature_key] (B, C, H, W)``."""
        if features is None or self.feature_key not in features:
            raise ValueError(
                f"the bev_semseg task needs the backbone's {self.feature_key!r} features: "
                "select a backbone (backbone=bevdetnet)"
            )
        x = features[self.feature_key]
        bev = batch.get("bev")
        if bev is not None and tuple(x.shape[-2:]) != tuple(bev.shape[-2:]):
            raise ValueError(
                f"backbone features {tuple(x.shape)} are not on the grid {tuple(bev.shape[-2:])} "
                f"(feature_key={self.feature_key!r} must be stride 1)"
            )
        return dict(self.head(x))

    def loss(self, outputs: Mapping[str, Tensor], targets: Mapping[str, Any]) -> dict[str, Tensor]:
        """``{"loss_ce": scalar}``: class-weighted mean cross-entropy over labelled cells."""
        logits = outputs["logits"].float()
        labels = targets["labels"]
        ce = F.cross_entropy(logits, labels, ignore_index=self.ignore_index, reduction="none")
        valid = labels != self.ignore_index
        weights = self.class_weights.to(logits.device)[labels.clamp(0, len(self.classes) - 1)]
        weights = weights * valid
        # no .any() test (no device sync): an all-ignored batch gives 0 / eps = 0
        return {"loss_ce": (ce * weights).sum() / weights.sum().clamp_min(1e-12)}

    @torch.no_grad()
    def decode(self, outputs: Mapping[str, Tensor]) -> dict[str, Tensor]:
        """``{"classes": (B, H, W) int64 argmax, "prob": (B, K, H, W) float32 softmax}``."""
        logits = outputs["logits"]
        if logits.ndim != 4 or logits.shape[1] != len(self.classes):
            raise ValueError(
                f"expected logits (B, {len(self.classes)}, H, W), got {tuple(logits.shape)}"
            )
        return {"classes": logits.argmax(dim=1), "prob": logits.float().softmax(dim=1)}

    def merge_mirrored(
        self, outputs: Mapping[str, Tensor], mirrored: Mapping[str, Tensor]
    ) -> dict[str, Tensor]:
        """Test-time mirroring: a cell's class does not change in the mirror, so the two views
        merge as any views do (``merge_views``)."""
        return self.merge_views([outputs, mirrored])

    def merge_shifted(
        self, outputs: Mapping[str, Tensor], shifted: Mapping[str, Tensor]
    ) -> dict[str, Tensor]:
        """Test-time shifting: a cell's class moves with the cell, so the view of the window
        moved by one cell (already moved back) merges as any view does."""
        return self.merge_views([outputs, shifted])

    def merge_views(self, views: Sequence[Mapping[str, Tensor]]) -> dict[str, Tensor]:
        """Several views (ensemble members): their class probabilities averaged, returned as
        logits."""
        return {"logits": mean_softmax_logits(*(v["logits"] for v in views))}

    # ------------------------------------------------------------------ metrics

    def metric_set(self) -> MetricCollection:
        return MetricCollection({"semseg": SemSegIoU(self.classes, self.ignore_index)})

    @torch.no_grad()
    def update(
        self, metrics: MetricCollection, outputs: Mapping[str, Tensor], targets: Mapping[str, Any]
    ) -> None:
        """Accumulate the argmax of ``outputs`` against ``targets["labels"]``."""
        metrics["semseg"].update(self.decode(outputs)["classes"], targets["labels"])

    # ------------------------------------------------------------------ deployment

    def point_outputs(
        self, decoded: Mapping[str, Tensor], cells: Tensor, heights: Tensor | None = None
    ) -> dict[str, Tensor]:
        """``{"classes": (N,) int64}``: each point's cell class; 255 outside the grid (-1).
        The points' heights are not needed: a class is the cell's."""
        classes = decoded["classes"].long()
        return {"classes": cell_values(classes, cells, self.ignore_index)}

    def raw_ids(self, point_classes: npt.ArrayLike) -> npt.NDArray[np.uint32]:
        """Raw SemanticKITTI ids ``(N,) uint32`` of per-point classes: each class's first raw id
        in the learning map, 0 (unlabeled) for 255 or any other label."""
        a = np.asarray(point_classes).astype(np.int64)
        return self._raw_ids[np.clip(a, 0, 255)]

    def write_predictions(
        self,
        decoded: Mapping[str, Tensor],
        points: Mapping[str, Tensor],
        meta: Mapping[str, Any],
        root: Path,
    ) -> list[Path]:
        """``root/sequences/<seq>/bev_semseg/<frame>.label``: one uint32 per point of the scan,
        the raw SemanticKITTI id of its predicted class (instance 0; 0 outside the grid), the
        ``.label`` format semantic-kitti-api reads. Written atomically."""
        from bevmtl.data.semantickitti import write_label

        path = Path(root) / "sequences" / str(meta["sequence"]) / "bev_semseg"
        path = path / f"{int(meta['frame']):06d}.label"
        write_label(path, self.raw_ids(points["classes"].cpu().numpy()))
        return [path]

    def draw(self, decoded: Mapping[str, Tensor] | None, sample: Mapping[str, Any]) -> Drawing:
        """Panels, forward up like every ``bevmtl.tasks.base.Panel``: the ground-truth class
        map, the predicted class map (only where frame t has points, when the sample says where)
        and the errors (correct green, wrong red, over labelled cells)."""
        from bevmtl.viz import to_image

        drawing = Drawing()
        truth = None
        if FIELD_KEY in sample:
            truth = torch.as_tensor(sample[FIELD_KEY]).cpu().numpy().astype(np.uint8)
            panel = to_image(colour_map(truth, self.classes))
            drawing.panels.append(("semantics: ground truth", panel))
        if decoded is not None:
            pred = decoded["classes"].cpu().numpy().astype(np.int64)
            shown = pred.copy()
            cells = sample.get("point_cells")
            if cells is not None:
                c = torch.as_tensor(cells).cpu().numpy().astype(np.int64)
                occupied = np.bincount(c[c >= 0], minlength=pred.size)[: pred.size] > 0
                shown[~occupied.reshape(pred.shape)] = self.ignore_index  # no point to label
            panel = to_image(colour_map(shown, self.classes))
            drawing.panels.append(("semantics: prediction", panel))
            if truth is not None:
                err = np.zeros((*truth.shape, 3), dtype=np.uint8)
                known = truth != self.ignore_index
                err[known & (pred == truth)] = (40, 200, 60)
                err[known & (pred != truth)] = (235, 50, 40)
                drawing.panels.append(("semantics: correct green, wrong red", to_image(err)))
        return drawing

    def report_masks(
        self, decoded: Mapping[str, Tensor], batch: Mapping[str, Any], b: int
    ) -> tuple[Tensor, Tensor] | None:
        """No binary per-frame report for a K-class task."""
        return None

    def export_info(self) -> dict[str, Any]:
        return {
            "classes": list(self.classes),
            "ignore_index": self.ignore_index,
            "learning_map": {k: list(v) for k, v in self.learning_map.items()},
            "decode": (
                "argmax over the K class logits per cell; softmax for probabilities; points take "
                f"their cell's class ({self.ignore_index} outside the grid)"
            ),
            "point_labels": "raw SemanticKITTI id of the class: its first id in learning_map",
        }
