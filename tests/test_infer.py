"""Streaming inference: the segmenter reproduces batch evaluation scan by scan, and
``bevmtl-infer`` writes the official ``.label`` files ``bevmtl-eval`` would."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from bevmtl.data.labels import RAW_MOVING, RAW_STATIC
from bevmtl.data.semantickitti import SemanticKITTISequence, read_label, read_scan

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def ckpt(tiny_ckpt: Path) -> Path:
    """The tiny model trained on ``tiny_root`` (conftest's ``tiny_ckpt``)."""
    return tiny_ckpt


@pytest.fixture(scope="module")
def export_dir(
    tiny_root: Path, ckpt: Path, export_cfg: Any, tmp_path_factory: pytest.TempPathFactory
) -> Path:
    from bevmtl.cli.export import run_export

    out = tmp_path_factory.mktemp("export")
    run_export(export_cfg(tiny_root, ckpt, out, "export=cpu", "options.evaluate=false"))
    return out


def _batch_predictions(datamodule: Any, ckpt: Path) -> list[dict[str, Any]]:
    """Per validation window (sequence 01, in order): logits, the decoded BEV mask, the mask
    and per-point flags as batch evaluation computes them (data pipeline + model + task
    decoding, refined by the window's points)."""
    from bevmtl.checkpoint import load_model

    model, _ = load_model(ckpt)
    task = model.tasks["motion"]
    ds = datamodule.dataset("val")
    out = []
    for i in range(len(ds)):
        sample = ds[i]
        with torch.no_grad():
            raw = model({"bev": sample["bev"][None]})["motion"]
        moving = task.decode(raw)["moving"][0]
        cells, z = sample["point_cells"], sample["point_z"]
        refined = task.refine({"moving": moving}, cells, z)
        flags = task.point_outputs(refined, cells, z)["moving"].numpy()
        out.append(
            {
                "logits": raw["logits"][0].numpy(),
                "decoded": moving.numpy(),
                "mask": refined["moving"].numpy(),
                "flags": flags,
                "cells": sample["point_cells"].numpy(),
            }
        )
    return out


def test_streaming_matches_batch_evaluation(
    tiny_root: Path, ckpt: Path, export_dir: Path, tiny_datamodule: Any
) -> None:
    from bevmtl.infer import StreamingSegmenter

    seq = SemanticKITTISequence(tiny_root / "sequences" / "01")
    batch = _batch_predictions(tiny_datamodule(tiny_root), ckpt)
    assert len(batch) == len(seq)
    assert any(b["mask"].any() for b in batch), "the model must predict some moving cells"
    for seg in (
        StreamingSegmenter.from_checkpoint(ckpt, threads=1),
        StreamingSegmenter.from_export(export_dir, precision="fp32", threads=1),
    ):
        for i, ref in enumerate(batch):
            result = seg.step(seq.scan(i), seq.poses[i])
            assert result.padded == tuple(k > i for k in range(3))
            assert seg.history == min(i + 1, 2)
            np.testing.assert_allclose(result.raw["motion_logits"], ref["logits"], atol=1e-4)
            np.testing.assert_array_equal(result.decoded["motion"]["moving"], ref["mask"])
            np.testing.assert_array_equal(result.points["motion"]["moving"], ref["flags"])
        seg.reset()
        assert seg.history == 0
        assert seg.step(seq.scan(3), seq.poses[3]).padded == (False, True, True)


def test_the_ground_rule_streams_as_the_batch_pipeline_back_projects(
    tiny_root: Path, ckpt: Path, tiny_datamodule: Any
) -> None:
    """With ``ground_clearance`` the stream's point labels are ``points_from_cells`` of the
    batch pipeline's mask, cells and heights (each the scan's own z); the rule only removes."""
    from bevmtl.infer import StreamingSegmenter
    from bevmtl.tasks.motion import points_from_cells

    seq = SemanticKITTISequence(tiny_root / "sequences" / "01")
    dataset = tiny_datamodule(tiny_root).dataset("val")
    batch = _batch_predictions(tiny_datamodule(tiny_root), ckpt)
    seg = StreamingSegmenter.from_checkpoint(ckpt, threads=1)
    seg.tasks["motion"].set_decode_options({"ground_clearance": 0.1, "ground_window": 3})
    removed = 0
    for i, ref in enumerate(batch):
        sample = dataset[i]
        np.testing.assert_array_equal(sample["point_z"].numpy(), seq.scan(i)[:, 2])
        mask, cells = torch.from_numpy(ref["decoded"]), sample["point_cells"]
        want = points_from_cells(mask, cells, sample["point_z"], 0.1, 3).numpy()
        got = seg.step(seq.scan(i), seq.poses[i]).points["motion"]["moving"]
        np.testing.assert_array_equal(got, want)
        every = points_from_cells(mask, cells).numpy()  # each point its cell's decision
        assert not (want & ~every).any()
        removed += int(np.count_nonzero(every & ~want))
    assert removed > 0  # the rule acted on some moving cell's low points


def test_int8_stream_agrees_and_non_finite_points_are_static(export_dir: Path) -> None:
    from bevmtl.infer import StreamingSegmenter

    rng = np.random.default_rng(0)
    seg32 = StreamingSegmenter.from_export(export_dir, precision="fp32")
    seg8 = StreamingSegmenter.from_export(export_dir, precision="int8_cpu")
    for k in range(3):
        pts = np.column_stack(
            [rng.uniform(0, 12.8, 500), rng.uniform(-6.4, 6.4, 500), rng.uniform(-2, 1, 500)]
        )
        pts = np.column_stack([pts, rng.uniform(0, 1, 500)]).astype(np.float32)
        pts[:5] = np.nan
        pts[5:10, 0] = 100.0  # outside the grid
        pose = np.eye(4)
        pose[0, 3] = 0.5 * k
        a, b = seg32.step(pts, pose), seg8.step(pts, pose)
        pa, pb = a.points["motion"]["moving"], b.points["motion"]["moving"]
        assert pa.shape == (500,) and not pa[:10].any() and not pb[:10].any()
        assert (a.cells[:10] == -1).all() and (a.cells[10:] >= 0).all()
        ma, mb = a.decoded["motion"]["moving"], b.decoded["motion"]["moving"]
        assert ma.shape == (64, 64) and (ma == mb).mean() >= 0.97


def test_segmenter_rejects_mismatched_backends_and_scans(export_dir: Path) -> None:
    from bevmtl.data.bev import BEVEncoder
    from bevmtl.export import open_backend
    from bevmtl.infer import StreamingSegmenter

    backend = open_backend(export_dir, "onnxruntime", "fp32")
    with pytest.raises(ValueError, match=r"takes windows \(3, 3, 64, 64\)"):
        model = StreamingSegmenter.from_export(export_dir).model
        StreamingSegmenter(backend, BEVEncoder(), 3, model)  # the default 480 x 320 grid
    seg = StreamingSegmenter.from_export(export_dir)
    with pytest.raises(ValueError, match=r"points must be \(N, 4\)"):
        seg.step(np.zeros((10, 3)), np.eye(4))
    with pytest.raises(ValueError, match="pose must be a finite"):
        seg.step(np.zeros((10, 4)), np.eye(3))


def test_infer_cli_writes_official_labels(
    tiny_root: Path,
    ckpt: Path,
    export_dir: Path,
    tiny_datamodule: Any,
    tmp_path: Path,
    capsys: Any,
) -> None:
    from bevmtl.cli.infer import main

    seq_dir = tiny_root / "sequences" / "01"
    batch = _batch_predictions(tiny_datamodule(tiny_root), ckpt)
    assert (
        main(["--ckpt", str(ckpt), "--sequence", str(seq_dir), "--out", str(tmp_path / "a")]) == 0
    )
    assert "frames/s" in capsys.readouterr().out
    args = ["--export", str(export_dir), "--precision", "int8_cpu", "--threads", "1"]
    assert main([*args, "--sequence", str(seq_dir), "--out", str(tmp_path / "b")]) == 0
    seq = SemanticKITTISequence(seq_dir)
    for i, ref in enumerate(batch):
        name = f"{seq.frame_ids[i]:06d}.label"
        sem, _ = read_label(tmp_path / "a" / "sequences" / "01" / "predictions" / name)
        assert len(sem) == len(read_scan(seq.scan_path(i)))
        np.testing.assert_array_equal(sem, np.where(ref["flags"], RAW_MOVING, RAW_STATIC))
        q, _ = read_label(tmp_path / "b" / "sequences" / "01" / "predictions" / name)
        assert set(np.unique(q)) <= {RAW_STATIC, RAW_MOVING} and len(q) == len(sem)
        assert (q == sem).mean() >= 0.97


def test_infer_cli_decode_option_moves_the_operating_point(
    tiny_root: Path, ckpt: Path, tiny_datamodule: Any, tmp_path: Path, capsys: Any
) -> None:
    """``--decode motion.threshold=t``: a point is moving where its cell's moving probability
    exceeds t, computed here from the batch logits; t is the 90th percentile of those
    probabilities, so the predictions differ from the default's. With ``seed_threshold=s`` as
    well, only the regions above t that hold a cell above s (``grow_from_seeds``)."""
    import torch

    from bevmtl.cli.infer import main
    from bevmtl.tasks.motion import grow_from_seeds

    seq_dir = tiny_root / "sequences" / "01"
    batch = _batch_predictions(tiny_datamodule(tiny_root), ckpt)
    diff = [(b["logits"][1] - b["logits"][0]).astype(np.float64) for b in batch]
    probs = 1.0 / (1.0 + np.exp(-np.concatenate([d.ravel() for d in diff])))
    t = float(np.quantile(probs, 0.9))
    assert abs(t - 0.5) > 1e-3
    args = ["--ckpt", str(ckpt), "--sequence", str(seq_dir), "--out", str(tmp_path / "a")]
    cellwise = ["--decode", "motion.ground_clearance=0"]  # every point its cell's decision
    plain = ["--decode", f"motion.threshold={t!r}", "--decode", "motion.seed_threshold=0"]
    assert main([*args, *plain, *cellwise]) == 0
    # seeds at the 99th percentile: some regions above t hold one, some do not
    s = float(np.quantile(probs, 0.99))
    hysteresis = ["--decode", f"motion.threshold={t!r}", "--decode", f"motion.seed_threshold={s!r}"]
    out_b = ["--out", str(tmp_path / "b")]
    assert main([*args[:-2], *out_b, *hysteresis, *cellwise]) == 0
    seq = SemanticKITTISequence(seq_dir)
    changed = dropped = 0
    for i, (ref, d) in enumerate(zip(batch, diff, strict=True)):
        cells = ref["cells"]
        above = d > np.log(t / (1.0 - t))  # (H, W)
        grown = grow_from_seeds(
            torch.from_numpy(d > np.log(s / (1.0 - s)))[None], torch.from_numpy(above)[None]
        )[0].numpy()
        name = f"{seq.frame_ids[i]:06d}.label"
        flags = {}
        for run, mask in (("a", above.ravel()), ("b", grown.ravel())):
            flags[run] = np.where(cells >= 0, mask[np.maximum(cells, 0)], False)
            sem, _ = read_label(tmp_path / run / "sequences" / "01" / "predictions" / name)
            np.testing.assert_array_equal(sem, np.where(flags[run], RAW_MOVING, RAW_STATIC))
        default = np.where(cells >= 0, ref["mask"].ravel()[np.maximum(cells, 0)], False)
        changed += int(np.count_nonzero(flags["a"] != default))  # the default's cells' points
        dropped += int(np.count_nonzero(flags["a"] & ~flags["b"]))  # points the seeds drop
    assert changed > 0 and dropped > 0
    capsys.readouterr()
    for bad, message in (
        ("motion.threshold", "--decode takes TASK.OPTION=VALUE"),
        ("motion.thresh=0.3", "--decode: MotionSegTask has no decode option 'thresh'"),
        ("motion.threshold=2", "--decode: MotionSegTask.threshold must lie in (0, 1)"),
    ):
        with pytest.raises(SystemExit) as exc:
            main([*args, "--decode", bad])
        assert exc.value.code == 2 and message in capsys.readouterr().err


def test_from_export_applies_the_manifest_operating_point(export_dir: Path, tmp_path: Path) -> None:
    """The manifest records each task's decode options; ``from_export`` applies them."""
    import json
    import shutil

    from bevmtl.infer import StreamingSegmenter

    task = StreamingSegmenter.from_export(export_dir).tasks["motion"]
    assert (task.threshold, task.seed_threshold) == (0.5, 0.9)  # conf/task/motion.yaml's
    copy = Path(shutil.copytree(export_dir, tmp_path / "export"))
    manifest = json.loads((copy / "manifest.json").read_text(encoding="utf-8"))
    assert manifest["tasks"]["motion"]["decode_options"]["threshold"] == 0.5
    manifest["tasks"]["motion"]["decode_options"] = {"threshold": 0.85, "seed_threshold": 0.95}
    (copy / "manifest.json").write_text(json.dumps(manifest), encoding="utf-8")
    task = StreamingSegmenter.from_export(copy).tasks["motion"]
    assert (task.threshold, task.seed_threshold) == (0.85, 0.95)
