"""Detection AP metrics: rotated BEV IoU, 101-point AP, greedy matching, DDP-style merging."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest
import torch
from torch import Tensor
from torchmetrics import MetricCollection

from bevmtl.tasks.detection_metrics import (
    BEVIoUAP,
    CenterDistanceAP,
    average_precision,
    rotated_iou_bev,
)

#: The hand case below: ranked TP, FP, TP against 2 ground truths. Precision 1, 1/2, 2/3 at
#: recall 1/2, 1/2, 1; the monotone envelope is 1 up to recall 0.5 (51 of the 101 points) and
#: 2/3 above it (50 points).
AP_TP_FP_TP = (51 * 1.0 + 50 * 2.0 / 3.0) / 101


def box(x: float, y: float, length: float = 4.0, width: float = 2.0, yaw: float = 0.0) -> list:
    return [x, y, -0.5, length, width, 1.5, yaw]


def frame_pred(boxes: Sequence[list], scores: Sequence[float], labels: Sequence[int]) -> dict:
    return {
        "boxes": torch.tensor(boxes, dtype=torch.float32).reshape(-1, 7),
        "scores": torch.tensor(scores, dtype=torch.float32),
        "labels": torch.tensor(labels, dtype=torch.long),
    }


def frame_gt(boxes: Sequence[list], labels: Sequence[int]) -> dict:
    return {
        "boxes": torch.tensor(boxes, dtype=torch.float32).reshape(-1, 7),
        "labels": torch.tensor(labels, dtype=torch.long),
    }


def values(out: dict[str, Tensor]) -> dict[str, float]:
    return {k: float(v) for k, v in out.items()}


# ----------------------------------------------------------------------------- rotated IoU


def test_rotated_iou_hand_cases() -> None:
    unit = [[0.0, 0.0, 1.0, 1.0, 0.0]]
    others = [
        [0.5, 0.0, 1.0, 1.0, 0.0],  # half overlap: 0.5 / 1.5
        [0.0, 0.0, 1.0, 1.0, math.pi / 4],  # centred octagon of area 2(sqrt2 - 1)
        [0.0, 0.0, 1.0, 1.0, math.pi / 2],  # the same square
        [3.0, 3.0, 1.0, 1.0, 0.3],  # far away
        [0.0, 0.0, 4.0, 4.0, 0.7],  # contains the unit square
        [1.0, 0.0, 1.0, 1.0, 0.0],  # touching edges
    ]
    octagon = 2 * (math.sqrt(2) - 1)
    iou = rotated_iou_bev(np.array(unit), np.array(others))
    assert isinstance(iou, np.ndarray) and iou.shape == (1, 6)
    expected = [1 / 3, octagon / (2 - octagon), 1.0, 0.0, 1 / 16, 0.0]
    np.testing.assert_allclose(iou[0], expected, atol=1e-9)


def test_rotated_iou_rectangles_and_45_degree_offset() -> None:
    # 2x1 rectangles: shifted by 1 along x -> 1/3; crossed at 90 degrees -> 1 / 3.
    a = torch.tensor([box(0, 0, 2, 1), box(0, 0, 2, 1)], dtype=torch.float64)
    b = torch.tensor([box(1, 0, 2, 1), box(0, 0, 2, 1, math.pi / 2)], dtype=torch.float64)
    iou = rotated_iou_bev(a, b)
    assert isinstance(iou, Tensor) and iou.dtype == torch.float64
    assert torch.allclose(iou.diagonal(), torch.tensor([1 / 3, 1 / 3], dtype=torch.float64))
    # A diamond (unit square at 45 deg) with its left corner at the unit square's centre: the
    # overlap is the diamond's corner triangle |y| <= x <= 0.5, area 0.25 -> IoU 0.25 / 1.75.
    h = math.sqrt(2) / 2
    diamond = [[h, 0.0, 1.0, 1.0, math.pi / 4]]
    got = rotated_iou_bev(np.array([[0.0, 0.0, 1.0, 1.0, 0.0]]), np.array(diamond))
    assert got[0, 0] == pytest.approx(0.25 / 1.75, abs=1e-9)


def test_rotated_iou_symmetric_and_bounded() -> None:
    rng = np.random.default_rng(0)
    n = 40
    a = np.column_stack(
        [rng.uniform(0, 8, n), rng.uniform(-4, 4, n), rng.uniform(0.5, 5, n),
         rng.uniform(0.5, 2, n), rng.uniform(-3, 3, n)]
    )  # fmt: skip
    b = a[rng.permutation(n)] + rng.normal(0, 0.3, a.shape) * [1, 1, 0, 0, 1]
    ab, ba = rotated_iou_bev(a, b), rotated_iou_bev(b, a)
    np.testing.assert_allclose(ab, ba.T, atol=1e-9)
    assert ((ab >= 0) & (ab <= 1)).all()
    np.testing.assert_allclose(np.diag(rotated_iou_bev(a, a)), 1.0, atol=1e-9)
    # (N, 7) and (N, 5) inputs agree; empty inputs give empty matrices; zero size gives 0.
    a7 = np.column_stack([a[:, :2], np.zeros(n), a[:, 2:4], np.ones(n), a[:, 4]])
    np.testing.assert_allclose(rotated_iou_bev(a7, b), ab)
    assert rotated_iou_bev(np.zeros((0, 7)), a7).shape == (0, n)
    assert rotated_iou_bev([[0, 0, 0, 0, 0]], [[0, 0, 0, 0, 0]])[0, 0] == 0.0
    with pytest.raises(ValueError, match=r"\(N, 7\) or \(N, 5\)"):
        rotated_iou_bev(np.zeros((1, 4)), a)


# ----------------------------------------------------------------------------- AP


def test_average_precision_hand_cases() -> None:
    assert average_precision([0.9, 0.8, 0.7], [True, False, True], 2) == pytest.approx(AP_TP_FP_TP)
    # Ranking is by score, not by input order.
    assert average_precision([0.7, 0.9, 0.8], [True, True, False], 2) == pytest.approx(AP_TP_FP_TP)
    assert average_precision([0.5, 0.4], [True, True], 2) == pytest.approx(1.0)
    assert average_precision([], [], 3) == 0.0
    assert math.isnan(average_precision([0.5], [False], 0))
    # Recall 1/3 only: points 0..0.33 (34 of 101) at precision 1.
    assert average_precision([0.5], [True], 3) == pytest.approx(34 / 101)
    # nuScenes clipping: recall points above 0.1 only, precision minus 0.1, rescaled.
    clipped = (40 * 0.9 + 50 * (2 / 3 - 0.1)) / 90 / 0.9
    got = average_precision([0.9, 0.8, 0.7], [1, 0, 1], 2, min_recall=0.1, min_precision=0.1)
    assert got == pytest.approx(clipped)


def hand_case() -> tuple[list[dict], list[dict]]:
    """One frame, 2 car GTs; car detections TP (0.1 m), FP, TP at 0.7 m; no pedestrian GT."""
    preds = [frame_pred([box(0.1, 0), box(20, 0), box(10, 0.7)], [0.9, 0.8, 0.7], [0, 0, 0])]
    targets = [frame_gt([box(0, 0), box(10, 0)], [0, 0])]
    return preds, targets


def test_center_distance_ap_hand_case() -> None:
    metric = CenterDistanceAP(("car", "pedestrian"))
    metric.update(*hand_case())
    out = values(metric.compute())
    # At 0.5 m the third detection (0.7 m off) is a false positive: TP, FP, FP -> 51/101.
    assert out["ap_car_0.5m"] == pytest.approx(51 / 101)
    for thr in ("1.0", "2.0", "4.0"):
        assert out[f"ap_car_{thr}m"] == pytest.approx(AP_TP_FP_TP)
        assert out[f"map_{thr}m"] == pytest.approx(AP_TP_FP_TP)  # pedestrian (no GT) left out
        assert math.isnan(out[f"ap_pedestrian_{thr}m"])
    assert out["map"] == pytest.approx((51 / 101 + 3 * AP_TP_FP_TP) / 4)
    assert set(out) == {
        *(f"ap_{c}_{t}m" for c in ("car", "pedestrian") for t in ("0.5", "1.0", "2.0", "4.0")),
        *(f"map_{t}m" for t in ("0.5", "1.0", "2.0", "4.0")),
        "map",
    }


def test_perfect_and_missing_detections() -> None:
    gts = [frame_gt([box(0, 0), box(5, 5), box(9, -3)], [0, 1, 0]), frame_gt([box(1, 1)], [1])]
    perfect = [
        frame_pred(g["boxes"].tolist(), [0.9] * len(g["labels"]), g["labels"].tolist()) for g in gts
    ]
    metric = CenterDistanceAP(("car", "pedestrian"), thresholds=(0.5, 2.0))
    metric.update(perfect, gts)
    assert all(v == pytest.approx(1.0) for v in values(metric.compute()).values())

    empty = CenterDistanceAP(("car", "pedestrian"), thresholds=(0.5, 2.0))
    empty.update([frame_pred([], [], []) for _ in gts], gts)
    assert all(v == 0.0 for v in values(empty.compute()).values())


def test_no_ground_truth_at_all_gives_nan() -> None:
    metric = CenterDistanceAP(("car",), thresholds=(1.0,))
    metric.update([frame_pred([box(0, 0)], [0.5], [0])], [frame_gt([], [])])
    out = values(metric.compute())
    assert math.isnan(out["ap_car_1.0m"]) and math.isnan(out["map_1.0m"])
    assert math.isnan(out["map"])


def test_matching_is_greedy_per_class_and_per_frame() -> None:
    # Two GTs 1.5 m apart; the best-scored detection sits between them, nearer the first.
    # Greedy: it takes GT 0 (0.6 m); the second detection (0.2 m from GT 0, 1.3 m from GT 1)
    # then only has GT 1 left -> a TP at 2 m, an FP at 1 m.
    preds = [frame_pred([box(0.6, 0), box(0.2, 0)], [0.9, 0.8], [0, 0])]
    targets = [frame_gt([box(0, 0), box(1.5, 0)], [0, 0])]
    metric = CenterDistanceAP(("car",), thresholds=(1.0, 2.0))
    metric.update(preds, targets)
    out = values(metric.compute())
    assert out["ap_car_1.0m"] == pytest.approx(51 / 101)
    assert out["ap_car_2.0m"] == pytest.approx(1.0)

    # A pedestrian detection on a car, or a car detection in another frame, matches nothing.
    metric = CenterDistanceAP(("car", "pedestrian"), thresholds=(1.0,))
    metric.update(
        [frame_pred([box(0, 0)], [0.9], [1]), frame_pred([box(5, 5)], [0.9], [0])],
        [frame_gt([box(0, 0)], [0]), frame_gt([box(0, 0)], [1])],
    )
    out = values(metric.compute())
    assert out["ap_car_1.0m"] == 0.0 and out["ap_pedestrian_1.0m"] == 0.0


def test_distance_threshold_is_respected() -> None:
    metric = CenterDistanceAP(("car",))
    metric.update([frame_pred([box(0.3, 1.0)], [0.5], [0])], [frame_gt([box(0, 0)], [0])])
    out = values(metric.compute())  # distance 1.044 m
    assert out["ap_car_0.5m"] == 0.0 and out["ap_car_1.0m"] == 0.0
    assert out["ap_car_2.0m"] == 1.0 and out["ap_car_4.0m"] == 1.0


def test_bev_iou_ap_thresholds() -> None:
    # 4 x 2 m boxes shifted by 1 m along their length: IoU (4 - 1) / (4 + 1) = 0.6.
    gts = [frame_gt([box(10, 0), box(20, 5, yaw=0.4)], [0, 0])]
    c, s = math.cos(0.4), math.sin(0.4)
    preds = [frame_pred([box(11, 0), box(20 + c, 5 + s, yaw=0.4)], [0.9, 0.8], [0, 0])]
    assert rotated_iou_bev(preds[0]["boxes"], gts[0]["boxes"]).diagonal().tolist() == (
        pytest.approx([0.6, 0.6], abs=1e-6)
    )
    metric = BEVIoUAP()
    metric.update(preds, gts)
    out = values(metric.compute())
    assert out["ap_car_iou0.5"] == pytest.approx(1.0)
    assert out["ap_car_iou0.7"] == 0.0
    assert out["map_iou"] == pytest.approx(0.5)
    assert set(out) == {"ap_car_iou0.5", "ap_car_iou0.7", "map_iou0.5", "map_iou0.7", "map_iou"}


def test_bev_iou_ap_class_selection() -> None:
    classes = ("car", "pedestrian", "cyclist")
    preds = [frame_pred([box(0, 0), box(5, 0, 0.8, 0.6)], [0.9, 0.9], [0, 1])]
    gts = [frame_gt([box(0, 0), box(5, 0, 0.8, 0.6)], [0, 1])]
    by_name = BEVIoUAP(classes, evaluate=("car",))
    by_index = BEVIoUAP(("car",), class_index=(0,))
    for metric in (by_name, by_index):
        metric.update(preds, gts)
        assert values(metric.compute())["ap_car_iou0.7"] == pytest.approx(1.0)
        assert "ap_pedestrian_iou0.7" not in metric.compute()
    with pytest.raises(ValueError, match="evaluate"):
        BEVIoUAP(classes, evaluate=("bus",))
    with pytest.raises(ValueError, match="not both"):
        BEVIoUAP(classes, class_index=(0,), evaluate=("car",))


def test_metric_collection_keys_do_not_collide() -> None:
    collection = MetricCollection(
        {"center_ap": CenterDistanceAP(("car",)), "iou_ap": BEVIoUAP(("car",))}
    )
    collection.update(*hand_case())
    out = collection.compute()
    assert "map" in out and "map_iou" in out and "ap_car_iou0.5" in out and "ap_car_2.0m" in out


def test_bad_input() -> None:
    metric = CenterDistanceAP(("car",))
    with pytest.raises(ValueError, match="frames"):
        metric.update([], [frame_gt([], [])])
    with pytest.raises(ValueError, match=r"\(K, 7\)"):
        bad = {"boxes": torch.zeros(1, 5), "scores": torch.ones(1), "labels": torch.zeros(1)}
        metric.update([bad], [frame_gt([], [])])
    with pytest.raises(KeyError, match="scores"):
        metric.update([{"boxes": torch.zeros(0, 7), "labels": torch.zeros(0)}], [frame_gt([], [])])


# ----------------------------------------------------------------------------- DDP


def many_frames(seed: int = 0, n: int = 8) -> tuple[list[dict], list[dict]]:
    rng = np.random.default_rng(seed)
    preds, targets = [], []
    for _ in range(n):
        m = int(rng.integers(0, 5))
        gt = [box(*rng.uniform(-20, 20, 2), yaw=rng.uniform(-3, 3)) for _ in range(m)]
        g_labels = rng.integers(0, 2, m).tolist()
        det = [[*g[:2] + rng.normal(0, 0.8, 2), *g[2:6], g[6] + rng.normal(0, 0.2)] for g in gt]
        det += [box(*rng.uniform(-20, 20, 2)) for _ in range(int(rng.integers(0, 3)))]
        labels = g_labels + rng.integers(0, 2, len(det) - m).tolist()
        preds.append(frame_pred(det, rng.uniform(0, 1, len(det)).tolist(), labels))
        targets.append(frame_gt(gt, g_labels))
    return preds, targets


def fake_sync(a: Any, b: Any) -> None:
    """Sync ``a`` as a 2-process all_gather would, with ``b`` as the other process."""
    sent: list[Tensor] = []

    def record(x: Tensor, group: Any = None) -> list[Tensor]:
        sent.append(x)
        return [x]

    def gather(x: Tensor, group: Any = None) -> list[Tensor]:
        other = sent.pop(0)
        # all_gather needs the same dtype and number of dimensions on every process.
        assert other.dtype == x.dtype and other.ndim == x.ndim
        return [x, other]

    b._sync_dist(dist_sync_fn=record)
    a._sync_dist(dist_sync_fn=gather)
    assert not sent


@pytest.mark.parametrize("metric_cls", [CenterDistanceAP, BEVIoUAP])
def test_split_data_merges_to_the_single_process_result(metric_cls: type) -> None:
    preds, targets = many_frames()
    args = (("car", "pedestrian"),)
    whole = metric_cls(*args)
    whole.update(preds, targets)
    expected = values(whole.compute())
    assert any(not math.isnan(v) and 0 < v < 1 for v in expected.values())

    merged_a, merged_b = metric_cls(*args), metric_cls(*args)
    merged_a.update(preds[:3], targets[:3])
    merged_b.update(preds[3:], targets[3:])
    merged_a.merge_state(merged_b)
    assert values(merged_a.compute()) == pytest.approx(expected, nan_ok=True)

    synced_a, synced_b = metric_cls(*args), metric_cls(*args)
    for i in range(len(preds)):  # interleaved frames, several updates per process
        (synced_a if i % 2 else synced_b).update(preds[i : i + 1], targets[i : i + 1])
    fake_sync(synced_a, synced_b)
    assert values(synced_a.compute()) == pytest.approx(expected, nan_ok=True)


@pytest.mark.parametrize("empty_first", [True, False])
@pytest.mark.filterwarnings("ignore:The ``compute`` method of metric")
def test_sync_with_a_process_that_saw_no_data(empty_first: bool) -> None:
    preds, targets = many_frames(seed=1)
    full, empty = CenterDistanceAP(("car", "pedestrian")), CenterDistanceAP(("car", "pedestrian"))
    full.update(preds, targets)
    expected = values(full.compute())
    full.reset()
    full.update(preds, targets)
    a, b = (empty, full) if empty_first else (full, empty)
    fake_sync(a, b)
    # The empty process never saw update(); after the sync it holds everyone's rows.
    assert values(a.compute()) == pytest.approx(expected, nan_ok=True)
