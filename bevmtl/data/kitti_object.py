"""The KITTI 3D object-detection layout (issue 5 §3b): scans, labels and calibration per frame.

On disk (``root/<split>/``, split ``training`` or ``testing``; ``testing`` has no ``label_2``):

* ``velodyne/NNNNNN.bin``: float32 ``(N, 4)`` x, y, z (LiDAR frame, metres), reflectance.
* ``label_2/NNNNNN.txt``: one object per line, 15 columns (16 with a detection score):
  ``type truncated occluded alpha bbox(4: left top right bottom, pixels) dimensions(3: h w l,
  metres) location(3: x y z, rectified camera frame, bottom centre of the box) rotation_y``.
* ``calib/NNNNNN.txt``: lines ``NAME: numbers``; ``P0..P3`` (3x4), ``R0_rect`` (3x3),
  ``Tr_velo_to_cam`` and ``Tr_imu_to_velo`` (3x4).

The rectified camera frame has x right, y down, z forward; a point of the LiDAR frame maps to it
as ``p_rect = R0_rect . Tr_velo_to_cam . p_velo`` (homogeneous, the matrices padded to 4x4).
Every reader raises ``DataError`` naming the file (and line) and what is wrong.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from bevmtl.data.boxes import Boxes
from bevmtl.data.semantickitti import DataError, check_rigid, read_scan, read_text_file

__all__ = [
    "KITTI_CLASS_MAP",
    "KITTIObject",
    "KITTIObjectDataset",
    "camera_to_lidar_boxes",
    "points_in_boxes",
    "read_object_calib",
    "read_object_labels",
]

F64 = npt.NDArray[np.float64]

#: KITTI label type -> bevmtl box class (``BOX_CLASSES``). Van counts as car and Person_sitting as
#: pedestrian; Truck, Tram and Misc are dropped by default (pass another map to keep them), and
#: DontCare regions are always dropped.
KITTI_CLASS_MAP: dict[str, str] = {
    "Car": "car",
    "Van": "car",
    "Pedestrian": "pedestrian",
    "Person_sitting": "pedestrian",
    "Cyclist": "cyclist",
}

#: Calibration entries the conversion needs, with their matrix shapes.
_REQUIRED_CALIB: dict[str, tuple[int, int]] = {
    "P2": (3, 4),
    "R0_rect": (3, 3),
    "Tr_velo_to_cam": (3, 4),
}
#: Entries that must be rotations (``R0_rect``) or rigid transforms (``Tr_velo_to_cam``):
#: ``check_rigid`` within ``RIGID_TOLERANCE``; a scaled or sheared one would distort the boxes.
_RIGID_CALIB = ("R0_rect", "Tr_velo_to_cam")
#: Other spellings of the same entries (KITTI tracking / raw-data calibration files).
_CALIB_ALIASES: dict[str, str] = {"R_rect": "R0_rect", "Tr_velo_cam": "Tr_velo_to_cam"}


def read_object_calib(path: str | os.PathLike[str]) -> dict[str, F64]:
    """Read a KITTI object ``calib/NNNNNN.txt``.

    Returns:
        ``{name: matrix}`` for every line: 12 numbers give ``(3, 4)``, 9 give ``(3, 3)``
        (``float64``). ``P2`` (3, 4), ``R0_rect`` (3, 3) and ``Tr_velo_to_cam`` (3, 4) are always
        there (``R_rect`` / ``Tr_velo_cam`` are accepted as their other names).

    Raises:
        DataError: missing file, malformed line (``file:line``), a missing required entry, or
            an ``R0_rect`` / ``Tr_velo_to_cam`` that is not a rotation / rigid (``file:line``).
    """
    p = Path(path)
    text = read_text_file(p, "calibration")
    out: dict[str, F64] = {}
    lines: dict[str, int] = {}
    for no, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line:
            continue
        key, sep, rest = line.partition(":")
        if not sep or not key.strip():
            raise DataError(f"{p}:{no}: expected 'NAME: numbers', got {line[:40]!r}")
        key = _CALIB_ALIASES.get(key.strip(), key.strip())
        try:
            values = np.array([float(v) for v in rest.split()], dtype=np.float64)
        except ValueError as err:
            raise DataError(f"{p}:{no}: '{key}' has a non-numeric value ({err})") from err
        if len(values) not in (9, 12):
            raise DataError(f"{p}:{no}: '{key}' has {len(values)} numbers, expected 9 or 12")
        if not np.isfinite(values).all():
            raise DataError(f"{p}:{no}: '{key}' holds NaN or inf")
        out[key] = values.reshape(3, -1)
        lines[key] = no
    for key, shape in _REQUIRED_CALIB.items():
        if key not in out:
            raise DataError(f"{p}: no '{key}' entry; found {sorted(out)}")
        if out[key].shape != shape:
            raise DataError(
                f"{p}:{lines[key]}: '{key}' must be {shape[0]}x{shape[1]}, got {out[key].shape}"
            )
    for key in _RIGID_CALIB:
        check_rigid(f"{p}:{lines[key]}", out[key], f"'{key}'")
    return out


@dataclass(frozen=True)
class KITTIObject:
    """One line of a KITTI ``label_2`` file (camera frame, as published).

    Attributes:
        type: class name (``Car``, ``Van``, ``Pedestrian``, ..., ``DontCare``).
        truncated: 0 (in image) .. 1 (leaving the image).
        occluded: 0 visible, 1 partly, 2 largely occluded, 3 unknown (-1 for DontCare).
        alpha: observation angle [rad], -pi..pi.
        bbox: 2-D image box ``(left, top, right, bottom)`` [pixels].
        dimensions: ``(h, w, l)`` [m].
        location: ``(x, y, z)`` [m] of the bottom centre, rectified camera frame (x right, y
            down, z forward).
        rotation_y: rotation about the camera y axis [rad], -pi..pi; 0 = facing camera x.
        score: detection confidence (16th column, result files only), else ``None``.
    """

    type: str
    truncated: float
    occluded: int
    alpha: float
    bbox: tuple[float, float, float, float]
    dimensions: tuple[float, float, float]
    location: tuple[float, float, float]
    rotation_y: float
    score: float | None = None


def read_object_labels(path: str | os.PathLike[str]) -> list[KITTIObject]:
    """Read a KITTI ``label_2/NNNNNN.txt`` (or a result file with the 16th score column).

    Raises:
        DataError: missing file, or a line with the wrong column count or a value that is not a
            finite number, naming ``file:line``.
    """
    p = Path(path)
    text = read_text_file(p, "label")
    objects: list[KITTIObject] = []
    for no, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if line:
            objects.append(_parse_object_line(f"{p}:{no}", line))
    return objects


def _parse_object_line(where: str, line: str) -> KITTIObject:
    parts = line.split()
    if len(parts) not in (15, 16):
        raise DataError(
            f"{where}: expected 15 columns (type truncated occluded alpha bbox(4) h w l x y z "
            f"rotation_y) or 16 with a score, got {len(parts)}"
        )
    try:
        v = [float(x) for x in parts[1:]]
    except ValueError as err:
        raise DataError(f"{where}: not a number ({err})") from err
    if not all(math.isfinite(x) for x in v):
        raise DataError(f"{where}: values must be finite, got {parts[1:]}")
    if not v[1].is_integer():
        raise DataError(f"{where}: occluded must be an integer, got {parts[2]}")
    return KITTIObject(
        type=parts[0],
        truncated=v[0],
        occluded=int(v[1]),
        alpha=v[2],
        bbox=(v[3], v[4], v[5], v[6]),
        dimensions=(v[7], v[8], v[9]),
        location=(v[10], v[11], v[12]),
        rotation_y=v[13],
        score=v[14] if len(v) == 15 else None,
    )


def _pad4(m: F64) -> F64:
    out = np.eye(4)
    out[: m.shape[0], : m.shape[1]] = m
    return out


def _wrap_pi(angle: F64) -> F64:
    """Angles wrapped to ``(-pi, pi]``."""
    return np.pi - np.mod(np.pi - angle, 2 * np.pi)


def points_in_boxes(points: npt.ArrayLike, boxes: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """Which points lie inside which boxes (boundary included).

    Args:
        points: ``(N, >=3)`` x, y, z [m] (extra columns ignored).
        boxes: ``(M, 7)`` x, y, z (centre), l, w, h [m], yaw [rad], same frame as the points.

    Returns:
        ``(M, N) bool``.
    """
    pts = np.asarray(points, dtype=np.float64)[:, :3]
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    d = pts[None, :, :] - b[:, None, :3]  # (M, N, 3)
    c, s = np.cos(b[:, 6])[:, None], np.sin(b[:, 6])[:, None]
    along = d[..., 0] * c + d[..., 1] * s
    across = -d[..., 0] * s + d[..., 1] * c
    return (
        (np.abs(along) <= b[:, 3:4] / 2)
        & (np.abs(across) <= b[:, 4:5] / 2)
        & (np.abs(d[..., 2]) <= b[:, 5:6] / 2)
    )


def camera_to_lidar_boxes(
    objects: Sequence[KITTIObject],
    calib: Mapping[str, F64],
    class_map: Mapping[str, str] = KITTI_CLASS_MAP,
    points: npt.ArrayLike | None = None,
) -> Boxes:
    """KITTI label objects (rectified camera frame) as ``Boxes`` in the LiDAR frame.

    The centre is ``location - (0, h/2, 0)`` (KITTI gives the bottom centre; camera y points
    down), mapped by ``inv(R0_rect . Tr_velo_to_cam)``. The yaw is ``-rotation_y - pi/2`` wrapped
    to ``(-pi, pi]`` (the nominal camera-to-LiDAR axis swap, as OpenPCDet and mmdet3d convert; the
    calibration's small residual rotation is not applied to the heading). ``l, w, h`` are kept.

    Args:
        objects: parsed label lines (``read_object_labels``).
        calib: ``read_object_calib`` output (``R0_rect`` (3, 3), ``Tr_velo_to_cam`` (3, 4)).
        class_map: KITTI type -> box class; unmapped types and ``DontCare`` are dropped.
        points: optional ``(N, >=3)`` LiDAR points of the frame to count per box.

    Returns:
        ``Boxes`` (M kept objects, label-file order): ``instance`` 1..M, ``moving`` False (a
        single frame has no motion), ``num_points`` the LiDAR points inside each box when
        ``points`` is given, else 0.
    """
    kept = [o for o in objects if o.type != "DontCare" and o.type in class_map]
    m = len(kept)
    boxes = np.zeros((m, 7), dtype=np.float64)
    if m:
        dims = np.array([o.dimensions for o in kept], dtype=np.float64)  # (M, 3) h, w, l
        loc = np.array([o.location for o in kept], dtype=np.float64)  # (M, 3) bottom centre
        ry = np.array([o.rotation_y for o in kept], dtype=np.float64)
        centre = loc - np.stack([np.zeros(m), dims[:, 0] / 2, np.zeros(m)], axis=1)
        rect_from_velo = _pad4(np.asarray(calib["R0_rect"])) @ _pad4(
            np.asarray(calib["Tr_velo_to_cam"])
        )
        velo_from_rect = np.linalg.inv(rect_from_velo)
        xyz = centre @ velo_from_rect[:3, :3].T + velo_from_rect[:3, 3]
        boxes[:, :3] = xyz
        boxes[:, 3] = dims[:, 2]  # l
        boxes[:, 4] = dims[:, 1]  # w
        boxes[:, 5] = dims[:, 0]  # h
        boxes[:, 6] = _wrap_pi(-ry - np.pi / 2)
    counts = np.zeros(m, dtype=np.int64)
    if points is not None and m:
        counts = points_in_boxes(points, boxes).sum(axis=1).astype(np.int64)
    return Boxes(
        names=np.asarray([class_map[o.type] for o in kept], dtype=np.str_),
        boxes=boxes,
        instance=np.arange(1, m + 1, dtype=np.int64),
        moving=np.zeros(m, dtype=bool),
        num_points=counts,
    )


_FRAME_NAME = re.compile(r"^(\d+)\.bin$")


class KITTIObjectDataset:
    """The frames of one split of the KITTI object layout (``root/training`` or ``root/testing``).

    Args:
        root: the folder holding ``training/`` (and ``testing/``).
        split: ``"training"`` or ``"testing"`` (any sub-folder with ``velodyne/`` works).
        ids: frame ids to use (``"000123"`` or ``123``), or the path of an ``ImageSets``-style
            text file with one id per line; default every ``velodyne/*.bin``, sorted.
        class_map: KITTI type -> box class for ``boxes``.

    ``len(ds)``; ``scan(i)``, ``boxes(i)``, ``calib(i)``, ``sample(i)`` and ``frame_id(i)`` take
    the position ``i`` in ``0..len-1``.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        split: str = "training",
        ids: Iterable[str | int] | str | os.PathLike[str] | None = None,
        class_map: Mapping[str, str] = KITTI_CLASS_MAP,
    ) -> None:
        self.root = Path(root)
        self.split = split
        self.path = self.root / split
        self.class_map = dict(class_map)
        if not self.root.is_dir():
            raise DataError(f"{self.root}: KITTI object root folder not found")
        if not self.path.is_dir():
            raise DataError(f"{self.path}: no '{split}' folder in the KITTI object root")
        vel = self.path / "velodyne"
        if not vel.is_dir():
            raise DataError(f"{self.path}: no 'velodyne' folder; not a KITTI object split")
        if not (self.path / "calib").is_dir():
            raise DataError(f"{self.path}: no 'calib' folder (needed for the LiDAR-frame boxes)")
        if ids is None:
            found = sorted(
                (int(m.group(1)), f.stem) for f in vel.iterdir() if (m := _FRAME_NAME.match(f.name))
            )
            self.ids: list[str] = [stem for _, stem in found]
            if not self.ids:
                raise DataError(f"{vel}: no NNNNNN.bin scans")
        else:
            self.ids = self._given_ids(ids)
            missing = [i for i in self.ids if not (vel / f"{i}.bin").is_file()]
            if missing:
                raise DataError(
                    f"{vel}: {len(missing)} of {len(self.ids)} requested scans are missing, "
                    f"e.g. {missing[0]}.bin"
                )

    @staticmethod
    def _given_ids(ids: Iterable[str | int] | str | os.PathLike[str]) -> list[str]:
        if isinstance(ids, (str, os.PathLike)):
            p = Path(ids)
            if not p.is_file():
                raise DataError(f"{p}: frame id list not found")
            text = read_text_file(p, "frame id list")
            raw: list[str | int] = [ln.strip() for ln in text.splitlines() if ln.strip()]
            where = str(p)
        else:
            raw, where = list(ids), "ids"
        out = []
        for k, i in enumerate(raw):
            text = str(i).strip()
            if not text.isdigit():
                raise DataError(f"{where}: entry {k + 1} ({i!r}) is not a frame number")
            out.append(f"{int(text):06d}")
        return out

    @property
    def has_labels(self) -> bool:
        """Whether the split has ``label_2`` (the ``testing`` split has not)."""
        return (self.path / "label_2").is_dir()

    def __len__(self) -> int:
        return len(self.ids)

    def __repr__(self) -> str:
        return f"KITTIObjectDataset({str(self.root)!r}, split={self.split!r}, frames={len(self)})"

    def frame_id(self, i: int) -> str:
        """The 6-digit file number of frame position ``i``."""
        if not -len(self) <= i < len(self):
            raise IndexError(f"{self.path}: frame position {i} out of range 0..{len(self) - 1}")
        return self.ids[i]

    def scan_path(self, i: int) -> Path:
        return self.path / "velodyne" / f"{self.frame_id(i)}.bin"

    def label_path(self, i: int) -> Path:
        return self.path / "label_2" / f"{self.frame_id(i)}.txt"

    def calib_path(self, i: int) -> Path:
        return self.path / "calib" / f"{self.frame_id(i)}.txt"

    def scan(self, i: int) -> npt.NDArray[np.float32]:
        """``(N, 4) float32`` x, y, z [m] (LiDAR frame) and reflectance of frame ``i``."""
        return read_scan(self.scan_path(i))

    def calib(self, i: int) -> dict[str, F64]:
        """The calibration of frame ``i`` (``read_object_calib``)."""
        return read_object_calib(self.calib_path(i))

    def objects(self, i: int) -> list[KITTIObject]:
        """The label lines of frame ``i`` as published (camera frame, DontCare included)."""
        if not self.has_labels:
            raise DataError(
                f"{self.path}: no 'label_2' folder; the '{self.split}' split is unlabelled"
            )
        return read_object_labels(self.label_path(i))

    def boxes(self, i: int, points: npt.ArrayLike | None = None) -> Boxes:
        """The objects of frame ``i`` in its LiDAR frame (``camera_to_lidar_boxes``).

        ``num_points`` is 0 unless ``points`` (the frame's ``(N, >=3)`` scan) is given.
        """
        return camera_to_lidar_boxes(self.objects(i), self.calib(i), self.class_map, points)

    def sample(self, i: int) -> tuple[npt.NDArray[np.float32], Boxes]:
        """``(scan (N, 4) float32, Boxes)`` of frame ``i``, with points counted per box."""
        pts = self.scan(i)
        return pts, self.boxes(i, points=pts)
