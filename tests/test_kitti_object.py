"""KITTI object layout: calibration and label readers, camera -> LiDAR boxes, the dataset."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from bevmtl.data.kitti_object import (
    KITTI_CLASS_MAP,
    KITTIObject,
    KITTIObjectDataset,
    camera_to_lidar_boxes,
    points_in_boxes,
    read_object_calib,
    read_object_labels,
)
from bevmtl.data.semantickitti import KITTI_TR_SEQ00, DataError, write_scan

#: LiDAR -> camera axes only (x_cam = -y_velo, y_cam = -z_velo, z_cam = x_velo), no offset.
NOMINAL_TR = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
#: Plausible intrinsics of the left colour camera (KITTI odometry sequence 00 values).
P2 = np.array(
    [
        [7.188560e02, 0.0, 6.071928e02, 4.538225e01],
        [0.0, 7.188560e02, 1.852157e02, -1.130887e-01],
        [0.0, 0.0, 1.0, 3.779761e-03],
    ]
)


def small_rotation(rx: float, ry: float, rz: float) -> npt.NDArray[np.float64]:
    """``(3, 3)`` rotation Rz @ Ry @ Rx (radians)."""
    cx, sx, cy, sy, cz, sz = (f(a) for a in (rx, ry, rz) for f in (math.cos, math.sin))
    rot_x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    rot_y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rot_z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rot_z @ rot_y @ rot_x


def write_calib_file(
    path: Path, r0: npt.NDArray[np.float64], tr: npt.NDArray[np.float64], drop: str = ""
) -> None:
    """A calib file as published: P0..P3, R0_rect (9 numbers), Tr_velo_to_cam, Tr_imu_to_velo."""
    entries = {f"P{i}": P2 for i in range(4)}
    entries |= {"R0_rect": r0, "Tr_velo_to_cam": tr[:3], "Tr_imu_to_velo": NOMINAL_TR}
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [
        f"{k}: " + " ".join(f"{v:.12e}" for v in np.asarray(m).ravel())
        for k, m in entries.items()
        if k != drop
    ]
    path.write_text("\n".join(lines) + "\n\n")


LABELS = """\
Car 0.00 0 -1.57 600.0 170.0 650.0 220.0 1.50 1.60 3.90 0.00 1.65 10.00 0.00
Pedestrian 0.00 1 0.50 700.0 160.0 720.0 230.0 1.80 0.60 0.80 -2.00 1.70 8.00 -1.5707963267948966
DontCare -1 -1 -10 500.0 180.0 520.0 190.0 -1 -1 -1 -1000 -1000 -1000 -10
Truck 0.00 0 0.0 100.0 150.0 200.0 220.0 3.00 2.50 8.00 5.00 1.60 30.00 1.5707963267948966
Van 0.30 2 0.0 100.0 150.0 200.0 220.0 2.00 1.90 4.50 -3.00 1.60 20.00 3.141592653589793
"""


def test_read_labels(tmp_path: Path) -> None:
    path = tmp_path / "000000.txt"
    path.write_text(LABELS + "Car 0 0 0 1 2 3 4 1.5 1.6 3.9 1 1.6 12 0.1 0.87\n")
    objs = read_object_labels(path)
    assert [o.type for o in objs] == ["Car", "Pedestrian", "DontCare", "Truck", "Van", "Car"]
    car = objs[0]
    assert car.dimensions == (1.5, 1.6, 3.9) and car.location == (0.0, 1.65, 10.0)
    assert car.bbox == (600.0, 170.0, 650.0, 220.0) and car.occluded == 0
    assert car.score is None and objs[-1].score == pytest.approx(0.87)
    assert objs[4].truncated == pytest.approx(0.3) and objs[4].occluded == 2


@pytest.mark.parametrize(
    ("line", "match"),
    [
        ("Car 0 0 0 1 2 3 4 1.5 1.6 3.9 1 1.6 12", "expected 15 columns"),
        ("Car 0 0 0 1 2 3 4 1.5 1.6 x 1 1.6 12 0.1", "not a number"),
        ("Car 0 0 0 1 2 3 4 1.5 1.6 nan 1 1.6 12 0.1", "finite"),
        ("Car 0 0.5 0 1 2 3 4 1.5 1.6 3.9 1 1.6 12 0.1", "occluded"),
    ],
)
def test_bad_label_line_names_file_and_line(tmp_path: Path, line: str, match: str) -> None:
    path = tmp_path / "000007.txt"
    path.write_text(LABELS.splitlines()[0] + "\n\n" + line + "\n")
    with pytest.raises(DataError, match=match) as err:
        read_object_labels(path)
    assert f"{path}:3:" in str(err.value)


def test_read_calib(tmp_path: Path) -> None:
    path = tmp_path / "calib.txt"
    r0 = small_rotation(0.004, -0.008, 0.01)
    write_calib_file(path, r0, KITTI_TR_SEQ00)
    calib = read_object_calib(path)
    assert calib["P2"].shape == (3, 4) and np.allclose(calib["P2"], P2)
    assert calib["R0_rect"].shape == (3, 3) and np.allclose(calib["R0_rect"], r0)
    assert np.allclose(calib["Tr_velo_to_cam"], KITTI_TR_SEQ00[:3])
    assert "Tr_imu_to_velo" in calib


def test_calib_errors_name_file_and_key(tmp_path: Path) -> None:
    path = tmp_path / "calib.txt"
    write_calib_file(path, np.eye(3), KITTI_TR_SEQ00, drop="Tr_velo_to_cam")
    with pytest.raises(DataError, match="Tr_velo_to_cam") as err:
        read_object_calib(path)
    assert str(path) in str(err.value)
    path.write_text("P2: 1 2 3\n")
    with pytest.raises(DataError, match=r"calib\.txt:1: 'P2' has 3 numbers"):
        read_object_calib(path)
    path.write_text("R0_rect: 1 0 0 0 1 0 0 0 z\n")
    with pytest.raises(DataError, match=r"calib\.txt:1: 'R0_rect' has a non-numeric"):
        read_object_calib(path)
    with pytest.raises(DataError, match="not found"):
        read_object_calib(tmp_path / "none.txt")


def nominal_calib() -> dict[str, npt.NDArray[np.float64]]:
    return {"P2": P2, "R0_rect": np.eye(3), "Tr_velo_to_cam": NOMINAL_TR}


def obj(
    type_: str, hwl: tuple[float, float, float], loc: tuple[float, float, float], ry: float
) -> KITTIObject:
    return KITTIObject(type_, 0.0, 0, 0.0, (0.0, 0.0, 1.0, 1.0), hwl, loc, ry)


def test_camera_to_lidar_hand_computed() -> None:
    # Car 10 m ahead (camera z), bottom 1.65 m below the camera (y down), 1.5 m tall:
    # centre camera (0, 0.9, 10) -> LiDAR (10, 0, -0.9). rotation_y 0 faces camera x (right),
    # which is LiDAR -y: yaw -pi/2.
    objects = [
        obj("Car", (1.5, 1.6, 3.9), (0.0, 1.65, 10.0), 0.0),
        obj("Pedestrian", (1.8, 0.6, 0.8), (-2.0, 1.7, 8.0), -math.pi / 2),
        obj("DontCare", (-1, -1, -1), (-1000, -1000, -1000), -10),
        obj("Truck", (3.0, 2.5, 8.0), (5.0, 1.6, 30.0), math.pi / 2),
        obj("Van", (2.0, 1.9, 4.5), (-3.0, 1.6, 20.0), math.pi),
    ]
    boxes = camera_to_lidar_boxes(objects, nominal_calib())
    assert boxes.names.tolist() == ["car", "pedestrian", "car"]  # DontCare, Truck dropped
    assert boxes.instance.tolist() == [1, 2, 3]
    assert not boxes.moving.any() and boxes.num_points.tolist() == [0, 0, 0]
    expected = np.array(
        [
            [10.0, 0.0, -0.9, 3.9, 1.6, 1.5, -math.pi / 2],
            [8.0, 2.0, -0.8, 0.8, 0.6, 1.8, 0.0],  # facing camera z = LiDAR x
            [20.0, 3.0, -0.6, 4.5, 1.9, 2.0, math.pi / 2],  # ry pi faces camera -x = LiDAR +y
        ]
    )
    np.testing.assert_allclose(boxes.boxes, expected, atol=1e-12)

    keep_all = camera_to_lidar_boxes(
        objects, nominal_calib(), {**KITTI_CLASS_MAP, "Truck": "truck"}
    )
    assert keep_all.names.tolist() == ["car", "pedestrian", "truck", "car"]
    # ry = pi/2 faces camera -z = LiDAR -x: -pi/2 - pi/2 = -pi, wrapped into (-pi, pi] -> pi.
    assert keep_all.boxes[2, 6] == pytest.approx(math.pi)


@pytest.mark.parametrize("ry", np.linspace(-math.pi, math.pi, 9))
def test_yaw_is_the_heading_in_lidar_frame(ry: float) -> None:
    # KITTI heading in the camera frame: the object's x axis rotated about y by ry.
    boxes = camera_to_lidar_boxes([obj("Car", (1.5, 1.6, 3.9), (1, 1, 10), ry)], nominal_calib())
    heading_cam = np.array([math.cos(ry), 0.0, -math.sin(ry)])
    heading_velo = NOMINAL_TR[:, :3].T @ heading_cam
    yaw = boxes.boxes[0, 6]
    assert -math.pi < yaw <= math.pi
    np.testing.assert_allclose([math.cos(yaw), math.sin(yaw)], heading_velo[:2], atol=1e-12)


def test_camera_to_lidar_real_calibration_round_trip() -> None:
    r0 = small_rotation(0.004, -0.008, 0.01)
    calib = {"P2": P2, "R0_rect": r0, "Tr_velo_to_cam": KITTI_TR_SEQ00[:3]}
    car = obj("Car", (1.5, 1.6, 3.9), (0.0, 1.65, 10.0), 0.0)
    box = camera_to_lidar_boxes([car], calib).boxes[0]
    assert box[0] == pytest.approx(10.0, abs=0.5) and abs(box[1]) < 0.3
    assert box[2] == pytest.approx(-0.9, abs=0.3)
    # Mapping the LiDAR centre forward with R0_rect . Tr gives the camera centre back.
    rect = r0 @ (KITTI_TR_SEQ00[:3, :3] @ box[:3] + KITTI_TR_SEQ00[:3, 3])
    np.testing.assert_allclose(rect, [0.0, 0.9, 10.0], atol=1e-9)


def test_points_counted_per_box() -> None:
    car = obj("Car", (1.5, 1.6, 3.9), (0.0, 1.65, 10.0), 0.0)  # LiDAR (10, 0, -0.9), yaw -pi/2
    # Rotated by -pi/2 the box spans 3.9 m along y and 1.6 m along x.
    pts = np.array([[10, 0, -0.9, 0], [10, 1.9, -0.9, 0], [10.9, 0, -0.9, 0], [10, 0, 0.0, 0]])
    boxes = camera_to_lidar_boxes([car], nominal_calib(), points=pts)
    assert boxes.num_points.tolist() == [2]
    assert points_in_boxes(pts, boxes.boxes).tolist() == [[True, True, False, False]]


def make_layout(root: Path, labels: bool = True, split: str = "training") -> None:
    rng = np.random.default_rng(0)
    for fid in (0, 3, 10):
        base = root / split
        pts = rng.uniform(-5, 5, (50, 4)).astype(np.float32)
        pts[0] = (10.0, 0.0, -0.9, 0.5)  # inside the car
        write_scan(base / "velodyne" / f"{fid:06d}.bin", pts)
        write_calib_file(
            base / "calib" / f"{fid:06d}.txt", np.eye(3), np.vstack([NOMINAL_TR, [0, 0, 0, 1]])
        )
        if labels:
            (base / "label_2").mkdir(parents=True, exist_ok=True)
            (base / "label_2" / f"{fid:06d}.txt").write_text(LABELS)


def test_dataset(tmp_path: Path) -> None:
    make_layout(tmp_path)
    ds = KITTIObjectDataset(tmp_path)
    assert len(ds) == 3 and ds.ids == ["000000", "000003", "000010"]
    assert ds.frame_id(1) == "000003" and ds.has_labels
    scan = ds.scan(2)
    assert scan.shape == (50, 4) and scan.dtype == np.float32
    boxes = ds.boxes(0)
    assert boxes.names.tolist() == ["car", "pedestrian", "car"]
    assert boxes.boxes[0, :3] == pytest.approx((10.0, 0.0, -0.9))
    pts, counted = ds.sample(0)
    assert len(pts) == 50 and counted.num_points[0] >= 1
    with pytest.raises(IndexError):
        ds.frame_id(3)

    sub = KITTIObjectDataset(tmp_path, ids=[10, "3"])
    assert sub.ids == ["000010", "000003"]
    split_file = tmp_path / "val.txt"
    split_file.write_text("000003\n000000\n")
    assert KITTIObjectDataset(tmp_path, ids=split_file).ids == ["000003", "000000"]
    with pytest.raises(DataError, match=r"000007\.bin"):
        KITTIObjectDataset(tmp_path, ids=[7])


def test_dataset_errors(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="root folder not found"):
        KITTIObjectDataset(tmp_path / "missing")
    with pytest.raises(DataError, match="no 'training' folder"):
        KITTIObjectDataset(tmp_path)
    (tmp_path / "training").mkdir()
    with pytest.raises(DataError, match="no 'velodyne' folder"):
        KITTIObjectDataset(tmp_path)
    make_layout(tmp_path, labels=False, split="testing")
    test = KITTIObjectDataset(tmp_path, split="testing")
    assert len(test) == 3 and not test.has_labels
    assert test.scan(0).shape == (50, 4)
    with pytest.raises(DataError, match="no 'label_2' folder"):
        test.boxes(0)
