"""The readers, compensation and rasterisation on real KITTI / SemanticKITTI files.

The files live in ``../shared/data`` (see its SOURCES.md); every test skips when it is absent.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from bevmtl.data.bev import BEVEncoder
from bevmtl.data.labels import IGNORE, STATIC, MotionLabelMap
from bevmtl.data.motion import compensate, compensate_window
from bevmtl.data.semantickitti import (
    SemanticKITTISequence,
    load_window,
    read_calib,
    read_calib_tr,
    read_label,
    read_poses,
    read_scan,
)
from bevmtl.geometry import BEVGrid

pytestmark = pytest.mark.realdata

KITTI00_POINTS = (124668, 124605, 124478, 124167, 123969, 123924)
POSES_FILES = ("poses.txt", "poses_icp_derived.txt")
#: SemanticKITTI's own (SuMa) poses of KITTI 00 scans 0-5: the poses its users have.
SEMANTICKITTI_POSES = "poses_semantickitti.txt"
#: Non-ground rule for the overlap checks: the sensor is 1.73 m above the road, so z > -1.4 m in
#: the LiDAR frame keeps walls, poles, trunks, cars and drops the road surface.
NON_GROUND_Z = -1.4


@pytest.fixture(scope="module")
def kitti00(shared_data: Path) -> Path:
    return shared_data / "kitti-odometry-seq00" / "sequences" / "00"


@pytest.fixture(scope="module")
def mmdet_seq(shared_data: Path) -> Path:
    return shared_data / "mmdet3d-semantickitti-sample" / "sequences" / "00"


@pytest.fixture(scope="module")
def kitti00_scans(kitti00: Path) -> list[npt.NDArray[np.float32]]:
    return [read_scan(kitti00 / "velodyne" / f"{i:06d}.bin") for i in range(6)]


# ============================================================================ files


def test_kitti00_scans(kitti00: Path, kitti00_scans: list[npt.NDArray[np.float32]]) -> None:
    assert [len(s) for s in kitti00_scans] == list(KITTI00_POINTS)
    for i, scan in enumerate(kitti00_scans):
        assert scan.dtype == np.float32
        assert scan.shape[1] == 4
        assert (kitti00 / "velodyne" / f"{i:06d}.bin").stat().st_size == 16 * len(scan)
        assert np.isfinite(scan).all()
        assert scan[:, 3].min() == np.float32(0.0)
        assert scan[:, 3].max() == np.float32(0.99)
        # A 64-beam scan around the car: ~80 m range, mostly below the sensor.
        rng = np.linalg.norm(scan[:, :3], axis=1)
        assert 79.0 < rng.max() < 81.0
        assert np.median(scan[:, 2]) < 0.0


def test_kitti00_sequence(kitti00: Path, kitti00_scans: list[npt.NDArray[np.float32]]) -> None:
    seq = SemanticKITTISequence(kitti00)
    assert len(seq) == 6
    assert seq.frame_ids == [0, 1, 2, 3, 4, 5]
    assert not seq.has_labels
    for i in range(6):
        np.testing.assert_array_equal(seq.scan(i), kitti00_scans[i])
    assert seq.dropped == {}
    w = load_window(seq, 2, 3)
    assert w.frame_ids == (2, 1, 0)
    assert w.frames[0].semantic is None


def test_kitti00_calib(kitti00: Path) -> None:
    calib = read_calib(kitti00 / "calib.txt")
    assert sorted(calib) == ["P0", "P1", "P2", "P3", "Tr"]
    assert calib["P0"][0, 0] == 718.856
    tr = read_calib_tr(kitti00 / "calib.txt")
    assert tr[0, 0] == 4.276802385584e-04
    assert tr[0, 1] == -9.999672484946e-01
    np.testing.assert_array_equal(tr[3], [0, 0, 0, 1])
    np.testing.assert_allclose(tr[:3, :3] @ tr[:3, :3].T, np.eye(3), atol=1e-6)
    # LiDAR forward (x) is camera forward (z) to within 0.5 degrees.
    assert tr[2, 0] > np.cos(np.radians(0.5))


@pytest.mark.parametrize(
    ("poses_file", "step01", "dist05"),
    # Forward motion of the LiDAR: official ground truth 0.86 m/scan (4.30 m over 0 -> 5);
    # the ICP poses derived from the scans 0.68 m for 0 -> 1 and 3.56 m over 0 -> 5.
    [("poses.txt", 0.859, 4.299), ("poses_icp_derived.txt", 0.680, 3.563)],
)
def test_kitti00_poses(kitti00: Path, poses_file: str, step01: float, dist05: float) -> None:
    raw = read_poses(kitti00 / poses_file)
    assert raw.shape == (6, 4, 4)
    assert raw.dtype == np.float64
    np.testing.assert_allclose(raw[0], np.eye(4), atol=1e-6)
    seq = SemanticKITTISequence(kitti00, poses_file=poses_file)
    poses = seq.poses
    assert poses.shape == (6, 4, 4)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-6)
    np.testing.assert_array_equal(poses[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (6, 1)))
    for p in poses:
        np.testing.assert_allclose(p[:3, :3] @ p[:3, :3].T, np.eye(3), atol=1e-5)
    xyz = poses[:, :3, 3]
    assert np.all(np.diff(xyz[:, 0]) > 0.5)  # driving forward along the LiDAR's x
    assert np.abs(xyz[:, 1:]).max() < 0.3
    assert xyz[1, 0] == pytest.approx(step01, abs=2e-3)
    assert np.linalg.norm(xyz[5]) == pytest.approx(dist05, abs=5e-3)


def test_kitti00_poses_files_differ(kitti00: Path) -> None:
    official = SemanticKITTISequence(kitti00).poses
    derived = SemanticKITTISequence(kitti00, poses_file="poses_icp_derived.txt").poses
    gap = np.linalg.norm(official[:, :3, 3] - derived[:, :3, 3], axis=1)
    assert gap[0] < 1e-6
    assert gap[5] > 0.5  # 4.30 m vs 3.56 m travelled


def test_mmdet3d_sample_labels(mmdet_seq: Path) -> None:
    seq = SemanticKITTISequence(mmdet_seq)
    assert seq.has_labels
    frame = seq.frame(0)
    assert frame.points.shape == (50, 4)
    assert frame.points[:, 3].max() == np.float32(0.67)
    assert frame.semantic is not None and frame.instance is not None
    ids, counts = np.unique(frame.semantic, return_counts=True)
    assert dict(zip(ids.tolist(), counts.tolist(), strict=True)) == {
        0: 2,
        50: 25,
        52: 1,
        70: 17,
        71: 3,
        80: 2,
    }
    assert not frame.instance.any()
    raw = np.fromfile(mmdet_seq / "labels" / "000000.label", dtype=np.uint32)
    np.testing.assert_array_equal(raw, frame.semantic)  # instance bits all zero
    motion = MotionLabelMap.default().motion(frame.semantic)
    assert int((motion == IGNORE).sum()) == 2
    assert int((motion == STATIC).sum()) == 48  # no moving labels in this sample


def test_mmdet3d_points_are_rows_of_kitti00_scan0(
    shared_data: Path, mmdet_seq: Path, kitti00_scans: list[npt.NDArray[np.float32]]
) -> None:
    rows_file = shared_data / "mmdet3d-semantickitti-sample" / "row_index_in_kitti00_000000.txt"
    rows = np.array([int(line) for line in rows_file.read_text().split()])
    assert rows.shape == (50,)
    assert len(np.unique(rows)) == 50
    sample = read_scan(mmdet_seq / "velodyne" / "000000.bin")
    sem, _ = read_label(mmdet_seq / "labels" / "000000.label", num_points=len(sample))
    full = kitti00_scans[0]
    np.testing.assert_array_equal(full[rows].view(np.uint32), sample.view(np.uint32))
    assert rows.max() < 10_000  # all from the first 10,000 rows (SOURCES.md)
    # Reading the full scan through a labelled sequence would need one label per row.
    assert len(sem) == 50 < len(full)


# ============================================================================ compensation


def non_ground_cells(points: npt.NDArray[np.floating], grid: BEVGrid) -> npt.NDArray[np.bool_]:
    """``(H * W,) bool`` occupancy of the grid by points with z > NON_GROUND_Z."""
    idx = grid.linear_index(points[points[:, 2] > NON_GROUND_Z])
    occ = np.zeros(grid.num_cells, dtype=bool)
    occ[idx[idx >= 0]] = True
    return occ


def iou(a: npt.NDArray[np.bool_], b: npt.NDArray[np.bool_]) -> float:
    return float((a & b).sum() / (a | b).sum())


def test_compensation_aligns_real_consecutive_scans(kitti00: Path) -> None:
    # Measured on these scans (z > -1.4 m, default grid, scan t vs scan t-1, t = 1..5):
    #   uncompensated          0.240 0.226 0.227 0.212 0.218  (mean 0.225)
    #   official poses.txt     0.390 0.399 0.407 0.417 0.437  (mean 0.410)
    #   poses_icp_derived.txt  0.548 0.553 0.552 0.559 0.543  (mean 0.551)
    grid = BEVGrid()
    seqs = {name: SemanticKITTISequence(kitti00, poses_file=name) for name in POSES_FILES}
    scans = [seqs["poses.txt"].scan(i) for i in range(6)]
    table: dict[str, list[float]] = {"none": [], **{name: [] for name in POSES_FILES}}
    for t in range(1, 6):
        current = non_ground_cells(scans[t], grid)
        table["none"].append(iou(current, non_ground_cells(scans[t - 1], grid)))
        for name, seq in seqs.items():
            moved = compensate(scans[t - 1], seq.poses[t - 1], seq.poses[t])
            table[name].append(iou(current, non_ground_cells(moved, grid)))
    for name, values in table.items():
        print(
            f"non-ground BEV IoU t vs t-1, {name:22s}",
            np.round(values, 3),
            f"{np.mean(values):.3f}",
        )
    none, official, derived = (np.array(table[k]) for k in ("none", *POSES_FILES))
    assert np.all(official > none + 0.10)
    assert np.all(derived > official + 0.06)
    assert none.mean() < 0.28
    assert official.mean() > 0.37
    assert derived.mean() > 0.50


def test_compensation_over_two_scans_through_windows(kitti00: Path) -> None:
    # Measured (t vs t-2, t = 2..5): uncompensated 0.163 0.155 0.150 0.139; official
    # 0.286 0.295 0.293 0.307 (its per-scan error accumulates); derived 0.537 0.525 0.528 0.526.
    grid = BEVGrid()
    result: dict[str, list[tuple[float, float]]] = {}
    for name in POSES_FILES:
        seq = SemanticKITTISequence(kitti00, poses_file=name)
        rows = []
        for t in range(2, 6):
            window = load_window(seq, t, 3)
            done = compensate_window(window)
            current = non_ground_cells(done.frames[0].points, grid)
            rows.append(
                (
                    iou(current, non_ground_cells(window.frames[2].points, grid)),
                    iou(current, non_ground_cells(done.frames[2].points, grid)),
                )
            )
        result[name] = rows
        print(f"non-ground BEV IoU t vs t-2, {name:22s}", np.round(rows, 3).tolist())
    official = np.array(result["poses.txt"])
    derived = np.array(result["poses_icp_derived.txt"])
    np.testing.assert_array_equal(official[:, 0], derived[:, 0])  # same raw scans
    assert np.all(official[:, 1] > official[:, 0] + 0.08)
    assert np.all(derived[:, 1] > official[:, 1] + 0.15)
    assert derived[:, 1].mean() > 0.48


@pytest.mark.parametrize("t", [0, 1, 5])
def test_encode_window_equals_compensate_then_encode(kitti00: Path, t: int) -> None:
    seq = SemanticKITTISequence(kitti00, poses_file="poses_icp_derived.txt")
    enc = BEVEncoder()
    window = load_window(seq, t, 3)
    folded = enc.encode_window(window)
    explicit = np.stack([enc.encode(f.points).bev for f in compensate_window(window).frames])
    assert folded.bev.shape == (3, enc.num_channels, *enc.grid.shape)
    assert folded.padded == window.padded
    assert folded.motion is None  # no labels in this sequence
    # Observed bit-identical; allow a handful of cells for float32 rounding at cell edges on
    # other BLAS builds (a point 1 ulp from a boundary may land in the neighbour).
    differ = (folded.bev != explicit).any(axis=1)
    assert differ.mean(axis=(1, 2)).max() < 1e-4
    np.testing.assert_array_equal(folded.bev[0], explicit[0])
    np.testing.assert_array_equal(folded.cells, enc.encode(window.frames[0].points).cells)
    raw = enc.encode_window(window, compensate=False).bev
    np.testing.assert_array_equal(raw[0], folded.bev[0])
    if t == 0:  # every frame is scan 0: padded copies, nothing to compensate
        np.testing.assert_array_equal(folded.bev[1], folded.bev[0])
        np.testing.assert_array_equal(folded.bev[2], folded.bev[0])
        np.testing.assert_array_equal(raw, folded.bev)
        return
    if t == 1:  # (1, 0, 0): the padded frame repeats the compensated scan 0
        np.testing.assert_array_equal(folded.bev[2], folded.bev[1])
    # Not vacuous: compensation moves the past scans by 0.7-3.5 m, so occupancy changes a lot.
    for k in range(1, 3):
        changed = (raw[k].any(axis=0) != folded.bev[k].any(axis=0)).mean()
        print(f"t={t} frame {k}: occupancy changed by compensation in {changed:.3f} of cells")
        assert changed > 0.05


# ------------------------------------------------ SemanticKITTI's poses and seq-08 moving people


def test_semantickitti_poses_compensate_better_than_the_official_ones(kitti00: Path) -> None:
    """SemanticKITTI's poses of KITTI 00 align consecutive real scans as well as the ICP
    poses derived here and far better than the official ground truth (non-ground BEV IoU of
    scan t with scan t-1 compensated, t = 1..5; measured 0.550 mean vs 0.410 official)."""
    grid = BEVGrid()
    seqs = {
        n: SemanticKITTISequence(kitti00, poses_file=n) for n in (*POSES_FILES, SEMANTICKITTI_POSES)
    }
    scans = [seqs[SEMANTICKITTI_POSES].scan(i) for i in range(6)]
    mean = {}
    for name, seq in seqs.items():
        values = []
        for t in range(1, 6):
            moved = compensate(scans[t - 1], seq.poses[t - 1], seq.poses[t])
            values.append(iou(non_ground_cells(scans[t], grid), non_ground_cells(moved, grid)))
        mean[name] = float(np.mean(values))
    assert mean[SEMANTICKITTI_POSES] > mean["poses.txt"] + 0.1
    assert abs(mean[SEMANTICKITTI_POSES] - mean["poses_icp_derived.txt"]) < 0.02
    assert mean[SEMANTICKITTI_POSES] > 0.53
    # the file holds rigid camera poses of the 6 scans, scan 0 at the origin
    poses = read_poses(kitti00 / SEMANTICKITTI_POSES)
    assert poses.shape == (6, 4, 4)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-6)


@pytest.fixture(scope="module")
def seq08(shared_data: Path) -> SemanticKITTISequence:
    return SemanticKITTISequence(shared_data / "semantickitti-seq08-pair" / "sequences" / "08")


#: (scan, points, moving-person points per instance) of the seq-08 pair, read off the files.
SEQ08 = ((720, 126661, {37: 10}), (1500, 126458, {6: 131, 7: 147}))


def test_seq08_labels_decode_to_real_moving_people(seq08: SemanticKITTISequence) -> None:
    """Label decoding on real files: semantic = low 16 bits, instance = high 16 bits; the only
    moving class in the pair is moving-person (254), which the MOS rule maps to moving."""
    assert seq08.frame_ids == [720, 1500]
    lm = MotionLabelMap.default()
    for i, (frame, num_points, people) in enumerate(SEQ08):
        assert seq08.frame_ids[i] == frame
        sem, inst = seq08.labels(i)
        assert len(sem) == len(inst) == len(seq08.scan(i)) == num_points
        raw = np.fromfile(seq08.path / "labels" / f"{frame:06d}.label", dtype=np.uint32)
        np.testing.assert_array_equal(sem, raw & 0xFFFF)
        np.testing.assert_array_equal(inst, raw >> 16)
        moving = lm.motion(sem) == 1
        np.testing.assert_array_equal(moving, sem == 254)
        ids, counts = np.unique(inst[moving], return_counts=True)
        assert dict(zip(ids.tolist(), counts.tolist(), strict=True)) == people
        assert np.all(lm.motion(sem[sem == 0]) == IGNORE)


def test_seq08_people_back_project_through_the_bev_grid(seq08: SemanticKITTISequence) -> None:
    """The two walkers of scan 1500 (12.5 m and 14.8 m away) light moving cells of the paper's
    grid; the cell mask back-projected to the points (the deployment path) gives every person
    point moving, and the moving-cell count equals the cells those points fall in."""
    import torch

    from bevmtl.tasks.motion import points_from_cells

    grid = BEVGrid()
    points = seq08.scan(1)
    sem, _ = seq08.labels(1)
    person = sem == 254
    rows, cols, inside = grid.points_to_cells(points)
    assert inside[person].all()  # both walkers are inside 0..48 m x -16..16 m
    cells = np.where(inside, rows * grid.shape[1] + cols, -1)
    mask = np.zeros(grid.num_cells, dtype=bool)
    mask[cells[person]] = True
    back = points_from_cells(torch.from_numpy(mask.reshape(grid.shape)), torch.from_numpy(cells))
    back = back.numpy()
    assert back[person].all()
    # static points sharing a person's cell are the only others marked moving
    shared = np.isin(cells, cells[person]) & ~person
    np.testing.assert_array_equal(back, person | shared)
    assert int(mask.sum()) == len(np.unique(cells[person])) > 20


def test_seq08_prediction_files_score_by_semantic_kitti_rules(
    seq08: SemanticKITTISequence, tmp_path: Path
) -> None:
    """Prediction files written as bevmtl writes them (9 static / 251 moving per point) and
    read back as semantic-kitti-api's evaluate_mos.py does (moving = raw 251..259, ignore 0/1 of
    the truth): the true mask scores IoU 1; marking 22 static points moving and missing one
    walker (147 points) gives the hand-computed IoU 131 / (278 + 22)."""
    from bevmtl.data.semantickitti import write_predictions

    sem, inst = seq08.labels(1)
    truth = sem == 254
    valid = sem > 1  # semantic-kitti-api ignores unlabeled (0) and outlier (1)

    def score(pred_moving: npt.NDArray[np.bool_], name: str) -> float:
        path = tmp_path / name / "001500.label"
        write_predictions(path, pred_moving)
        raw = np.fromfile(path, dtype=np.uint32) & 0xFFFF
        assert set(np.unique(raw).tolist()) <= {9, 251}
        pred = (raw >= 251) & (raw <= 259)
        tp = int((pred & truth & valid).sum())
        fp = int((pred & ~truth & valid).sum())
        fn = int((~pred & truth & valid).sum())
        return tp / (tp + fp + fn)

    assert score(truth, "exact") == 1.0
    wrong = truth & (inst != 7)  # walker 7 (147 points) missed
    static = np.flatnonzero(~truth & valid)[:22]
    wrong[static] = True
    assert score(wrong, "wrong") == pytest.approx(131 / (278 + 22))
