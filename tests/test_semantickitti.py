"""SemanticKITTI I/O (bevmtl/data/semantickitti.py) and atomic writes (bevmtl/fileio.py)."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest
from conftest import MakeSequence, SyntheticSequence, lidar_pose

from bevmtl.data.labels import MotionLabelMap
from bevmtl.data.semantickitti import (
    KITTI_TR_SEQ00,
    SPLITS,
    DataError,
    SemanticKITTIIndex,
    SemanticKITTISequence,
    cam_to_velo_poses,
    load_window,
    read_calib,
    read_calib_tr,
    read_label,
    read_poses,
    read_scan,
    velo_to_cam_poses,
    write_calib,
    write_label,
    write_poses,
    write_predictions,
    write_scan,
)
from bevmtl.fileio import atomic_dir, atomic_path, atomic_write_bytes, atomic_write_text

BEVMTL_DIR = Path(__import__("bevmtl").__file__).resolve().parent

# velodyne -> camera 0 as an exact axis permutation: x_cam = -y_velo, y_cam = -z_velo,
# z_cam = x_velo (the rotation part of the real KITTI Tr, rounded).
TR_PERM = np.array(
    [[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)


def translation(x: float, y: float, z: float) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = [x, y, z]
    return m


def pose_line(values: list[float] | list[str]) -> str:
    return " ".join(str(v) for v in values) + "\n"


def assert_data_error(
    err: pytest.ExceptionInfo[BaseException], path: Path, *fragments: str
) -> None:
    """A ``DataError`` (a ``ValueError``) raised by bevmtl itself, naming the file and problem."""
    assert isinstance(err.value, DataError)
    assert isinstance(err.value, ValueError)
    msg = str(err.value)
    assert str(path) in msg, msg
    for fragment in fragments:
        assert fragment in msg, f"{fragment!r} not in {msg!r}"
    # Raised by bevmtl's own check, not deep inside numpy.
    assert Path(str(err.traceback[-1].path)).resolve().is_relative_to(BEVMTL_DIR)


def seq_dir(tmp_path: Path, name: str = "00") -> Path:
    return tmp_path / "sequences" / name


# ============================================================================ scans


def test_scan_round_trip_is_bit_exact(tmp_path: Path) -> None:
    pts = np.array(
        [[1.0, 2.0, 3.0, 0.5], [-1.5, 0.0, 2.25, 1.0], [1e-7, -40.125, -1.73, 0.0]],
        dtype=np.float32,
    )
    path = tmp_path / "000000.bin"
    write_scan(path, pts)
    assert path.stat().st_size == 3 * 16
    out = read_scan(path)
    assert out.dtype == np.float32
    assert out.shape == (3, 4)
    np.testing.assert_array_equal(out.view(np.uint32), pts.view(np.uint32))


def test_read_scan_reads_little_endian_float32_rows(tmp_path: Path) -> None:
    # Written by hand, not by write_scan: 2 points as raw little-endian float32.
    path = tmp_path / "000000.bin"
    np.array([10.0, -2.0, 0.5, 0.25, 3.0, 4.0, -1.0, 0.0], dtype="<f4").tofile(path)
    np.testing.assert_array_equal(read_scan(path), [[10.0, -2.0, 0.5, 0.25], [3.0, 4.0, -1.0, 0.0]])


def test_write_scan_casts_float64_to_float32(tmp_path: Path) -> None:
    path = tmp_path / "a.bin"
    write_scan(path, np.array([[0.1, 0.2, 0.3, 0.4]], dtype=np.float64))
    np.testing.assert_array_equal(read_scan(path), np.float32([[0.1, 0.2, 0.3, 0.4]]))


@pytest.mark.parametrize("shape", [(5, 3), (5, 5), (20,)])
def test_write_scan_rejects_wrong_shape(tmp_path: Path, shape: tuple[int, ...]) -> None:
    path = tmp_path / "a.bin"
    with pytest.raises(ValueError, match=r"shape \(N, 4\)"):
        write_scan(path, np.zeros(shape))
    assert not path.exists()


@pytest.mark.parametrize(
    ("size", "fragments"),
    [
        (17, ("size 17 bytes", "not a multiple of 16")),
        (20, ("size 20 bytes", "not a multiple of 16")),
        (1994690, ("not a multiple of 16",)),  # a real scan + 2 stray bytes
        (0, ("empty scan", "0 points")),
    ],
)
def test_read_scan_bad_size(tmp_path: Path, size: int, fragments: tuple[str, ...]) -> None:
    path = tmp_path / "000000.bin"
    path.write_bytes(b"\0" * size)
    with pytest.raises(DataError) as err:
        read_scan(path)
    assert_data_error(err, path, *fragments)


def test_read_scan_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.bin"
    with pytest.raises(DataError) as err:
        read_scan(path)
    assert_data_error(err, path, "scan file not found")


# ============================================================================ labels


def test_read_label_splits_semantic_low_and_instance_high_bits(tmp_path: Path) -> None:
    words = np.array(
        [(7 << 16) | 252, 40, (0xFFFF << 16) | 9, 0xFFFF, (1 << 16) | 0], dtype=np.uint32
    )
    path = tmp_path / "000000.label"
    words.tofile(path)
    sem, inst = read_label(path)
    assert sem.dtype == np.uint16
    assert inst.dtype == np.uint16
    np.testing.assert_array_equal(sem, [252, 40, 9, 0xFFFF, 0])
    np.testing.assert_array_equal(inst, [7, 0, 0xFFFF, 0, 1])


def test_write_label_packs_instance_into_high_bits(tmp_path: Path) -> None:
    path = tmp_path / "a.label"
    write_label(path, [252, 40, 9], [7, 0, 3])
    np.testing.assert_array_equal(
        np.fromfile(path, dtype=np.uint32), [(7 << 16) | 252, 40, (3 << 16) | 9]
    )
    sem, inst = read_label(path, num_points=3)
    np.testing.assert_array_equal(sem, [252, 40, 9])
    np.testing.assert_array_equal(inst, [7, 0, 3])


def test_write_label_without_instance_writes_zero_instances(tmp_path: Path) -> None:
    path = tmp_path / "a.label"
    write_label(path, np.array([251, 1], dtype=np.uint16))
    np.testing.assert_array_equal(np.fromfile(path, dtype=np.uint32), [251, 1])


@pytest.mark.parametrize(
    ("semantic", "instance", "match"),
    [
        ([70000], [0], "16 bits"),
        ([5], [1 << 16], "16 bits"),
        ([1, 2], [0], "must be"),
        ([[1, 2]], [[0, 0]], "must be"),
    ],
)
def test_write_label_rejects_bad_ids(
    tmp_path: Path, semantic: list[int], instance: list[int], match: str
) -> None:
    path = tmp_path / "a.label"
    with pytest.raises(ValueError, match=match):
        write_label(path, semantic, instance)
    assert not path.exists()


def test_read_label_count_must_match_scan(tmp_path: Path) -> None:
    path = tmp_path / "000000.label"
    np.zeros(99, dtype=np.uint32).tofile(path)
    with pytest.raises(DataError) as err:
        read_label(path, num_points=100)
    assert_data_error(err, path, "holds 99 labels", "has 100 points")


def test_read_label_size_not_multiple_of_4(tmp_path: Path) -> None:
    path = tmp_path / "000000.label"
    path.write_bytes(b"\0" * 10)
    with pytest.raises(DataError) as err:
        read_label(path)
    assert_data_error(err, path, "size 10 bytes", "multiple of 4")


def test_sequence_label_count_mismatch_names_label_file(
    synthetic_sequence: SyntheticSequence,
) -> None:
    label = synthetic_sequence.path / "labels" / "000002.label"
    write_label(label, np.zeros(101, dtype=np.uint16))
    seq = SemanticKITTISequence(synthetic_sequence.path)
    assert len(seq.frame(1).points) == 100  # other scans unaffected
    with pytest.raises(DataError) as err:
        seq.frame(2)
    assert_data_error(err, label, "holds 101 labels", "has 100 points")


def test_missing_label_file_in_labelled_sequence(synthetic_sequence: SyntheticSequence) -> None:
    label = synthetic_sequence.path / "labels" / "000003.label"
    label.unlink()
    seq = SemanticKITTISequence(synthetic_sequence.path)
    with pytest.raises(DataError) as err:
        seq.labels(3)
    assert_data_error(err, label, "label file not found")
    # Points alone are still readable.
    np.testing.assert_array_equal(seq.scan(3), synthetic_sequence.points[3])


# ============================================================================ poses / calib


def test_read_poses_values_shape_dtype(tmp_path: Path) -> None:
    path = tmp_path / "poses.txt"
    path.write_text(
        pose_line([1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0])
        + "\n"  # blank lines are skipped
        + pose_line([0, -1, 0, 1.5, 1, 0, 0, -2.25, 0, 0, 1, 3e-3])
    )
    poses = read_poses(path)
    assert poses.shape == (2, 4, 4)
    assert poses.dtype == np.float64
    np.testing.assert_array_equal(poses[0], np.eye(4))
    np.testing.assert_array_equal(
        poses[1], [[0, -1, 0, 1.5], [1, 0, 0, -2.25], [0, 0, 1, 3e-3], [0, 0, 0, 1]]
    )


def test_poses_round_trip_keeps_12_significant_digits(tmp_path: Path) -> None:
    poses = np.stack([lidar_pose(i) for i in range(4)]) @ translation(1234.5678901234, -0.1, 7.0)
    write_poses(tmp_path / "poses.txt", poses[:, :3, :])  # (F, 3, 4) is accepted too
    out = read_poses(tmp_path / "poses.txt")
    np.testing.assert_allclose(out, poses, rtol=1e-12, atol=1e-15)
    assert len((tmp_path / "poses.txt").read_text().splitlines()) == 4


@pytest.mark.parametrize(
    ("text", "fragments"),
    [
        (pose_line([1.0] * 12) + pose_line([1.0] * 12) + pose_line([1.0] * 11), (":3:", "got 11")),
        (pose_line([1.0] * 13), (":1:", "got 13")),
        (pose_line([1.0] * 16), (":1:", "got 16")),  # a 4x4 matrix is not the format
        (pose_line([1.0] * 12) + "\n" + "P0: " + pose_line([1.0] * 12), (":3:", "'P0:' key")),
        (pose_line([1.0] * 12) + pose_line(["1.0"] * 11 + ["abc"]), (":2:", "non-numeric", "abc")),
        (pose_line(["1,0"] * 12), (":1:", "non-numeric")),
        (pose_line([1.0] * 12) + pose_line([1.0] * 11 + ["nan"]), (":2:", "NaN or inf")),
        (pose_line([1.0] * 3 + ["inf"] + [1.0] * 8), (":1:", "NaN or inf")),
        ("", ("no poses",)),
        ("\n\n", ("no poses",)),
    ],
)
def test_read_poses_bad_lines(tmp_path: Path, text: str, fragments: tuple[str, ...]) -> None:
    path = tmp_path / "poses.txt"
    path.write_text(text)
    with pytest.raises(DataError) as err:
        read_poses(path)
    assert_data_error(err, path, *fragments)


def test_read_poses_binary_file(tmp_path: Path) -> None:
    path = tmp_path / "poses.txt"
    path.write_bytes(b"\xff\xfe\x00\x81")
    with pytest.raises(DataError) as err:
        read_poses(path)
    assert_data_error(err, path, "not a text file")


def test_read_calib_and_tr(tmp_path: Path) -> None:
    path = tmp_path / "calib.txt"
    p0 = "7.188560000000e+02 0 6.071928000000e+02 0 0 7.188560000000e+02 1.852157e+02 0 0 0 1 0"
    tr = " ".join(f"{v:.12e}" for v in KITTI_TR_SEQ00[:3].ravel())
    path.write_text(f"P0: {p0}\nTr: {tr}\n")
    calib = read_calib(path)
    assert sorted(calib) == ["P0", "Tr"]
    assert calib["P0"].shape == (3, 4)
    assert calib["P0"].dtype == np.float64
    assert calib["P0"][0, 0] == 718.856
    assert calib["P0"][1, 2] == 185.2157
    m = read_calib_tr(path)
    assert m.shape == (4, 4)
    assert m.dtype == np.float64
    np.testing.assert_array_equal(m[3], [0.0, 0.0, 0.0, 1.0])
    assert m[0, 0] == 4.276802385584e-04
    assert m[2, 3] == -2.921968648686e-01
    np.testing.assert_array_equal(m, KITTI_TR_SEQ00)


def test_write_calib_round_trip_is_exact_for_kitti_tr(tmp_path: Path) -> None:
    path = tmp_path / "calib.txt"
    write_calib(path, {"P0": np.eye(4)[:3], "Tr": KITTI_TR_SEQ00})
    assert path.read_text().splitlines()[1].startswith("Tr: 4.276802385584e-04 ")
    np.testing.assert_array_equal(read_calib_tr(path), KITTI_TR_SEQ00)


TR_LINE = " ".join(f"{v:.12e}" for v in KITTI_TR_SEQ00[:3].ravel())


@pytest.mark.parametrize(
    ("text", "fragments"),
    [
        ("P0: " + " ".join(["0"] * 12) + "\n", ("no 'Tr'", "'P0'")),
        ("Tr: " + " ".join(["1"] * 11) + "\n", (":1:", "'Tr' has 11 numbers")),
        ("P0: " + " ".join(["0"] * 12) + "\n" + " ".join(["1"] * 12) + "\n", (":2:", "NAME")),
        ("Tr: 2 0 0 0 0 2 0 0 0 0 2 0\n", ("not a rotation",)),
        ("Tr: " + TR_LINE.replace("-1.198459927713e-02", "nan") + "\n", (":1:", "NaN or inf")),
        ("Tr: " + TR_LINE.replace("4.276802385584e-04", "inf", 1) + "\n", (":1:", "NaN or inf")),
        ("Tr: 1 0 0 0 0 1 0 0 0 0 1 x\n", (":1:", "non-numeric")),
    ],
)
def test_read_calib_tr_bad_files(tmp_path: Path, text: str, fragments: tuple[str, ...]) -> None:
    path = tmp_path / "calib.txt"
    path.write_text(text)
    with pytest.raises(DataError) as err:
        read_calib_tr(path)
    assert_data_error(err, path, *fragments)


def test_read_calib_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "calib.txt"
    with pytest.raises(DataError) as err:
        read_calib_tr(path)
    assert_data_error(err, path, "calibration file not found")


# ---------------------------------------------------------------------------- camera <-> LiDAR


def test_cam_to_velo_forward_motion_hand_computed() -> None:
    # Camera 0 moves 2 m along its z (forward) -> the LiDAR moves 2 m along its x (forward).
    out = cam_to_velo_poses(translation(0.0, 0.0, 2.0)[None], TR_PERM)
    np.testing.assert_allclose(out[0], translation(2.0, 0.0, 0.0), atol=1e-15)
    # Camera moves 1 m right (+x_cam) -> LiDAR moves 1 m right (-y_velo).
    out = cam_to_velo_poses(translation(1.0, 0.0, 0.0)[None], TR_PERM)
    np.testing.assert_allclose(out[0], translation(0.0, -1.0, 0.0), atol=1e-15)


def test_cam_to_velo_translation_offset_of_tr_cancels_for_pure_translation() -> None:
    # Tr^-1 (I, d) Tr = (I, R^T d): the lever arm of Tr does not enter a pure translation.
    tr = TR_PERM @ translation(0.3, -0.2, 0.1)
    out = cam_to_velo_poses(translation(0.0, 0.0, 2.0)[None], tr)
    np.testing.assert_allclose(out[0], translation(2.0, 0.0, 0.0), atol=1e-12)


def test_cam_to_velo_yaw_hand_computed() -> None:
    # +theta about the camera's y axis (pointing down) is a right turn: -theta about z_velo (up).
    th = 0.3
    c, s = np.cos(th), np.sin(th)
    p_cam = np.eye(4)
    p_cam[:3, :3] = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    expected = np.eye(4)
    expected[:3, :3] = [[c, s, 0], [-s, c, 0], [0, 0, 1]]
    np.testing.assert_allclose(cam_to_velo_poses(p_cam[None], TR_PERM)[0], expected, atol=1e-15)


def test_cam_to_velo_is_tr_inverse_p_tr() -> None:
    poses_cam = velo_to_cam_poses(np.stack([lidar_pose(i) for i in range(3)]), KITTI_TR_SEQ00)
    expected = np.stack([np.linalg.inv(KITTI_TR_SEQ00) @ p @ KITTI_TR_SEQ00 for p in poses_cam])
    np.testing.assert_allclose(cam_to_velo_poses(poses_cam, KITTI_TR_SEQ00), expected, atol=1e-12)


def test_cam_velo_conversions_are_inverses() -> None:
    rng = np.random.default_rng(3)
    poses = []
    for _ in range(4):
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        p = np.eye(4)
        p[:3, :3] = q * np.sign(np.linalg.det(q))
        p[:3, 3] = rng.uniform(-100, 100, 3)
        poses.append(p)
    velo = np.stack(poses)
    cam = velo_to_cam_poses(velo, KITTI_TR_SEQ00)
    assert not np.allclose(cam, velo)  # the conversion does something
    np.testing.assert_allclose(cam_to_velo_poses(cam, KITTI_TR_SEQ00), velo, atol=1e-10)
    np.testing.assert_allclose(velo_to_cam_poses(cam_to_velo_poses(cam, TR_PERM), TR_PERM), cam)
    # Points: T_velo maps a LiDAR point as P maps the same point in camera coordinates.
    pt = np.array([3.0, -1.0, 0.5, 1.0])
    np.testing.assert_allclose(KITTI_TR_SEQ00 @ (velo[0] @ pt), cam[0] @ (KITTI_TR_SEQ00 @ pt))


# ---------------------------------------------------------------------------- predictions


def test_write_predictions_decodes_like_evaluate_mos(tmp_path: Path) -> None:
    path = tmp_path / "predictions" / "000000.label"  # parent folders are created
    moving = np.array([True, False, False, True, True])
    write_predictions(path, moving)
    words = np.fromfile(path, dtype=np.uint32)
    np.testing.assert_array_equal(words, [251, 9, 9, 251, 251])
    # evaluate_mos.py: label & 0xFFFF, then learning_map (9 -> 1 static, 251 -> 2 moving).
    learning_map = {9: 1, 251: 2}
    decoded = np.array([learning_map[int(w & 0xFFFF)] for w in words])
    np.testing.assert_array_equal(decoded == 2, moving)
    np.testing.assert_array_equal(words >> 16, 0)


def test_write_predictions_accepts_int_flags_and_custom_raw_ids(tmp_path: Path) -> None:
    path = tmp_path / "p.label"
    lm = MotionLabelMap(MotionLabelMap.default().table, raw_static=40, raw_moving=252)
    write_predictions(path, np.array([0, 1, 0], dtype=np.uint8), label_map=lm)
    np.testing.assert_array_equal(np.fromfile(path, dtype=np.uint32), [40, 252, 40])
    np.testing.assert_array_equal(read_label(path, num_points=3)[0], [40, 252, 40])


# ============================================================================ sequences


def test_sequence_reads_what_was_written(synthetic_sequence: SyntheticSequence) -> None:
    s = synthetic_sequence
    seq = SemanticKITTISequence(s.path)
    assert len(seq) == 5
    assert seq.name == "00"
    assert seq.frame_ids == [0, 1, 2, 3, 4]
    assert seq.has_labels
    for i in range(5):
        frame = seq.frame(i)
        np.testing.assert_array_equal(frame.points, s.points[i])
        np.testing.assert_array_equal(frame.semantic, s.semantic[i])
        np.testing.assert_array_equal(frame.instance, s.instance[i])
        assert frame.dropped == 0
    np.testing.assert_array_equal(seq.scan(-1), s.points[4])
    assert seq.frame(2, labels=False).semantic is None
    assert seq.dropped == {}


def test_sequence_lidar_poses_come_back_from_camera_file(
    synthetic_sequence: SyntheticSequence,
) -> None:
    seq = SemanticKITTISequence(synthetic_sequence.path)
    np.testing.assert_array_equal(seq.calib_tr, KITTI_TR_SEQ00)
    assert seq.poses_cam.shape == (5, 4, 4)
    # poses.txt holds camera poses, which differ from the LiDAR ones ...
    assert not np.allclose(seq.poses_cam, synthetic_sequence.poses_velo, atol=1e-3)
    # ... and T_velo = Tr^-1 . P . Tr recovers them (12 printed digits).
    assert seq.poses.dtype == np.float64
    np.testing.assert_allclose(seq.poses, synthetic_sequence.poses_velo, atol=1e-9)
    np.testing.assert_allclose(seq.poses[3, :3, 3], [2.1, 0.15, 0.0], atol=1e-9)


def test_sequence_selects_poses_file(synthetic_sequence: SyntheticSequence) -> None:
    other = np.stack([translation(0.0, 0.0, 2.0 * i) for i in range(5)])  # camera forward 2 m
    write_poses(synthetic_sequence.path / "poses_other.txt", other)
    seq = SemanticKITTISequence(synthetic_sequence.path, poses_file="poses_other.txt")
    np.testing.assert_allclose(
        seq.poses[:, :3, 3] @ KITTI_TR_SEQ00[:3, :3].T, other[:, :3, 3], atol=1e-12
    )
    # Camera forward (z_cam) is LiDAR forward (x_velo): 2 m per scan along x.
    np.testing.assert_allclose(seq.poses[:, 0, 3], 2.0 * np.arange(5), atol=1e-3)
    np.testing.assert_allclose(
        np.linalg.norm(seq.poses[:, :3, 3], axis=1), 2.0 * np.arange(5), atol=1e-12
    )
    default = SemanticKITTISequence(synthetic_sequence.path)
    assert not np.allclose(default.poses, seq.poses)


def test_cropped_sequence_takes_poses_by_file_number(make_sequence: MakeSequence) -> None:
    s = make_sequence(frame_ids=[3, 4, 5, 6])  # poses.txt has 7 lines (0..6)
    seq = SemanticKITTISequence(s.path)
    assert seq.frame_ids == [3, 4, 5, 6]
    np.testing.assert_allclose(seq.poses, s.poses_velo[3:7], atol=1e-9)
    np.testing.assert_array_equal(seq.scan(0), s.points[0])
    assert seq.scan_path(0).name == "000003.bin"
    assert seq.label_path(3).name == "000006.label"


def test_sequence_ignores_non_scan_files(synthetic_sequence: SyntheticSequence) -> None:
    vel = synthetic_sequence.path / "velodyne"
    (vel / "README.txt").write_text("x")
    (vel / "000009.bin.bak").write_bytes(b"")
    assert len(SemanticKITTISequence(synthetic_sequence.path)) == 5


def test_scan_position_out_of_range(synthetic_sequence: SyntheticSequence) -> None:
    seq = SemanticKITTISequence(synthetic_sequence.path)
    with pytest.raises(IndexError, match=r"out of range 0\.\.4"):
        seq.frame(5)
    with pytest.raises(IndexError):
        seq.scan(-6)


@pytest.mark.parametrize(
    ("bad_rows", "bad_values"),
    [
        ([3], [np.nan]),
        ([0, 7, 99], [np.nan, np.inf, -np.inf]),
        ([50, 51], [np.nan, np.nan]),
    ],
)
def test_non_finite_points_are_dropped_and_counted(
    synthetic_sequence: SyntheticSequence,
    caplog: pytest.LogCaptureFixture,
    bad_rows: list[int],
    bad_values: list[float],
) -> None:
    s = synthetic_sequence
    pts = s.points[2].copy()
    for k, (row, value) in enumerate(zip(bad_rows, bad_values, strict=True)):
        pts[row, k % 4] = value  # x, then y, z, remission
    write_scan(s.path / "velodyne" / "000002.bin", pts)
    seq = SemanticKITTISequence(s.path)
    assert len(read_scan(seq.scan_path(2))) == 100  # the reader keeps them as stored
    with caplog.at_level(logging.WARNING, logger="bevmtl.data.semantickitti"):
        frame = seq.frame(2)
        seq.frame(2)
    keep = np.setdiff1d(np.arange(100), bad_rows)
    n_bad = len(bad_rows)
    assert frame.dropped == n_bad
    assert seq.dropped == {2: n_bad}
    assert np.isfinite(frame.points).all()
    np.testing.assert_array_equal(frame.points, s.points[2][keep])
    np.testing.assert_array_equal(frame.semantic, s.semantic[2][keep])
    np.testing.assert_array_equal(frame.instance, s.instance[2][keep])
    # scan() and labels() stay aligned with frame().
    assert len(seq.scan(2)) == 100 - n_bad
    sem, inst = seq.labels(2)
    np.testing.assert_array_equal(sem, s.semantic[2][keep])
    np.testing.assert_array_equal(inst, s.instance[2][keep])
    # Warned once per scan, naming the file and the count.
    warnings = [r.getMessage() for r in caplog.records if "non-finite" in r.getMessage()]
    assert len(warnings) == 1
    assert "000002.bin" in warnings[0]
    assert f"dropped {n_bad} " in warnings[0]


def test_scan_with_no_finite_point(synthetic_sequence: SyntheticSequence) -> None:
    path = synthetic_sequence.path / "velodyne" / "000001.bin"
    write_scan(path, np.full((4, 4), np.nan))
    write_label(synthetic_sequence.path / "labels" / "000001.label", np.zeros(4))
    with pytest.raises(DataError) as err:
        SemanticKITTISequence(synthetic_sequence.path).frame(1)
    assert_data_error(err, path, "no finite points")


def test_poses_file_with_fewer_lines_than_scans(synthetic_sequence: SyntheticSequence) -> None:
    path = synthetic_sequence.path / "poses.txt"
    write_poses(path, np.tile(np.eye(4), (4, 1, 1)))
    seq = SemanticKITTISequence(synthetic_sequence.path)
    with pytest.raises(DataError) as err:
        _ = seq.poses
    assert_data_error(err, path, "4 poses for 5 scans", "too few")
    with pytest.raises(DataError):
        load_window(seq, 4, 3)


def test_cropped_sequence_poses_file_too_short_for_last_scan(make_sequence: MakeSequence) -> None:
    s = make_sequence(frame_ids=[3, 4, 5, 6])
    path = s.path / "poses.txt"
    write_poses(path, np.tile(np.eye(4), (6, 1, 1)))  # lines 1..6, scan 000006 needs line 7
    with pytest.raises(DataError) as err:
        _ = SemanticKITTISequence(s.path).poses
    assert_data_error(err, path, "scan 000006 needs line 7")


def test_extra_pose_lines_are_cut(synthetic_sequence: SyntheticSequence) -> None:
    poses = np.stack([lidar_pose(i) for i in range(8)])
    write_poses(synthetic_sequence.path / "poses.txt", velo_to_cam_poses(poses, KITTI_TR_SEQ00))
    seq = SemanticKITTISequence(synthetic_sequence.path)
    assert seq.poses.shape == (5, 4, 4)
    np.testing.assert_allclose(seq.poses, poses[:5], atol=1e-9)


def test_sequence_bad_pose_line_names_line(synthetic_sequence: SyntheticSequence) -> None:
    path = synthetic_sequence.path / "poses.txt"
    lines = path.read_text().splitlines(keepends=True)
    lines[3] = " ".join(lines[3].split()[:10]) + "\n"
    path.write_text("".join(lines))
    with pytest.raises(DataError) as err:
        _ = SemanticKITTISequence(synthetic_sequence.path).poses
    assert_data_error(err, path, ":4:", "expected 12 numbers", "got 10")


def test_sequence_calib_without_tr(synthetic_sequence: SyntheticSequence) -> None:
    path = synthetic_sequence.path / "calib.txt"
    write_calib(path, {"P0": np.eye(4), "P1": np.eye(4)})
    with pytest.raises(DataError) as err:
        _ = SemanticKITTISequence(synthetic_sequence.path).poses
    assert_data_error(err, path, "no 'Tr'", "['P0', 'P1']")


def test_missing_poses_file(synthetic_sequence: SyntheticSequence) -> None:
    seq = SemanticKITTISequence(synthetic_sequence.path, poses_file="poses_missing.txt")
    with pytest.raises(DataError) as err:
        _ = seq.poses
    assert_data_error(err, synthetic_sequence.path / "poses_missing.txt", "poses file not found")


def test_missing_velodyne_folder(tmp_path: Path) -> None:
    path = seq_dir(tmp_path)
    path.mkdir(parents=True)
    with pytest.raises(DataError) as err:
        SemanticKITTISequence(path)
    assert_data_error(err, path, "no 'velodyne' folder")


def test_empty_velodyne_folder(tmp_path: Path) -> None:
    path = seq_dir(tmp_path)
    (path / "velodyne").mkdir(parents=True)
    (path / "velodyne" / "notes.txt").write_text("no scans here")
    with pytest.raises(DataError) as err:
        SemanticKITTISequence(path)
    assert_data_error(err, path / "velodyne", "no NNNNNN.bin scans")


def test_labels_of_unlabelled_sequence(make_sequence: MakeSequence) -> None:
    s = make_sequence(labels=False)
    seq = SemanticKITTISequence(s.path)
    assert not seq.has_labels
    assert seq.frame(0).semantic is None
    with pytest.raises(DataError) as err:
        seq.labels(0)
    assert_data_error(err, s.path, "no 'labels' folder")


# ============================================================================ windows


def test_window_order_is_current_first(synthetic_sequence: SyntheticSequence) -> None:
    s = synthetic_sequence
    seq = SemanticKITTISequence(s.path)
    w = load_window(seq, 3, 3)
    assert w.sequence == "00"
    assert w.num_frames == 3
    assert w.frame_ids == (3, 2, 1)
    assert w.padded == (False, False, False)
    for k, fid in enumerate((3, 2, 1)):
        np.testing.assert_array_equal(w.frames[k].points, s.points[fid])
        np.testing.assert_array_equal(w.frames[k].semantic, s.semantic[fid])
    assert w.poses.shape == (3, 4, 4)
    np.testing.assert_array_equal(w.poses, seq.poses[[3, 2, 1]])
    np.testing.assert_allclose(w.poses, s.poses_velo[[3, 2, 1]], atol=1e-9)


def test_window_at_sequence_start_pads_with_earliest_scan(
    synthetic_sequence: SyntheticSequence,
) -> None:
    s = synthetic_sequence
    seq = SemanticKITTISequence(s.path)
    w = load_window(seq, 0, 3)
    assert w.frame_ids == (0, 0, 0)
    assert w.padded == (False, True, True)
    for frame in w.frames:
        np.testing.assert_array_equal(frame.points, s.points[0])
        np.testing.assert_array_equal(frame.semantic, s.semantic[0])
    assert w.frames[1] is w.frames[0]  # read once, shared
    np.testing.assert_array_equal(w.poses, np.stack([seq.poses[0]] * 3))


def test_window_one_after_start_pads_only_the_last(synthetic_sequence: SyntheticSequence) -> None:
    s = synthetic_sequence
    seq = SemanticKITTISequence(s.path)
    w = load_window(seq, 1, 3)
    assert w.frame_ids == (1, 0, 0)
    assert w.padded == (False, False, True)
    np.testing.assert_array_equal(w.frames[0].points, s.points[1])
    np.testing.assert_array_equal(w.frames[1].points, s.points[0])
    np.testing.assert_array_equal(w.frames[2].points, s.points[0])
    np.testing.assert_array_equal(w.poses, seq.poses[[1, 0, 0]])


def test_window_without_labels_and_of_length_one(synthetic_sequence: SyntheticSequence) -> None:
    seq = SemanticKITTISequence(synthetic_sequence.path)
    w = load_window(seq, 4, 2, labels=False)
    assert w.frame_ids == (4, 3)
    assert all(f.semantic is None and f.instance is None for f in w.frames)
    w1 = load_window(seq, -1, 1)
    assert w1.frame_ids == (4,)
    assert w1.padded == (False,)


def test_window_of_cropped_sequence_uses_file_numbers(make_sequence: MakeSequence) -> None:
    s = make_sequence(frame_ids=[3, 4, 5])
    seq = SemanticKITTISequence(s.path)
    w = load_window(seq, 1, 3)
    assert w.frame_ids == (4, 3, 3)
    assert w.padded == (False, False, True)
    np.testing.assert_allclose(w.poses, s.poses_velo[[4, 3, 3]], atol=1e-9)


def test_window_longer_than_sequence(make_sequence: MakeSequence) -> None:
    s = make_sequence(num_scans=2)
    seq = SemanticKITTISequence(s.path)
    with pytest.raises(DataError) as err:
        load_window(seq, 1, 3)
    assert_data_error(err, s.path, "has 2 scans", "window of 3 frames")
    with pytest.raises(ValueError, match="num_frames must be >= 1"):
        load_window(seq, 0, 0)


# ============================================================================ index


def test_official_splits() -> None:
    assert SPLITS["train"] == ("00", "01", "02", "03", "04", "05", "06", "07", "09", "10")
    assert SPLITS["val"] == ("08",)
    assert SPLITS["test"] == tuple(str(i) for i in range(11, 22))
    all_seqs = [s for names in SPLITS.values() for s in names]
    assert sorted(all_seqs) == [f"{i:02d}" for i in range(22)]  # disjoint, complete


def test_index_official_splits_skip_missing_sequences(
    make_sequence: MakeSequence, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    make_sequence(name="00", num_scans=5)
    make_sequence(name="01", num_scans=3, seed=1)
    make_sequence(name="08", num_scans=4, seed=2)
    make_sequence(name="11", num_scans=3, seed=3, labels=False)
    with caplog.at_level(logging.WARNING, logger="bevmtl.data.semantickitti"):
        train = SemanticKITTIIndex(tmp_path, "train", num_frames=3)
    assert len(train) == 8
    assert list(train.sequence_names()) == ["00", "01"]
    assert train.items[:6] == [("00", 0), ("00", 1), ("00", 2), ("00", 3), ("00", 4), ("01", 0)]
    assert "'02'" in caplog.text  # missing train sequences are reported
    assert "'08'" not in caplog.text
    w = train[7]
    assert (w.sequence, w.frame_ids, w.padded) == ("01", (2, 1, 0), (False, False, False))
    w = train[5]
    assert (w.sequence, w.frame_ids, w.padded) == ("01", (0, 0, 0), (False, True, True))

    val = SemanticKITTIIndex(tmp_path, "val", num_frames=2)
    assert len(val) == 4
    assert val[2].frame_ids == (2, 1)

    test = SemanticKITTIIndex(tmp_path, "test", num_frames=3, require_labels=False)
    assert len(test) == 3
    assert test[1].frames[0].semantic is None


def test_index_custom_splits(make_sequence: MakeSequence, tmp_path: Path) -> None:
    make_sequence(name="01", num_scans=3)
    make_sequence(name="08", num_scans=4, seed=1)
    # Names are normalised to two digits, so the official YAML's integer lists work as is.
    index = SemanticKITTIIndex(tmp_path, "valid", num_frames=2, splits={"valid": [8, "1"]})
    assert list(index.sequence_names()) == ["08", "01"]
    assert len(index) == 7
    assert index[4].sequence == "01"
    with pytest.raises(ValueError, match="unknown split 'train'"):
        SemanticKITTIIndex(tmp_path, "train", splits={"valid": [8]})


@pytest.mark.parametrize("split", ["training", "valid", "", "TRAIN"])
def test_index_unknown_split(make_sequence: MakeSequence, tmp_path: Path, split: str) -> None:
    make_sequence()
    with pytest.raises(ValueError, match=r"unknown split .*known: \['test', 'train', 'val'\]"):
        SemanticKITTIIndex(tmp_path, split)


def test_index_require_labels(make_sequence: MakeSequence, tmp_path: Path) -> None:
    s = make_sequence(name="00", labels=False)
    with pytest.raises(DataError) as err:
        SemanticKITTIIndex(tmp_path, "train")
    assert_data_error(err, s.path, "needs labels")
    index = SemanticKITTIIndex(tmp_path, "train", require_labels=False)
    assert len(index) == 5


def test_index_sequence_shorter_than_window(make_sequence: MakeSequence, tmp_path: Path) -> None:
    make_sequence(name="00", num_scans=5)
    short = make_sequence(name="01", num_scans=2, seed=1)
    with pytest.raises(DataError) as err:
        SemanticKITTIIndex(tmp_path, "train", num_frames=3)
    assert_data_error(err, short.path, "has 2 scans", "window of 3 frames")
    assert len(SemanticKITTIIndex(tmp_path, "train", num_frames=2)) == 7
    with pytest.raises(ValueError, match="num_frames must be >= 1"):
        SemanticKITTIIndex(tmp_path, "train", num_frames=0)


def test_index_without_any_split_sequence(make_sequence: MakeSequence, tmp_path: Path) -> None:
    make_sequence(name="08")
    with pytest.raises(DataError) as err:
        SemanticKITTIIndex(tmp_path, "train")
    assert_data_error(err, tmp_path / "sequences", "none of the 'train' sequences")


def test_index_root_without_sequences_folder(tmp_path: Path) -> None:
    with pytest.raises(DataError) as err:
        SemanticKITTIIndex(tmp_path, "train")
    assert_data_error(err, tmp_path, "no 'sequences' folder")


def test_index_passes_poses_file(make_sequence: MakeSequence, tmp_path: Path) -> None:
    s = make_sequence(name="08")
    write_poses(s.path / "poses_alt.txt", np.tile(np.eye(4), (5, 1, 1)))
    index = SemanticKITTIIndex(tmp_path, "val", num_frames=2, poses_file="poses_alt.txt")
    np.testing.assert_allclose(index[3].poses, np.tile(np.eye(4), (2, 1, 1)), atol=1e-12)
    default = SemanticKITTIIndex(tmp_path, "val", num_frames=2)
    np.testing.assert_allclose(default[3].poses, s.poses_velo[[3, 2]], atol=1e-9)


# ============================================================================ atomic writes


def listing(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_atomic_writes_leave_only_the_target(tmp_path: Path) -> None:
    atomic_write_text(tmp_path / "a.txt", "héllo\n")
    atomic_write_bytes(tmp_path / "b.bin", b"\x00\x01")
    write_scan(tmp_path / "c.bin", np.zeros((2, 4)))
    write_label(tmp_path / "c.label", [1, 2])
    write_poses(tmp_path / "poses.txt", np.eye(4)[None])
    assert listing(tmp_path) == ["a.txt", "b.bin", "c.bin", "c.label", "poses.txt"]
    assert (tmp_path / "a.txt").read_text(encoding="utf-8") == "héllo\n"
    assert (tmp_path / "b.bin").read_bytes() == b"\x00\x01"
    atomic_write_text(tmp_path / "a.txt", "new")  # replacing works too
    assert (tmp_path / "a.txt").read_text() == "new"
    assert len(listing(tmp_path)) == 5


def test_atomic_path_creates_parents_and_keeps_suffix(tmp_path: Path) -> None:
    target = tmp_path / "x" / "y" / "arr.npy"
    with atomic_path(target, suffix=".npy") as tmp:
        assert tmp.parent == target.parent
        assert tmp.name.endswith(".npy")
        assert tmp != target
        np.save(tmp, np.arange(3))  # np.save would append .npy to a name without it
        assert not target.exists()  # nothing visible before the block ends
    np.testing.assert_array_equal(np.load(target), [0, 1, 2])
    assert listing(target.parent) == ["arr.npy"]


def test_atomic_path_failure_keeps_previous_content(tmp_path: Path) -> None:
    target = tmp_path / "poses.txt"
    target.write_text("old\n")
    with pytest.raises(RuntimeError, match="writer failed"), atomic_path(target) as tmp:
        tmp.write_text("half-writ")
        raise RuntimeError("writer failed")
    assert target.read_text() == "old\n"
    assert listing(tmp_path) == ["poses.txt"]


def test_atomic_path_failure_without_previous_file(tmp_path: Path) -> None:
    with pytest.raises(KeyboardInterrupt), atomic_path(tmp_path / "a.bin") as tmp:
        tmp.write_bytes(b"123")
        raise KeyboardInterrupt
    assert listing(tmp_path) == []


def test_rejected_write_keeps_previous_scan(tmp_path: Path) -> None:
    target = tmp_path / "000000.bin"
    write_scan(target, np.ones((3, 4)))
    with pytest.raises(ValueError):
        write_scan(target, np.zeros((3, 3)))
    np.testing.assert_array_equal(read_scan(target), np.ones((3, 4)))
    assert listing(tmp_path) == ["000000.bin"]


def test_atomic_writes_get_normal_permissions(tmp_path: Path) -> None:
    # Same mode as a plain open()/mkdir() (umask applied), not mkstemp's private 0600/0700.
    (tmp_path / "plain.txt").write_text("x")
    (tmp_path / "plain_dir").mkdir()
    atomic_write_text(tmp_path / "atomic.txt", "x")
    with atomic_dir(tmp_path / "atomic_dir") as d:
        (d / "f").write_text("x")

    def mode(name: str) -> int:
        return (tmp_path / name).stat().st_mode & 0o777

    assert mode("atomic.txt") == mode("plain.txt")
    assert mode("atomic_dir") == mode("plain_dir")


def test_atomic_dir_new_folder(tmp_path: Path) -> None:
    target = tmp_path / "export"
    with atomic_dir(target) as tmp:
        assert tmp.parent == tmp_path
        (tmp / "model.onnx").write_bytes(b"onnx")
        (tmp / "sub").mkdir()
        (tmp / "sub" / "a.txt").write_text("a")
        assert not target.exists()
    assert listing(tmp_path) == ["export"]
    assert listing(target) == ["model.onnx", "sub"]
    assert (target / "sub" / "a.txt").read_text() == "a"


def test_atomic_dir_refuses_to_overwrite_by_default(tmp_path: Path) -> None:
    target = tmp_path / "export"
    target.mkdir()
    (target / "old.txt").write_text("old")
    entered = False
    with pytest.raises(FileExistsError, match="overwrite=True"), atomic_dir(target):
        entered = True
    assert not entered  # refused before anything was written
    assert listing(target) == ["old.txt"]
    assert listing(tmp_path) == ["export"]


def test_atomic_dir_overwrite_replaces_whole_folder(tmp_path: Path) -> None:
    target = tmp_path / "export"
    target.mkdir()
    (target / "old.txt").write_text("old")
    with atomic_dir(target, overwrite=True) as tmp:
        (tmp / "new.txt").write_text("new")
        assert (target / "old.txt").exists()  # old content stays until the new one is done
    assert listing(target) == ["new.txt"]
    assert listing(tmp_path) == ["export"]  # no .old-<pid> or .tmp left


@pytest.mark.parametrize("overwrite", [False, True])
def test_atomic_dir_failure_keeps_previous_content(tmp_path: Path, overwrite: bool) -> None:
    target = tmp_path / "export"
    if overwrite:
        target.mkdir()
        (target / "old.txt").write_text("old")
    with pytest.raises(OSError, match="disk full"), atomic_dir(target, overwrite=overwrite) as tmp:
        (tmp / "partial.txt").write_text("partial")
        raise OSError("disk full")
    if overwrite:
        assert listing(target) == ["old.txt"]
        assert (target / "old.txt").read_text() == "old"
        assert listing(tmp_path) == ["export"]
    else:
        assert listing(tmp_path) == []
