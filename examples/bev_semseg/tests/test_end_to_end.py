"""The three-task model (detection + motion + bev_semseg on one backbone) through bevmtl's real
CLIs, as subprocesses: train, eval, export (ONNX parity), infer (checkpoint and export), viz,
bench; and the streaming predictor API in-process. Tiny synthetic data, 64 x 64 grid.

These are the specification of a plugin task that needs no change to bevmtl: a failure here
names the framework path that still reaches tasks by name instead of through ``Task``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from bev_semseg_testing import TINY_DATA, TINY_GRID, failure, run_cli

pytestmark = pytest.mark.slow

CLASSES = ["road", "sidewalk", "terrain", "building", "vegetation", "vehicle", "person"]
#: raw ids predictions may hold: each class's first raw id, 0 outside the grid
RAW_IDS = {40, 48, 72, 50, 70, 10, 30, 0}


def _scan_sizes(root: Path, seq: str) -> dict[str, int]:
    """``{frame name: points in its .bin}`` of a sequence."""
    folder = root / "sequences" / seq / "velodyne"
    return {p.stem: p.stat().st_size // 16 for p in sorted(folder.glob("*.bin"))}


def _check_label_files(folder: Path, sizes: dict[str, int]) -> dict[str, np.ndarray]:
    files = sorted(folder.glob("*.label"))
    assert [p.stem for p in files] == sorted(sizes), f"{folder}: {[p.name for p in files]}"
    out = {}
    for p in files:
        raw = np.fromfile(p, dtype=np.uint32)
        assert len(raw) == sizes[p.stem], p  # one word per point of the .bin
        assert set(np.unique(raw).tolist()) <= RAW_IDS, (p, np.unique(raw))
        out[p.stem] = raw
    return out


@pytest.fixture(scope="module")
def evaluated(trained_run: Path, tiny_root: Path, tmp_path_factory: pytest.TempPathFactory):
    work = tmp_path_factory.mktemp("bev_semseg_eval")
    ckpt = trained_run / "checkpoints" / "last.ckpt"
    proc = run_cli(
        "eval",
        [f"ckpt_path={ckpt}", f"data.root={tiny_root}", *TINY_DATA, "hydra.run.dir=ev"],
        work,
    )
    return proc, work / "ev"


@pytest.fixture(scope="module")
def exported(trained_run: Path, tiny_root: Path, tmp_path_factory: pytest.TempPathFactory):
    work = tmp_path_factory.mktemp("bev_semseg_export")
    ckpt = trained_run / "checkpoints" / "last.ckpt"
    args = [
        f"ckpt_path={ckpt}",
        f"data.root={tiny_root}",
        *TINY_DATA,
        "export=cpu",
        "options.parity_windows=2",
        "options.calibration_windows=2",
        "options.latency_repeat=2",
        "hydra.run.dir=ex",
    ]
    proc = run_cli("export", args, work)
    return proc, work / "ex"


# ---------------------------------------------------------------------------- train


def test_train_scores_bev_semseg(trained_run: Path) -> None:
    metrics = json.loads((trained_run / "metrics.json").read_text())
    miou = metrics["val/bev_semseg/miou"]
    assert 0.0 <= miou <= 1.0
    for name in CLASSES:
        assert f"val/bev_semseg/iou_{name}" in metrics
    assert math.isfinite(metrics["train/bev_semseg/loss_ce"])
    # the other two tasks trained in the same run, on the same backbone
    assert "val/motion/bev_iou" in metrics
    assert any(k.startswith("val/detection/") for k in metrics)


def test_checkpoint_stores_the_plugin_task(trained_run: Path) -> None:
    from bevmtl.checkpoint import load_model

    from bev_semseg.task import BEVSemSegTask

    model, cfg = load_model(trained_run / "checkpoints" / "last.ckpt")
    assert isinstance(model.tasks["bev_semseg"], BEVSemSegTask)
    assert cfg["model"]["tasks"]["bev_semseg"]["_target_"] == "bev_semseg.task.BEVSemSegTask"


# ---------------------------------------------------------------------------- eval


def test_eval_scores_and_writes_label_files(evaluated, tiny_root: Path) -> None:
    proc, out = evaluated
    assert proc.returncode == 0, failure(proc)
    metrics = json.loads((out / "metrics.json").read_text())
    assert 0.0 <= metrics["val/bev_semseg/miou"] <= 1.0
    assert "val/bev_semseg/acc" in metrics
    folder = out / "predictions" / "sequences" / "01" / "bev_semseg"
    _check_label_files(folder, _scan_sizes(tiny_root, "01"))
    # the other tasks keep their own files
    assert (out / "predictions" / "sequences" / "01" / "predictions").is_dir()


# ---------------------------------------------------------------------------- export


def test_export_has_bev_semseg_outputs_with_onnx_parity(exported) -> None:
    proc, out = exported
    assert proc.returncode == 0, failure(proc)
    manifest = json.loads((out / "manifest.json").read_text())
    names = {o["name"]: o for o in manifest["outputs"]}
    assert names["bev_semseg_logits"]["shape"] == [1, len(CLASSES), 64, 64]
    record = manifest["tasks"]["bev_semseg"]
    assert record["classes"] == CLASSES
    assert record["outputs"] == {"logits": "bev_semseg_logits"}
    parity = manifest["reports"]["parity"]["onnxruntime_fp32"]
    assert parity["max_abs_diff_bev_semseg_logits"] < 1e-4
    assert parity["agreement_bev_semseg"] >= 0.999
    # every exported variant is scored on bev_semseg too
    rows = json.loads((out / "evaluation.json").read_text())
    assert rows and all("bev_semseg/miou" in r["metrics"] for r in rows)


# ---------------------------------------------------------------------------- infer


def test_infer_from_checkpoint_writes_what_eval_writes(
    trained_run: Path, tiny_root: Path, evaluated, tmp_path: Path
) -> None:
    seq = tiny_root / "sequences" / "01"
    ckpt = trained_run / "checkpoints" / "last.ckpt"
    proc = run_cli(
        "infer", ["--ckpt", str(ckpt), "--sequence", str(seq), "--out", "preds"], tmp_path
    )
    assert proc.returncode == 0, failure(proc)
    assert "bev_semseg" in proc.stdout
    streamed = _check_label_files(
        tmp_path / "preds" / "sequences" / "01" / "bev_semseg", _scan_sizes(tiny_root, "01")
    )
    eval_proc, eval_out = evaluated
    assert eval_proc.returncode == 0, failure(eval_proc)
    batch = _check_label_files(
        eval_out / "predictions" / "sequences" / "01" / "bev_semseg", _scan_sizes(tiny_root, "01")
    )
    # one preprocessing and decoding path: streaming = evaluation, point for point
    for frame, raw in streamed.items():
        assert np.mean(raw == batch[frame]) >= 0.999, frame


def test_infer_from_export(exported, tiny_root: Path, tmp_path: Path) -> None:
    proc, out = exported
    assert proc.returncode == 0, failure(proc)
    seq = tiny_root / "sequences" / "01"
    proc = run_cli(
        "infer", ["--export", str(out), "--sequence", str(seq), "--out", "preds"], tmp_path
    )
    assert proc.returncode == 0, failure(proc)
    _check_label_files(
        tmp_path / "preds" / "sequences" / "01" / "bev_semseg", _scan_sizes(tiny_root, "01")
    )


def test_streaming_predictor_api(trained_run: Path, exported, tiny_root: Path) -> None:
    """``bevmtl.infer.StreamingPredictor`` from a checkpoint and from the export agree on the
    semantic classes of every cell and point."""
    from bevmtl.data.semantickitti import SemanticKITTISequence, read_scan
    from bevmtl.infer import StreamingPredictor

    proc, out = exported
    assert proc.returncode == 0, failure(proc)
    torch_pred = StreamingPredictor.from_checkpoint(trained_run / "checkpoints" / "last.ckpt")
    onnx_pred = StreamingPredictor.from_export(out, threads=1)
    seq = SemanticKITTISequence(tiny_root / "sequences" / "01")
    for i in range(len(seq)):
        points = read_scan(seq.scan_path(i))
        a = torch_pred.step(points, seq.poses[i])
        b = onnx_pred.step(points, seq.poses[i])
        for result in (a, b):
            decoded = result.decoded["bev_semseg"]
            assert decoded["classes"].shape == (64, 64)
            assert decoded["prob"].shape == (len(CLASSES), 64, 64)
            per_point = result.points["bev_semseg"]["classes"]
            assert per_point.shape == (len(points),)
            assert (per_point[result.cells < 0] == 255).all()
            assert set(np.unique(per_point).tolist()) <= {*range(len(CLASSES)), 255}
            assert result.raw["bev_semseg_logits"].shape == (len(CLASSES), 64, 64)
        agree = np.mean(a.decoded["bev_semseg"]["classes"] == b.decoded["bev_semseg"]["classes"])
        assert agree >= 0.999, (i, agree)


# ---------------------------------------------------------------------------- pictures


def test_viz_cli_runs(trained_run: Path, tiny_root: Path, tmp_path: Path) -> None:
    ckpt = trained_run / "checkpoints" / "last.ckpt"
    args = [f"ckpt_path={ckpt}", f"data.root={tiny_root}", *TINY_DATA, "hydra.run.dir=viz"]
    proc = run_cli("viz", args, tmp_path)
    assert proc.returncode == 0, failure(proc)
    assert list((tmp_path / "viz").glob("*.png"))


def test_viz_draws_the_plugin_task(
    trained_run: Path, tiny_root: Path, tmp_path: Path, compose_train, monkeypatch
) -> None:
    """``bevmtl-viz`` with a checkpoint reaches every task through ``Task.draw``, with samples
    that carry the task's requested fields."""
    from bevmtl.cli.viz import render

    from bev_semseg.task import BEVSemSegTask

    calls: list[tuple[bool, bool]] = []
    original = BEVSemSegTask.draw

    def spy(self, decoded, sample):
        calls.append((decoded is not None, "bev_semseg" in sample))
        return original(self, decoded, sample)

    monkeypatch.setattr(BEVSemSegTask, "draw", spy)
    ckpt = trained_run / "checkpoints" / "last.ckpt"
    cfg = compose_train(
        [f"ckpt_path={ckpt}", f"data.root={tiny_root}", *TINY_DATA, f"out_dir={tmp_path}"],
        name="viz",
    )
    written = render(cfg)
    assert written
    assert calls, "bevmtl-viz never called BEVSemSegTask.draw"
    assert any(with_pred and with_labels for with_pred, with_labels in calls), calls


def test_viz_shows_the_panels_forward_up(
    trained_run: Path, tiny_root: Path, tmp_path: Path, compose_train, monkeypatch
) -> None:
    """``Task.draw`` panels are forward up (``bevmtl.tasks.base.Panel``), like the frames: the
    task turns its grid-oriented class map (``bevmtl.viz.to_image``) and the figure shows the
    panel as drawn."""
    import bevmtl.cli.viz as viz_cli

    from bev_semseg.task import BEVSemSegTask

    drawn: list = []
    original = BEVSemSegTask.draw

    def spy(self, decoded, sample):
        drawing = original(self, decoded, sample)
        drawn.append(drawing)
        return drawing

    rendered: list = []
    real_render = viz_cli.render_panels

    def capture(panels, grid, path, *args, **kwargs):
        rendered.append(list(panels))
        return real_render(panels, grid, path, *args, **kwargs)

    monkeypatch.setattr(BEVSemSegTask, "draw", spy)
    monkeypatch.setattr(viz_cli, "render_panels", capture)
    ckpt = trained_run / "checkpoints" / "last.ckpt"
    cfg = compose_train(
        [f"ckpt_path={ckpt}", f"data.root={tiny_root}", *TINY_DATA, f"out_dir={tmp_path}"],
        name="viz",
    )
    viz_cli.render(cfg)
    assert drawn and rendered
    title, panel = drawn[0].panels[0]
    shown = [img for name, img in rendered[0] if name.endswith(title)]
    assert shown, [name for name, _ in rendered[0]]
    np.testing.assert_array_equal(shown[0], panel)  # shown as drawn (forward up)
    assert panel.shape[:2] == (64, 64)  # the orientation itself: test_task.py


def test_plugin_panels_render_with_bevmtl_viz(trained_run: Path, tiny_root: Path, tmp_path: Path):
    """What a plugin author can do today: render ``Task.draw`` panels with
    ``bevmtl.viz.render_panels`` (turned forward-up with ``to_image``)."""
    import torch
    from bevmtl.checkpoint import load_model
    from bevmtl.geometry import BEVGrid
    from bevmtl.tasks.base import one_sample
    from bevmtl.viz import render_panels, to_image

    from bev_semseg.fields import SemanticCells

    model, cfg = load_model(trained_run / "checkpoints" / "last.ckpt")
    task = model.tasks["bev_semseg"]
    grid = BEVGrid.from_dict(cfg["data"]["grid"])
    labels = np.full(grid.shape, 255, dtype=np.uint8)
    labels[:10] = 0
    sample = {"bev": torch.rand(3, 3, *grid.shape), "bev_semseg": torch.from_numpy(labels)}
    with torch.no_grad():
        decoded = one_sample(task.decode(model({"bev": sample["bev"][None]})["bev_semseg"]), 0)
    drawing = task.draw(decoded, sample)
    assert len(drawing.panels) == 3
    panels = [(title, to_image(image)) for title, image in drawing.panels]
    path = render_panels(panels, grid, tmp_path / "semseg.png", drawing.boxes)
    assert path.is_file() and path.stat().st_size > 1000
    assert isinstance(task.fields, SemanticCells)


# ---------------------------------------------------------------------------- bench


def test_bench_multitask_with_the_plugin_task(tmp_path: Path) -> None:
    args = ["multitask", "--repeat", "2", "task=[detection,motion,bev_semseg]", *TINY_GRID]
    proc = run_cli("bench", args, tmp_path)
    assert proc.returncode == 0, failure(proc)
    assert "bev_semseg" in proc.stdout
