"""Keypoint detection: the head, target encoding and decoding, losses, and training runs."""

from __future__ import annotations

import math
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from bevmtl.geometry import BEVGrid
from bevmtl.heads import KeypointHead
from bevmtl.tasks.detection import (
    KeypointDetectionTask,
    bin_to_yaw,
    gaussian_radius,
    yaw_to_bin,
)

GRID = BEVGrid(x_range=(0.0, 12.8), y_range=(-6.4, 3.2), resolution=0.2)  # 64 x 48, H != W
CLASSES = ("car", "pedestrian", "cyclist")


def _task(**kwargs: object) -> KeypointDetectionTask:
    head = KeypointHead(in_channels=8, num_classes=3, hidden_channels=8, num_yaw_bins=8)
    return KeypointDetectionTask(head, GRID, CLASSES, **kwargs)  # type: ignore[arg-type]


def _batch(boxes: list[list[list[float]]], labels: list[list[int]], has: list[bool]) -> dict:
    m = max((len(b) for b in boxes), default=0)
    out = torch.zeros(len(boxes), m, 7)
    lab = torch.full((len(boxes), m), -1, dtype=torch.long)
    for i, (b, c) in enumerate(zip(boxes, labels, strict=True)):
        if b:
            out[i, : len(b)] = torch.tensor(b)
            lab[i, : len(c)] = torch.tensor(c)
    return {
        "bev": torch.zeros(len(boxes), 3, 3, *GRID.shape),
        "boxes": out,
        "box_labels": lab,
        "box_mask": lab >= 0,
        "has_boxes": torch.tensor(has),
    }


def _perfect_outputs(task: KeypointDetectionTask, targets: dict) -> dict[str, torch.Tensor]:
    """Raw maps that a perfect head would output for ``targets`` (for decode round trips)."""
    b = targets["index"].shape[0]
    h, w = GRID.shape
    heat = torch.full((b, len(CLASSES), h, w), -10.0)
    heat[targets["samples"]] = torch.logit(targets["heatmap"].clamp(1e-5, 1 - 1e-5))
    maps = {
        "offset": torch.zeros(b, 2, h * w),
        "z": torch.zeros(b, 1, h * w),
        "size": torch.zeros(b, 3, h * w),
        "yaw_bin": torch.zeros(b, task.num_yaw_bins, h * w),
        "yaw_res": torch.zeros(b, task.num_yaw_bins, h * w),
    }
    for bi, mi in torch.nonzero(targets["mask"]).tolist():
        c = targets["index"][bi, mi]
        maps["offset"][bi, :, c] = targets["offset"][bi, mi]
        maps["z"][bi, 0, c] = targets["z"][bi, mi]
        maps["size"][bi, :, c] = targets["log_size"][bi, mi]
        maps["yaw_bin"][bi, targets["yaw_bin"][bi, mi], c] = 10.0
        maps["yaw_res"][bi, targets["yaw_bin"][bi, mi], c] = targets["yaw_res"][bi, mi]
    out = {k: v.reshape(b, -1, h, w) for k, v in maps.items()}
    out["heatmap"] = heat
    return out


def test_head_shapes_finite_and_every_parameter_gets_a_gradient() -> None:
    head = KeypointHead(in_channels=8, num_classes=3, hidden_channels=8, num_yaw_bins=6)
    out = head(torch.rand(2, 8, 64, 48))
    shapes = {k: tuple(v.shape) for k, v in out.items()}
    assert shapes == {
        "heatmap": (2, 3, 64, 48),
        "offset": (2, 2, 64, 48),
        "z": (2, 1, 64, 48),
        "size": (2, 3, 64, 48),
        "yaw_bin": (2, 6, 64, 48),
        "yaw_res": (2, 6, 64, 48),
    }
    assert all(torch.isfinite(v).all() for v in out.values())
    # the heatmap starts at the prior probability
    assert torch.sigmoid(out["heatmap"]).mean().item() == pytest.approx(0.01, rel=0.05)
    sum(v.sum() for v in out.values()).backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in head.parameters())


def test_gaussian_radius_hand_computed() -> None:
    # CenterNet's three cases for a 10 x 10 cell box at IoU 0.7: the third is the smallest
    b3, c3 = -2 * 0.7 * 20, (0.7 - 1) * 100
    expected = (b3 + math.sqrt(b3**2 - 4 * 4 * 0.7 * c3)) / 2
    r = gaussian_radius(torch.tensor([10.0]), torch.tensor([10.0]), 0.7)
    assert r.item() == pytest.approx(expected, rel=1e-5)
    assert expected == pytest.approx(2.733, abs=1e-3)


def test_yaw_bins_round_trip() -> None:
    yaw = torch.linspace(-math.pi, math.pi - 1e-4, 97)
    bins, res = yaw_to_bin(yaw, 8)
    assert ((res >= -0.5) & (res < 0.5)).all() and bins.min() == 0 and bins.max() == 7
    torch.testing.assert_close(bin_to_yaw(bins, res, 8), yaw, atol=1e-5, rtol=0)
    assert yaw_to_bin(torch.tensor([0.0]), 8)[0].item() == 4  # [0, pi/4) is bin 4


def test_targets_encode_then_decode_give_back_the_boxes() -> None:
    task = _task(score_threshold=0.5)
    truth = [
        [[5.13, -1.77, -0.9, 4.2, 1.8, 1.5, 0.3], [9.05, 2.05, -1.1, 0.6, 0.6, 1.7, -2.0]],
        [[2.53, -4.97, -0.8, 1.8, 0.7, 1.6, 3.0]],
    ]
    batch = _batch(truth, [[0, 1], [2]], [True, True])
    targets = task.build_targets(batch)
    assert targets is not None
    heat = targets["heatmap"]
    assert heat.shape == (2, 3, *GRID.shape)
    # peak 1 at the centre cell of each object, on its class's map
    assert heat[0, 0, 25, 23] == 1.0 and heat[0, 1, 45, 42] == 1.0 and heat[1, 2, 12, 7] == 1.0
    assert (heat == 1.0).sum() == 3
    decoded = task.decode(_perfect_outputs(task, targets))
    found = task.as_lists(decoded)
    for sample, (boxes, labels) in enumerate(zip(truth, [[0, 1], [2]], strict=True)):
        got = found[sample]
        assert sorted(got["labels"].tolist()) == sorted(labels)
        for box, label in zip(boxes, labels, strict=True):
            k = int(torch.nonzero(got["labels"] == label)[0])
            pred = got["boxes"][k]
            centre = torch.tensor(box[:2])
            assert torch.linalg.norm(pred[:2] - centre) < GRID.resolution  # within one cell
            torch.testing.assert_close(pred[2:6], torch.tensor(box[2:6]), atol=1e-4, rtol=1e-4)
            dyaw = math.remainder(float(pred[6]) - box[6], 2 * math.pi)
            assert abs(dyaw) < 2 * math.pi / 8  # within one bin (here exact)
            assert abs(dyaw) < 1e-4
    # the score threshold is a decode option: above every peak's score nothing is valid
    assert task.decode_options() == {"score_threshold": 0.5}
    task.set_decode_options({"score_threshold": "1.01"})
    assert not task.decode(_perfect_outputs(task, targets))["valid"].any()


def test_objects_outside_the_grid_are_not_targets() -> None:
    task = _task()
    batch = _batch(
        [[[30.0, 0.0, -1, 4, 2, 1.5, 0], [6.0, 0.0, -1, 4, 2, 1.5, 0]]], [[0, 0]], [True]
    )
    targets = task.build_targets(batch)
    assert targets is not None
    assert targets["mask"].tolist() == [[False, True]]
    assert (targets["heatmap"] == 1.0).sum() == 1


def test_loss_is_finite_with_zero_objects() -> None:
    task = _task()
    batch = _batch([[], []], [[], []], [True, True])
    targets = task.build_targets(batch)
    assert targets is not None and targets["heatmap"].sum() == 0
    outputs = task.head(torch.rand(2, 8, *GRID.shape))
    terms = task.loss(outputs, targets)
    assert set(terms) == {
        f"loss_{k}" for k in ("heatmap", "offset", "z", "size", "yaw_bin", "yaw_res")
    }
    assert all(torch.isfinite(v) for v in terms.values())
    assert terms["loss_offset"] == 0 and terms["loss_yaw_bin"] == 0
    assert terms["loss_heatmap"] > 0  # every cell is a negative


def test_samples_without_boxes_add_no_loss() -> None:
    task = _task()
    box = [[6.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.0]]
    batch = _batch([box, box], [[0], [0]], [True, False])
    targets = task.build_targets(batch)
    assert targets is not None and targets["samples"].tolist() == [0]
    torch.manual_seed(0)
    outputs = task.head(torch.rand(2, 8, *GRID.shape))
    base = {k: float(v.detach()) for k, v in task.loss(outputs, targets).items()}
    changed = {k: v.clone() for k, v in outputs.items()}
    for v in changed.values():
        v[1] = torch.randn_like(v[1]) * 5  # whatever the head says about sample 1
    again = {k: float(v.detach()) for k, v in task.loss(changed, targets).items()}
    assert again == pytest.approx(base)
    assert task.build_targets(_batch([box], [[0]], [False])) is None
    assert task.build_targets({"bev": torch.zeros(1)}) is None


def test_metrics_from_perfect_outputs_are_one() -> None:
    task = _task(score_threshold=0.5)
    truth = [[[5.13, -1.77, -0.9, 4.2, 1.8, 1.5, 0.3]], [[9.0, 2.0, -1.1, 4.0, 1.9, 1.7, -2.0]]]
    batch = _batch(truth, [[0], [0]], [True, True])
    targets = task.build_targets(batch)
    assert targets is not None
    task.update_metrics("val", _perfect_outputs(task, targets), targets)
    center = task.metrics["val"]["center_ap"].compute()
    iou = task.metrics["val"]["iou_ap"].compute()
    assert float(center["ap_car_0.5m"]) == pytest.approx(1.0)
    assert float(iou["ap_car_iou0.7"]) == pytest.approx(1.0)


def test_detection_task_rejects_a_missing_backbone() -> None:
    with pytest.raises(ValueError, match="backbone"):
        _task()(None, {"bev": torch.zeros(1, 3, 3, *GRID.shape)})
    with pytest.raises(ValueError, match="heatmaps"):
        KeypointDetectionTask(KeypointHead(8, num_classes=2), GRID, CLASSES)


def test_heads_and_tasks_from_plain_pytorch() -> None:
    """The README's plain-PyTorch use: no Lightning or Hydra gets imported."""
    code = """
import sys, torch
from bevmtl.heads import KeypointHead, MotionSegHead
from bevmtl.models.backbone import BEVDetNetBackbone
from bevmtl.tasks import KeypointDetectionTask
from bevmtl.geometry import BEVGrid
grid = BEVGrid(x_range=(0, 12.8), y_range=(-3.2, 3.2), resolution=0.2)
backbone = BEVDetNetBackbone(in_channels=3, widths=(8, 8, 16, 16, 16))
task = KeypointDetectionTask(KeypointHead(backbone.out_channels["out"]), grid)
bev = torch.rand(1, 3, 3, *grid.shape)
out = task(backbone(bev[:, 0]), {"bev": bev})
det = task.decode(out)
assert det["boxes"].shape[-1] == 7
assert MotionSegHead(in_channels=3, num_frames=3)(bev)["logits"].shape == (1, 2, *grid.shape)
bad = [m for m in sys.modules if m.split(".")[0] in ("pytorch_lightning", "lightning", "hydra")]
assert not bad, bad
print("ok")
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr[-2000:]


# ----------------------------------------------------------------------------- training


def test_bevdetnet_train_then_eval(
    tiny_root: Path, tmp_path: Path, compose_cfg: Any, tiny_overrides: list[str]
) -> None:
    from bevmtl.cli.eval import evaluate
    from bevmtl.cli.train import train

    tiny = [o for o in tiny_overrides if not o.startswith("tasks.motion")]
    cfg = compose_cfg(
        "train",
        [
            "experiment=bevdetnet",
            f"data.root={tiny_root}",
            *tiny,
            "backbone.widths=[8,8,16,16,16]",
            "tasks.detection.head.hidden_channels=8",
            "logger=none",
            "callbacks.bev_images=null",
        ],
        tmp_path / "run",
    )
    metrics = train(cfg)
    assert np.isfinite(metrics["train/detection/loss_heatmap"])
    assert "val/detection/ap_car_2.0m" in metrics
    # bevmtl-eval takes the detection classes from the checkpoint (its config has no tasks)
    ev = compose_cfg(
        "eval",
        [f"data.root={tiny_root}", *tiny[:6], f"ckpt_path={metrics['best_model_path']}"],
        tmp_path / "eval",
    )
    scores = evaluate(ev)
    assert scores["val/detection/ap_car_2.0m"] == pytest.approx(
        metrics["test/detection/ap_car_2.0m"], abs=1e-6
    )


def test_objects_outside_the_grid_are_not_scored() -> None:
    task = _task(score_threshold=0.5)
    inside, outside = [6.03, 0.05, -1.0, 4.0, 2.0, 1.5, 0.0], [30.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.0]
    batch = _batch([[inside, outside]], [[0, 0]], [True])
    targets = task.build_targets(batch)
    assert targets is not None
    task.update_metrics("val", _perfect_outputs(task, targets), targets)
    assert float(task.metrics["val"]["center_ap"].compute()["ap_car_2.0m"]) == 1.0


# ----------------------------------------------------------------------------- multi-task


KITTI_TYPES = {"car": "Car", "pedestrian": "Pedestrian", "cyclist": "Cyclist"}


def _write_kitti_object(src: Path, out: Path) -> int:
    """A KITTI object-layout copy of a synthetic sequence (scans + boxes as label_2 lines)."""
    from bevmtl.data.boxes import read_boxes
    from bevmtl.data.semantickitti import KITTI_TR_SEQ00

    tr = KITTI_TR_SEQ00
    train = out / "training"
    for sub in ("velodyne", "label_2", "calib"):
        (train / sub).mkdir(parents=True)
    scans = sorted((src / "velodyne").glob("*.bin"))
    for i, scan in enumerate(scans):
        name = f"{i:06d}"
        (train / "velodyne" / f"{name}.bin").write_bytes(scan.read_bytes())
        eye = " ".join(["1", "0", "0", "0", "1", "0", "0", "0", "1"])
        p2 = " ".join(["700", "0", "600", "0", "0", "700", "180", "0", "0", "0", "1", "0"])
        calib = [
            f"P2: {p2}",
            f"R0_rect: {eye}",
            "Tr_velo_to_cam: " + " ".join(f"{v:.12e}" for v in tr[:3].ravel()),
        ]
        (train / "calib" / f"{name}.txt").write_text("\n".join(calib) + "\n")
        lines = []
        boxes = read_boxes(src / "boxes" / scan.with_suffix(".txt").name)
        for cls, (x, y, z, length, width, height, yaw) in zip(
            boxes.names, boxes.boxes, strict=True
        ):
            cam = tr @ np.array([x, y, z, 1.0])
            bottom = cam[:3] + np.array([0.0, height / 2, 0.0])
            ry = math.remainder(-yaw - math.pi / 2, 2 * math.pi)
            lines.append(
                f"{KITTI_TYPES[str(cls)]} 0.00 0 0.00 0 0 100 100 {height:.3f} {width:.3f} "
                f"{length:.3f} {bottom[0]:.4f} {bottom[1]:.4f} {bottom[2]:.4f} {ry:.4f}"
            )
        (train / "label_2" / f"{name}.txt").write_text("\n".join(lines) + "\n")
    return len(scans)


@pytest.fixture(scope="module")
def kitti_root(tiny_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("kitti_object")
    _write_kitti_object(tiny_root / "sequences" / "00", out)
    return out


@pytest.fixture
def mixed_cfg(
    tiny_root: Path, kitti_root: Path, compose_cfg: Any, tiny_overrides: list[str]
) -> Callable[..., Any]:
    """``mixed_cfg(out, *extra)``: experiment=multitask on data=mixed (the tiny synthetic data
    and the KITTI object layout written from it), tiny sizes."""
    tiny = [o.replace("data.splits", "data.sources.synthetic.splits") for o in tiny_overrides]
    return lambda out, *extra: compose_cfg(
        "train",
        [
            "experiment=multitask",
            "data=mixed",
            f"data.sources.synthetic.root={tiny_root}",
            f"data.sources.kitti_object.root={kitti_root}",
            "data.sources.kitti_object.val_fraction=0.5",
            *tiny,
            "backbone.widths=[8,8,16,16,16]",
            "tasks.detection.head.hidden_channels=8",
            "logger=none",
            *extra,
        ],
        out,
    )


def test_kitti_object_windows_have_boxes_and_no_motion(
    tiny_root: Path, kitti_root: Path, mixed_cfg: Callable[..., Any]
) -> None:
    from bevmtl.config import build
    from bevmtl.data.boxes import read_boxes
    from bevmtl.data.requests import DataRequest

    cfg = mixed_cfg(kitti_root / "out")
    data = build(cfg.data)
    data.request([DataRequest(box_classes=("car", "pedestrian", "cyclist"))])  # as a task asks
    data.setup("fit")
    kitti = data.sources["kitti_object"]
    val = kitti.datasets["val"]
    assert len(val) == 3 and len(kitti.datasets["train"]) == 3  # every 2nd frame held out
    sample = val[0]
    assert "motion" not in sample and sample["meta"]["padded"] == [False, True, True]
    torch.testing.assert_close(sample["bev"][1], sample["bev"][0])  # one scan, repeated
    # the boxes came back from the camera frame to where the generator put them
    frame = sample["meta"]["frame"]
    truth = read_boxes(tiny_root / "sequences" / "00" / "boxes" / f"{frame:06d}.txt")
    seen = truth.boxes[(truth.num_points >= 5) & np.isin(truth.names, list(CLASSES))]
    got = sample["boxes"].numpy()
    # points are recounted inside the written (rounded) boxes: a box on the 5-point edge may go
    assert len(seen) - 1 <= len(got) <= len(seen) and len(got) > 0
    for box in got:
        d = np.linalg.norm(truth.boxes[:, :2] - box[:2], axis=1)
        assert d.min() < 1e-3
        k = int(d.argmin())
        np.testing.assert_allclose(box[3:6], truth.boxes[k, 3:6], atol=1e-3)
        assert abs(math.remainder(float(box[6] - truth.boxes[k, 6]), 2 * math.pi)) < 1e-3


def test_mixed_batch_scores_each_task_on_its_own_labels(
    kitti_root: Path, mixed_cfg: Callable[..., Any]
) -> None:
    from bevmtl.cli.train import build_system
    from bevmtl.data.datamodule import collate_windows

    cfg = mixed_cfg(kitti_root / "out2")
    data, module = build_system(cfg)
    data.setup("fit")
    synth = data.sources["synthetic"].datasets["val"][0]
    kitti = data.sources["kitti_object"].datasets["val"][0]
    mixed = collate_windows([synth, kitti])
    assert mixed["has_motion"].tolist() == [True, False]
    assert mixed["has_boxes"].tolist() == [True, True]
    model = module.model.eval()
    motion = model.tasks["motion"]
    with torch.no_grad():
        out = model(mixed)
        alone = model(collate_windows([synth]))
        both = motion.loss(out["motion"], motion.build_targets(mixed))
        one = motion.loss(alone["motion"], motion.build_targets(collate_windows([synth])))
    for key in one:  # the sample without motion labels changes nothing
        assert float(both[key]) == pytest.approx(float(one[key]), rel=1e-5)
    det = model.tasks["detection"]
    targets = det.build_targets(mixed)
    assert targets is not None and targets["samples"].tolist() == [0, 1]


def test_multitask_fast_dev_run_on_mixed_data(
    kitti_root: Path, mixed_cfg: Callable[..., Any]
) -> None:
    from bevmtl.cli.train import train

    cfg = mixed_cfg(kitti_root / "run", "trainer.fast_dev_run=true", "data.batch_size=4")
    metrics = train(cfg)
    assert np.isfinite(metrics["train/loss"])
    assert np.isfinite(metrics["train/detection/loss_heatmap"])
    assert "val/detection/ap_car_2.0m" in metrics


def test_multitask_model_exports_every_task(
    tiny_root: Path, tmp_path: Path, compose_cfg: Any, tiny_overrides: list[str]
) -> None:
    """The export hook covers detection too: one graph, every task's raw maps as outputs."""
    import onnx

    from bevmtl.config import build
    from bevmtl.export.pipeline import ExportOptions, export_model

    cfg = compose_cfg(
        "train",
        [
            "experiment=multitask",
            f"data.root={tiny_root}",
            *tiny_overrides,
            "backbone.widths=[8,8,16,16,16]",
            "tasks.detection.head.hidden_channels=8",
        ],
        tmp_path,
    )
    torch.manual_seed(0)
    model = build(cfg.model).eval()
    data = build(cfg.data)
    options = ExportOptions(parity_windows=2, calibration_windows=2, evaluate=False, threads=1)
    result = export_model(model, data, tmp_path / "export", options=options)
    graph = onnx.load(str(tmp_path / "export" / "model_fp32.onnx"))
    names = [o.name for o in graph.graph.output]
    assert names[:6] == [
        f"detection_{k}" for k in ("heatmap", "offset", "z", "size", "yaw_bin", "yaw_res")
    ]
    assert names[6:] == ["motion_logits"]
    assert result is not None
