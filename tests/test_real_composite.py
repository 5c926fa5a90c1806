"""The real-scan composite validation set (``bevmtl.data.real_composite``, ``bevmtl-composite``,
``data=real_composite``): real KITTI seq-00 backgrounds, real SemanticKITTI persons walking and cars
parked, written in the SemanticKITTI layout and scored as bevmtl-eval's predictions are."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from bevmtl.data.motion import compensate
from bevmtl.data.real_composite import (
    BACKGROUND_DIR,
    BACKGROUND_MOVERS,
    BACKGROUND_MOVING,
    BACKGROUND_POSES,
    BACKGROUND_SEMANTIC,
    CAR,
    PERSON,
    CompositeError,
    build_real_composite,
    composite_datamodule,
    occluded,
    score_predictions,
)
from bevmtl.data.semantickitti import (
    SemanticKITTISequence,
    write_predictions,
)
from bevmtl.geometry import BEVGrid

pytestmark = pytest.mark.realdata

#: sequences with persons in the ``composite`` fixture (conftest), each with its twin
NUM_SEQUENCES = 2
#: raw ids of every moving point of a composite: pasted persons, the background's own mover
MOVERS = [PERSON, BACKGROUND_MOVING]


def _records(info: dict[str, Any], movers: bool) -> list[dict[str, Any]]:
    return [s for s in info["sequences"] if s["movers"] == movers]


def _sequence(root: Path, name: str) -> SemanticKITTISequence:
    return SemanticKITTISequence(root / "sequences" / name)


def _persons(record: dict[str, Any]) -> list[dict[str, Any]]:
    return [o for o in record["objects"] if o["moving"]]


def test_reads_back_in_the_semantickitti_layout(
    composite: tuple[Path, dict[str, Any]], shared_data: Path
) -> None:
    root, info = composite
    names = sorted(p.name for p in (root / "sequences").iterdir())
    assert names == [f"{k:02d}" for k in range(2 * NUM_SEQUENCES)]
    assert [s["name"] for s in info["sequences"]] == names
    assert json.loads((root / "composite.json").read_text()) == info
    background = SemanticKITTISequence(shared_data / BACKGROUND_DIR, poses_file=BACKGROUND_POSES)
    for name in names:
        seq = _sequence(root, name)
        assert len(seq) == 6 and seq.frame_ids == background.frame_ids and seq.has_labels
        np.testing.assert_allclose(seq.poses, background.poses, atol=1e-9)  # its own poses
        for i in range(len(seq)):
            sem, inst = seq.labels(i)
            assert len(sem) == len(seq.scan(i))
            assert set(np.unique(sem)) <= {0, BACKGROUND_SEMANTIC, BACKGROUND_MOVING, CAR, PERSON}
            assert not inst[sem == BACKGROUND_SEMANTIC].any()


def test_moving_labels_are_the_pasted_persons(composite: tuple[Path, dict[str, Any]]) -> None:
    root, info = composite
    warmup = info["warmup_scans"]
    for record in _records(info, movers=True):
        seq = _sequence(root, record["name"])
        persons = _persons(record)
        assert len(persons) >= 2
        for i in range(len(seq)):
            points = seq.scan(i)
            sem, inst = seq.labels(i)
            pasted = sum(p["scans"][i]["points"] for p in persons)
            assert record["scans"][i]["moving_points"] == np.count_nonzero(np.isin(sem, MOVERS))
            # every pasted person point survived (objects never hide each other); warm-up
            # scans hold them unlabeled (0), their windows being padded
            expected = pasted if i >= warmup else 0
            assert np.count_nonzero(sem == PERSON) == expected
            for p in persons:
                mine = inst == p["instance"]
                assert np.count_nonzero(mine) == p["scans"][i]["points"]
                assert set(np.unique(sem[mine])) == {PERSON if i >= warmup else 0}
                centre = np.array(p["scans"][i]["centre_lidar_m"])
                dist = np.hypot(*(points[mine, :2] - centre[:2]).T)
                assert dist.max() < 1.0  # where composite.json says it is
                assert BEVGrid().points_to_cells(points[mine])[2].all()  # in the grid


def test_persons_walk_at_real_speeds_after_motion_compensation(
    composite: tuple[Path, dict[str, Any]],
) -> None:
    root, info = composite
    for record in _records(info, movers=True):
        seq = _sequence(root, record["name"])
        poses = seq.poses  # as written: Tr^-1 . P . Tr
        for p in _persons(record):
            assert 0.8 <= p["speed_mps"] <= 1.8
            centroids = []
            for i in range(len(seq)):
                _, inst = seq.labels(i)
                centroids.append(seq.scan(i)[inst == p["instance"]])
            for k in range(1, len(seq)):
                prev = compensate(centroids[k - 1], poses[k - 1], poses[k])[:, :3].mean(axis=0)
                now = centroids[k][:, :3].mean(axis=0)
                step = float(np.linalg.norm(now - prev))
                assert 0.08 <= step <= 0.18, (p["instance"], k, step)
                assert step == pytest.approx(p["step_m"], abs=0.02)
                # without compensation the ego motion (~0.7 m per scan) would dominate
                raw = float(np.linalg.norm(now - centroids[k - 1][:, :3].mean(axis=0)))
                assert raw > 0.3


def test_occlusion_removes_what_an_object_hides_and_keeps_the_rest(
    composite: tuple[Path, dict[str, Any]], shared_data: Path
) -> None:
    root, info = composite
    background = SemanticKITTISequence(shared_data / BACKGROUND_DIR, poses_file=BACKGROUND_POSES)
    for record in (_records(info, True)[0], _records(info, False)[0]):  # a pair: fast enough
        seq = _sequence(root, record["name"])
        for i in range(len(seq)):
            points = seq.scan(i)
            _, inst = seq.labels(i)
            # the background: static (instance 0) and its own mover, whatever its label
            kept = points[np.isin(inst, [0, *(m.instance for m in BACKGROUND_MOVERS)])]
            original = background.scan(i)
            hidden = np.zeros(len(original), dtype=bool)
            for o in record["objects"]:
                obj = points[inst == o["instance"]]
                # nothing farther than the object in its angular footprint is left
                assert not occluded(kept, obj).any()
                assert not occluded(points[inst != o["instance"]], obj).any()
                hidden |= occluded(original, obj)
            # the rest of the real scan is kept, unchanged and in file order
            assert hidden.any()
            np.testing.assert_array_equal(kept, original[~hidden])
            assert record["scans"][i]["background_hidden"] == np.count_nonzero(hidden)


def test_twins_hold_the_same_scans_without_persons(
    composite: tuple[Path, dict[str, Any]],
) -> None:
    root, info = composite
    movers, twins = _records(info, True), _records(info, False)
    assert len(movers) == len(twins) == NUM_SEQUENCES
    for mover, twin in zip(movers, twins, strict=True):
        assert not _persons(twin)
        assert [o for o in mover["objects"] if not o["moving"]] == twin["objects"]  # same cars
        seq = _sequence(root, twin["name"])
        for i in range(len(seq)):
            sem, _ = seq.labels(i)
            assert not np.isin(sem, [PERSON]).any()
            # the background's own mover is there too (0 in the warm-up scans; a pasted car
            # in front of it may hide it)
            assert twin["scans"][i]["moving_points"] == np.count_nonzero(sem == BACKGROUND_MOVING)
            assert np.count_nonzero(sem == CAR) == sum(
                o["scans"][i]["points"] for o in twin["objects"]
            )


def _new_points(points: npt.NDArray[np.floating], before: npt.NDArray[np.floating]) -> Any:
    """``(N,) bool``: which ``points (N, 3)`` have no point of ``before (M, 3)`` (same frame,
    metres) in their 0.25 m voxel or its 26 neighbours (none within 0.25 m, at least)."""
    size = 0.25
    key = np.floor(before / size).astype(np.int64)
    lo = key.min(axis=0) - 1
    span = key.max(axis=0) - lo + 2
    occupied = np.unique(np.ravel_multi_index((key - lo).T, span))  # sorted
    ij = np.floor(points / size).astype(np.int64) - lo
    new = np.ones(len(points), dtype=bool)
    for d in np.array(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1])).reshape(3, -1).T:
        at = ij + d
        ok = np.flatnonzero(((at >= 0) & (at < span)).all(axis=1))
        flat = np.ravel_multi_index(at[ok].T, span)
        pos = np.minimum(np.searchsorted(occupied, flat), len(occupied) - 1)
        new[ok[occupied[pos] == flat]] = False
    return new


def test_the_background_mover_is_labelled_moving_and_the_rest_is_static(
    composite: tuple[Path, dict[str, Any]], shared_data: Path
) -> None:
    """The road user of KITTI 00 scans 0-5 (``BACKGROUND_MOVERS``) is labelled moving in every
    sequence: all of it (no other point near its box), moving about 1.09 m per scan in the world,
    and almost all of its points are where the previous scan had nothing, as on no static part."""
    root, info = composite
    (mover,) = BACKGROUND_MOVERS
    assert info["background_movers"] == [mover.to_dict()]
    background = SemanticKITTISequence(shared_data / BACKGROUND_DIR, poses_file=BACKGROUND_POSES)
    poses = background.poses  # LiDAR poses, world = LiDAR frame of scan 0
    world = [compensate(background.scan(i), poses[i], poses[0])[:, :3] for i in range(6)]
    ground = [-1.73 + poses[i][2, 3] for i in range(6)]  # the road under the car, roughly
    seen = 0
    for name in [r["name"] for r in info["sequences"]]:
        seq = _sequence(root, name)
        for i in range(len(seq)):
            sem, inst = seq.labels(i)
            mine = inst == mover.instance
            expected = BACKGROUND_MOVING if i >= info["warmup_scans"] else 0
            assert set(np.unique(sem[mine])) <= {expected}  # empty where a pasted car hides it
            assert not (sem == BACKGROUND_MOVING)[~mine].any()
            seen += int(np.count_nonzero(sem[mine] == BACKGROUND_MOVING))
    assert seen > 0
    centres = []
    for i in range(6):
        w = world[i]
        c = mover.centre(i)
        near = (np.abs(w[:, 0] - c[0]) < 2.5) & (np.abs(w[:, 1] - c[1]) < 1.5)
        above = w[:, 2] > ground[i] + mover.z_above_ground[0] + 0.1
        box = np.abs(w[:, 0] - c[0]) <= mover.half_size[0]
        box &= np.abs(w[:, 1] - c[1]) <= mover.half_size[1]
        assert not (near & above & ~box).any()  # nothing of it sticks out of the box
        centres.append(w[near & above].mean(axis=0))
        if i == 0:
            continue
        own = near & above
        static = (w[:, 2] > ground[i] + 0.3) & ~own  # static non-ground points in the grid
        static &= (w[:, 0] - poses[i][0, 3] > 0) & (w[:, 0] - poses[i][0, 3] < 48)
        static &= np.abs(w[:, 1]) < 16
        new_own = _new_points(w[own], world[i - 1])
        new_static = _new_points(w[static], world[i - 1])
        # measured: 36-76 % of the mover's points, 0.2-0.4 % of the static ones
        assert np.count_nonzero(new_own) >= 0.3 * len(new_own)
        assert np.count_nonzero(new_static) <= 0.01 * len(new_static)
        step = np.linalg.norm((centres[-1] - centres[-2])[:2])
        assert 0.9 <= step <= 1.3, (i, step)


def _files(root: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


def test_same_seed_same_bytes_and_atomic_root(shared_data: Path, tmp_path: Path) -> None:
    a = tmp_path / "a"
    build_real_composite(a, shared_data, seed=11, num_sequences=1)
    build_real_composite(tmp_path / "b", shared_data, seed=11, num_sequences=1)
    build_real_composite(tmp_path / "c", shared_data, seed=12, num_sequences=1)
    files = _files(a)
    assert len(files) == 1 + 2 * (6 * 2 + 2)  # composite.json; per sequence scans, labels, txt
    assert files == _files(tmp_path / "b")
    assert files != _files(tmp_path / "c")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a", "b", "c"]  # no temporary left
    with pytest.raises(FileExistsError):
        build_real_composite(a, shared_data, seed=11, num_sequences=1)
    assert _files(a) == files


def test_bad_sources_name_the_folder(tmp_path: Path) -> None:
    with pytest.raises(CompositeError, match=r"kitti-odometry-seq00.*not found"):
        build_real_composite(tmp_path / "out", tmp_path, seed=0)
    assert not (tmp_path / "out").exists()


def _predict(root: Path, preds: Path, rule: Any) -> None:
    """Write a prediction file for every scan: ``rule(semantic, points) -> moving (N,) bool``."""
    for seq_dir in sorted((root / "sequences").iterdir()):
        seq = SemanticKITTISequence(seq_dir)
        for i in range(len(seq)):
            sem, _ = seq.labels(i)
            path = preds / "sequences" / seq.name / "predictions" / f"{seq.frame_ids[i]:06d}.label"
            write_predictions(path, rule(sem, seq.scan(i)))


def _persons_and_background(count: int, x_min: float, x_max: float) -> Any:
    """A prediction rule: every person point moving, plus the first ``count`` background points
    per scan with x in (``x_min``, ``x_max``) m, |y| < 9 m and z in (-2.5, 1.0) m (LiDAR frame)."""

    def rule(sem: npt.NDArray[np.uint16], points: npt.NDArray[np.float32]) -> Any:
        moving = np.isin(sem, MOVERS)
        pick = (sem == BACKGROUND_SEMANTIC) & (points[:, 0] > x_min) & (points[:, 0] < x_max)
        pick &= (np.abs(points[:, 1]) < 9) & (points[:, 2] > -2.5) & (points[:, 2] < 1.0)
        moving[np.flatnonzero(pick)[:count]] = True
        return moving

    return rule


def test_score_predictions(composite: tuple[Path, dict[str, Any]], tmp_path: Path) -> None:
    root, info = composite
    grid = BEVGrid()

    def static(sem: npt.NDArray[np.uint16], _: Any) -> Any:
        return np.zeros(len(sem), dtype=bool)

    _predict(root, tmp_path / "static", static)
    scores = score_predictions(root, tmp_path / "static", grid)
    assert set(scores) == {s["name"] for s in info["sequences"]}
    for s in scores.values():  # every sequence holds a mover: the background's own, at least
        assert s.fp == s.fp_in_grid == 0 and s.fp_per_scan == 0 and s.scans == 6
        assert s.moving_iou == 0.0 and s.moving == s.fn > 0

    _predict(root, tmp_path / "exact", lambda sem, _: np.isin(sem, MOVERS))
    for s in score_predictions(root, tmp_path / "exact", grid).values():
        assert s.fp == s.fn == 0 and s.moving_iou == 1.0

    # the background's mover predicted static is missed, not a false positive
    _predict(root, tmp_path / "persons", lambda sem, _: sem == PERSON)
    for name, s in score_predictions(root, tmp_path / "persons", grid).items():
        seq = _sequence(root, name)
        mover = sum(np.count_nonzero(seq.labels(i)[0] == BACKGROUND_MOVING) for i in range(6))
        assert s.fp == 0 and s.fn == mover > 0

    def few(sem: npt.NDArray[np.uint16], points: npt.NDArray[np.float32]) -> Any:
        moving = np.isin(sem, MOVERS)
        inside = np.flatnonzero((sem == BACKGROUND_SEMANTIC) & grid.points_to_cells(points)[2])
        moving[inside[:7]] = True  # 7 static points inside the grid
        outside = np.flatnonzero((sem == BACKGROUND_SEMANTIC) & (points[:, 0] < -5))
        moving[outside[:3]] = True  # 3 behind the sensor, outside the grid
        return moving

    _predict(root, tmp_path / "few", few)
    for s in score_predictions(root, tmp_path / "few", grid).values():
        assert s.fp == 10 * 6 and s.fp_in_grid == 7 * 6 and s.fp_per_scan == 7.0
        assert s.moving_iou == pytest.approx(s.moving / (s.moving + 60))

    # a missing prediction file is named
    first = sorted((tmp_path / "few").rglob("*.label"))[0]
    first.unlink()
    with pytest.raises(CompositeError, match=first.name):
        score_predictions(root, tmp_path / "few", grid)


def test_cli_build_and_score(
    composite: tuple[Path, dict[str, Any]],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from bevmtl.cli.composite import main

    root, _ = composite
    _predict(root, tmp_path / "preds", lambda sem, _: np.isin(sem, MOVERS))
    assert main(["score", str(root), str(tmp_path / "preds")]) == 0
    out = capsys.readouterr().out
    assert "| 00 | yes | 6 |" in out and "| static | no |" in out
    assert "| all | both | 24 |" in out and "1.000" in out
    with pytest.raises(SystemExit) as stop:
        main(["build", str(root)])  # exists: one line, exit 2, nothing read or written
    assert stop.value.code == 2
    assert "--overwrite" in capsys.readouterr().err


def test_cli_score_counts_false_positives_inside_the_chosen_grid(
    composite: tuple[Path, dict[str, Any]],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """Static points marked moving at x = 27..47 m are false positives of the paper's grid
    (x 0..48 m) and outside grid=near (x 0..25.6 m)."""
    from bevmtl.cli.composite import main

    root, _ = composite

    _predict(root, tmp_path / "preds", _persons_and_background(5, 27.0, 47.0))
    assert main(["score", str(root), str(tmp_path / "preds"), "--grid", "paper"]) == 0
    paper = capsys.readouterr().out
    assert main(["score", str(root), str(tmp_path / "preds"), "--grid", "near"]) == 0
    near = capsys.readouterr().out
    assert "x 0..48 m" in paper and "x 0..25.6 m, y -9.6..9.6 m (256 x 192" in near
    assert "| all | both | 24 |" in near
    row = {
        out: next(r for r in out.splitlines() if r.startswith("| all |")) for out in (paper, near)
    }
    assert row[paper].endswith("| 5.0 |") and row[near].endswith("| 0.0 |")


@pytest.mark.slow  # imports Lightning, reads 3 x 6 x 4 real scans
def test_eval_config_builds_the_composite_data_module(
    composite: tuple[Path, dict[str, Any]], compose_cfg: Any, tmp_path: Path
) -> None:
    from bevmtl.config import build
    from bevmtl.data.datamodule import BEVDataModule

    root, info = composite
    overrides = ["ckpt_path=x.ckpt", "data=real_composite", f"data.root={root}", "split=val"]
    cfg = compose_cfg("eval", overrides, tmp_path)
    assert cfg.data.root == str(root)
    dm = build(cfg.data)
    assert isinstance(dm, BEVDataModule)
    names = [s["name"] for s in info["sequences"]]
    assert dm.splits["val"] == names and dm.splits["movers"] == names[:NUM_SEQUENCES]
    dm.test_split = cfg.split
    dm.setup("test")
    dataset = dm.datasets["test"]
    assert len(dataset) == 6 * len(names)
    sample = dataset[3]
    assert tuple(sample["bev"].shape) == (3, 3, *BEVGrid().shape)
    assert int((sample["motion"] == 1).sum()) > 0  # persons are moving cells

    # the default location and a missing root: the error says how to build it
    cfg = compose_cfg("eval", ["ckpt_path=x.ckpt", "data=real_composite"], tmp_path)
    assert cfg.data.root == "data/real_composite"
    with pytest.raises(CompositeError, match=r"bevmtl-composite build .*missing"):
        composite_datamodule(str(tmp_path / "missing"))


def test_real_metrics_by_hand(composite: tuple[Path, dict[str, Any]], tmp_path: Path) -> None:
    """Every person point found and 3 static points per scan marked moving inside the paper's
    grid: walker IoU P / (P + 3 x 12 scans), recall 1, 3 false positives per scan everywhere."""
    from bevmtl.cli.composite import real_metrics

    root, info = composite

    _predict(root, tmp_path / "preds", _persons_and_background(3, 5.0, 40.0))
    m = real_metrics(root, score_predictions(root, tmp_path / "preds", BEVGrid()))
    moving = sum(s["moving_points"] for r in _records(info, True) for s in r["scans"])
    assert moving > 0
    assert m["real/moving_iou"] == pytest.approx(moving / (moving + 3 * 6 * NUM_SEQUENCES))
    assert m["real/recall"] == 1.0
    assert m["real/fp_per_scan"] == m["real/static_fp_per_scan"] == 3.0


@pytest.mark.slow  # evaluates an ensemble on 24 real scans (Lightning)
def test_cli_runs_scores_the_ensemble_of_runs(
    composite: tuple[Path, dict[str, Any]],
    tiny_ckpt: Path,
    perturbed_checkpoint: Any,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """``bevmtl-composite runs ROOT RUN RUN --ensemble OUT``: the two runs' best checkpoints
    predict the composite as one ensemble; OUT gets the predictions and the figures with both
    checkpoints; the figures are those of the files written; fewer than two runs is refused."""
    from bevmtl.cli.composite import main, real_metrics, score_grid

    root, _ = composite
    runs = []
    for i in range(2):
        run = tmp_path / f"run{i}"
        (run / "checkpoints").mkdir(parents=True)
        best = run / "checkpoints" / "best-epoch000.ckpt"
        if i == 0:
            best.write_bytes(tiny_ckpt.read_bytes())
        else:
            perturbed_checkpoint(tiny_ckpt, best)
        runs.append(run)
    out = tmp_path / "ensemble"
    assert main(["runs", str(root), *map(str, runs), "--ensemble", str(out)]) == 0
    assert f"wrote real_composite.json into {out}" in capsys.readouterr().out
    record = json.loads((out / "real_composite.json").read_text())
    assert record["checkpoints"] == [str(r / "checkpoints" / "best-epoch000.ckpt") for r in runs]
    grid = score_grid(str(tiny_ckpt), None)
    preds = out / "real_composite" / "predictions"
    expected = real_metrics(root, score_predictions(root, preds, grid))
    for key, value in expected.items():
        assert record[key] == pytest.approx(value, nan_ok=True)
    assert not any((r / "real_composite.json").exists() for r in runs)  # nothing per run
    # the ensemble's labels are neither run's own
    assert main(["runs", str(root), str(runs[0])]) == 0
    own = runs[0] / "real_composite" / "predictions" / "sequences"
    files = sorted((preds / "sequences").glob("*/predictions/*.label"))
    assert files and any(
        (f.read_bytes() != (own / f.relative_to(preds / "sequences")).read_bytes()) for f in files
    )
    with pytest.raises(SystemExit):
        main(["runs", str(root), str(runs[0]), "--ensemble", str(out)])
    assert "--ensemble needs at least two runs, got 1" in capsys.readouterr().err


@pytest.mark.slow  # evaluates a checkpoint on 24 real scans (Lightning)
def test_cli_runs_scores_a_sweep_and_the_report_adds_it(
    composite: tuple[Path, dict[str, Any]],
    tiny_ckpt: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """``bevmtl-composite runs ROOT SWEEP``: each run's best checkpoint predicts the composite,
    the figures go to RUN/real_composite.json, a run without a checkpoint is skipped, and
    ``bevmtl-report`` shows the figures beside the run's own metrics."""
    import shutil

    import yaml

    from bevmtl.cli.composite import main, real_metrics, score_grid
    from bevmtl.cli.report import collect

    root, _ = composite
    sweep = tmp_path / "sweep"
    for job, trained in (("0", True), ("1", False)):
        run = sweep / job
        (run / ".hydra").mkdir(parents=True)
        (run / ".hydra" / "config.yaml").write_text(yaml.safe_dump({"seed": int(job)}))
        if trained:
            (run / "checkpoints").mkdir()
            shutil.copy(tiny_ckpt, run / "checkpoints" / "best-epoch000.ckpt")
            (run / "metrics.json").write_text(json.dumps({"best_model_score": 0.5}))
    assert main(["runs", str(root), str(sweep)]) == 0
    out = capsys.readouterr().out
    assert f"| {sweep / '1'} | skipped: no best checkpoint |" in out
    record = json.loads((sweep / "0" / "real_composite.json").read_text())
    assert record["checkpoint"].endswith("best-epoch000.ckpt")
    # the figures are those of the predictions it wrote, inside the checkpoint's grid
    grid = score_grid(str(tiny_ckpt), None)
    assert grid.shape == (64, 64)
    preds = sweep / "0" / "real_composite" / "predictions"
    expected = real_metrics(root, score_predictions(root, preds, grid))
    for key, value in expected.items():
        assert record[key] == pytest.approx(value, nan_ok=True)
    assert not (sweep / "1" / "real_composite.json").exists()
    assert record["tta"] == "none" and record["decode"] == {}
    runs = {r.job: r for r in collect(sweep)}
    assert runs[0].metrics["best_model_score"] == 0.5
    assert runs[0].metrics["real/fp_per_scan"] == pytest.approx(expected["real/fp_per_scan"])
    assert runs[1].status == "failed" and "real/fp_per_scan" not in runs[1].metrics
    # an unreadable record leaves the run's own metrics standing, without real-scan figures
    (sweep / "0" / "real_composite.json").write_text("{not json")
    broken = {r.job: r for r in collect(sweep)}[0]
    assert broken.status == "ok" and broken.metrics == {"best_model_score": 0.5}
    # a folder that is neither a run nor a sweep is named
    with pytest.raises(SystemExit):
        main(["runs", str(root), str(tmp_path)])
    assert "neither a training run" in capsys.readouterr().err

    # another operating point: a threshold of 0.01 marks strictly more points moving
    assert main(["runs", str(root), str(sweep / "0"), "--decode", "motion.threshold=0.01"]) == 0
    loose = json.loads((sweep / "0" / "real_composite.json").read_text())
    assert loose["decode"] == {"motion": {"threshold": "0.01"}}
    rescored = real_metrics(root, score_predictions(root, preds, grid))  # the files it wrote
    assert loose["real/fp_per_scan"] == pytest.approx(rescored["real/fp_per_scan"])
    assert loose["real/fp_per_scan"] > expected["real/fp_per_scan"]
    assert loose["real/recall"] >= expected["real/recall"] or math.isnan(expected["real/recall"])
    capsys.readouterr()
    # values reach the task as they are (no Hydra parsing): a bad one skips the run, one line
    for item, why in (
        ("motion.thresh=0.9", "decode: MotionSegTask has no decode option 'thresh'"),
        ("motion.threshold=0.8,0.9", "threshold='0.8,0.9': not a float"),
    ):
        assert main(["runs", str(root), str(sweep / "0"), "--decode", item]) == 0
        assert why in capsys.readouterr().out
    with pytest.raises(SystemExit) as bad:
        main(["runs", str(root), str(sweep / "0"), "--decode", "motion.threshold"])
    assert bad.value.code == 2
    err = capsys.readouterr()
    assert "| run |" not in err.out  # refused before the table starts
    assert "--decode takes TASK.OPTION=VALUE" in err.err
