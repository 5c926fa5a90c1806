"""MotionSegTask: targets, losses, metrics (hand-computed confusion matrices), decode, overfit.

The head is a tiny stand-in with MotionSegHead's call signature, so that these tests do not
depend on heads/motion_seg.py.
"""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from torch import nn

from bevmtl.losses import LovaszSoftmax, WeightedCrossEntropy
from bevmtl.tasks import MotionSegTask
from bevmtl.tasks.motion import (
    MovingIoU,
    PointMovingIoU,
    cell_frequencies,
    cells_of_points,
    grow_from_seeds,
    height_above_floor,
    points_from_cells,
)

IGN = 255
ROOT = Path(__file__).resolve().parents[1]


class StandInHead(nn.Module):
    """``(B, T, C, H, W) -> {"logits": (B, 2, H, W)}``: frames stacked as channels, 3 convs."""

    def __init__(self, num_frames: int = 3, in_channels: int = 3, hidden: int = 16) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(num_frames * in_channels, hidden, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(hidden, hidden, 3, padding=1),
            nn.ReLU(),
            nn.Conv2d(hidden, 2, 1),
        )
        self.seen_features: dict[str, torch.Tensor] | None = None

    def forward(
        self, frames: torch.Tensor, current_features: dict[str, torch.Tensor] | None = None
    ) -> dict[str, torch.Tensor]:
        self.seen_features = current_features
        return {"logits": self.net(frames.flatten(1, 2))}


# --- hand-computed frames (H = 2, W = 3) -------------------------------------------------------
# Frame A: TP 1 (0,0), FN 1 (0,1), FP 1 (0,2), TN 2; the predicted-moving (1,1) is ignored.
# Frame B: no moving ground truth: FP 2, TN 3, one ignored cell.
# Frame C: TP 2, FN 1 (1,1), TN 2, one ignored cell.
TARGETS = torch.tensor(
    [
        [[1, 1, 0], [0, IGN, 0]],
        [[0, 0, 0], [0, 0, IGN]],
        [[1, 0, 0], [1, 1, IGN]],
    ]
)
PREDS = torch.tensor(
    [
        [[1, 0, 1], [0, 1, 0]],
        [[1, 1, 0], [0, 0, 1]],
        [[1, 0, 0], [1, 0, 0]],
    ]
).bool()
# All frames: TP 3, FP 3, FN 2, TN 7 -> 3/8. Without frame B: TP 3, FP 1, FN 2 -> 3/6.
CONFMAT_ALL = [[7, 3], [2, 3]]
CONFMAT_SKIP = [[4, 1], [2, 3]]


def as_logits(moving: torch.Tensor) -> torch.Tensor:
    """``(B, 2, H, W)`` logits whose argmax is ``moving (B, H, W)``."""
    m = moving.float()
    return torch.stack([1 - m, m], dim=1) * 4.0 - 2.0


def make_batch(b: int = 2, t: int = 3, h: int = 32, w: int = 64, labels: bool = True) -> dict:
    g = torch.Generator().manual_seed(0)
    batch: dict = {"bev": torch.rand(b, t, 3, h, w, generator=g), "meta": [{}] * b}
    if labels:
        batch["motion"] = torch.randint(0, 2, (b, h, w), generator=g).to(torch.uint8)
        batch["motion"][:, :2] = IGN
    return batch


# --- BEV metrics -------------------------------------------------------------------------------


def test_bev_iou_dataset_level_confusion_matrix():
    metric = MovingIoU()
    metric.update(PREDS, TARGETS)
    assert metric.confmat.tolist() == CONFMAT_ALL
    assert metric.compute().item() == pytest.approx(3 / 8)


def test_bev_iou_skip_empty_frames_drops_frame_without_moving_gt():
    metric = MovingIoU(skip_empty_frames=True)
    metric.update(PREDS, TARGETS)
    assert metric.confmat.tolist() == CONFMAT_SKIP
    assert metric.compute().item() == pytest.approx(3 / 6)


def test_bev_iou_merges_updates_not_averages():
    # Frames A+B then C: per-batch IoUs 1/5 and 2/3, per-frame 1/3, 0, 2/3; dataset level is 3/8.
    metric = MovingIoU()
    metric.update(PREDS[:2], TARGETS[:2])
    assert metric.compute().item() == pytest.approx(1 / 5)
    metric.update(as_logits(PREDS[2:]), TARGETS[2:])  # logits are argmax-ed
    assert metric.confmat.tolist() == CONFMAT_ALL
    assert metric.compute().item() == pytest.approx(3 / 8)


def test_bev_iou_state_sums_like_ddp():
    # merge_state applies the states' dist_reduce_fx, as the sync across processes does.
    rank0, rank1 = MovingIoU(skip_empty_frames=True), MovingIoU(skip_empty_frames=True)
    rank0.update(PREDS[:1], TARGETS[:1])
    rank1.update(PREDS[1:], TARGETS[1:])
    rank0.merge_state(rank1)
    assert rank0.confmat.tolist() == CONFMAT_SKIP
    assert rank0._reductions["confmat"] is not None


def test_bev_iou_zero_when_nothing_moving_anywhere():
    metric = MovingIoU()
    metric.update(torch.zeros(1, 2, 3, dtype=torch.bool), torch.tensor([[[0, 0, IGN], [0, 0, 0]]]))
    assert metric.compute().item() == 0.0


def test_bev_iou_rejects_bad_labels_and_shapes():
    metric = MovingIoU()
    with pytest.raises(ValueError, match="labels"):
        metric.update(PREDS[:1], torch.full((1, 2, 3), 7))
    with pytest.raises(ValueError, match="expected"):
        metric.update(PREDS[:1], TARGETS[:1, :, :2])


# --- point metrics -----------------------------------------------------------------------------
# Sample 0 predicts frame A's mask (flat 1 0 1 / 0 1 0); sample 1 predicts all static.
POINT_CELLS = [
    torch.tensor([0, 0, 1, 2, 4, 5, -1, -1, 3]),
    torch.tensor([0, 5]),
]
POINT_MOTION = [
    torch.tensor([1, 0, 1, IGN, 1, 0, 1, 0, 0], dtype=torch.uint8),
    torch.tensor([1, 0], dtype=torch.uint8),
]
POINT_PREDS = torch.stack([PREDS[0], torch.zeros(2, 3, dtype=torch.bool)])
# Sample 0 (gt, pred): TP, FP, FN, ignored, TP, TN, FN (outside), TN (outside), TN.
# Sample 1: FN, TN.   All: TP 2, FP 1, FN 3, TN 4 -> 2/6.   In grid: TP 2, FP 1, FN 2, TN 3 -> 2/5.


def test_points_from_cells_outside_is_static():
    moving = torch.tensor([[True, False, True], [False, True, False]])
    cells = torch.tensor([0, 1, 2, 4, -1, 5, 0])
    assert points_from_cells(moving, cells).tolist() == [1, 0, 1, 1, 0, 0, 1]
    assert points_from_cells(moving, torch.zeros(0, dtype=torch.long)).shape == (0,)
    with pytest.raises(ValueError, match="cell indices"):
        points_from_cells(moving, torch.tensor([6]))


# --- the ground rule of the back-projection (a 3 x 3 grid, flat cells 0..8) -----------------------
# Cell 4 (the centre) holds a walker's foot at -1.70 m, its knee at -1.00 and head at -0.20; cell
# 0 holds road at -1.80 m, cell 8 road at -1.75; then a point outside the grid and one without a
# finite height (the reader's NaN).
GROUND_CELLS = torch.tensor([4, 4, 4, 0, 8, -1, 4])
GROUND_Z = torch.tensor([-1.70, -1.00, -0.20, -1.80, -1.75, -1.0, math.nan])


def test_height_above_floor_by_hand():
    own = height_above_floor(GROUND_Z, GROUND_CELLS, (3, 3), window=1)
    # each point over its own cell's lowest: the foot is its cell's floor
    np.testing.assert_allclose(own[:5].numpy(), [0.0, 0.70, 1.50, 0.0, 0.0], atol=1e-6)
    assert torch.isnan(own[5:]).all()  # outside the grid, no height
    near = height_above_floor(GROUND_Z, GROUND_CELLS, (3, 3), window=3)
    # cell 4's 3 x 3 neighbourhood holds the road of cells 0 and 8 (floor -1.80); corner cell
    # 8's holds cells 4, 5, 7, 8 only, so its road is its floor (not cell 0's, 0.05 m lower)
    np.testing.assert_allclose(near[:5].numpy(), [0.10, 0.80, 1.60, 0.0, 0.0], atol=1e-6)
    with pytest.raises(ValueError, match="heights"):
        height_above_floor(GROUND_Z[:3], GROUND_CELLS, (3, 3), window=3)
    with pytest.raises(ValueError, match="odd count of cells >= 1, got 4"):
        height_above_floor(GROUND_Z, GROUND_CELLS, (3, 3), window=4)


@pytest.mark.parametrize("window", [1, 3, 5, 9, 15, 31])
def test_height_above_floor_equals_a_brute_force_minimum(window: int):
    """Random points on a 20 x 17 grid (some outside, some without a height): each point's
    height over the lowest point whose cell lies within window // 2 rows and columns of its."""
    g = torch.Generator().manual_seed(window)
    h, w, n = 20, 17, 300
    cells = torch.randint(-1, h * w, (n,), generator=g)
    z = torch.rand(n, generator=g) * 3.0 - 2.0
    z[::37] = math.nan
    got = height_above_floor(z, cells, (h, w), window).numpy()
    zn, cn = z.numpy(), cells.numpy()
    ok = (cn >= 0) & np.isfinite(zn)
    rows, cols = np.divmod(cn, w)
    r = window // 2
    for i in range(n):
        if not ok[i]:
            assert np.isnan(got[i])
            continue
        near = ok & (np.abs(rows - rows[i]) <= r) & (np.abs(cols - cols[i]) <= r)
        assert got[i] == pytest.approx(zn[i] - zn[near].min(), abs=1e-6)


def test_points_from_cells_keeps_the_road_under_a_mover_static():
    moving = torch.zeros(3, 3, dtype=torch.bool)
    moving[1, 1] = True  # the walker's cell
    every = points_from_cells(moving, GROUND_CELLS)
    assert every.tolist() == [True, True, True, False, False, False, True]
    kept = points_from_cells(moving, GROUND_CELLS, GROUND_Z, ground_clearance=0.15, ground_window=3)
    # the foot is 0.10 m above the road beside it: static; knee and head moving; no height: static
    assert kept.tolist() == [False, True, True, False, False, False, False]
    # a clearance over the knee's 0.80 m leaves the head alone; 0 turns the rule off
    high = points_from_cells(moving, GROUND_CELLS, GROUND_Z, 1.0, 3)
    assert high.tolist() == [False, False, True, False, False, False, False]
    assert points_from_cells(moving, GROUND_CELLS, GROUND_Z, 0.0, 3).tolist() == every.tolist()
    # only its own cell: the foot is its floor (0 above it), the knee 0.70 m above the foot
    assert points_from_cells(moving, GROUND_CELLS, GROUND_Z, 0.05, 1).tolist()[:3] == [
        False,
        True,
        True,
    ]
    with pytest.raises(ValueError, match="ground_clearance > 0 needs the points' heights"):
        points_from_cells(moving, GROUND_CELLS, None, 0.05, 3)


def test_point_iou_and_point_outputs_apply_the_task_ground_rule():
    """The same rule in the point metric (through ``update``, with the task's options) and in
    ``point_outputs``: the foot's road is labelled static, so it is a false positive without it."""
    labels = torch.tensor([0, 1, 1, 0, 0, 0, IGN], dtype=torch.uint8)  # foot point: road, static
    logits = as_logits(torch.tensor([[[0, 0, 0], [0, 1, 0], [0, 0, 0]]]).bool())
    task = MotionSegTask(StandInHead())
    targets = {
        "motion": torch.zeros(1, 3, 3, dtype=torch.long),
        "point_cells": [GROUND_CELLS],
        "point_motion": [labels],
        "point_z": [GROUND_Z],
    }
    task.update_metrics("val", {"logits": logits}, targets)
    assert task.metrics["val"]["point_iou"].confmat.tolist() == [[3, 1], [0, 2]]  # FP: the foot
    task.set_decode_options({"ground_clearance": "0.15", "ground_window": "3"})
    task.metrics["val"].reset()
    task.update_metrics("val", {"logits": logits}, targets)
    assert task.metrics["val"]["point_iou"].confmat.tolist() == [[4, 0], [0, 2]]
    decoded = {"moving": logits[0, 1] > logits[0, 0]}
    out = task.point_outputs(decoded, GROUND_CELLS, GROUND_Z)["moving"]
    assert out.tolist() == [False, True, True, False, False, False, False]
    with pytest.raises(ValueError, match="needs the points' heights"):
        task.point_outputs(decoded, GROUND_CELLS)
    metric = PointMovingIoU()  # the metric alone, without heights: every point its cell's
    metric.update(logits, [GROUND_CELLS], [labels])
    assert metric.confmat.tolist() == [[3, 1], [0, 2]]


def test_cells_of_points_by_hand():
    flags = torch.tensor([True, False, False, True, False, True, True])
    # cell 4 holds a moving point (the foot), cell 0 one too; the outside point holds no cell
    got = cells_of_points(flags, GROUND_CELLS, (3, 3))
    assert got.shape == (3, 3) and got.dtype == torch.bool
    assert got.flatten().nonzero().flatten().tolist() == [0, 4]
    assert not cells_of_points(
        torch.zeros(0, dtype=torch.bool), torch.zeros(0).long(), (2, 2)
    ).any()
    with pytest.raises(ValueError, match="moving"):
        cells_of_points(flags[:3], GROUND_CELLS, (3, 3))


def test_the_cells_of_the_rule_s_points_keep_the_walker_s_cell():
    """Cells 0, 2, 4 and 8 decoded moving: the walker's cell 4 holds points above the clearance;
    cells 0 and 8 hold road alone (0 m above their floor), cell 2 no point at all."""
    moving = torch.zeros(3, 3, dtype=torch.bool)
    moving.view(-1)[[0, 2, 4, 8]] = True
    points = points_from_cells(moving, GROUND_CELLS, GROUND_Z, 0.15, 3)
    assert points.tolist() == [False, True, True, False, False, False, False]
    cells = cells_of_points(points, GROUND_CELLS, (3, 3))
    assert cells.flatten().nonzero().flatten().tolist() == [4]
    assert torch.equal(points_from_cells(cells, GROUND_CELLS, GROUND_Z, 0.15, 3), points)


@pytest.mark.parametrize("seed", range(6))
def test_trimmed_cells_back_project_to_the_same_points(seed: int):
    """On random maps and points (some outside, some without a height): the cells of the moving
    points are a subset of the decoded ones and back-project to the same points; the task's
    ``refine`` gives those cells, and ``point_outputs`` of its result (its floor) those points."""
    g = torch.Generator().manual_seed(seed)
    h, w, n = 12, 9, 400
    moving = torch.rand(h, w, generator=g) < 0.4
    cells = torch.randint(-1, h * w, (n,), generator=g)
    z = torch.rand(n, generator=g) * 2.0 - 1.8
    z[::29] = math.nan
    clearance, window = (0.05, 0.3, 1.0)[seed % 3], (1, 3, 7)[seed % 3]
    points = points_from_cells(moving, cells, z, clearance, window)
    trimmed = cells_of_points(points, cells, (h, w))
    assert not (trimmed & ~moving).any()
    again = points_from_cells(trimmed, cells, z, clearance, window)
    assert torch.equal(again, points)
    task = MotionSegTask(StandInHead(), ground_clearance=clearance, ground_window=window)
    refined = task.refine({"moving": moving}, cells, z)
    assert torch.equal(refined["moving"], trimmed)
    assert torch.equal(task.point_outputs(refined, cells, z)["moving"], points)


def test_refine_and_the_bev_metrics_score_the_trimmed_cells():
    """Cells 0, 4 and 8 decoded moving; only the walker's cell 4 is labelled so. With the rule
    ``refine`` keeps cell 4 alone and the BEV metric counts no false positive; the points
    are the same through the refined map."""
    logits = as_logits(torch.tensor([[[1, 0, 0], [0, 1, 0], [0, 0, 1]]]).bool())
    labels = torch.tensor([[[0, 0, 0], [0, 1, 0], [0, 0, 0]]])
    targets = {
        "motion": labels,
        "point_cells": [GROUND_CELLS],
        "point_motion": [torch.tensor([0, 1, 1, 0, 0, 0, IGN], dtype=torch.uint8)],
        "point_z": [GROUND_Z],
    }
    task = MotionSegTask(StandInHead())  # the rule off: the cells as decoded
    task.update_metrics("val", {"logits": logits}, targets)
    assert task.metrics["val"]["bev_iou"].confmat.tolist() == [[6, 2], [0, 1]]
    decoded = {k: v[0] for k, v in task.decode({"logits": logits}).items()}
    assert torch.equal(task.refine(decoded, GROUND_CELLS, GROUND_Z)["moving"], decoded["moving"])
    task.set_decode_options({"ground_clearance": 0.15, "ground_window": 3})
    task.metrics["val"].reset()
    task.update_metrics("val", {"logits": logits}, targets)
    assert task.metrics["val"]["bev_iou"].confmat.tolist() == [[8, 0], [0, 1]]
    assert task.metrics["val"]["bev_iou"].compute().item() == 1.0
    assert task.metrics["val"]["point_iou"].confmat.tolist() == [[4, 0], [0, 2]]
    refined = task.refine(decoded, GROUND_CELLS, GROUND_Z)
    assert refined["moving"].flatten().nonzero().flatten().tolist() == [4]
    assert torch.equal(refined["prob"], decoded["prob"])  # probabilities stay
    # each cell's floor over its 3 x 3 cells: the road of cell 0 reaches cells 0, 1, 3, 4; cell
    # 8's road cells 4, 5, 7, 8; the foot (-1.70) the rest around cell 4
    want = [[-1.80, -1.80, -1.70], [-1.80, -1.80, -1.75], [-1.70, -1.75, -1.75]]
    np.testing.assert_allclose(refined["floor"].numpy(), want, atol=1e-6)
    # point_outputs reads refine's floor: one 9 m down lifts the foot above the clearance
    stale = dict(refined, floor=torch.full((3, 3), -9.0))
    got = task.point_outputs(stale, GROUND_CELLS, GROUND_Z)["moving"]
    assert got.tolist() == [True, True, True, False, False, False, False]
    # and refine keeps a floor the decoded sample carries: the road cells lift off it too
    kept = task.refine(dict(decoded, floor=stale["floor"]), GROUND_CELLS, GROUND_Z)
    assert kept["moving"].flatten().nonzero().flatten().tolist() == [0, 4, 8]
    assert torch.equal(
        task.point_outputs(refined, GROUND_CELLS, GROUND_Z)["moving"],
        task.point_outputs(decoded, GROUND_CELLS, GROUND_Z)["moving"],
    )
    with pytest.raises(ValueError, match="needs the points' heights"):
        task.refine(decoded, GROUND_CELLS)


def test_point_iou_counts_outside_points_static():
    metric = PointMovingIoU()
    metric.update(POINT_PREDS, POINT_CELLS, POINT_MOTION)
    assert metric.confmat.tolist() == [[4, 1], [3, 2]]
    assert metric.compute().item() == pytest.approx(2 / 6)


def test_point_iou_in_grid_only_drops_outside_points():
    metric = PointMovingIoU(in_grid_only=True)
    metric.update(as_logits(POINT_PREDS), POINT_CELLS, POINT_MOTION)
    assert metric.confmat.tolist() == [[3, 1], [2, 2]]
    assert metric.compute().item() == pytest.approx(2 / 5)


def test_point_iou_merges_updates_and_skips_samples_without_labels():
    metric = PointMovingIoU()
    metric.update(POINT_PREDS[:1], POINT_CELLS[:1], POINT_MOTION[:1])  # TP 2 FP 1 FN 2 TN 3
    assert metric.compute().item() == pytest.approx(2 / 5)
    metric.update(POINT_PREDS, [POINT_CELLS[1], POINT_CELLS[1]], [None, POINT_MOTION[1]])
    assert metric.confmat.tolist() == [[4, 1], [3, 2]]


# --- task --------------------------------------------------------------------------------------


def test_build_targets_none_without_motion_labels_and_no_metric_update():
    task = MotionSegTask(StandInHead())
    batch = make_batch(labels=False)
    assert task.build_targets(batch) is None
    outputs = task(None, batch)
    task.update_metrics("val", outputs, None)
    assert task.metrics["val"]["bev_iou"].confmat.sum() == 0


def test_build_targets_keeps_batch_and_carries_points():
    task = MotionSegTask(StandInHead())
    batch = make_batch()
    batch["point_cells"], batch["point_motion"] = POINT_CELLS, POINT_MOTION
    targets = task.build_targets(batch)
    assert targets is not None
    assert targets["motion"].dtype == torch.int64 and batch["motion"].dtype == torch.uint8
    assert targets["point_cells"] is POINT_CELLS and "point_z" not in targets
    batch["point_z"] = [torch.zeros(len(c)) for c in POINT_CELLS]
    targets = task.build_targets(batch)
    assert targets is not None and targets["point_z"] is batch["point_z"]
    with pytest.raises(ValueError, match="do not match"):
        task.build_targets({"bev": batch["bev"], "motion": batch["motion"][:, :8]})


def test_forward_shapes_and_every_parameter_gets_a_gradient():
    task = MotionSegTask(
        StandInHead(), losses={"ce": WeightedCrossEntropy(), "lovasz": LovaszSoftmax()}
    )
    batch = make_batch(h=32, w=64)
    outputs = task(None, batch)
    assert outputs["logits"].shape == (2, 2, 32, 64)
    losses = task.loss(outputs, task.build_targets(batch))
    sum(losses.values()).backward()
    for name, p in task.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def test_loss_keys_and_term_weights():
    head = StandInHead()
    task = MotionSegTask(
        head,
        losses={"ce": WeightedCrossEntropy(class_weights=[1.0, 2.0]), "lovasz": LovaszSoftmax()},
        loss_weights={"lovasz": 0.5},
    )
    assert task.loss_weights == {"ce": 1.0, "lovasz": 0.5}
    batch = make_batch()
    outputs = task(None, batch)
    targets = task.build_targets(batch)
    losses = task.loss(outputs, targets)
    assert set(losses) == {"loss_ce", "loss_lovasz"}
    logits, target = outputs["logits"], targets["motion"]
    lovasz = LovaszSoftmax()(logits, target)
    ce = WeightedCrossEntropy(class_weights=[1.0, 2.0])(logits, target)
    assert losses["loss_lovasz"].item() == pytest.approx(0.5 * lovasz.item(), rel=1e-6)
    assert losses["loss_ce"].item() == pytest.approx(ce.item(), rel=1e-6)


def test_default_loss_is_weighted_ce_and_unknown_weight_names_raise():
    task = MotionSegTask(StandInHead())
    assert list(task.losses) == ["ce"] and isinstance(task.losses["ce"], WeightedCrossEntropy)
    with pytest.raises(ValueError, match="lovasz"):
        MotionSegTask(StandInHead(), loss_weights={"lovasz": 1.0})


def test_set_class_frequencies_reaches_weighted_losses_only():
    task = MotionSegTask(
        StandInHead(),
        losses={
            "ce": WeightedCrossEntropy(weighting="log"),
            "ce_fixed": WeightedCrossEntropy(class_weights=[1.0, 9.0]),
            "lovasz": LovaszSoftmax(),
        },
    )
    task.set_class_frequencies([0.98, 0.02])
    assert task.losses["ce"].weight.tolist() == pytest.approx(
        [1 / math.log(2.00), 1 / math.log(1.04)], rel=1e-6
    )
    assert task.losses["ce_fixed"].weight.tolist() == [1.0, 9.0]


def test_use_backbone_encoder_passes_enc1_to_enc3():
    head = StandInHead()
    task = MotionSegTask(head, use_backbone_encoder=True)
    batch = make_batch()
    feats = {k: torch.zeros(1) for k in ("stem", "enc1", "enc2", "enc3", "enc4", "out")}
    task(feats, batch)
    assert head.seen_features is not None and set(head.seen_features) == {"enc1", "enc2", "enc3"}
    with pytest.raises(ValueError, match="enc1"):
        task(None, batch)
    MotionSegTask(head)(feats, batch)
    assert head.seen_features is None


def test_decode_argmax_and_moving_probability():
    logits = torch.tensor([[[[0.0, 2.0, 0.0]], [[math.log(3.0), 0.0, 0.0]]]])  # (1, 2, 1, 3)
    out = MotionSegTask(StandInHead()).decode({"logits": logits})
    assert out["moving"].dtype == torch.bool and out["moving"].tolist() == [[[True, False, False]]]
    assert out["prob"].shape == (1, 1, 3)
    expected = [0.75, 1 / (1 + math.exp(2.0)), 0.5]
    assert out["prob"].flatten().tolist() == pytest.approx(expected, rel=1e-6)


def test_decode_matches_argmax_on_random_logits_with_ties():
    gen = torch.Generator().manual_seed(0)
    logits = torch.randint(-2, 3, (2, 2, 17, 23), generator=gen).float()  # many exact ties
    out = MotionSegTask(StandInHead()).decode({"logits": logits})
    assert torch.equal(out["moving"], logits.argmax(dim=1) == 1)


def test_decode_threshold_cuts_the_moving_probability():
    # moving probabilities 0.75, 1 / (1 + e^2) = 0.119 and 0.5 (the logits of the first test)
    logits = torch.tensor([[[[0.0, 2.0, 0.0]], [[math.log(3.0), 0.0, 0.0]]]])
    cases = ((0.1, [True, True, True]), (0.7, [True, False, False]), (0.750001, [False] * 3))
    for t, expected in cases:
        out = MotionSegTask(StandInHead(), threshold=t).decode({"logits": logits})
        assert out["moving"].flatten().tolist() == expected, t
    gen = torch.Generator().manual_seed(1)
    rand = torch.randn(2, 2, 17, 23, generator=gen) * 3
    prob = rand.double().softmax(dim=1)[:, 1]
    for t in (0.2, 0.8, 0.97):
        moving = MotionSegTask(StandInHead(), threshold=t).decode({"logits": rand})["moving"]
        clear = (prob - t).abs() > 1e-6  # away from the float32 boundary
        assert torch.equal(moving[clear], (prob > t)[clear])
        assert 0 < int(moving.sum()) < moving.numel()


def test_grow_from_seeds_keeps_whole_8_connected_regions_holding_a_seed():
    region = torch.tensor(
        [
            [1, 1, 0, 0, 0, 1, 1],
            [0, 0, 1, 0, 0, 0, 1],  # (1, 2) touches (0, 1) diagonally only
            [0, 0, 0, 1, 0, 0, 0],  # and (2, 3) touches (1, 2): one region of four cells
            [1, 0, 0, 0, 0, 0, 0],
        ],
        dtype=torch.bool,
    )[None]
    seeds = torch.zeros_like(region)
    seeds[0, 2, 3] = True  # the far end of the diagonal chain
    seeds[0, 3, 6] = True  # outside the region: seeds nothing
    expected = torch.zeros_like(region)
    expected[0, [0, 0, 1, 2], [0, 1, 2, 3]] = True
    assert torch.equal(grow_from_seeds(seeds, region), expected)
    assert torch.equal(grow_from_seeds(seeds, region, check_every=1), expected)
    assert not grow_from_seeds(torch.zeros_like(region), region).any()
    assert torch.equal(grow_from_seeds(region, region), region)  # every cell its own seed
    # each sample alone: a seed in sample 0 grows nothing in sample 1's identical region
    both = torch.cat([region, region])
    grown = grow_from_seeds(torch.cat([seeds, torch.zeros_like(seeds)]), both)
    assert torch.equal(grown[0], expected[0]) and not grown[1].any()
    # a region longer than many check rounds (a 1-cell-wide snake of 60 cells) is followed
    snake = torch.zeros(1, 7, 20, dtype=torch.bool)
    snake[0, 0::2, :] = True
    snake[0, 1, 19] = snake[0, 3, 0] = snake[0, 5, 19] = True
    tip = torch.zeros_like(snake)
    tip[0, 6, 0] = True
    assert torch.equal(grow_from_seeds(tip, snake), snake)
    with pytest.raises(ValueError, match=r"must both be \(B, H, W\)"):
        grow_from_seeds(seeds[0], region[0])
    with pytest.raises(ValueError, match="check_every must be >= 1, got 0"):
        grow_from_seeds(seeds, region, check_every=0)


def test_grow_from_seeds_equals_connected_component_labelling():
    ndimage = pytest.importorskip("scipy.ndimage")
    from hypothesis import given, settings
    from hypothesis import strategies as st
    from hypothesis.extra import numpy as hnp

    masks = hnp.arrays(np.bool_, st.tuples(st.integers(1, 9), st.integers(1, 9)))

    @settings(max_examples=200, deadline=None, derandomize=True)
    @given(region=masks, seed_draw=st.integers(0, 2**32 - 1))
    def check(region: np.ndarray, seed_draw: int) -> None:
        seeds = np.random.default_rng(seed_draw).random(region.shape) < 0.1
        labels, n = ndimage.label(region, structure=np.ones((3, 3), dtype=bool))
        keep = np.zeros(n + 1, dtype=bool)
        keep[np.unique(labels[seeds & region])] = True
        keep[0] = False
        grown = grow_from_seeds(torch.from_numpy(seeds)[None], torch.from_numpy(region)[None])
        assert np.array_equal(grown[0].numpy(), keep[labels])

    check()


def test_decode_seed_threshold_keeps_regions_sure_somewhere():
    # moving probabilities along one row: 0.75 and 0.6 side by side (one region), a static gap,
    # then 0.7 alone; logits l_moving = ln(p / (1 - p)), l_static = 0
    probs = torch.tensor([0.75, 0.6, 0.1, 0.7])
    logits = torch.stack([torch.zeros(4), (probs / (1 - probs)).log()])[None, :, None]
    decode = {"logits": logits}  # (1, 2, 1, 4)
    cases = (
        (0.0, [True, True, False, True]),  # off: plain thresholding at 0.5
        (0.5, [True, True, False, True]),  # at the threshold: every region is its own seed
        (0.72, [True, True, False, False]),  # 0.6 stays with its 0.75; the lone 0.7 goes
        (0.8, [False, False, False, False]),
    )
    for seed, expected in cases:
        task = MotionSegTask(StandInHead(), seed_threshold=seed)
        assert task.decode(decode)["moving"].flatten().tolist() == expected, seed
    task = MotionSegTask(StandInHead(), threshold=0.65, seed_threshold=0.72)
    assert task.decode(decode)["moving"].flatten().tolist() == [True, False, False, False]
    task.set_decode_options({"seed_threshold": "0.2"})  # a command line gives strings
    assert task.seed_threshold == 0.2
    for bad in (-0.1, 1.0, float("nan")):
        with pytest.raises(ValueError, match=r"seed_threshold must lie in \[0, 1\)"):
            task.set_decode_options({"seed_threshold": bad})
    assert task.seed_threshold == 0.2


def test_decode_options_cast_validate_and_name_the_choices():
    from omegaconf import OmegaConf

    from bevmtl.checkpoint import apply_decode_options
    from bevmtl.errors import ConfigError
    from bevmtl.models.multitask import MultiTaskModel

    task = MotionSegTask(StandInHead())
    assert task.decode_options() == {
        "threshold": 0.5,
        "seed_threshold": 0.0,
        "static_without_past": True,
        "ground_clearance": 0.0,
        "ground_window": 15,
    }
    task.set_decode_options({"threshold": "0.8"})  # a command line gives strings
    assert task.threshold == 0.8 and task.decode_options()["threshold"] == 0.8
    task.set_decode_options({"static_without_past": "false"})  # not bool("false")
    assert task.static_without_past is False
    task.set_decode_options({"static_without_past": "1"})
    assert task.static_without_past is True
    with pytest.raises(ValueError, match="static_without_past='maybe': not a bool"):
        task.set_decode_options({"static_without_past": "maybe"})
    known = (
        r"\['ground_clearance', 'ground_window', 'seed_threshold', 'static_without_past', "
        r"'threshold'\]"
    )
    with pytest.raises(ValueError, match=rf"no decode option 'thresh'; it has {known}"):
        task.set_decode_options({"thresh": 0.3})
    with pytest.raises(ValueError, match="threshold='high': not a float"):
        task.set_decode_options({"threshold": "high"})
    for bad in (0.0, 1.0, -0.2, float("nan")):
        with pytest.raises(ValueError, match=r"must lie in \(0, 1\)"):
            task.set_decode_options({"threshold": bad})
    assert task.threshold == 0.8  # the refusals changed nothing
    task.set_decode_options({"ground_clearance": "0.05", "ground_window": "3"})
    assert (task.ground_clearance, task.ground_window) == (0.05, 3)
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="ground_clearance must be >= 0 metres"):
            task.set_decode_options({"ground_clearance": bad})
    for bad in (0, 4, -3, 2.5):
        with pytest.raises(ValueError, match="ground_window must be an odd count >= 1"):
            MotionSegTask(StandInHead(), ground_window=bad)
    with pytest.raises(ValueError, match=r"ground_window='2.5': not an int"):
        task.set_decode_options({"ground_window": "2.5"})
    assert (task.ground_clearance, task.ground_window) == (0.05, 3)
    with pytest.raises(ValueError, match=r"must lie in \(0, 1\)"):
        MotionSegTask(StandInHead(), threshold=1.5)

    model = MultiTaskModel({"motion": MotionSegTask(StandInHead())})
    apply_decode_options(model, OmegaConf.create({"motion": {"threshold": 0.9}}), "decode")
    assert model.tasks["motion"].threshold == 0.9
    apply_decode_options(model, OmegaConf.create({}), "decode")  # nothing to change
    apply_decode_options(model, None, "decode")
    assert model.tasks["motion"].threshold == 0.9
    with pytest.raises(ConfigError, match=r"^decode: no task 'moton'; the model has \['motion'\]"):
        apply_decode_options(model, {"moton": {"threshold": 0.9}}, "decode")
    with pytest.raises(ConfigError, match=r"^--decode: expected task -> \{option: value\}"):
        apply_decode_options(model, {"motion": 0.9}, "--decode")


def test_metric_collections_per_stage_and_logged_names():
    task = MotionSegTask(StandInHead())
    assert list(task.metrics) == ["train", "val", "test"] and "train" in task.metrics
    names = {"bev_iou", "bev_iou_skip_empty", "point_iou", "point_iou_in_grid"}
    for stage in ("train", "val", "test"):
        assert set(task.metrics[stage].keys()) == names
    assert task.metrics["train"]["bev_iou"] is not task.metrics["val"]["bev_iou"]


def test_update_metrics_through_the_task():
    task = MotionSegTask(StandInHead())
    # Two calls, as two validation steps; the second carries points.
    for sl, points in ((slice(0, 2), False), (slice(2, 3), True)):
        targets: dict[str, Any] = {"motion": TARGETS[sl]}
        if points:
            targets["point_cells"], targets["point_motion"] = POINT_CELLS[:1], POINT_MOTION[:1]
        task.update_metrics("val", {"logits": as_logits(PREDS[sl])}, targets)
    result = task.metrics["val"].compute()
    assert result["bev_iou"].item() == pytest.approx(3 / 8)
    assert result["bev_iou_skip_empty"].item() == pytest.approx(3 / 6)
    # Frame C's mask (flat 1 0 0 / 1 0 0) against sample 0's points, (gt, pred):
    # TP, FP, FN, ignored, FN, TN, FN (outside), TN (outside), FP -> TP 1, FP 2, FN 3 -> 1/6;
    # in the grid only TP 1, FP 2, FN 2 -> 1/5.
    assert result["point_iou"].item() == pytest.approx(1 / 6)
    assert result["point_iou_in_grid"].item() == pytest.approx(1 / 5)
    assert task.metrics["train"]["bev_iou"].confmat.sum() == 0


def test_skip_variant_stays_separate_when_first_batch_has_moving_everywhere():
    # After frames A and C both variants hold the same matrix; torchmetrics compute groups
    # would merge them here and the skip variant would then count frame B.
    task = MotionSegTask(StandInHead())
    for idx in ([0, 2], [1]):
        task.update_metrics("test", {"logits": as_logits(PREDS[idx])}, {"motion": TARGETS[idx]})
    metrics = task.metrics["test"]
    assert metrics["bev_iou"].confmat.tolist() == CONFMAT_ALL
    assert metrics["bev_iou_skip_empty"].confmat.tolist() == CONFMAT_SKIP


def test_cell_frequencies_count_labelled_cells_only():
    maps = [
        np.array([[0, 0, 1], [IGN, 0, 0]], dtype=np.uint8),  # 4 static, 1 moving
        torch.tensor([[IGN, IGN], [1, 0]]),  # 1 static, 1 moving
    ]
    assert cell_frequencies(maps) == pytest.approx([5 / 7, 2 / 7])
    with pytest.raises(ValueError, match="no labelled"):
        cell_frequencies([np.full((2, 2), IGN)])
    with pytest.raises(ValueError, match="cell labels"):
        cell_frequencies([np.array([[0, 3]])])


def test_importing_tasks_package_does_not_load_torchmetrics():
    code = "import sys, bevmtl.tasks; sys.exit('torchmetrics' in sys.modules)"
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr


# --- overfitting -------------------------------------------------------------------------------


def synthetic_moving_blob(h: int = 32, w: int = 48) -> dict:
    """One frame stack (T = 3) of static clutter and one 6 x 6 blob moving 6 cells per frame.

    Channels (height, intensity, density) take the cell maximum of clutter and blob, so a blob
    cell over clutter still differs from the past frames.
    """
    g = torch.Generator().manual_seed(1)
    clutter = (torch.rand(h, w, generator=g) < 0.35).float()
    clutter_h = clutter * (0.1 + 0.3 * torch.rand(h, w, generator=g))
    clutter_i = clutter * (0.1 + 0.3 * torch.rand(h, w, generator=g))
    bev = torch.zeros(1, 3, 3, h, w)
    motion = torch.full((1, h, w), IGN, dtype=torch.uint8)
    motion[0][clutter > 0] = 0
    for k in range(3):
        blob = torch.zeros(h, w)
        r0, c0 = 12, 30 - 6 * k  # frame t (k = 0) holds the blob furthest along y
        blob[r0 : r0 + 6, c0 : c0 + 6] = 1.0
        bev[0, k, 0] = torch.maximum(clutter_h, 0.8 * blob)
        bev[0, k, 1] = torch.maximum(clutter_i, 0.9 * blob)
        bev[0, k, 2] = torch.maximum(clutter, blob)
        if k == 0:
            motion[0][blob > 0] = 1
    return {"bev": bev, "motion": motion}


def test_overfits_one_synthetic_batch():
    torch.manual_seed(0)
    batch = synthetic_moving_blob()
    task = MotionSegTask(
        StandInHead(hidden=16),
        losses={"ce": WeightedCrossEntropy(), "lovasz": LovaszSoftmax()},
    )
    task.set_class_frequencies(cell_frequencies(batch["motion"]))
    opt = torch.optim.Adam(task.parameters(), lr=1e-2)
    targets = task.build_targets(batch)
    assert targets is not None
    for _ in range(100):
        opt.zero_grad()
        loss = sum(task.loss(task(None, batch), targets).values())
        loss.backward()
        opt.step()
    task.update_metrics("train", task(None, batch), targets)
    assert task.metrics["train"]["bev_iou"].compute().item() >= 0.95


def test_a_window_whose_past_repeats_frame_t_is_static_outside_training() -> None:
    torch.manual_seed(0)
    head = StandInHead()
    with torch.no_grad():  # a head that calls every cell moving
        head.net[-1].bias.copy_(torch.tensor([-5.0, 5.0]))
    task = MotionSegTask(head).eval()
    scan = torch.rand(1, 1, 3, 4, 5)
    start = scan.expand(1, 3, 3, 4, 5).clone()  # a sequence start: the padding repeats scan t
    later = start.clone()
    later[0, 2, 1, 3, 4] += 0.25  # one cell of one past frame differs: a real past
    batch = torch.cat([start, later])
    with torch.no_grad():
        raw = head(batch)["logits"]
        out = task(None, {"bev": batch})["logits"]
        decoded = task.decode({"logits": out})
        task.train()
        trained = task(None, {"bev": batch})["logits"]
        task.eval()
        task.static_without_past = False
        kept = task(None, {"bev": batch})["logits"]
    assert not decoded["moving"][0].any() and decoded["moving"][1].all()
    torch.testing.assert_close(out[0].softmax(0)[1], torch.full((4, 5), 1 / (1 + math.exp(30))))
    torch.testing.assert_close(out[1], raw[1])  # a window with a past is the network's
    torch.testing.assert_close(trained, raw)  # the loss sees the network's answer
    torch.testing.assert_close(kept, raw)
    single = MotionSegTask(StandInHead(num_frames=1)).eval()  # no past by design: untouched
    with torch.no_grad():
        alone = scan[:, :1]
        torch.testing.assert_close(
            single(None, {"bev": alone})["logits"], single.head(alone)["logits"]
        )


def test_a_checkpoint_saved_before_seed_threshold_decodes_plain(tiny_ckpt: Path) -> None:
    """The class default (0: plain thresholding) is what a stored config without the key gets,
    so a checkpoint saved before hysteresis decodes as it was trained; the config's 0.9 is what
    a new one stores."""
    import copy

    from bevmtl.checkpoint import build_model, read_checkpoint, stored_config

    config = stored_config(read_checkpoint(tiny_ckpt), tiny_ckpt)
    assert config["model"]["tasks"]["motion"]["seed_threshold"] == 0.9
    old = copy.deepcopy(config["model"])
    del old["tasks"]["motion"]["seed_threshold"]
    assert build_model(old, "old").tasks["motion"].seed_threshold == 0.0
    assert build_model(config["model"], "new").tasks["motion"].seed_threshold == 0.9
