"""Ensembles of trained models: the N-view merge rules by hand, ``ModelEnsemble``'s forward,
decoding, options and refusals, and checkpoint lists through ``load_model``, ``bevmtl-eval``,
``bevmtl-infer``, ``bevmtl-export`` and the main job's ``--seeds``."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from torch import Tensor

from bevmtl.checkpoint import CheckpointError, checkpoint_paths, load_model
from bevmtl.geometry import BEVGrid
from bevmtl.heads import KeypointHead, MotionSegHead
from bevmtl.models.ensemble import ModelEnsemble
from bevmtl.models.multitask import MultiTaskModel
from bevmtl.tasks.base import Task, mean_sigmoid_logits, mean_softmax_logits
from bevmtl.tasks.detection import KeypointDetectionTask
from bevmtl.tasks.motion import MotionSegTask

pytestmark = pytest.mark.usefixtures("one_torch_thread")

#: the motion network's stride 32 divides it; symmetric about y = 0 (for mirroring)
SQUARE = BEVGrid(x_range=(0.0, 12.8), y_range=(-6.4, 6.4), resolution=0.2)
THIRD = math.log(3.0)  # softmax of (0, ln 3): (1/4, 3/4); sigmoid(ln 3) = 3/4


def test_the_mean_of_three_views_by_hand() -> None:
    a = torch.tensor([[0.0, THIRD]])  # (1/4, 3/4)
    b = torch.tensor([[THIRD, 0.0]])  # (3/4, 1/4)
    c = torch.tensor([[0.0, 0.0]])  # (1/2, 1/2)
    torch.testing.assert_close(mean_softmax_logits(a, b, c).softmax(1), torch.tensor([[0.5, 0.5]]))
    # (1/4 + 1/4 + 1/2) / 3 = 1/3 static
    torch.testing.assert_close(
        mean_softmax_logits(a, a, c).softmax(1), torch.tensor([[1 / 3, 2 / 3]])
    )
    torch.testing.assert_close(mean_softmax_logits(a).softmax(1), a.softmax(1))  # one view
    # sure views that disagree stay finite: (1 + 0 + 0) / 3
    sure = mean_softmax_logits(*(torch.tensor([[0.0, s]]) for s in (300.0, -300.0, -300.0)))
    assert torch.isfinite(sure).all()
    torch.testing.assert_close(sure.softmax(1), torch.tensor([[2 / 3, 1 / 3]]))
    up, down, half = torch.tensor([THIRD]), torch.tensor([-THIRD]), torch.tensor([0.0])
    torch.testing.assert_close(mean_sigmoid_logits(up, down, half).sigmoid(), torch.tensor([0.5]))
    torch.testing.assert_close(mean_sigmoid_logits(up, up, half).sigmoid(), torch.tensor([2 / 3]))
    with pytest.raises(ValueError, match="no views"):
        mean_softmax_logits()


def _member(seed: int) -> MultiTaskModel:
    torch.manual_seed(seed)
    head = MotionSegHead(
        in_channels=3, num_frames=3, encoder_widths=(4, 4, 8), joint_widths=(8, 8, 8, 8)
    )
    return MultiTaskModel({"motion": MotionSegTask(head)}).eval()


def _probs(model: MultiTaskModel, bev: Tensor) -> Tensor:
    with torch.no_grad():
        return model({"bev": bev})["motion"]["logits"].softmax(1)


def test_an_ensemble_averages_its_members_probabilities_and_decodes_as_a_model() -> None:
    members = [_member(s) for s in (0, 1, 2)]
    ensemble = ModelEnsemble(members).eval()
    assert isinstance(ensemble, MultiTaskModel) and len(ensemble) == 3
    assert ensemble.tasks is members[0].tasks and ensemble.backbone is None
    assert all(k.startswith("members.") for k in ensemble.state_dict())
    bev = torch.rand(2, 3, 3, *SQUARE.shape)
    each = [_probs(m, bev) for m in members]
    assert not torch.allclose(each[0], each[1], atol=1e-3)  # three different networks
    mean = sum(each) / 3
    merged = _probs(ensemble, bev)
    torch.testing.assert_close(merged, mean)
    with torch.no_grad():
        raw = ensemble({"bev": bev})["motion"]
    decoded = ensemble.tasks["motion"].decode(raw)
    torch.testing.assert_close(decoded["prob"], mean[:, 1])
    # an ensemble of a model with itself is that model
    twice = ModelEnsemble([members[0], members[0]])
    torch.testing.assert_close(_probs(twice, bev), each[0])
    # mirrored: the mean of all six views (each member, each view)
    mirrored = [_probs(m, bev.flip(-1)).flip(-1) for m in members]
    ensemble.set_test_time_augmentation("mirror", SQUARE)
    torch.testing.assert_close(_probs(ensemble, bev), (sum(each) + sum(mirrored)) / 6)


def test_an_ensemble_sets_every_members_decode_options() -> None:
    members = [_member(0), _member(1)]
    ensemble = ModelEnsemble(members)
    ensemble.set_decode_options({"motion": {"threshold": 0.7, "static_without_past": False}})
    for member in members:
        options = member.tasks["motion"].decode_options()
        assert options["threshold"] == 0.7 and options["static_without_past"] is False
    # static_without_past acts in every member's forward: a window without a past is static
    ensemble.set_decode_options({"motion": {"static_without_past": True}})
    still = torch.rand(1, 1, 3, *SQUARE.shape).expand(1, 3, 3, *SQUARE.shape).contiguous()
    assert (_probs(ensemble, still)[:, 1] < 1e-6).all()


class _NoViews(MotionSegTask):
    merge_views = Task.merge_views  # type: ignore[assignment]


def test_what_an_ensemble_refuses() -> None:
    with pytest.raises(ValueError, match="at least two models, got 1"):
        ModelEnsemble([_member(0)])
    with pytest.raises(ValueError, match="member 1 is a Linear"):
        ModelEnsemble([_member(0), torch.nn.Linear(1, 1)])  # type: ignore[list-item]
    with pytest.raises(ValueError, match="member 0 is a ModelEnsemble"):
        ModelEnsemble([ModelEnsemble([_member(0), _member(1)]), _member(2)])
    detector = MultiTaskModel(
        {"motion": KeypointDetectionTask(KeypointHead(3, num_classes=3, hidden_channels=4), SQUARE)}
    )
    with pytest.raises(ValueError, match="same tasks"):
        ModelEnsemble([_member(0), detector])
    head = MotionSegHead(in_channels=3, num_frames=3, encoder_widths=(4, 4, 8))
    plain = MultiTaskModel({"motion": _NoViews(head)})
    assert not _NoViews.ensembles() and MotionSegTask.ensembles()
    with pytest.raises(ValueError, match=r"motion \(_NoViews\) state no rule.*merge_views"):
        ModelEnsemble([plain, plain])
    with pytest.raises(NotImplementedError, match="_NoViews has no rule"):
        _NoViews(head).merge_views([{}, {}])


def test_detection_views_weight_each_regression_by_its_centre_probability() -> None:
    """Two views of one cell: centre probability 3/4 with offset 0.2, and 1/4 with 0.6."""

    def view(centre: float, value: float, yaw_logit: float) -> dict[str, Tensor]:
        return {
            "heatmap": torch.full((1, 1, 1, 1), centre),
            "offset": torch.full((1, 2, 1, 1), value),
            "z": torch.full((1, 1, 1, 1), value),
            "size": torch.full((1, 3, 1, 1), value),
            "yaw_bin": torch.tensor([yaw_logit, 0.0]).reshape(1, 2, 1, 1),
            "yaw_res": torch.full((1, 2, 1, 1), value),
        }

    task = KeypointDetectionTask(KeypointHead(3, num_classes=3, hidden_channels=4), SQUARE)
    a, b = view(THIRD, 0.2, THIRD), view(-THIRD, 0.6, 0.0)
    merged = task.merge_views([a, b])
    assert list(merged) == list(a)  # the first view's key order (an export binds it)
    torch.testing.assert_close(merged["heatmap"].sigmoid(), torch.full((1, 1, 1, 1), 0.5))
    weighted = (0.75 * 0.2 + 0.25 * 0.6) / (0.75 + 0.25)  # 0.3
    for key in ("offset", "z", "size"):
        torch.testing.assert_close(merged[key], torch.full_like(a[key], weighted))
    # yaw bin probabilities: a (3/4, 1/4), b (1/2, 1/2), averaged (5/8, 3/8)
    torch.testing.assert_close(merged["yaw_bin"].softmax(1).flatten(), torch.tensor([0.625, 0.375]))
    # residuals: weights centre x bin, bin 0: 3/4 * 3/4 and 1/4 * 1/2
    res0 = (0.5625 * 0.2 + 0.125 * 0.6) / (0.5625 + 0.125)
    res1 = (0.1875 * 0.2 + 0.125 * 0.6) / (0.1875 + 0.125)
    torch.testing.assert_close(merged["yaw_res"].flatten(), torch.tensor([res0, res1]))
    # a third view that sees nothing adds nothing to the regressions
    blind = view(-40.0, 5.0, 0.0)
    torch.testing.assert_close(task.merge_views([a, blind])["offset"], a["offset"])


# ----------------------------------------------------------------------------- checkpoints


def test_load_model_builds_an_ensemble_of_checkpoints_that_agree(
    tiny_ckpt: Path, perturbed_checkpoint: Any, tmp_path: Path
) -> None:
    other = perturbed_checkpoint(tiny_ckpt, tmp_path / "other.ckpt")
    stored = torch.load(other, map_location="cpu", weights_only=True)
    stored["hyper_parameters"]["config"]["model"]["tasks"]["motion"]["threshold"] = 0.7
    torch.save(stored, other)  # its own operating point, which the ensemble does not take
    first, _ = load_model(tiny_ckpt)
    second, _ = load_model(other)
    ensemble, config = load_model([tiny_ckpt, other])
    assert isinstance(ensemble, ModelEnsemble) and not ensemble.training
    assert config["ensemble"] == [str(tiny_ckpt), str(other)]
    h, w = BEVGrid.from_dict(config["data"]["grid"]).shape
    bev = torch.rand(1, 3, len(config["data"]["channels"]), h, w)
    one, two = _probs(first, bev), _probs(second, bev)
    assert not torch.allclose(one, two, atol=1e-3)
    torch.testing.assert_close(_probs(ensemble, bev), (one + two) / 2)
    # the first checkpoint's decode options hold for every member
    first_options = first.tasks["motion"].decode_options()
    assert second.tasks["motion"].threshold == 0.7 != first_options["threshold"]
    for member in ensemble.members:
        assert member.tasks["motion"].decode_options() == first_options

    moved = perturbed_checkpoint(tiny_ckpt, tmp_path / "moved.ckpt", 2, num_frames=2)
    with pytest.raises(CheckpointError, match=r"moved.ckpt: trained with data.num_frames=2"):
        load_model([tiny_ckpt, other, moved])


def _detector(classes: tuple[str, ...], yaw_bins: int = 8) -> MultiTaskModel:
    from bevmtl.models.backbone import BEVDetNetBackbone

    torch.manual_seed(0)
    backbone = BEVDetNetBackbone(in_channels=3, widths=(4, 4, 8, 8, 8), stem_channels=4)
    head = KeypointHead(
        backbone.out_channels["out"], len(classes), hidden_channels=4, num_yaw_bins=yaw_bins
    )
    task = KeypointDetectionTask(head, SQUARE, classes=classes)
    return MultiTaskModel({"detection": task}, backbone=backbone).eval()


def test_members_that_do_not_fit_the_first_are_named() -> None:
    """Another class order, or a head with other outputs: one line naming that file."""
    from bevmtl.checkpoint import _check_members

    config = {"data": {"grid": SQUARE.to_dict(), "channels": ["a", "b", "c"], "num_frames": 3}}
    cars = ("car", "pedestrian", "cyclist")
    paths = ["a.ckpt", "b.ckpt"]
    _check_members(paths, [(_detector(cars), config), (_detector(cars), config)])
    swapped = ("pedestrian", "car", "cyclist")
    with pytest.raises(CheckpointError, match=r"^ckpt_path=b.ckpt: task 'detection' is a Keyp"):
        _check_members(paths, [(_detector(cars), config), (_detector(swapped), config)])
    with pytest.raises(CheckpointError, match=r"b.ckpt: task 'detection' outputs .*same outputs"):
        _check_members(paths, [(_detector(cars), config), (_detector(cars, 12), config)])
    with pytest.raises(
        CheckpointError, match=r"b.ckpt: task 'detection' is a Keypoi.*a.ckpt absent"
    ):
        _check_members(paths, [(_member(0), config), (_detector(cars), config)])


def test_checkpoint_paths_of_one_path_or_a_list() -> None:
    from omegaconf import OmegaConf

    assert checkpoint_paths("a.ckpt") == ["a.ckpt"]
    assert checkpoint_paths(Path("a.ckpt")) == ["a.ckpt"]
    assert checkpoint_paths(OmegaConf.create(["a.ckpt", "b.ckpt"])) == ["a.ckpt", "b.ckpt"]
    for bad in ([], [1], 3):
        with pytest.raises(CheckpointError, match="expected a checkpoint path"):
            checkpoint_paths(bad)


def test_eval_infer_and_export_take_a_list_of_checkpoints(
    compose_cfg: Any,
    export_cfg: Any,
    tiny_root: Path,
    tiny_ckpt: Path,
    tiny_overrides: list[str],
    tiny_datamodule: Any,
    perturbed_checkpoint: Any,
    tmp_path: Path,
) -> None:
    from bevmtl.cli.eval import evaluate
    from bevmtl.cli.infer import main as infer
    from bevmtl.data.labels import RAW_MOVING, RAW_STATIC
    from bevmtl.data.semantickitti import SemanticKITTISequence, read_label

    other = perturbed_checkpoint(tiny_ckpt, tmp_path / "other.ckpt")
    pair = f"ckpt_path=[{tiny_ckpt},{other}]"
    ensemble, _ = load_model([tiny_ckpt, other])
    task = ensemble.tasks["motion"]
    ds = tiny_datamodule(tiny_root).dataset("val")
    flags = []
    for i in range(len(ds)):
        sample = ds[i]
        with torch.no_grad():
            moving = task.decode(ensemble({"bev": sample["bev"][None]})["motion"])["moving"][0]
        points = task.point_outputs({"moving": moving}, sample["point_cells"], sample["point_z"])
        flags.append(points["moving"].numpy())
    assert any(f.any() for f in flags), "the ensemble must call some points moving"

    seq_dir = tiny_root / "sequences" / "01"
    args = ["--ckpt", str(tiny_ckpt), str(other), "--sequence", str(seq_dir)]
    assert infer([*args, "--out", str(tmp_path / "infer")]) == 0
    seq = SemanticKITTISequence(seq_dir)
    written = tmp_path / "infer" / "sequences" / "01"
    for i, ref in enumerate(flags):
        sem, _ = read_label(written / "predictions" / f"{seq.frame_ids[i]:06d}.label")
        np.testing.assert_array_equal(sem, np.where(ref, RAW_MOVING, RAW_STATIC))
    summary = json.loads((written / "infer_summary.json").read_text())
    assert str(other) in summary["model"]

    cfg = compose_cfg(
        "eval",
        [f"data.root={tiny_root}", *tiny_overrides[:6], pair, "split=val"],
        tmp_path / "eval",
    )
    metrics = evaluate(cfg)
    for i, ref in enumerate(flags):  # the predictions bevmtl-eval writes are the ensemble's
        path = tmp_path / "eval" / "predictions" / "sequences" / "01" / "predictions"
        sem, _ = read_label(path / f"{seq.frame_ids[i]:06d}.label")
        np.testing.assert_array_equal(sem, np.where(ref, RAW_MOVING, RAW_STATIC))
    assert 0.0 <= metrics["val/motion/bev_iou"] <= 1.0
    # a swept forward option reaches every member: its row is that option's own evaluation
    swept = compose_cfg(
        "eval",
        [
            f"data.root={tiny_root}",
            *tiny_overrides[:6],
            pair,
            "split=val",
            "write_predictions=false",
            "+sweep.motion.static_without_past=[false]",
        ],
        tmp_path / "swept",
    )
    evaluate(swept)
    (row,) = json.loads((tmp_path / "swept" / "sweep.json").read_text())
    alone = compose_cfg(
        "eval",
        [
            f"data.root={tiny_root}",
            *tiny_overrides[:6],
            pair,
            "split=val",
            "write_predictions=false",
            "+decode.motion.static_without_past=false",
        ],
        tmp_path / "alone",
    )
    separate = evaluate(alone)
    for name, value in row["metrics"].items():
        assert value == pytest.approx(separate[f"val/motion/{name}"]), name
    assert row["metrics"]["bev_iou"] != pytest.approx(metrics["val/motion/bev_iou"])

    # the export's graph holds both members: its logits are the ensemble's
    pytest.importorskip("onnxruntime")
    from bevmtl.cli.export import run_export
    from bevmtl.export import open_backend

    out = tmp_path / "export"
    run_export(
        export_cfg(tiny_root, f"[{tiny_ckpt},{other}]", out, "export=cpu", "options.evaluate=false")
    )
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["checkpoint"] == [str(tiny_ckpt), str(other)]
    assert len(manifest["checkpoint_sha256"]) == 2
    backend = open_backend(out, "onnxruntime", "fp32", threads=1)
    sample = ds[len(ds) - 1]
    got = backend.run(sample["bev"].numpy())["motion_logits"]
    with torch.no_grad():
        want = ensemble({"bev": sample["bev"][None]})["motion"]["logits"]
    np.testing.assert_allclose(
        torch.from_numpy(got).softmax(1).numpy(), want.softmax(1).numpy(), atol=1e-4
    )


def test_main_job_seeds_are_two_or_more_distinct_integers() -> None:
    from bevmtl.cli.main import _seeds

    assert _seeds(None) is None
    assert _seeds("0,1,2") == [0, 1, 2]
    for bad in ("0", "0,0", "a,b"):
        with pytest.raises(argparse.ArgumentTypeError):
            _seeds(bad)
