"""bevmtl.report: per-frame BEV counts, IoU tables, plots, and the report ``bevmtl-eval`` writes."""

from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from bevmtl.errors import ConfigError
from bevmtl.report import (
    REPORT_FILES,
    FrameStats,
    FrameStatsAccumulator,
    confusion_matrix,
    dataset_iou,
    frame_counts,
    per_frame_iou,
    per_sequence_iou,
    plot_confusion_matrix,
    plot_iou_per_frame,
    plot_iou_per_sequence,
    write_report,
)


def _frame(tp: int, fp: int, fn: int, tn: int, ignored: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """A 1-row ``(moving, labels)`` pair with exactly these counts plus ``ignored`` 255 cells
    (predicted moving, so a bug that counts ignored cells shows up as extra FP/TP)."""
    pred = [True] * tp + [True] * fp + [False] * fn + [False] * tn + [True] * ignored
    gt = [1] * tp + [0] * fp + [1] * fn + [0] * tn + [255] * ignored
    return np.array([pred]), np.array([gt], dtype=np.uint8)


# 2 sequences x 2 frames; (tp, fp, fn, tn)
COUNTS = {
    ("00", 0): (2, 1, 1, 4),  # IoU 2/4
    ("00", 1): (1, 0, 2, 5),  # IoU 1/3
    ("05", 0): (0, 0, 0, 6),  # nothing moving anywhere: NaN
    ("05", 1): (3, 1, 0, 2),  # IoU 3/4
}


def _stats() -> FrameStatsAccumulator:
    acc = FrameStatsAccumulator()
    for (seq, frame), c in COUNTS.items():
        moving, labels = _frame(*c)
        acc.add(seq, frame, torch.from_numpy(moving), torch.from_numpy(labels))
    return acc


def test_frame_counts_single_and_batch() -> None:
    moving, labels = _frame(2, 1, 1, 4)
    assert frame_counts(moving, labels).tolist() == [2, 1, 1, 4]
    other_m, other_l = _frame(0, 3, 2, 3)
    batch = frame_counts(
        torch.from_numpy(np.concatenate([moving, other_m])[:, None]),
        torch.from_numpy(np.concatenate([labels, other_l])[:, None]),
    )
    assert batch.shape == (2, 4) and batch.tolist() == [[2, 1, 1, 4], [0, 3, 2, 3]]
    with pytest.raises(ValueError, match="0/1/255"):
        frame_counts(moving, np.full_like(labels, 7))
    with pytest.raises(ValueError, match="expected moving and labels"):
        frame_counts(moving, labels[:, :-1])


def test_hand_computed_iou_and_nan_rule() -> None:
    acc = _stats()
    assert len(acc) == 4
    assert [(s.tp, s.fp, s.fn, s.tn) for s in acc] == list(COUNTS.values())
    frames = per_frame_iou(acc)
    assert list(frames) == ["00", "05"]
    assert frames["00"] == {0: pytest.approx(0.5), 1: pytest.approx(1 / 3)}
    assert math.isnan(frames["05"][0])  # kept as NaN, not omitted
    assert frames["05"][1] == pytest.approx(0.75)
    # dataset-level per sequence: sum first, then divide (not a mean of frame IoUs)
    seqs = per_sequence_iou(acc)
    assert seqs == {"00": pytest.approx(3 / 7), "05": pytest.approx(3 / 4)}
    assert dataset_iou(acc) == pytest.approx(6 / 11)
    assert confusion_matrix(acc).tolist() == [[17, 2], [3, 6]]  # [gt, pred]

    only_static = [FrameStats("07", 0, 0, 0, 0, 9), FrameStats("07", 1, 0, 0, 0, 4)]
    assert math.isnan(per_sequence_iou(only_static)["07"])  # sequence kept, NaN
    assert math.isnan(dataset_iou(only_static))
    assert math.isnan(dataset_iou([]))


def test_accumulator_batches_and_duplicates() -> None:
    acc = FrameStatsAccumulator()
    m0, l0 = _frame(2, 1, 1, 4)
    m1, l1 = _frame(1, 0, 2, 5)
    added = acc.add_batch(
        [{"sequence": "00", "frame": 0}, {"sequence": "00", "frame": 1}],
        torch.from_numpy(np.stack([m0, m1])),
        torch.from_numpy(np.stack([l0, l1])),
    )
    assert [s.iou for s in added] == [pytest.approx(0.5), pytest.approx(1 / 3)]
    with pytest.raises(ValueError, match="added twice"):
        acc.add("00", 1, m1, l1)
    with pytest.raises(ValueError, match="metas"):
        acc.add_batch([{"sequence": "01", "frame": 0}], np.stack([m0, m1]), np.stack([l0, l1]))


def _assert_png(path: Path) -> None:
    from matplotlib import image as mpimg

    img = mpimg.imread(path)
    assert img.ndim == 3 and img.shape[0] >= 200 and img.shape[1] >= 300, img.shape
    assert img.std() > 0.01  # something is drawn


def test_write_report_files(tmp_path: Path) -> None:
    out = tmp_path / "plots"
    paths = write_report(_stats(), out)
    assert paths == [out / name for name in REPORT_FILES]
    for p in paths[:3]:
        _assert_png(p)
    with open(paths[3], newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["sequence"], int(r["frame"])) for r in rows] == list(COUNTS)
    assert [tuple(int(r[k]) for k in ("tp", "fp", "fn", "tn")) for r in rows] == list(
        COUNTS.values()
    )
    assert float(rows[0]["iou"]) == pytest.approx(0.5, abs=1e-6)
    assert rows[2]["iou"] == "nan"
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary left over
    with pytest.raises(ValueError, match="at least one"):
        write_report([], tmp_path / "empty")


def test_single_plots_edge_cases(tmp_path: Path) -> None:
    # one sequence, all frames NaN, a missing frame id, and a confusion row without samples
    stats = [FrameStats("03", i, 0, 0, 0, 5) for i in (0, 1, 4)]
    _assert_png(plot_iou_per_sequence(stats, tmp_path / "seq.png"))
    _assert_png(plot_iou_per_frame(stats, tmp_path / "frame.png"))
    _assert_png(plot_confusion_matrix(torch.tensor([[5, 0], [0, 0]]), tmp_path / "cm.png"))
    with pytest.raises(ValueError, match=r"\(2, 2\)"):
        plot_confusion_matrix(np.zeros((3, 3)), tmp_path / "bad.png")


def test_eval_writes_report_consistent_with_bev_iou(
    tmp_path: Path, compose_cfg: Any, train_cfg: Any, tiny_overrides: list[str]
) -> None:
    from bevmtl.cli.eval import evaluate
    from bevmtl.cli.train import train
    from bevmtl.data.synth import SynthConfig, generate_dataset

    root = tmp_path / "synth"
    generate_dataset(
        root,
        SynthConfig(num_sequences=2, num_frames=4, num_azimuth=400, quiet_stretches=0, seed=3),
    )
    run = tmp_path / "run"
    train(train_cfg(root, run, "test_after_fit=false", "trainer.limit_train_batches=1"))
    ev = compose_cfg(
        "eval",
        [
            f"data.root={root}",
            *tiny_overrides[:6],
            f"ckpt_path={run / 'checkpoints' / 'last.ckpt'}",
            "split=val",
            "write_predictions=false",
        ],
        tmp_path / "eval",
    )
    metrics = evaluate(ev)
    plots = tmp_path / "eval" / "plots"
    for name in ("iou_per_sequence.png", "iou_per_frame.png", "confusion_matrix.png"):
        _assert_png(plots / name)
    assert not (tmp_path / "eval" / "predictions").exists()  # report without .label files
    with open(plots / "per_frame.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["sequence"], int(r["frame"])) for r in rows] == [("01", i) for i in range(4)]
    tp, fp, fn = (sum(int(r[k]) for r in rows) for k in ("tp", "fp", "fn"))
    assert tp + fp + fn > 0
    assert tp / (tp + fp + fn) == pytest.approx(metrics["val/motion/bev_iou"], abs=1e-6)

    # another operating point: a higher threshold predicts a subset of the cells
    ev.decode = {"motion": {"threshold": 0.99}}
    ev.paths.output_dir = str(tmp_path / "eval99")
    evaluate(ev)
    with open(tmp_path / "eval99" / "plots" / "per_frame.csv", newline="") as f:
        rows99 = list(csv.DictReader(f))
    for r, r99 in zip(rows, rows99, strict=True):
        assert int(r99["tp"]) <= int(r["tp"]) and int(r99["fp"]) <= int(r["fp"])
        assert int(r99["tp"]) + int(r99["fn"]) == int(r["tp"]) + int(r["fn"])
    ev.decode = {"motion": {"thresh": 0.9}}
    with pytest.raises(ConfigError, match=r"decode: MotionSegTask has no decode option 'thresh'"):
        evaluate(ev)
