"""Faulty data: non-rigid poses and calibrations, non-finite points, stale caches, corrupt scans
in a streamed sequence, synthetic sequences too short for their quiet stretches."""

from __future__ import annotations

import json
import math
import os
import warnings
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
import torch
from conftest import SHARED_DATA, lidar_pose, write_sequence

from bevmtl.data.bev import CHANNELS, BEVEncoder
from bevmtl.data.datamodule import BEVDataModule, WindowDataset
from bevmtl.data.kitti_object import read_object_calib
from bevmtl.data.labels import RAW_MOVING, RAW_STATIC, MotionLabelMap
from bevmtl.data.semantickitti import (
    KITTI_TR_SEQ00,
    RIGID_TOLERANCE,
    DataError,
    Frame,
    SemanticKITTIIndex,
    SemanticKITTISequence,
    Window,
    read_calib_tr,
    read_label,
    read_poses,
    read_scan,
    velo_to_cam_poses,
    write_label,
    write_poses,
    write_scan,
)
from bevmtl.geometry import BEVGrid


def _line(m: npt.ArrayLike) -> str:
    return " ".join(f"{v:.9e}" for v in np.asarray(m, dtype=np.float64)[:3, :4].ravel())


def _diag(*values: float) -> npt.NDArray[np.float64]:
    m = np.eye(4)
    m[:3, :3] = np.diag(values)
    return m


SHEAR = np.eye(4)
SHEAR[0, 1] = 0.01  # det 1, but R^T R - I has 0.01 at (0, 1)


# ============================================================================ 1. rigid poses


@pytest.mark.parametrize(
    ("matrix", "fragments"),
    [
        (SHEAR, ("max |R^T R - I| = 0.01,", "det = 1,")),  # a shear with det exactly 1
        (_diag(1.01, 1.01, 1.01), ("= 0.0201,", "det = 1.0303,")),  # 1.01^2 - 1, 1.01^3
        (_diag(1.0, 1.0, -1.0), ("= 0,", "det = -1,")),  # a mirror: R^T R = I
        (_diag(1.0004, 1.0004, 1.0004), ("= 0.0008,", "det = 1.0012,")),  # only det fails
    ],
)
def test_read_poses_rejects_non_rigid_rotations(
    tmp_path: Path, matrix: npt.NDArray[np.float64], fragments: tuple[str, ...]
) -> None:
    path = tmp_path / "poses.txt"
    path.write_text(f"{_line(np.eye(4))}\n\n{_line(matrix)}\n")  # the bad pose is on line 3
    with pytest.raises(DataError) as err:
        read_poses(path)
    msg = str(err.value)
    assert msg.startswith(f"{path}:3: pose is not a rigid transform"), msg
    assert f"tolerance {RIGID_TOLERANCE:g}" in msg and "\n" not in msg
    for fragment in fragments:
        assert fragment in msg, msg


def test_read_poses_accepts_rounding_within_the_tolerance(tmp_path: Path) -> None:
    # scale 1.0003: |R^T R - I| = 6.0e-4 and |det - 1| = 9.0e-4, both <= 1e-3
    path = tmp_path / "poses.txt"
    pose = _diag(1.0003, 1.0003, 1.0003)
    pose[:3, 3] = [1.0, 2.0, 3.0]
    path.write_text(f"{_line(np.eye(4))}\n{_line(pose)}\n")
    poses = read_poses(path)
    assert poses.shape == (2, 4, 4)
    np.testing.assert_allclose(poses[1], pose, rtol=1e-9)


def test_calib_tr_must_be_rigid(tmp_path: Path) -> None:
    path = tmp_path / "calib.txt"
    tr = KITTI_TR_SEQ00 @ SHEAR
    path.write_text(f"P0: {_line(np.eye(4))}\nTr: {_line(tr)}\n")
    with pytest.raises(DataError) as err:
        read_calib_tr(path)
    assert str(err.value).startswith(f"{path}:2: 'Tr' is not a rigid transform: its 3x3 part")
    # a sequence with it cannot give LiDAR poses
    seq_dir = tmp_path / "sequences" / "00"
    write_scan(seq_dir / "velodyne" / "000000.bin", np.zeros((1, 4), np.float32))
    write_poses(seq_dir / "poses.txt", np.eye(4)[None])
    (seq_dir / "calib.txt").write_text(path.read_text())
    with pytest.raises(DataError, match=r"calib\.txt:2: 'Tr' is not a rigid"):
        _ = SemanticKITTISequence(seq_dir).poses


def test_real_poses_and_calibrations_are_rigid_well_within_the_tolerance() -> None:
    if not SHARED_DATA.is_dir():
        pytest.skip("../shared/data not present")
    files = sorted(SHARED_DATA.glob("*/sequences/*/poses*.txt"))
    assert len(files) >= 4
    worst = 0.0
    for f in files:
        rot = read_poses(f)[:, :3, :3]  # reads: within the tolerance
        orth = np.abs(np.einsum("nji,njk->nik", rot, rot) - np.eye(3)).max()
        worst = max(worst, orth, np.abs(np.linalg.det(rot) - 1).max())
    for f in sorted(SHARED_DATA.glob("*/sequences/*/calib.txt")):
        tr = read_calib_tr(f)[:3, :3]
        worst = max(worst, np.abs(tr.T @ tr - np.eye(3)).max(), abs(np.linalg.det(tr) - 1))
    # measured 1.6e-6 (SemanticKITTI seq 08 poses): the tolerance leaves a margin over 100x
    assert 0 < worst < RIGID_TOLERANCE / 100


def _object_calib(path: Path, r0: npt.NDArray[np.float64], tr: npt.NDArray[np.float64]) -> None:
    p2 = "7.188560e+02 0 6.071928e+02 4.538225e+01 0 7.188560e+02 1.852157e+02 -1.1e-01 0 0 1 0"
    lines = [f"P{i}: {p2}" for i in range(4)]  # lines 1-4
    lines.append("R0_rect: " + " ".join(f"{v:.9e}" for v in r0.ravel()))  # line 5
    lines.append(f"Tr_velo_to_cam: {_line(tr)}")  # line 6
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize(
    ("r0", "tr", "where"),
    [
        (np.eye(3) * 1.01, KITTI_TR_SEQ00, ":5: 'R0_rect' is not a rigid"),
        (np.eye(3), KITTI_TR_SEQ00 @ SHEAR, ":6: 'Tr_velo_to_cam' is not a rigid"),
    ],
)
def test_kitti_object_calib_must_be_rigid(
    tmp_path: Path, r0: npt.NDArray[np.float64], tr: npt.NDArray[np.float64], where: str
) -> None:
    path = tmp_path / "000000.txt"
    _object_calib(path, r0, tr)
    with pytest.raises(DataError) as err:
        read_object_calib(path)
    assert str(err.value).startswith(f"{path}{where}"), str(err.value)
    _object_calib(path, np.eye(3), KITTI_TR_SEQ00)
    assert read_object_calib(path)["R0_rect"].shape == (3, 3)


# ============================================================================ 2. .label counts


def test_frame_from_raw_keeps_the_mask_and_replace_drops_it() -> None:
    nan, inf = np.nan, np.inf
    raw = np.array(
        [[1, 2, 0, 0.5], [nan, 0, 0, 0.1], [3, 4, 0, inf], [5, 6, 0, 0.2]], dtype=np.float32
    )
    sem = np.array([10, 11, 12, 13], dtype=np.uint16)
    frame = Frame.from_raw(raw, sem, sem + 1)
    assert frame.dropped == 2
    assert frame.kept is not None and frame.kept.tolist() == [True, False, False, True]
    np.testing.assert_array_equal(frame.points, raw[[0, 3]])
    assert frame.semantic is not None and frame.semantic.tolist() == [10, 13]
    assert frame.instance is not None and frame.instance.tolist() == [11, 14]
    # an augmentation's new frame cannot carry a mask of other points
    fewer = replace(frame, points=frame.points[:1], semantic=None, instance=None)
    assert fewer.kept is None and fewer.dropped == 2
    assert Frame.from_raw(raw[[0, 3]]).kept is None


def _nan_rows(path: Path, rows: slice) -> npt.NDArray[np.bool_]:
    """Make ``rows`` of the scan at ``path`` non-finite; returns which points stay finite."""
    pts = read_scan(path).copy()
    pts[rows.start : rows.start + 4, 0] = np.nan  # x
    pts[rows.start + 4 : rows.stop, 3] = np.inf  # remission
    write_scan(path, pts)
    return np.isfinite(pts).all(axis=1)


class _OccupiedIsMoving(torch.nn.Module):
    """Stand-in motion head: a cell is moving where frame t has a point (its log_density)."""

    def forward(self, frames: torch.Tensor) -> dict[str, torch.Tensor]:
        density = frames[:, 0, 2]  # (B, H, W)
        return {"logits": torch.stack([-density, density], dim=1)}


class _Module:
    """What ``_write_predictions`` reads of a training module: ``model`` and ``eval``."""

    def __init__(self) -> None:
        from bevmtl.models.multitask import MultiTaskModel
        from bevmtl.tasks import MotionSegTask

        self.model = MultiTaskModel({"motion": MotionSegTask(_OccupiedIsMoving())})

    def eval(self) -> _Module:
        return self


def test_eval_writes_one_value_per_point_of_the_bin(tmp_path: Path) -> None:
    from bevmtl.cli.eval import _write_predictions

    seq = write_sequence(tmp_path / "data", num_scans=3, num_points=100, seed=1)
    finite = _nan_rows(seq.path / "velodyne" / "000001.bin", slice(10, 17))
    dm = BEVDataModule(
        str(tmp_path / "data"),
        splits={"train": ["00"], "val": ["00"]},
        test_split="val",
        min_moving_points=0,
        batch_size=2,
    )
    sample = dm.dataset("val")[1]
    assert sample["meta"]["num_points"] == 93 and sample["meta"]["num_raw_points"] == 100
    assert sample["meta"]["point_kept"].tolist() == finite.tolist()
    assert "point_kept" not in dm.dataset("val")[0]["meta"]
    dm.setup("test")
    n, _ = _write_predictions(_Module(), dm, tmp_path / "pred")
    assert n == 3
    for i in range(3):
        sem, _ = read_label(
            tmp_path / "pred" / "sequences" / "00" / "predictions" / f"{i:06d}.label"
        )
        assert len(sem) == 100  # every point of the .bin, the 7 non-finite ones included
        # every finite point lies inside the grid, in an occupied (so "moving") cell
        want = np.where(finite, RAW_MOVING, RAW_STATIC) if i == 1 else np.full(100, RAW_MOVING)
        np.testing.assert_array_equal(sem, want)
    # the heights travel with the cells: the finite points' z, the file's order
    raw = read_scan(seq.path / "velodyne" / "000001.bin")
    np.testing.assert_array_equal(sample["point_z"].numpy(), raw[finite, 2])
    # with the ground rule (0.05 m over the lowest point within 41 x 41 cells: these scans are
    # sparse), by brute force over the .bin's points; the non-finite ones (no height) static
    dm.setup("test")
    module = _Module()
    module.model.tasks["motion"].set_decode_options({"ground_clearance": 0.05, "ground_window": 41})
    _write_predictions(module, dm, tmp_path / "ground")
    grid = dm.dataset("val").encoder.grid
    for i in range(3):
        sem, _ = read_label(
            tmp_path / "ground" / "sequences" / "00" / "predictions" / f"{i:06d}.label"
        )
        pts = read_scan(seq.path / "velodyne" / f"{i:06d}.bin")
        ok = np.isfinite(pts).all(axis=1)
        cell = np.full(len(pts), -1)
        cell[ok] = grid.linear_index(pts[ok])
        row, col = np.divmod(cell, grid.shape[1])
        want = np.zeros(len(pts), dtype=bool)
        for j in np.flatnonzero(cell >= 0):
            near = (cell >= 0) & (abs(row - row[j]) <= 20) & (abs(col - col[j]) <= 20)
            want[j] = pts[j, 2] - pts[near, 2].min() > 0.05
        assert 0 < np.count_nonzero(want) < np.count_nonzero(ok)
        np.testing.assert_array_equal(sem, np.where(want, RAW_MOVING, RAW_STATIC))


def test_raw_point_values_spread_a_sample_over_the_bin() -> None:
    from bevmtl.data.datamodule import raw_point_values
    from bevmtl.data.semantickitti import DataError

    kept = torch.tensor([True, False, True, True, False])
    meta = {"sequence": "00", "frame": 7, "point_kept": kept}
    out = raw_point_values(torch.tensor([1.0, 2.0, 3.0]), meta, math.nan)
    np.testing.assert_array_equal(out.numpy(), [1.0, np.nan, 2.0, 3.0, np.nan])
    cells = raw_point_values(torch.tensor([[4], [5], [6]]), meta, -1)  # trailing axes kept
    assert cells.tolist() == [[4], [-1], [5], [6], [-1]]
    values = torch.tensor([1.0, 2.0])
    assert raw_point_values(values, {"sequence": "00", "frame": 7}, math.nan) is values
    with pytest.raises(DataError, match="sequence 00 scan 7: 2 per-point values for 3 kept"):
        raw_point_values(values, meta, math.nan)


# ============================================================================ 3. stale caches


class _CountingEncoder:
    def __init__(self, encoder: BEVEncoder) -> None:
        self.encoder, self.calls = encoder, 0

    def encode_window(self, *args: Any, **kwargs: Any) -> Any:
        self.calls += 1
        return self.encoder.encode_window(*args, **kwargs)


def _rewrite(path: Path, points: npt.NDArray[np.float32], labels: int | None = None) -> None:
    write_scan(path, points)
    if labels is not None:
        lab = path.parents[1] / "labels" / f"{path.stem}.label"
        write_label(lab, np.full(labels, 40, np.uint16))
    st = path.stat()  # a later mtime even on a coarse clock (same-size rewrites)
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 2_000_000_000))


def _dataset(root: Path, cache: Path) -> WindowDataset:
    index = SemanticKITTIIndex(root, split="train", num_frames=2, splits={"train": ["00"]})
    ds = WindowDataset(index, BEVEncoder(), MotionLabelMap.default(), cache_dir=cache)
    ds.encoder = _CountingEncoder(ds.encoder)  # type: ignore[assignment]
    return ds


def test_sample_cache_follows_changed_input_files(tmp_path: Path) -> None:
    seq = write_sequence(tmp_path / "data", num_scans=3, num_points=100)
    ds = _dataset(tmp_path / "data", tmp_path / "cache")
    assert ds[1]["meta"]["num_points"] == 100
    assert ds[1]["meta"]["num_points"] == 100
    assert ds.encoder.calls == 1  # type: ignore[attr-defined]  # the second read: the cache
    # frame t changes (36466 -> 36683 points in the report; here 100 -> 130)
    rng = np.random.default_rng(5)
    xy = rng.uniform([1, -15], [40, 15], (130, 2))
    new = np.column_stack([xy, np.zeros((130, 2))]).astype(np.float32)
    _rewrite(seq.path / "velodyne" / "000001.bin", new, labels=130)
    sample = ds[1]
    assert sample["meta"]["num_points"] == 130 and len(sample["point_cells"]) == 130
    assert ds.encoder.calls == 2  # type: ignore[attr-defined]
    # a past frame changes, same size: frame t-1 of the window is re-rasterised
    old_past = sample["bev"][1].clone()
    _rewrite(seq.path / "velodyne" / "000000.bin", new[:100] + np.float32(0.5))
    assert not torch.equal(ds[1]["bev"][1], old_past)
    # poses.txt changes under the running dataset: its sequence reads the new poses, and the
    # cache entry is rewritten with them
    before = ds[2]["bev"][1].clone()
    poses = np.stack([lidar_pose(i) for i in range(3)])
    poses[1, 0, 3] += 3.0
    write_poses(seq.path / "poses.txt", velo_to_cam_poses(poses, KITTI_TR_SEQ00))
    after = ds[2]["bev"][1].clone()
    assert not torch.equal(after, before)
    fresh = _dataset(tmp_path / "data", tmp_path / "other-cache")[2]["bev"][1]
    assert torch.equal(after, fresh)  # what a run without a cache computes
    again = _dataset(tmp_path / "data", tmp_path / "cache")
    assert torch.equal(again[2]["bev"][1], after)
    assert again.encoder.calls == 0  # type: ignore[attr-defined]  # a new run: from the cache


def test_a_cached_sample_without_point_heights_is_made_again(tmp_path: Path) -> None:
    """Cache files written before samples carried ``point_z`` lack it: they are recomputed
    and rewritten, not read half-filled."""
    write_sequence(tmp_path / "data", num_scans=3, num_points=100)
    ds = _dataset(tmp_path / "data", tmp_path / "cache")
    want = ds[1]["point_z"]
    [path] = (tmp_path / "cache").rglob("*.npz")
    with np.load(path) as z:
        old = {k: z[k] for k in z.files if k != "point_z"}
    np.savez(path, **old)
    again = _dataset(tmp_path / "data", tmp_path / "cache")
    assert torch.equal(again[1]["point_z"], want)
    assert again.encoder.calls == 1  # type: ignore[attr-defined]
    with np.load(path) as z:
        assert "point_z" in z.files
    assert torch.equal(_dataset(tmp_path / "data", tmp_path / "cache")[1]["point_z"], want)


def test_class_frequencies_and_filter_caches_follow_scans(tmp_path: Path) -> None:
    seq = write_sequence(tmp_path / "data", num_scans=3, num_points=200)

    def module(cache: Path) -> BEVDataModule:
        return BEVDataModule(
            str(tmp_path / "data"),
            splits={"train": ["00"], "val": ["00"]},
            min_moving_points=0,
            cache_dir=str(cache),
        )

    first = module(tmp_path / "cache").class_frequencies()
    dm = module(tmp_path / "cache")
    index = dm._index("train")
    labels_fp, inputs_fp = dm._labels_fingerprint(index), dm._inputs_fingerprint(index)
    # same labels, points moved: the cells (and so the frequencies) change
    pts = read_scan(seq.path / "velodyne" / "000000.bin").copy()
    pts[:, :2] = [10.05, 0.05]  # every point in one cell
    _rewrite(seq.path / "velodyne" / "000000.bin", pts)
    assert dm._labels_fingerprint(index) == labels_fp  # what the moving counts depend on
    assert dm._inputs_fingerprint(index) != inputs_fp  # augmented filter, class frequencies
    cached = module(tmp_path / "cache").class_frequencies()
    fresh = module(tmp_path / "other").class_frequencies()
    assert cached == fresh and cached != first


# ============================================================================ 4. BEV encoder


def test_encoder_drops_non_finite_points_and_keeps_channels_finite() -> None:
    enc = BEVEncoder(channels=CHANNELS)
    nan, inf = np.nan, np.inf
    pts = np.array(
        [
            [1.05, 0.05, 0.27, 0.5],  # row 10, col 160, height (0.27 + 2.73) / 4 = 0.75
            [1.07, 0.07, -0.73, nan],  # same cell, NaN remission: dropped
            [inf, 0.05, 0.27, 0.5],  # dropped
            [1e30, 0.0, 0.0, 0.5],  # finite, far outside
            [nan, nan, nan, nan],  # dropped
        ],
        dtype=np.float32,
    )
    sem = np.array([10, 252, 30, 30, 30], dtype=np.uint16)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = enc.encode(pts, semantic=sem)
    assert out.dropped == 3 and out.num_points == 5
    assert out.cells.tolist() == [10 * 320 + 160, -1, -1, -1, -1]
    assert np.isfinite(out.bev).all() and out.bev.min() >= 0 and out.bev.max() <= 1
    want = {
        "max_height": 0.75,
        "max_intensity": 0.5,
        "log_density": 1 / 6,  # ln 2 / ln 64: one point
        "mean_height": 0.75,
        "mean_intensity": 0.5,
        "min_height": 0.75,
        "occupancy": 1.0,
        "semantic_vehicle": 1.0,
        "semantic_person": 0.0,
        "semantic_two_wheeler": 0.0,
        "free_space": 0.0,  # one scan: nothing to compare with
        "vacated": 0.0,
    }
    for k, name in enumerate(CHANNELS):
        assert out.bev[k, 10, 160] == pytest.approx(want[name], abs=1e-6), name
        assert np.count_nonzero(out.bev[k]) == (1 if want[name] else 0), name


def test_encoder_huge_coordinates_with_a_transform_and_the_height_bound() -> None:
    grid = BEVGrid(z_range=(-1.9, 0.25))
    enc = BEVEncoder(grid=grid, channels=("max_height", "max_intensity", "log_density"))
    c, s = math.cos(0.5), math.sin(0.5)
    rot = np.array([[c, -s, 0, 1.0], [s, c, 0, 2.0], [0, 0, 1, 0.5], [0, 0, 0, 1]])
    huge = np.array([[1e308, -1e308, 1e308, 1.0], [1.0, 0.0, 0.0, np.inf]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow warning either
        out = enc.encode(huge, transform=rot)
        assert enc.cell_index(huge).tolist() == [-1, 10 * 320 + 160]  # x 1.0, y 0.0
    assert out.dropped == 1 and not out.bev.any()
    # z just below z_max: float32 rounding gives (0.25 + 1.9) * (1 / 2.15) > 1 unclipped
    top = np.array([[1.05, 0.05, np.nextafter(0.25, -np.inf), 1.0]])
    bev = enc.encode(top).bev
    assert bev[0].max() == 1.0 and np.isfinite(bev).all()


def test_encode_window_with_non_finite_frames() -> None:
    enc = BEVEncoder()
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(0, 48, (50, 2)), np.zeros((50, 2))]).astype(np.float32)
    bad = pts.copy()
    bad[:49] = np.nan  # one finite point left
    sem = np.full(50, 252, np.uint16)
    frames = (Frame(bad, sem, sem), Frame(pts, sem, sem))
    window = Window("x", (1, 0), frames, np.stack([lidar_pose(1), lidar_pose(0)]), (False, False))
    out = enc.encode_window(window)
    assert out.dropped == 49 and (out.cells[:49] == -1).all()
    assert np.isfinite(out.bev).all() and out.bev.max() <= 1
    assert out.motion is not None and set(np.unique(out.motion)) <= {1, 255}


def test_streaming_reports_dropped_points_and_refuses_a_scan_with_none_finite(
    occupancy_segmenter: Any,
) -> None:
    seg = occupancy_segmenter()
    rng = np.random.default_rng(1)
    xy = rng.uniform([1, -15], [40, 15], (20, 2))  # inside the default grid
    pts = np.column_stack([xy, np.zeros((20, 2))]).astype(np.float32)
    pts[:3, 3] = np.nan
    first = seg.step(pts, lidar_pose(0))
    assert first.dropped == 3
    moving = first.points["motion"]["moving"].tolist()
    assert moving == [False] * 3 + [True] * 17  # occupied cells are "moving"
    for scan, needle in ((np.full((20, 4), np.nan), "no finite point"), (pts[:0], "no point")):
        with pytest.raises(DataError, match=needle):
            seg.step(scan, lidar_pose(1))
        assert seg.history == 1  # the stream did not advance
    assert seg.step(pts[3:], lidar_pose(1)).padded == (False, False, True)


# ============================================================================ 5. bevmtl-infer


@pytest.fixture
def infer_env(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, occupancy_segmenter: Any
) -> dict[str, Any]:
    """A 5-scan sequence and ``--ckpt`` answered by the occupancy segmenter (calls recorded)."""
    from bevmtl.infer import StreamingSegmenter

    calls: list[dict[str, Any]] = []

    def from_checkpoint(cls: type, path: Path, **kwargs: Any) -> StreamingSegmenter:
        calls.append({"path": path, **kwargs})
        return occupancy_segmenter()

    monkeypatch.setattr(StreamingSegmenter, "from_checkpoint", classmethod(from_checkpoint))
    seq = write_sequence(tmp_path / "data", num_scans=5, num_points=100)
    out = tmp_path / "out"
    argv = ["--ckpt", str(tmp_path / "m.ckpt"), "--sequence", str(seq.path), "--out", str(out)]
    return {"seq": seq.path, "out": out / "sequences" / "00", "argv": argv, "calls": calls}


def _summary(env: dict[str, Any]) -> dict[str, Any]:
    return json.loads((env["out"] / "infer_summary.json").read_text())


def _labels(env: dict[str, Any]) -> list[str]:
    pred = env["out"] / "predictions"
    return sorted(p.name for p in pred.iterdir()) if pred.is_dir() else []


def _run_fails(env: dict[str, Any], capsys: Any, *extra: str) -> str:
    from bevmtl.cli.infer import main

    with pytest.raises(SystemExit) as exc:
        main([*env["argv"], *extra])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("bevmtl-infer: error: ") and err.count("\n") == 1, err
    return err


def test_infer_stop_on_a_corrupt_scan_writes_nothing_but_the_summary(
    infer_env: dict[str, Any], capsys: Any
) -> None:
    (infer_env["seq"] / "velodyne" / "000002.bin").write_bytes(bytes(17))
    err = _run_fails(infer_env, capsys)
    assert "000002.bin: size 17 bytes" in err
    assert infer_env["calls"] == [] and _labels(infer_env) == []  # checked before the model
    summary = _summary(infer_env)
    assert summary["completed"] is False and summary["scans_done"] == 0
    assert "000002.bin" in summary["failed"]["reason"]
    assert not (infer_env["out"] / "infer.complete").exists()


def test_infer_skip_records_the_scan_and_keeps_going(
    infer_env: dict[str, Any], capsys: Any
) -> None:
    from bevmtl.cli.infer import main

    (infer_env["seq"] / "velodyne" / "000002.bin").write_bytes(bytes(17))
    finite = _nan_rows(infer_env["seq"] / "velodyne" / "000003.bin", slice(0, 6))
    stale = infer_env["out"] / "predictions" / "000002.label"
    stale.parent.mkdir(parents=True)
    stale.write_bytes(bytes(8))  # from an earlier run
    args = [
        *infer_env["argv"],
        "--on-error",
        "skip",
        "--trust-target",
        "a.B",
        "--trust-target",
        "c",
    ]
    assert main(args) == 0
    assert "skipped 1 of 5 scans" in capsys.readouterr().err
    assert infer_env["calls"][0]["trusted_targets"] == ["a.B", "c"]
    assert _labels(infer_env) == ["000000.label", "000001.label", "000003.label", "000004.label"]
    for name in _labels(infer_env):
        sem, _ = read_label(infer_env["out"] / "predictions" / name)
        want = np.where(finite, RAW_MOVING, RAW_STATIC) if name == "000003.label" else RAW_MOVING
        np.testing.assert_array_equal(sem, np.broadcast_to(want, (100,)))
    summary = _summary(infer_env)
    assert summary["completed"] is True and summary["on_error"] == "skip"
    assert (summary["scans_total"], summary["scans_done"], summary["scans_skipped"]) == (5, 4, 1)
    (skipped,) = summary["skipped"]
    assert skipped["frame"] == "000002" and skipped["file"].endswith("velodyne/000002.bin")
    assert "not a multiple of 16" in skipped["reason"]
    assert summary["dropped_points"] == 6 and summary["history_after_skip"] == "kept"
    assert (infer_env["out"] / "infer.complete").is_file()


def test_infer_stop_mid_run_leaves_an_incomplete_summary(
    infer_env: dict[str, Any], capsys: Any
) -> None:
    from bevmtl.cli.infer import main

    assert main(infer_env["argv"]) == 0
    assert (infer_env["out"] / "infer.complete").is_file()
    capsys.readouterr()
    for name in _labels(infer_env):
        (infer_env["out"] / "predictions" / name).unlink()
    write_scan(infer_env["seq"] / "velodyne" / "000002.bin", np.full((100, 4), np.nan))
    err = _run_fails(infer_env, capsys)
    assert "no finite point" in err
    assert _labels(infer_env) == ["000000.label", "000001.label"]
    summary = _summary(infer_env)
    assert summary["completed"] is False and summary["scans_done"] == 2
    assert (
        summary["failed"]["frame"] == "000002" and "no finite point" in summary["failed"]["reason"]
    )
    assert not (infer_env["out"] / "infer.complete").exists()  # the earlier run's is gone


def test_infer_checks_the_sequence_before_loading_the_model(
    infer_env: dict[str, Any], capsys: Any
) -> None:
    poses = np.stack([lidar_pose(i) for i in range(3)])
    write_poses(infer_env["seq"] / "poses.txt", velo_to_cam_poses(poses, KITTI_TR_SEQ00))
    assert "3 poses for 5 scans" in _run_fails(infer_env, capsys)
    assert infer_env["calls"] == [] and _labels(infer_env) == []
    assert _summary(infer_env)["completed"] is False


# ============================================================================ 6. bevmtl-synth


def test_synth_short_sequences_still_move(tmp_path: Path) -> None:
    from bevmtl.cli.synth import main
    from bevmtl.data.synth import SynthConfig

    assert SynthConfig().quiet_frames == 15  # 100 frames: as configured
    assert SynthConfig(num_frames=24, quiet_length=12).quiet_frames == 12
    assert SynthConfig(num_frames=12).quiet_frames == 6  # at most half
    assert SynthConfig(num_frames=12, quiet_stretches=4).quiet_frames == 1
    assert SynthConfig(num_frames=2).quiet_frames == 0  # one step only: it must move
    root = tmp_path / "ds"
    assert main([str(root), "--frames", "12", "--azimuth", "256", "--no-progress"]) == 0
    for name in ("00", "01"):
        seq = SemanticKITTISequence(root / "sequences" / name)
        assert len(seq) == 12
        moving = [
            int(((s >= 251) & (s <= 259)).sum()) for s in (seq.labels(i)[0] for i in range(12))
        ]
        assert sum(moving) > 0, moving
        assert sum(m == 0 for m in moving) >= 1  # the (shortened) quiet stretch is there
