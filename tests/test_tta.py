"""Test-time augmentation (mirror, one-cell shift, both): the merge rules of the tasks, the
model's augmented forward, its errors."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import pytest
import torch
from torch import Tensor
from torchmetrics import MetricCollection

from bevmtl.geometry import BEVGrid
from bevmtl.heads import KeypointHead, MotionSegHead
from bevmtl.models.multitask import (
    TEST_TIME_AUGMENTATIONS,
    MultiTaskModel,
    shift_cells,
    unshift_cells,
)
from bevmtl.tasks.base import (
    Task,
    log_add_exp,
    log_sigmoid,
    mean_sigmoid_logits,
    mean_softmax_logits,
)
from bevmtl.tasks.detection import KeypointDetectionTask, yaw_to_bin
from bevmtl.tasks.motion import MotionSegTask

#: symmetric about y = 0: 64 x 48 cells of 0.2 m (detection), 64 x 64 (the motion network's
#: stride 32 divides it)
GRID = BEVGrid(x_range=(0.0, 12.8), y_range=(-4.8, 4.8), resolution=0.2)
SQUARE = BEVGrid(x_range=(0.0, 12.8), y_range=(-6.4, 6.4), resolution=0.2)


def test_mean_softmax_logits_average_the_probabilities_by_hand() -> None:
    third = math.log(3.0)
    a = torch.tensor([[0.0, third]])  # p = (1/4, 3/4)
    b = torch.tensor([[third, 0.0]])  # p = (3/4, 1/4)
    c = torch.tensor([[0.0, 0.0]])  # p = (1/2, 1/2)
    torch.testing.assert_close(mean_softmax_logits(a, b).softmax(1), torch.tensor([[0.5, 0.5]]))
    torch.testing.assert_close(mean_softmax_logits(a, c).softmax(1), torch.tensor([[0.375, 0.625]]))
    # two confident, opposite views: probabilities 1 and 0 average to 1/2, with no log 0
    sure = mean_softmax_logits(torch.tensor([[0.0, 200.0]]), torch.tensor([[0.0, -200.0]]))
    assert torch.isfinite(sure).all()
    torch.testing.assert_close(sure.softmax(1), torch.tensor([[0.5, 0.5]]))


def test_mean_sigmoid_logits_and_the_float16_safe_pieces_by_hand() -> None:
    third = math.log(3.0)  # sigmoid: 3/4; -third: 1/4
    merged = mean_sigmoid_logits(
        torch.tensor([third, third, 0.0]), torch.tensor([-third, 0.0, 0.0])
    )
    torch.testing.assert_close(merged.sigmoid(), torch.tensor([0.5, 0.625, 0.5]))
    far = mean_sigmoid_logits(torch.tensor([60.0]), torch.tensor([60.0]))
    torch.testing.assert_close(far, torch.tensor([60.0]))  # sure views stay sure and finite
    # in float16 (a TensorRT FP16 engine) neither piece exponentiates anything large
    x = torch.tensor([-30.0, 0.0, 11.5, -200.0], dtype=torch.float16)
    y = torch.tensor([0.0, 0.0, -11.5, -200.0], dtype=torch.float16)
    got = log_add_exp(x, y)
    assert got.dtype == torch.float16 and torch.isfinite(got).all()
    torch.testing.assert_close(
        got.float(), torch.logaddexp(x.float(), y.float()), atol=2e-2, rtol=1e-3
    )
    sig = log_sigmoid(x)
    assert torch.isfinite(sig).all()
    torch.testing.assert_close(
        sig.float(), torch.nn.functional.logsigmoid(x.float()), atol=2e-2, rtol=1e-3
    )


def _motion_model() -> MultiTaskModel:
    torch.manual_seed(0)
    head = MotionSegHead(
        in_channels=3, num_frames=3, encoder_widths=(4, 4, 8), joint_widths=(8, 8, 8, 8)
    )
    return MultiTaskModel({"motion": MotionSegTask(head)}).eval()


def test_mirrored_motion_is_the_mean_of_both_views_and_exactly_mirror_equivariant() -> None:
    model = _motion_model()
    bev = torch.rand(2, 3, 3, *SQUARE.shape)
    with torch.no_grad():
        plain = model({"bev": bev})["motion"]["logits"].softmax(1)
        seen_mirrored = model({"bev": bev.flip(-1)})["motion"]["logits"].softmax(1).flip(-1)
        model.set_test_time_augmentation("mirror", SQUARE)
        both = model({"bev": bev})["motion"]["logits"]
        of_mirror = model({"bev": bev.flip(-1)})["motion"]["logits"]
    assert both.shape == (2, 2, *SQUARE.shape)
    assert not torch.allclose(plain, seen_mirrored, atol=1e-3)  # the network is not symmetric
    torch.testing.assert_close(both.softmax(1), (plain + seen_mirrored) / 2)
    # the mirrored model's answer to the mirror image is the mirror image of its answer
    torch.testing.assert_close(of_mirror.softmax(1).flip(-1), both.softmax(1))
    decoded = model.tasks["motion"].decode({"logits": both})
    torch.testing.assert_close(decoded["prob"], ((plain + seen_mirrored) / 2)[:, 1])


def test_training_mode_runs_the_network_once() -> None:
    mirrored, plain = _motion_model(), _motion_model()
    mirrored.set_test_time_augmentation("mirror", SQUARE)
    bev = torch.rand(1, 3, 3, *SQUARE.shape)
    with torch.no_grad():
        for model in (mirrored, plain):
            model.train()  # batch statistics: a doubled batch would change them
        # the same weights, so the same outputs: training never sees the mirror
        torch.testing.assert_close(
            mirrored({"bev": bev})["motion"]["logits"], plain({"bev": bev})["motion"]["logits"]
        )


def _maps(boxes: list[tuple[float, ...]], grid: BEVGrid, bins: int = 8) -> dict[str, Tensor]:
    """Raw outputs (batch 1) that say ``boxes`` ``(x, y, z, l, w, h, yaw, class)`` (LiDAR
    frame, metres, radians) with certainty: centre logit 3, yaw-bin logit 5, exact regression."""
    h, w = grid.shape
    out = {
        "heatmap": torch.full((1, 3, h, w), -10.0),
        "offset": torch.zeros(1, 2, h, w),
        "z": torch.zeros(1, 1, h, w),
        "size": torch.zeros(1, 3, h, w),
        "yaw_bin": torch.zeros(1, bins, h, w),
        "yaw_res": torch.zeros(1, bins, h, w),
    }
    for x, y, z, length, width, height, yaw, cls in boxes:
        u = (x - grid.x_range[0]) / grid.resolution
        v = (y - grid.y_range[0]) / grid.resolution
        r, c = int(u), int(v)
        out["heatmap"][0, int(cls), r, c] = 3.0
        out["offset"][0, :, r, c] = torch.tensor([u - r, v - c])
        out["z"][0, 0, r, c] = z
        out["size"][0, :, r, c] = torch.tensor([length, width, height]).log()
        b, res = yaw_to_bin(torch.tensor([yaw]), bins)
        out["yaw_bin"][0, int(b), r, c] = 5.0
        out["yaw_res"][0, int(b), r, c] = float(res)
    return out


def test_detection_merge_maps_the_mirror_views_boxes_back_by_hand() -> None:
    task = KeypointDetectionTask(KeypointHead(8, num_classes=3, hidden_channels=8), GRID)
    task.set_decode_options({"score_threshold": 0.5})
    # yaw 3.0 sits in the last bin, its mirror -3.0 in the first: the wrap is crossed
    boxes = [(5.13, 1.37, -0.9, 4.2, 1.8, 1.5, 0.3, 0), (9.07, -2.91, -1.1, 0.8, 0.6, 1.7, 3.0, 1)]
    mirror = [(x, -y, z, ln, wd, ht, -yaw, c) for x, y, z, ln, wd, ht, yaw, c in boxes]
    # the framework reverses the mirrored view's columns before the task merges
    seen = {k: v.flip(-1) for k, v in _maps(mirror, GRID).items()}
    merged = task.merge_mirrored(_maps(boxes, GRID), seen)
    assert {k: tuple(v.shape) for k, v in merged.items()} == {
        k: tuple(v.shape) for k, v in seen.items()
    }
    found = task.as_lists(task.decode(merged))[0]
    order = found["labels"].argsort()
    want = torch.tensor([b[:7] for b in boxes])
    torch.testing.assert_close(found["boxes"][order], want, atol=1e-4, rtol=0)
    torch.testing.assert_close(found["scores"], torch.full((2,), torch.sigmoid(torch.tensor(3.0))))
    # a view that sees nothing halves the centre probability, 1/2 (sigmoid(3) + sigmoid(-10)),
    # and leaves the box as the other view has it: regressions are weighted by each view's
    # centre (and bin) probability, so its untrained zeros weigh sigmoid(-10) / sigmoid(3)
    alone = task.merge_mirrored(_maps(boxes, GRID), _maps([], GRID))
    peak = alone["heatmap"][0, 0].max().sigmoid()
    expected = (torch.sigmoid(torch.tensor(3.0)) + torch.sigmoid(torch.tensor(-10.0))) / 2
    torch.testing.assert_close(peak, expected)
    task.set_decode_options({"score_threshold": 0.45})
    kept = task.as_lists(task.decode(alone))[0]
    torch.testing.assert_close(kept["boxes"][kept["labels"].argsort()], want, atol=2e-3, rtol=0)
    assert list(alone) == list(_maps([], GRID))  # the head's output order, for an export


class _NoMirror(Task):
    """A task that states no mirror rule (the base class default)."""

    def build_targets(self, batch: Mapping[str, Any]) -> None:
        return None

    def forward(self, features: Mapping[str, Tensor] | None, batch: Mapping[str, Any]) -> dict:
        return {"logits": batch["bev"][:, 0, :1]}

    def loss(self, outputs: Mapping[str, Tensor], targets: Mapping[str, Any]) -> dict:
        return {}

    def decode(self, outputs: Mapping[str, Tensor]) -> dict[str, Tensor]:
        return dict(outputs)

    def metric_set(self) -> MetricCollection:
        return MetricCollection({})

    def update(self, metrics: MetricCollection, outputs: Any, targets: Any) -> None:
        """Nothing to accumulate: no metric."""


@pytest.mark.parametrize(
    ("mode", "grid", "match"),
    [
        ("flip", GRID, r"'flip': expected one of \['none', 'mirror', 'shift', 'mirror_shift'\]"),
        ("mirror", None, "needs the model's grid"),
        ("mirror_shift", None, "'mirror_shift' needs the model's grid"),
        (
            "mirror",
            BEVGrid(x_range=(0.0, 12.8), y_range=(-6.4, 3.2), resolution=0.2),
            r"symmetric about y = 0, got y_range \[-6.4, 3.2\]",
        ),
    ],
)
def test_mirror_setting_errors(mode: str, grid: BEVGrid | None, match: str) -> None:
    model = _motion_model()
    with pytest.raises(ValueError, match=match):
        model.set_test_time_augmentation(mode, grid)
    assert model.test_time_augmentation == "none"


def test_a_task_without_a_mirror_or_shift_rule_is_named() -> None:
    assert MotionSegTask.mirrors() and KeypointDetectionTask.mirrors()
    assert not _NoMirror.mirrors()
    model = MultiTaskModel({"motion": _motion_model().tasks["motion"], "plain": _NoMirror()})
    with pytest.raises(ValueError, match=r"task\(s\) plain \(_NoMirror\) state no mirror rule"):
        model.set_test_time_augmentation("mirror", GRID)
    with pytest.raises(NotImplementedError, match="_NoMirror has no test-time mirror rule"):
        _NoMirror().merge_mirrored({}, {})
    assert MotionSegTask.shifts() and KeypointDetectionTask.shifts() and not _NoMirror.shifts()
    for mode, rule in (("shift", "shift"), ("mirror_shift", "mirror")):  # the first it lacks
        with pytest.raises(ValueError, match=rf"'{mode}': .* \(_NoMirror\) state no {rule} rule"):
            model.set_test_time_augmentation(mode, SQUARE)
    assert model.test_time_augmentation == "none"
    with pytest.raises(NotImplementedError, match="_NoMirror has no test-time shift rule"):
        _NoMirror().merge_shifted({}, {})


# ---------------------------------------------------------------------------- one-cell shift


def test_shift_cells_and_unshift_cells_by_hand() -> None:
    x = torch.arange(1.0, 13.0).reshape(1, 1, 3, 4)  # rows 1-4, 5-8, 9-12
    shifted = shift_cells(x)
    want = torch.tensor([[0.0, 0, 0, 0], [0, 1, 2, 3], [0, 5, 6, 7]])
    torch.testing.assert_close(shifted[0, 0], want)  # the scene one cell on; row/column 0 empty
    plain = -x  # the plain view's map, recognisable where it fills in
    back = unshift_cells(shifted, plain)
    want = torch.tensor([[1.0, 2, 3, -4], [5, 6, 7, -8], [-9, -10, -11, -12]])
    torch.testing.assert_close(back[0, 0], want)
    # a map that moved with the input comes back exactly (the unseen band from the plain view)
    y = torch.rand(2, 3, 5, 7)
    torch.testing.assert_close(unshift_cells(shift_cells(y), y), y)
    with pytest.raises(ValueError, match=r"motion/logits: the shifted view's map \(1, 1, 3, 4\)"):
        unshift_cells(shifted, torch.zeros(1, 1, 3, 5), "motion/logits")


def test_shifted_motion_is_the_mean_of_the_views_by_hand() -> None:
    model = _motion_model()
    bev = torch.rand(2, 3, 3, *SQUARE.shape)
    with torch.no_grad():
        plain = model({"bev": bev})["motion"]["logits"]
        moved = model({"bev": shift_cells(bev)})["motion"]["logits"]
        mirror = model({"bev": bev.flip(-1)})["motion"]["logits"].flip(-1)
        moved_mirror = model({"bev": shift_cells(bev).flip(-1)})["motion"]["logits"].flip(-1)
        model.set_test_time_augmentation("shift", SQUARE)
        shift = model({"bev": bev})["motion"]["logits"]
        model.set_test_time_augmentation("mirror_shift", SQUARE)
        four = model({"bev": bev})["motion"]["logits"]
    p = [v.softmax(1) for v in (plain, moved, mirror, moved_mirror)]
    # the network is not shift-invariant at the stride phase: the views differ
    assert not torch.allclose(p[0][..., :-1, :-1], p[1][..., 1:, 1:], atol=1e-3)
    both = p[0].clone()
    both[..., :-1, :-1] = (p[0][..., :-1, :-1] + p[1][..., 1:, 1:]) / 2  # the band: plain alone
    torch.testing.assert_close(shift.softmax(1), both)
    pairs = [(p[0] + p[2]) / 2, (p[1] + p[3]) / 2]
    all_four = pairs[0].clone()
    all_four[..., :-1, :-1] = (pairs[0][..., :-1, :-1] + pairs[1][..., 1:, 1:]) / 2
    torch.testing.assert_close(four.softmax(1), all_four)


def test_detection_boxes_survive_the_shift_round_trip() -> None:
    """A detection map that moved with the input comes back to the same boxes: every output is
    relative to its cell, so the shift rule is the plain view merge."""
    task = KeypointDetectionTask(KeypointHead(8, num_classes=3, hidden_channels=8), GRID)
    task.set_decode_options({"score_threshold": 0.5})
    boxes = [(5.13, 1.37, -0.9, 4.2, 1.8, 1.5, 0.3, 0), (9.07, -2.91, -1.1, 0.8, 0.6, 1.7, 3.0, 1)]
    maps = _maps(boxes, GRID)
    seen = {k: unshift_cells(shift_cells(v), v) for k, v in maps.items()}
    merged = task.merge_shifted(maps, seen)
    assert list(merged) == list(maps)
    found = task.as_lists(task.decode(merged))[0]
    want = torch.tensor([b[:7] for b in boxes])
    torch.testing.assert_close(found["boxes"][found["labels"].argsort()], want, atol=1e-4, rtol=0)


class _Coarse(_NoMirror):
    """A task whose map is at stride 2: a one-cell shift of the input is half a cell of it."""

    def forward(self, features: Mapping[str, Tensor] | None, batch: Mapping[str, Any]) -> dict:
        return {"logits": batch["bev"][:, 0, :1, ::2, ::2]}

    def merge_shifted(self, outputs: Mapping[str, Tensor], shifted: Mapping[str, Tensor]) -> dict:
        return dict(outputs)


def test_a_shift_refuses_maps_off_the_input_cells() -> None:
    model = MultiTaskModel({"coarse": _Coarse()}).eval()
    model.set_test_time_augmentation("shift", SQUARE)
    with pytest.raises(ValueError, match=r"coarse/logits is \(32, 32\) cells, not the input's"):
        model({"bev": torch.rand(1, 3, 3, *SQUARE.shape)})


def test_the_command_line_choices_are_the_models_modes() -> None:
    from bevmtl.cli.common import TTA_MODES

    assert TTA_MODES == TEST_TIME_AUGMENTATIONS
