"""Every tool works for every set of tasks: detection alone, motion alone and both on one
backbone are trained, evaluated, exported, drawn and streamed through the same commands, with
no task named in the framework (the Task contract, tasks/base.py)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hydra import compose, initialize_config_module
from hydra.core.global_hydra import GlobalHydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, open_dict

#: a 64 x 64 grid, tiny widths, one short epoch
TINY = [
    "data.splits={train:['00'],val:['01'],test:['01']}",
    "data.grid.x_range=[0.0,12.8]",
    "data.grid.y_range=[-6.4,6.4]",
    "data.grid.resolution=0.2",
    "data.min_moving_points=0",
    "data.batch_size=2",
    "data.cache=false",
    "trainer.max_epochs=1",
    "trainer.limit_train_batches=2",
    "trainer.limit_val_batches=2",
    "trainer.limit_test_batches=1",
    "trainer.enable_progress_bar=false",
    "test_after_fit=false",
    "logger=none",
    "callbacks.bev_images=null",
]
BACKBONE = [
    "backbone=bevdetnet",
    "backbone.widths=[8,8,16,16,16]",
    "backbone.stem_channels=8",
    "tasks.detection.head.hidden_channels=8",
]
MOTION = ["tasks.motion.head.encoder_widths=[8,8,16]", "tasks.motion.head.joint_widths=[8,8,8,8]"]

#: name -> (tasks, overrides, the metric the checkpoint callback watches)
MODELS: dict[str, tuple[list[str], list[str], str]] = {
    "detection": (["detection"], ["task=[detection]", *BACKBONE], "val/detection/map"),
    "motion": (["motion"], ["task=[motion]", *MOTION], "val/motion/bev_iou"),
    "multitask": (
        ["detection", "motion"],
        ["task=[detection,motion]", *BACKBONE, "tasks.motion.head.joint_widths=[8,8,8,8]"],
        "val/motion/bev_iou",
    ),
}


def _compose(name: str, overrides: list[str], out: Path) -> DictConfig:
    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="bevmtl.conf", version_base="1.3"):
        cfg = compose(name, overrides=overrides, return_hydra_config=True)
    HydraConfig.instance().set_config(cfg)
    with open_dict(cfg):
        cfg.paths.output_dir = str(out)
    return cfg


@pytest.fixture(scope="module", params=list(MODELS))
def trained(
    request: pytest.FixtureRequest, tiny_root: Path, tmp_path_factory: pytest.TempPathFactory
) -> dict[str, Any]:
    """One tiny training per task set: its checkpoint and folders."""
    from bevmtl.cli.train import train

    name = request.param
    tasks, overrides, metric = MODELS[name]
    out = tmp_path_factory.mktemp(f"matrix_{name}")
    cfg = _compose(
        "train",
        [f"data.root={tiny_root}", *TINY, *overrides, f"optimized_metric={metric}"],
        out / "train",
    )
    metrics = train(cfg)
    ckpt = out / "train" / "checkpoints" / "last.ckpt"
    assert ckpt.is_file()
    return {"name": name, "tasks": tasks, "ckpt": ckpt, "out": out, "metrics": metrics}


@pytest.mark.slow
def test_train_logs_every_task(trained: dict[str, Any]) -> None:
    for task in trained["tasks"]:
        keys = [k for k in trained["metrics"] if k.startswith(f"val/{task}/")]
        assert keys, f"no validation metric of {task}: {sorted(trained['metrics'])}"


@pytest.mark.slow
def test_eval_scores_and_writes_every_task(trained: dict[str, Any], tiny_root: Path) -> None:
    from bevmtl.cli.eval import evaluate

    out = trained["out"] / "eval"
    # only root and split are chosen: grid, channels and T come from the checkpoint
    cfg = _compose(
        "eval",
        [
            f"data.root={tiny_root}",
            "data.splits={train:['00'],val:['01'],test:['01']}",
            f"ckpt_path={trained['ckpt']}",
            "split=val",
        ],
        out,
    )
    metrics = evaluate(cfg)
    for task in trained["tasks"]:
        assert any(k.startswith(f"val/{task}/") for k in metrics), (task, sorted(metrics))
    written = json.loads((out / "metrics.json").read_text())
    assert written == pytest.approx(metrics, nan_ok=True)  # AP of an absent class is NaN
    seq = out / "predictions" / "sequences" / "01"
    if "motion" in trained["tasks"]:
        labels = sorted((seq / "predictions").glob("*.label"))
        assert len(labels) == 6  # every window of sequence 01
    if "detection" in trained["tasks"]:
        dets = sorted((seq / "detections").glob("*.txt"))
        assert len(dets) == 6
        for line in dets[0].read_text().splitlines():
            fields = line.split()
            assert fields[0] in ("car", "pedestrian", "cyclist") and len(fields) == 9


@pytest.mark.slow
def test_export_stream_and_draw_every_task(
    trained: dict[str, Any], tiny_root: Path, tmp_path: Path
) -> None:
    from bevmtl.cli.export import run_export
    from bevmtl.cli.infer import main as infer_main
    from bevmtl.cli.viz import render
    from bevmtl.data.semantickitti import SemanticKITTISequence
    from bevmtl.infer import StreamingPredictor

    data = [f"data.root={tiny_root}", "data.splits={train:['00'],val:['01'],test:['01']}"]
    export_dir = tmp_path / "export"
    cfg = _compose(
        "export",
        [
            *data,
            f"ckpt_path={trained['ckpt']}",
            "export=cpu",
            f"out_dir={export_dir}",
            "options.calibration_windows=2",
            "options.parity_windows=2",
            "options.eval_windows=2",
            "options.latency_repeat=1",
        ],
        tmp_path / "export_run",
    )
    result = run_export(cfg)
    manifest = json.loads((export_dir / "manifest.json").read_text())
    outputs = {o["name"] for o in manifest["outputs"]}
    for task in trained["tasks"]:
        assert any(n.startswith(f"{task}_") for n in outputs), (task, outputs)
    assert result.table

    # streaming: the checkpoint on PyTorch and the export on onnxruntime agree
    seq = SemanticKITTISequence(tiny_root / "sequences" / "01")
    torch_pred = StreamingPredictor.from_checkpoint(trained["ckpt"], threads=1)
    ort_pred = StreamingPredictor.from_export(export_dir, precision="fp32", threads=1)
    assert set(torch_pred.tasks) == set(ort_pred.tasks) == set(trained["tasks"])
    for i in range(3):
        a = torch_pred.step(seq.scan(i), seq.poses[i])
        b = ort_pred.step(seq.scan(i), seq.poses[i])
        for name in a.raw:
            np.testing.assert_allclose(a.raw[name], b.raw[name], atol=1e-3)
        for task in trained["tasks"]:
            for key, value in a.points[task].items():
                assert len(value) == len(seq.scan(i)), (task, key)
                assert (value == b.points[task][key]).mean() >= 0.99
    assert (
        infer_main(
            [
                "--export",
                str(export_dir),
                "--sequence",
                str(seq.path),
                "--out",
                str(tmp_path / "stream"),
                "--limit",
                "2",
            ]
        )
        == 0
    )
    summary = json.loads(
        (tmp_path / "stream" / "sequences" / "01" / "infer_summary.json").read_text()
    )
    assert summary["completed"] is True and summary["scans_done"] == 2

    # pictures with the checkpoint's predictions
    viz = _compose(
        "viz",
        [*data, f"ckpt_path={trained['ckpt']}", "windows=[1]", f"out_dir={tmp_path / 'viz'}"],
        tmp_path / "viz",
    )
    written = render(viz)
    assert any(p.name.startswith("fig1_01_") for p in written)


@pytest.mark.slow
def test_mirrored_test_time_augmentation_for_every_task(
    trained: dict[str, Any], tiny_root: Path, tmp_path: Path
) -> None:
    """``tta=mirror`` through evaluation, ``tta=mirror_shift`` through export and streaming:
    the graph holds the four views, the PyTorch predictor and the export agree, and the answer
    to a mirror image is the mirror image of the answer (each task's values mapped back as its
    ``merge_mirrored`` says)."""
    import torch

    from bevmtl.checkpoint import grid_from_config, load_model
    from bevmtl.cli.eval import evaluate
    from bevmtl.cli.export import run_export
    from bevmtl.cli.infer import main as infer_main
    from bevmtl.data.semantickitti import SemanticKITTISequence
    from bevmtl.errors import ConfigError
    from bevmtl.infer import StreamingPredictor

    data = [f"data.root={tiny_root}", "data.splits={train:['00'],val:['01'],test:['01']}"]
    ckpt = f"ckpt_path={trained['ckpt']}"
    metrics = evaluate(_compose("eval", [*data, ckpt, "split=val", "tta=mirror"], tmp_path / "e"))
    for task in trained["tasks"]:
        assert any(k.startswith(f"val/{task}/") for k in metrics), (task, sorted(metrics))
    with pytest.raises(ConfigError, match=r"^tta: test-time augmentation 'flip'"):
        evaluate(_compose("eval", [*data, ckpt, "split=val", "tta=flip"], tmp_path / "bad"))

    model, cfg = load_model(trained["ckpt"])
    model.set_test_time_augmentation("mirror", grid_from_config(cfg, "ckpt"))
    bev = torch.rand(1, 3, 3, 64, 64)
    with torch.no_grad():
        out, of_mirror = model({"bev": bev}), model({"bev": bev.flip(-1)})
    for task, maps in out.items():
        back = {k: v.flip(-1) for k, v in of_mirror[task].items()}
        if task == "detection":  # lateral offset and heading change sign in the mirror
            back["offset"] = torch.cat([back["offset"][:, :1], 1 - back["offset"][:, 1:]], 1)
            back["yaw_bin"], back["yaw_res"] = back["yaw_bin"].flip(1), -back["yaw_res"].flip(1)
        for key, value in maps.items():
            if key in ("logits", "yaw_bin"):  # logits up to a constant per cell
                value, back[key] = value.log_softmax(1), back[key].log_softmax(1)
            torch.testing.assert_close(back[key], value, atol=1e-4, rtol=1e-4, msg=key)

    export_dir = tmp_path / "export"
    run_export(
        _compose(
            "export",
            [
                *data,
                ckpt,
                "export=cpu",
                "export.precisions=[fp32]",
                f"out_dir={export_dir}",
                "tta=mirror_shift",
                "options.calibration_windows=2",
                "options.parity_windows=2",
                "options.eval_windows=2",
                "options.latency_repeat=1",
            ],
            tmp_path / "export_run",
        )
    )
    manifest = json.loads((export_dir / "manifest.json").read_text())
    assert manifest["test_time_augmentation"] == "mirror_shift"
    seq = SemanticKITTISequence(tiny_root / "sequences" / "01")
    mirrored = StreamingPredictor.from_checkpoint(trained["ckpt"], threads=1, tta="mirror_shift")
    plain = StreamingPredictor.from_checkpoint(trained["ckpt"], threads=1)
    ort = StreamingPredictor.from_export(export_dir, precision="fp32", threads=1)
    for i in range(2):
        a, b = mirrored.step(seq.scan(i), seq.poses[i]), ort.step(seq.scan(i), seq.poses[i])
        c = plain.step(seq.scan(i), seq.poses[i])
        for name in a.raw:
            np.testing.assert_allclose(a.raw[name], b.raw[name], atol=1e-3)
        assert any(not np.allclose(a.raw[n], c.raw[n], atol=1e-3) for n in a.raw)
    with pytest.raises(SystemExit) as exit_info:
        infer_main(["--export", str(export_dir), "--sequence", str(seq.path), "--tta", "mirror"])
    assert exit_info.value.code == 2


@pytest.mark.slow
def test_an_ensemble_of_every_task(
    trained: dict[str, Any], perturbed_checkpoint: Any, tmp_path: Path
) -> None:
    """Two checkpoints of every task set run as one model (``load_model`` of a list): each
    task's class probabilities are the mean of the two models', every task decodes the merged
    outputs, and an ensemble of a checkpoint with itself answers as that checkpoint."""
    import torch

    from bevmtl.checkpoint import load_model

    other = perturbed_checkpoint(trained["ckpt"], tmp_path / "other.ckpt")
    alone, _ = load_model(trained["ckpt"])
    second, _ = load_model(other)
    pair, _ = load_model([trained["ckpt"], other])
    same, _ = load_model([trained["ckpt"], trained["ckpt"]])
    bev = torch.rand(1, 3, 3, 64, 64)
    with torch.no_grad():
        a, b = alone({"bev": bev}), second({"bev": bev})
        merged, twice = pair({"bev": bev}), same({"bev": bev})
    for task in trained["tasks"]:
        for key, value in a[task].items():
            own, doubled = value, twice[task][key]
            if key in ("logits", "yaw_bin"):  # class logits: up to a constant per cell
                own, doubled = own.log_softmax(1), doubled.log_softmax(1)
            torch.testing.assert_close(doubled, own, atol=1e-5, rtol=1e-5, msg=key)
            if key in ("logits", "yaw_bin"):  # class probabilities: the mean of both
                mean = (value.softmax(1) + b[task][key].softmax(1)) / 2
                torch.testing.assert_close(merged[task][key].softmax(1), mean, msg=key)
            if key == "heatmap":
                mean = (value.sigmoid() + b[task][key].sigmoid()) / 2
                torch.testing.assert_close(merged[task][key].sigmoid(), mean, msg=key)
        if task == "detection":  # regressions: each model's weighted by its centre probability
            wa = a[task]["heatmap"].sigmoid().amax(1, keepdim=True)
            wb = b[task]["heatmap"].sigmoid().amax(1, keepdim=True)
            for key in ("offset", "z", "size"):
                mean = (wa * a[task][key] + wb * b[task][key]) / (wa + wb)
                torch.testing.assert_close(merged[task][key], mean, msg=key)
        decoded = pair.tasks[task].decode(merged[task])  # the first model's task decodes them
        assert decoded and all(torch.isfinite(v.float()).all() for v in decoded.values())
