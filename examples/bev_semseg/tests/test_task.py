"""BEVSemSegTask: binding, targets, loss, decoding, metrics (numbers by hand), deployment hooks."""

from __future__ import annotations

import functools
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from bevmtl.models.backbone import BEVDetNetBackbone
from bevmtl.models.multitask import MultiTaskModel
from bevmtl.tasks.base import Drawing, Task, one_sample

from bev_semseg.fields import DEFAULT_CLASSES, SemanticCells
from bev_semseg.head import BEVSemSegHead
from bev_semseg.metrics import SemSegIoU
from bev_semseg.task import PALETTE, BEVSemSegTask

pytestmark = pytest.mark.usefixtures("one_torch_thread")

K = len(DEFAULT_CLASSES)


def _task(**kwargs) -> BEVSemSegTask:
    task = BEVSemSegTask(functools.partial(BEVSemSegHead, hidden_channels=4), **kwargs)
    task.bind({"out": 6})
    return task


def _one_hot_logits(labels: torch.Tensor, k: int, scale: float = 10.0) -> torch.Tensor:
    """``(B, K, H, W)`` logits whose argmax is ``labels`` (255 -> class 0)."""
    clean = torch.where(labels == 255, 0, labels).long()
    return scale * torch.nn.functional.one_hot(clean, k).permute(0, 3, 1, 2).float()


# ---------------------------------------------------------------------------- construction


def test_is_a_task_and_binds_the_head_from_the_backbone() -> None:
    task = BEVSemSegTask(functools.partial(BEVSemSegHead, hidden_channels=4))
    assert isinstance(task, Task)
    task.bind({"enc1": 3, "out": 6})
    assert isinstance(task.head, BEVSemSegHead)
    assert (task.head.in_channels, task.head.num_classes) == (6, K)
    assert task.head.hidden_channels == 4


def test_bind_needs_the_feature_key() -> None:
    task = BEVSemSegTask(BEVSemSegHead)
    with pytest.raises(ValueError, match="backbone=bevdetnet"):
        task.bind(None)
    with pytest.raises(ValueError, match="'out'"):
        task.bind({"enc1": 4})


def test_a_whole_head_is_kept_and_checked() -> None:
    head = BEVSemSegHead(5, K)
    task = BEVSemSegTask(head)
    task.bind({"out": 16})  # a whole head is not rebuilt
    assert task.head is head
    with pytest.raises(ValueError, match="head has 3 classes for 7"):
        BEVSemSegTask(BEVSemSegHead(5, 3))


@pytest.mark.parametrize("weights", [[1.0, 2.0], [1.0] * (K - 1) + [-1.0], [math.nan] * K])
def test_bad_class_weights(weights: list[float]) -> None:
    with pytest.raises(ValueError, match="class_weights"):
        BEVSemSegTask(BEVSemSegHead, class_weights=weights)


def test_in_a_multitask_model_on_h_not_w_every_parameter_learns() -> None:
    torch.manual_seed(0)
    backbone = BEVDetNetBackbone(in_channels=3, widths=[4, 4, 8, 8, 8], stem_channels=4)
    head = functools.partial(BEVSemSegHead, hidden_channels=4)
    model = MultiTaskModel({"bev_semseg": BEVSemSegTask(head)}, backbone=backbone)
    task = model.tasks["bev_semseg"]
    assert task.head.in_channels == backbone.out_channels["out"]
    h, w = 64, 32
    labels = torch.randint(0, K, (2, h, w))
    labels[:, :5] = 255
    batch = {
        "bev": torch.rand(2, 3, 3, h, w),
        "bev_semseg": labels.to(torch.uint8),
        "has_bev_semseg": torch.tensor([True, True]),
    }
    out = model(batch)["bev_semseg"]
    assert out["logits"].shape == (2, K, h, w)
    assert torch.isfinite(out["logits"]).all()
    targets = task.build_targets(batch)
    assert targets is not None
    terms = task.loss(out, targets)
    assert set(terms) == {"loss_ce"}
    assert torch.isfinite(terms["loss_ce"])
    terms["loss_ce"].backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert all(p.grad.abs().sum() > 0 for p in task.parameters())


def test_forward_checks_features() -> None:
    task = _task()
    bev = torch.zeros(1, 3, 3, 8, 8)
    with pytest.raises(ValueError, match="backbone=bevdetnet"):
        task(None, {"bev": bev})
    with pytest.raises(ValueError, match="stride 1"):
        task({"out": torch.zeros(1, 6, 4, 4)}, {"bev": bev})


# ---------------------------------------------------------------------------- targets and loss


def test_build_targets_none_without_labels() -> None:
    task = _task()
    bev = torch.zeros(2, 3, 3, 4, 5)
    assert task.build_targets({"bev": bev}) is None
    none_has = {
        "bev": bev,
        "bev_semseg": torch.full((2, 4, 5), 255, dtype=torch.uint8),
        "has_bev_semseg": torch.tensor([False, False]),
    }
    assert task.build_targets(none_has) is None


def test_build_targets_of_a_mixed_batch() -> None:
    task = _task()
    labels = torch.full((2, 4, 5), 255, dtype=torch.uint8)
    labels[0, 1, 2] = 3
    batch = {
        "bev": torch.zeros(2, 3, 3, 4, 5),
        "bev_semseg": labels,
        "has_bev_semseg": torch.tensor([True, False]),
    }
    targets = task.build_targets(batch)
    assert targets is not None
    assert targets["labels"].dtype == torch.int64
    assert torch.equal(targets["labels"], labels.long())
    with pytest.raises(ValueError, match="do not match bev"):
        task.build_targets({**batch, "bev": torch.zeros(2, 3, 3, 5, 5)})


def test_loss_by_hand() -> None:
    # 2 classes; cell a: logits (0, ln 3) -> p = (1/4, 3/4), label 0 -> ln 4;
    # cell b: same logits, label 1 -> ln 4/3; cell c: ignored.
    task = BEVSemSegTask(BEVSemSegHead(2, 2), classes=("road", "vehicle"))
    logits = torch.tensor([0.0, math.log(3.0)]).view(1, 2, 1, 1).expand(1, 2, 1, 3).clone()
    labels = torch.tensor([[[0, 1, 255]]])
    got = task.loss({"logits": logits}, {"labels": labels})["loss_ce"]
    assert got.item() == pytest.approx((math.log(4) + math.log(4 / 3)) / 2, rel=1e-6)
    weighted = BEVSemSegTask(BEVSemSegHead(2, 2), classes=("road", "vehicle"), class_weights=[2, 1])
    got = weighted.loss({"logits": logits}, {"labels": labels})["loss_ce"]
    assert got.item() == pytest.approx((2 * math.log(4) + math.log(4 / 3)) / 3, rel=1e-6)
    # the same as torch's weighted mean
    ref = torch.nn.functional.cross_entropy(
        logits, labels, weight=torch.tensor([2.0, 1.0]), ignore_index=255
    )
    assert got.item() == pytest.approx(ref.item(), rel=1e-6)


def test_loss_of_uniform_logits_is_ln_k_and_zero_without_labelled_cells() -> None:
    task = _task()
    logits = torch.zeros(2, K, 3, 4, requires_grad=True)
    labels = torch.randint(0, K, (2, 3, 4))
    loss = task.loss({"logits": logits}, {"labels": labels})["loss_ce"]
    assert loss.item() == pytest.approx(math.log(K), rel=1e-6)
    empty = task.loss({"logits": logits}, {"labels": torch.full((2, 3, 4), 255)})["loss_ce"]
    assert empty.item() == 0.0
    empty.backward()  # finite, and still in the graph
    assert logits.grad is not None and torch.isfinite(logits.grad).all()


# ---------------------------------------------------------------------------- decode and metrics


def test_decode() -> None:
    task = _task()
    labels = torch.randint(0, K, (2, 5, 3))
    decoded = task.decode({"logits": _one_hot_logits(labels, K)})
    assert set(decoded) == {"classes", "prob"}
    assert decoded["classes"].dtype == torch.int64
    assert torch.equal(decoded["classes"], labels)
    assert decoded["prob"].shape == (2, K, 5, 3)
    assert torch.allclose(decoded["prob"].sum(1), torch.ones(2, 5, 3))
    with pytest.raises(ValueError, match="expected logits"):
        task.decode({"logits": torch.zeros(1, K + 1, 2, 2)})


def test_perfect_prediction_gives_miou_one() -> None:
    task = _task()
    labels = torch.randint(0, K, (2, 6, 4))
    labels[0, 0] = 255
    metrics = task.metrics_for("val")
    task.update(metrics, {"logits": _one_hot_logits(labels, K)}, {"labels": labels})
    values = task.summarize(metrics)
    assert values["miou"].item() == pytest.approx(1.0)
    assert values["acc"].item() == pytest.approx(1.0)
    for c, name in enumerate(DEFAULT_CLASSES):
        expected = 1.0 if (labels == c).any() else math.nan
        assert values[f"iou_{name}"].item() == pytest.approx(expected, nan_ok=True)


def test_ious_by_hand() -> None:
    # gt   0 0 0 1 1 2 255      confusion [gt, pred]: (0,0)=2 (0,1)=1 (1,1)=1 (1,2)=1 (2,2)=1
    # pred 0 0 1 1 2 2 0        IoU0 = 2/(3+2-2) = 2/3, IoU1 = 1/(2+2-1) = 1/3,
    #                           IoU2 = 1/(1+2-1) = 1/2; mIoU 1/2; accuracy 4/6
    metric = SemSegIoU(("a", "b", "c"))
    gt = torch.tensor([[[0, 0, 0, 1, 1, 2, 255]]])
    pred = torch.tensor([[[0, 0, 1, 1, 2, 2, 0]]])
    metric.update(pred, gt)
    assert metric.confmat.tolist() == [[2, 1, 0], [0, 1, 1], [0, 0, 1]]
    out = metric.compute()
    assert out["iou_a"].item() == pytest.approx(2 / 3)
    assert out["iou_b"].item() == pytest.approx(1 / 3)
    assert out["iou_c"].item() == pytest.approx(1 / 2)
    assert out["miou"].item() == pytest.approx(1 / 2)
    assert out["acc"].item() == pytest.approx(4 / 6)


def test_miou_over_classes_present_in_the_ground_truth() -> None:
    # class d is predicted once but never true: its IoU is undefined (NaN), left out of the mean;
    # its false positive still costs class a (IoU 1/2).
    metric = SemSegIoU(("a", "b", "c", "d"))
    metric.update(torch.tensor([[[0, 3, 1]]]), torch.tensor([[[0, 0, 1]]]))
    out = metric.compute()
    assert math.isnan(out["iou_c"].item()) and math.isnan(out["iou_d"].item())
    assert out["iou_a"].item() == pytest.approx(1 / 2)
    assert out["iou_b"].item() == pytest.approx(1.0)
    assert out["miou"].item() == pytest.approx(3 / 4)


def test_metric_is_dataset_level_not_a_mean_over_batches() -> None:
    # batch 1: 1 cell of a, right. batch 2: 3 cells of a, 1 right, 2 predicted b.
    # dataset: IoU_a = 2 / (4 + 2 - 2) = 1/2 (a mean of batch IoUs would give (1 + 1/3) / 2)
    metric = SemSegIoU(("a", "b"))
    metric.update(torch.tensor([[[0]]]), torch.tensor([[[0]]]))
    metric.update(torch.tensor([[[0, 1, 1]]]), torch.tensor([[[0, 0, 0]]]))
    assert metric.compute()["iou_a"].item() == pytest.approx(1 / 2)
    assert metric.confmat.tolist() == [[2, 2], [0, 0]]


def test_metric_states_sum_across_processes_and_are_not_saved() -> None:
    metric = SemSegIoU(("a", "b"))
    assert metric._reductions["confmat"].__name__ in ("dim_zero_sum", "sum")
    task = _task()
    task.metrics_for("val")
    assert not any("confmat" in k for k in task.state_dict())


def test_metric_refuses_bad_labels() -> None:
    metric = SemSegIoU(("a", "b"))
    with pytest.raises(ValueError, match="target classes"):
        metric.update(torch.tensor([[[0]]]), torch.tensor([[[5]]]))
    with pytest.raises(ValueError, match=r"\(B, H, W\)"):
        metric.update(torch.tensor([[0]]), torch.tensor([[[0]]]))


# ---------------------------------------------------------------------------- deployment


def test_data_request_asks_for_semantic_cells() -> None:
    request = _task().data_request()
    assert request.box_classes == ()
    assert len(request.fields) == 1 and isinstance(request.fields[0], SemanticCells)
    assert request.fields[0].keys == ("bev_semseg",)


def test_point_outputs_back_project_cells() -> None:
    task = _task()
    classes = torch.tensor([[0, 1, 2], [3, 4, 5]])  # (H, W) = (2, 3)
    cells = torch.tensor([5, 0, -1, 4, 4])
    out = task.point_outputs({"classes": classes}, cells)
    assert out["classes"].tolist() == [5, 0, 255, 4, 4]
    with pytest.raises(ValueError, match="cell indices"):
        task.point_outputs({"classes": classes}, torch.tensor([6]))


def test_write_predictions_raw_ids(tmp_path: Path) -> None:
    task = _task()
    points = {"classes": torch.tensor([0, 1, 2, 3, 4, 5, 6, 255])}
    written = task.write_predictions({}, points, {"sequence": "08", "frame": 7}, tmp_path)
    assert written == [tmp_path / "sequences" / "08" / "bev_semseg" / "000007.label"]
    raw = np.fromfile(written[0], dtype=np.uint32)
    # road 40, sidewalk 48, terrain 72, building 50, vegetation 70, vehicle 10, person 30;
    # 255 (outside the grid) -> 0 unlabeled; instance bits 0
    assert raw.tolist() == [40, 48, 72, 50, 70, 10, 30, 0]
    assert not list(written[0].parent.glob(".*tmp"))  # atomic: no temporary left


def test_write_predictions_of_a_decoded_batch_sample(tmp_path: Path) -> None:
    """``decode`` -> ``one_sample`` -> ``point_outputs`` -> file: one word per point."""
    from bevmtl.data.semantickitti import read_label

    task = _task()
    labels = torch.tensor([[[5, 0], [1, 6]]])
    decoded = one_sample(task.decode({"logits": _one_hot_logits(labels, K)}), 0)
    points = task.point_outputs(decoded, torch.tensor([0, 3, -1, 1, 2]))
    path = task.write_predictions(decoded, points, {"sequence": 1, "frame": 2}, tmp_path)[0]
    semantic, instance = read_label(path)
    assert semantic.tolist() == [10, 30, 0, 40, 48]
    assert instance.tolist() == [0] * 5


def test_draw_panels() -> None:
    task = _task()
    truth = torch.full((4, 3), 255, dtype=torch.uint8)
    truth[0, 0], truth[3, 2] = 0, 5  # road at row 0 (x min), vehicle at the far corner
    sample = {"bev_semseg": truth, "point_cells": torch.tensor([0, 11, 11])}
    assert isinstance(task.draw(None, sample), Drawing)
    labels_only = task.draw(None, sample)
    assert [t for t, _ in labels_only.panels] == ["semantics: ground truth"]
    image = labels_only.panels[0][1]
    assert image.shape == (4, 3, 3) and image.dtype == np.uint8
    # forward up (bevmtl.viz.to_image): grid cell (row, col) is image pixel (H-1-row, W-1-col)
    assert tuple(image[3, 2]) == PALETTE["road"]  # grid (0, 0): x min, y min
    assert tuple(image[0, 0]) == PALETTE["vehicle"]  # grid (3, 2)
    assert tuple(image[2, 1]) == (0, 0, 0)  # grid (1, 1)
    pred = torch.tensor([[0, 1, 1], [1, 1, 1], [1, 1, 1], [1, 1, 3]])
    drawing = task.draw({"classes": pred}, sample)
    titles = [t for t, _ in drawing.panels]
    assert titles == [
        "semantics: ground truth",
        "semantics: prediction",
        "semantics: correct green, wrong red",
    ]
    shown, errors = drawing.panels[1][1], drawing.panels[2][1]
    assert tuple(shown[3, 2]) == PALETTE["road"]
    assert tuple(shown[0, 0]) == PALETTE["building"]  # class 3 at grid (3, 2)
    assert tuple(shown[2, 1]) == (0, 0, 0)  # no point of frame t at grid (1, 1)
    assert tuple(errors[3, 2]) == (40, 200, 60) and tuple(errors[0, 0]) == (235, 50, 40)
    assert tuple(errors[2, 1]) == (0, 0, 0)
    assert drawing.boxes == {}


def test_report_masks_and_export_info() -> None:
    task = _task()
    assert task.report_masks({}, {}, 0) is None
    info = task.export_info()
    assert info["classes"] == list(DEFAULT_CLASSES)
    assert "argmax" in info["decode"]
    assert info["learning_map"]["vehicle"][0] == 10


# ---------------------------------------------------------------------------- test-time mirror


def test_mirror_rule_averages_class_probabilities() -> None:
    task = _task()
    assert task.mirrors()
    labels = torch.tensor([[[0, 1], [2, 1]]])
    sure = _one_hot_logits(labels, K)  # the view that knows
    flat = torch.zeros_like(sure)  # a view that cannot tell: 1 / K everywhere
    merged = task.merge_mirrored({"logits": sure}, {"logits": flat})["logits"]
    assert merged.shape == sure.shape
    expected = (sure.softmax(1) + 1.0 / K) / 2
    torch.testing.assert_close(merged.softmax(1), expected)
    assert torch.equal(task.decode({"logits": merged})["classes"], labels)
    assert task.shifts()  # and the shifted view merges the same way
    shifted = task.merge_shifted({"logits": sure}, {"logits": flat})["logits"]
    torch.testing.assert_close(shifted.softmax(1), expected)
