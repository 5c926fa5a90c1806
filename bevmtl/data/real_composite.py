"""A validation set from real scans, real objects pasted into them (``data=real_composite``).

Backgrounds are the 6 consecutive real KITTI scans 000000-000005 of sequence 00
(``kitti-odometry-seq00/sequences/00``) with SemanticKITTI's own poses
(``poses_semantickitti.txt``). They have no labels. Every background point is labelled
``BACKGROUND_SEMANTIC = 9``, the id semantic-kitti-api's ``semantic-kitti-mos.yaml`` names
``static``, except those of the one real road user that moves through them
(``BACKGROUND_MOVERS``, annotated by hand here): those are ``BACKGROUND_MOVING = 251``, that
file's ``moving``. ``MotionLabelMap`` maps 9 to static (so does the official MOS map), never to
ignore: a moving prediction on the background is a false positive that the scores must count (0
"unlabeled" or 1 "outlier" would hide it), and 9 and 251 claim no semantic class (road,
building, car) that nobody checked.

Objects are real labelled SemanticKITTI instances of ``semantickitti-seq08-pair/sequences/08``
(scans 000720 and 001500): moving persons (raw id 254) pasted walking, and cars (raw id 10) pasted
parked. Each instance is cut in its source LiDAR frame and normalised to its footprint centre on
the ground (``Template``). It is pasted at about its source range (the point density fits) and
turned about the sensor's z axis by the change of azimuth, so the sensor sees the side it saw in
the source. A person walks in the world frame (the LiDAR frame of scan 0) at 0.8-1.8 m/s (one scan
= 0.1 s) along a straight or gently curved path; in scan k its points are ``inv(T_k) . world``
(``T_k`` the LiDAR pose, ``Tr^-1 . P_k . Tr``, as ``bevmtl.data.semantickitti`` reads it). A car
keeps one world pose. The ground height comes from the background (a low percentile of the heights
of the 6 scans, merged in the world frame, around the object), and a position is rejected where
background points above the ground stand in the object's footprint, where it leaves the BEV grid in
any scan, or where it would hide or be hidden by another pasted object. Background points behind
an object (in its angular footprint in a 64 x 2048 range image over the HDL-64E's +2..-24.9 deg,
farther than the object there) are removed, as a ray would be stopped.

Persons are labelled 254 (instance ids 1, 2, ...) except in the first ``warmup_scans`` scans of a
sequence, where they are 0 (unlabeled, ignored): a window there is padded by repeating the first
scan (``SemanticKITTIIndex``), so nothing can look moving in it.

Written (``build_real_composite``, atomically as one folder)::

    ROOT/composite.json                 seed, sources, speeds, what was pasted where (per scan)
    ROOT/sequences/NN/velodyne/*.bin    background points first (file order), then the objects
    ROOT/sequences/NN/labels/*.label    9 background, 251 the background's mover, 10 car,
                                        254 person (movers 0 in warm-up scans)
    ROOT/sequences/NN/poses.txt         the background's poses (camera 0, KITTI convention)
    ROOT/sequences/NN/calib.txt         the background's calibration

Sequences ``00 .. N-1`` hold persons and cars; ``N .. 2N-1`` are the same scans with the same cars
and no person (false-positive counting; the background's own mover is in both).
``score_predictions`` scores ``bevmtl-eval`` predictions on it; ``composite_datamodule`` is the
data module of ``conf/data/real_composite.yaml``.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import numpy.typing as npt

from bevmtl.data.labels import MOVING, MotionLabelMap
from bevmtl.data.semantickitti import (
    DataError,
    SemanticKITTISequence,
    read_calib,
    read_label,
    read_scan,
    write_calib,
    write_label,
    write_poses,
    write_scan,
)
from bevmtl.fileio import atomic_dir
from bevmtl.geometry import BEVGrid

if TYPE_CHECKING:
    from bevmtl.data.datamodule import BEVDataModule

__all__ = [
    "BACKGROUND_DIR",
    "BACKGROUND_MOVERS",
    "BACKGROUND_MOVING",
    "BACKGROUND_SEMANTIC",
    "CAR",
    "OBJECTS_DIR",
    "PERSON",
    "BackgroundMover",
    "CompositeError",
    "CompositeScore",
    "Template",
    "build_real_composite",
    "composite_datamodule",
    "ground_height",
    "load_templates",
    "occluded",
    "range_image_cells",
    "read_composite_info",
    "score_predictions",
    "total_score",
]

#: Raw id of every background point: "static" in semantic-kitti-mos.yaml (module docstring).
BACKGROUND_SEMANTIC = 9
#: Raw id of the background's own movers: "moving" in semantic-kitti-mos.yaml (module docstring).
BACKGROUND_MOVING = 251
#: Raw ids of the pasted objects (semantic-kitti.yaml): moving-person and car.
PERSON = 254
CAR = 10
UNLABELED = 0
#: Where the sources lie under the shared data folder (names recorded in composite.json).
BACKGROUND_DIR = "kitti-odometry-seq00/sequences/00"
BACKGROUND_POSES = "poses_semantickitti.txt"
OBJECTS_DIR = "semantickitti-seq08-pair/sequences/08"
#: KITTI's HDL-64E is mounted 1.73 m above the road; a paste position's ground may differ from
#: the road under the car by at most ``MAX_GROUND_STEP`` [m] (a kerb, a slope).
SENSOR_HEIGHT = 1.73
MAX_GROUND_STEP = 0.4
#: HDL-64E at 10 Hz: time between scans [s]; walking speeds [m/s].
SCAN_PERIOD = 0.1
SPEED_RANGE = (0.8, 1.8)
#: Range image of the occlusion test: rows over the vertical field of view [deg], columns over
#: 360 deg of azimuth.
RANGE_IMAGE_SHAPE = (64, 2048)
FOV_UP_DEG, FOV_DOWN_DEG = 2.0, -24.9
COMPOSITE_INFO = "composite.json"

ObjectKind = Literal["person", "car"]
F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]


class CompositeError(DataError):
    """A source, composite or prediction file that cannot be used; the message names it."""


# ----------------------------------------------------------------------------- geometry


def _yaw(pose: F64) -> float:
    """Heading [rad] of a ``(4, 4)`` pose's x axis about z."""
    return math.atan2(float(pose[1, 0]), float(pose[0, 0]))


def _rot_z(angle: float) -> F64:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rigid_inverse(pose: F64) -> F64:
    """``inv(pose)`` of a rigid ``(4, 4)`` transform, exact, in float64."""
    inv = np.eye(4)
    inv[:3, :3] = pose[:3, :3].T
    inv[:3, 3] = -pose[:3, :3].T @ pose[:3, 3]
    return inv


def _transform(points: npt.NDArray[np.floating], matrix: F64) -> F64:
    """``(N, 3) float64``: x, y, z of ``points (N, >=3)`` mapped by a ``(4, 4)`` transform."""
    xyz = np.asarray(points, dtype=np.float64)[:, :3]
    return xyz @ matrix[:3, :3].T + matrix[:3, 3]


def range_image_cells(
    points: npt.ArrayLike,
) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], F64]:
    """Range-image cells of points, as the HDL-64E sees them from the LiDAR origin.

    Args:
        points: ``(N, >=3)`` x, y, z [m] in the scan's LiDAR frame.

    Returns:
        ``rows (N,)`` over elevation ``FOV_UP_DEG`` (row 0) .. ``FOV_DOWN_DEG`` (clipped to the
        ``RANGE_IMAGE_SHAPE[0]`` rows), ``cols (N,)`` over azimuth (``RANGE_IMAGE_SHAPE[1]``
        columns, wrapping at +-pi), and ``ranges (N,)`` [m], the 3-D distance from the origin.
    """
    xyz = np.asarray(points, dtype=np.float64)[:, :3]
    h, w = RANGE_IMAGE_SHAPE
    ranges = np.linalg.norm(xyz, axis=1)
    elev = np.degrees(np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1])))
    rows = np.floor((FOV_UP_DEG - elev) / (FOV_UP_DEG - FOV_DOWN_DEG) * h).astype(np.int64)
    azim = np.arctan2(xyz[:, 1], xyz[:, 0])
    cols = np.floor((azim + np.pi) / (2 * np.pi) * w).astype(np.int64) % w
    return np.clip(rows, 0, h - 1), cols, ranges


def footprint_image(occluder: npt.ArrayLike, dilate: int = 1) -> F64:
    """``RANGE_IMAGE_SHAPE`` float64: the nearest range [m] of an object per range-image cell of
    its angular footprint (``range_image_cells``), grown by ``dilate`` cells each way (closing
    the gaps between its own scan lines; columns wrap around); inf elsewhere.

    Args:
        occluder: ``(M, >=3)`` the object's points, x, y, z [m] in the scan's LiDAR frame.
    """
    h, w = RANGE_IMAGE_SHAPE
    nearest = np.full((h, w), np.inf)
    rows, cols, ranges = range_image_cells(occluder)
    np.minimum.at(nearest, (rows, cols), ranges)
    grown = nearest.copy()
    for dr in range(-dilate, dilate + 1):
        for dc in range(-dilate, dilate + 1):
            shifted = np.roll(nearest, dc, axis=1)  # azimuth wraps around
            if dr > 0:
                shifted = np.vstack([np.full((dr, w), np.inf), shifted[:-dr]])
            elif dr < 0:
                shifted = np.vstack([shifted[-dr:], np.full((-dr, w), np.inf)])
            np.minimum(grown, shifted, out=grown)
    return grown


def occluded(
    points: npt.ArrayLike, occluder: npt.ArrayLike, dilate: int = 1
) -> npt.NDArray[np.bool_]:
    """Which ``points`` a pasted object hides: a ray to them would stop at the object first.

    A point is hidden where its range-image cell is in the object's angular footprint
    (``footprint_image``) and its range is larger than the object's nearest range there.

    Args:
        points: ``(N, >=3)`` x, y, z [m], LiDAR frame of the scan.
        occluder: ``(M, >=3)`` the object's points [m], same frame.
        dilate: cells the footprint grows by, in rows and columns.

    Returns:
        ``(N,) bool``, True for a hidden point.
    """
    return _hidden(range_image_cells(points), footprint_image(occluder, dilate))


def _hidden(
    cells: tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], F64], image: F64
) -> npt.NDArray[np.bool_]:
    rows, cols, ranges = cells
    return np.asarray(ranges > image[rows, cols])


class _CloudIndex:
    """Points of a cloud bucketed by 1 m x-y cells, for radius queries in a large cloud.

    ``xyz``: ``(N, 3) float64`` [m], any frame with z up.
    """

    def __init__(self, xyz: F64, cell: float = 1.0) -> None:
        self.cell = cell
        ij = np.floor(xyz[:, :2] / cell).astype(np.int64)
        self.lo = ij.min(axis=0)
        self.ny = int(ij[:, 1].max() - self.lo[1] + 1)
        self.nx = int(ij[:, 0].max() - self.lo[0] + 1)
        keys = (ij[:, 0] - self.lo[0]) * self.ny + (ij[:, 1] - self.lo[1])
        order = np.argsort(keys, kind="stable")
        self.keys = keys[order]
        self.xyz = xyz[order]

    def near(self, at: npt.ArrayLike, radius: float) -> F64:
        """``(K, 3)`` the points within ``radius`` [m] (horizontally) of ``at`` ``(2,)`` [m]."""
        xy = [float(v) for v in np.asarray(at, dtype=np.float64)[:2]]
        i0, j0 = (math.floor((xy[d] - radius) / self.cell) for d in (0, 1))
        i1, j1 = (math.floor((xy[d] + radius) / self.cell) for d in (0, 1))
        j0, j1 = max(j0 - self.lo[1], 0), min(j1 - self.lo[1], self.ny - 1)
        parts = []
        for i in range(max(i0 - self.lo[0], 0), min(i1 - self.lo[0], self.nx - 1) + 1):
            a, b = np.searchsorted(self.keys, [i * self.ny + j0, i * self.ny + j1 + 1])
            parts.append(self.xyz[a:b])
        pts = np.concatenate(parts) if parts else np.zeros((0, 3))
        keep = np.hypot(pts[:, 0] - xy[0], pts[:, 1] - xy[1]) < radius
        return pts[keep]


def ground_height(
    cloud: npt.ArrayLike,
    xy: Sequence[float],
    radius: float = 1.5,
    percentile: float = 10.0,
    min_points: int = 20,
) -> float | None:
    """Ground height [m] at ``xy``: a low percentile of the heights of the cloud's points within
    ``radius`` [m] (horizontally) of it; None where fewer than ``min_points`` are there.

    Args:
        cloud: ``(N, >=3)`` x, y, z [m], any frame with z up (here: the world frame).
        xy: ``(2,)`` the position [m] in that frame.
    """
    pts = np.asarray(cloud)
    near = np.hypot(pts[:, 0] - xy[0], pts[:, 1] - xy[1]) < radius
    if np.count_nonzero(near) < min_points:
        return None
    return float(np.percentile(pts[near, 2], percentile))


# ----------------------------------------------------------------------------- background movers


@dataclass(frozen=True)
class BackgroundMover:
    """A real object that moves through the background scans, annotated by hand.

    The shared KITTI 00 scans have no labels, and they are not all static: a road user drives
    ahead of the car, slightly left of its lane. Left at 9, its points would count as false
    positives against a model that finds it. Its points in scan ``k`` are those inside an
    axis-aligned box of the world frame (the LiDAR frame of scan 0, metres): centred at
    ``start + k * step`` in x and y, ``half_size`` about it, and from ``z_above_ground[0]`` to
    ``z_above_ground[1]`` above the ground there (``ground_height`` of all scans within 3 m).
    It must hold at least ``min_points`` points of every scan (else the background files are
    not the ones it was annotated on).

    How it was annotated: the scans' non-ground points whose nearest neighbour in the previous
    scan (both in the world frame, SemanticKITTI's poses) lies more than 0.3 m away were
    clustered; one cluster of 50-80 points recurs in all six scans, moving 1.09 m per scan
    (10.9 m/s) along the road; every other cluster appears in at most three scans, at no
    consistent offset. ``start`` and ``step`` are the straight-line fit of the centre of its
    points above ground (residuals below 0.12 m), ``half_size`` holds its 1.7 x 0.8 m of
    returns with a margin, and no other point lies within 2.5 x 1.5 m of the centre.
    """

    description: str
    instance: int
    start: tuple[float, float]
    step: tuple[float, float]
    half_size: tuple[float, float] = (1.7, 1.0)
    z_above_ground: tuple[float, float] = (0.2, 2.5)
    min_points: int = 40

    def centre(self, k: int) -> F64:
        """``(2,)`` the box centre in scan ``k``, world frame [m]."""
        return np.asarray(self.start) + k * np.asarray(self.step)

    def inside(self, world: F64, k: int, ground: float) -> npt.NDArray[np.bool_]:
        """``(N,) bool``: which points ``world (N, 3)`` (world frame [m]) of scan ``k`` are its,
        with the ground at height ``ground`` [m] there."""
        c = self.centre(k)
        z = world[:, 2] - ground
        return (
            (np.abs(world[:, 0] - c[0]) <= self.half_size[0])
            & (np.abs(world[:, 1] - c[1]) <= self.half_size[1])
            & (z >= self.z_above_ground[0])
            & (z <= self.z_above_ground[1])
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "description": self.description,
            "semantic": BACKGROUND_MOVING,
            "instance": self.instance,
            "start_world_m": list(self.start),
            "step_world_m": list(self.step),
            "half_size_m": list(self.half_size),
            "z_above_ground_m": list(self.z_above_ground),
        }


#: The movers of the background scans (``BackgroundMover``). Instance ids start at 1000, clear
#: of the pasted objects' 1, 2, ...
BACKGROUND_MOVERS = (
    BackgroundMover(
        "a road user ahead, 24-31 m, driving away at 10.9 m/s (0.8 m wide, 1.65 m tall: a "
        "two-wheeler, by its returns)",
        instance=1000,
        start=(24.98, 2.17),
        step=(1.088, 0.071),
    ),
)


# ----------------------------------------------------------------------------- templates


@dataclass(frozen=True)
class Template:
    """One real instance cut from a labelled scan, normalised to its footprint on the ground.

    Attributes:
        kind: ``"person"`` or ``"car"``; ``semantic`` the raw id it is pasted with.
        source: ``"08/001500#6"`` (sequence / scan # instance).
        points: ``(N, 4) float32`` x, y [m] relative to the footprint centre (the middle of the
            points' x-y extent), z [m] above the source's ground there, remission; axes of the
            source LiDAR frame.
        azimuth: ``atan2(y, x)`` [rad] of the footprint centre in the source LiDAR frame.
        range: horizontal distance [m] of the footprint centre from the source sensor.
    """

    kind: ObjectKind
    semantic: int
    source: str
    points: F32
    azimuth: float
    range: float

    @property
    def radius(self) -> float:
        """Horizontal radius [m] of the points about the footprint centre."""
        return float(np.hypot(self.points[:, 0], self.points[:, 1]).max())

    @property
    def height(self) -> float:
        return float(self.points[:, 2].max())

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "source": self.source,
            "points": len(self.points),
            "range_m": round(self.range, 3),
            "azimuth_rad": round(self.azimuth, 5),
            "height_m": round(self.height, 3),
            "radius_m": round(self.radius, 3),
        }


def load_templates(
    objects_dir: str | os.PathLike[str],
    min_person_points: int = 30,
    min_car_points: int = 100,
    min_car_height: float = 1.0,
    max_range: float = 40.0,
) -> list[Template]:
    """The moving persons (raw 254) and cars (raw 10) of every labelled scan of a sequence.

    Args:
        objects_dir: a labelled SemanticKITTI sequence folder (``.../sequences/08``).
        min_person_points / min_car_points: instances with fewer points are left out (too
            sparse to be seen as what they are).
        min_car_height: cars seen less than this tall [m] (mostly hidden) are left out.
        max_range: instances farther [m] than this from the sensor are left out (they could not
            be pasted at their range inside the BEV grid).

    Returns:
        The templates, persons first, each kind ordered by scan and instance id.
    """
    seq = SemanticKITTISequence(objects_dir)
    if not seq.has_labels:
        raise CompositeError(f"{seq.path}: no 'labels' folder; object sources need labels")
    persons: list[Template] = []
    cars: list[Template] = []
    for i in range(len(seq)):
        frame = seq.frame(i)
        assert frame.semantic is not None and frame.instance is not None
        pts, sem, inst = frame.points, frame.semantic, frame.instance
        for semantic, out, least in (
            (PERSON, persons, min_person_points),
            (CAR, cars, min_car_points),
        ):
            for k in np.unique(inst[sem == semantic]):
                mask = (sem == semantic) & (inst == k)
                if np.count_nonzero(mask) < least:
                    continue
                obj = pts[mask]
                lo, hi = obj[:, :2].min(axis=0), obj[:, :2].max(axis=0)
                cx, cy = (float(v) for v in (lo + hi) / 2)
                if math.hypot(cx, cy) > max_range:
                    continue
                ground = ground_height(pts[~mask], (cx, cy), radius=2.5)
                lowest = float(obj[:, 2].min())
                base = lowest if ground is None else min(ground, lowest)
                local = obj.copy()
                local[:, 0] -= cx
                local[:, 1] -= cy
                local[:, 2] -= base
                kind: ObjectKind = "person" if semantic == PERSON else "car"
                if kind == "car" and float(local[:, 2].max()) < min_car_height:
                    continue
                source = f"{seq.name}/{seq.frame_ids[i]:06d}#{int(k)}"
                out.append(
                    Template(kind, semantic, source, local, math.atan2(cy, cx), math.hypot(cx, cy))
                )
    if not persons:
        raise CompositeError(
            f"{seq.path}: no moving-person instance (raw id {PERSON}) with at least "
            f"{min_person_points} points within {max_range} m"
        )
    return persons + cars


# ----------------------------------------------------------------------------- background


@dataclass(frozen=True)
class _Background:
    """The real scans the objects are pasted into.

    ``scans``: per scan ``(N_k, 4) float32`` (its LiDAR frame, metres; finite rows as in the
    file); ``poses_cam`` ``(F, 4, 4)`` camera-0 poses as stored; ``poses`` ``(F, 4, 4)`` LiDAR
    poses in the LiDAR frame of scan 0 (the world); ``calib`` the calibration matrices; ``world``
    every scan's points in the world frame, indexed; ``cells`` each scan's range-image cells;
    ``instance`` per scan ``(N_k,) uint16``: the ``BackgroundMover`` instance of each point (0:
    static background).
    """

    seq: SemanticKITTISequence
    scans: list[F32]
    poses_cam: F64
    poses: F64
    calib: dict[str, F64]
    world: _CloudIndex
    cells: list[tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], F64]]
    instance: list[npt.NDArray[np.uint16]]


def _load_background(path: Path) -> _Background:
    seq = SemanticKITTISequence(path, poses_file=BACKGROUND_POSES)
    for f in (path / BACKGROUND_POSES, path / "calib.txt"):
        if not f.is_file():
            raise CompositeError(f"{f}: background {f.name} not found")
    dropped = []
    scans = []
    for i in range(len(seq)):
        raw = read_scan(seq.scan_path(i))
        finite = np.isfinite(raw).all(axis=1)
        if not finite.all():
            dropped.append(seq.scan_path(i).name)
        scans.append(raw[finite])
    if dropped:  # kept-row order must match the files for the occlusion bookkeeping
        raise CompositeError(f"{path / 'velodyne'}: non-finite points in {dropped}")
    poses = seq.poses  # DataError naming the file for a bad line or a non-rigid pose
    per_scan = [_transform(s, p) for s, p in zip(scans, poses, strict=True)]
    world = _CloudIndex(np.concatenate(per_scan))
    calib = read_calib(path / "calib.txt")
    cells = [range_image_cells(s) for s in scans]
    return _Background(
        seq,
        scans,
        seq.poses_cam,
        poses,
        calib,
        world,
        cells,
        _mover_instances(path, per_scan, world),
    )


def _mover_instances(
    path: Path, per_scan: Sequence[F64], world: _CloudIndex
) -> list[npt.NDArray[np.uint16]]:
    """Per scan ``(N_k,) uint16``: the ``BACKGROUND_MOVERS`` instance of each point (0: none);
    ``per_scan`` the scans in the world frame [m]. A mover's box holding fewer than its
    ``min_points`` in a scan is a ``CompositeError``: not the scans it was annotated on."""
    out = [np.zeros(len(w), dtype=np.uint16) for w in per_scan]
    for mover in BACKGROUND_MOVERS:
        for k, w in enumerate(per_scan):
            centre = [float(v) for v in mover.centre(k)]
            ground = ground_height(world.near(centre, 3.0), centre, radius=3.0)
            own = mover.inside(w, k, ground) if ground is not None else np.zeros(len(w), bool)
            found = int(np.count_nonzero(own))
            if found < mover.min_points:
                raise CompositeError(
                    f"{path / 'velodyne'}: scan {k} has {found} points in the "
                    f"box of the annotated background mover ({mover.description}), expected >= "
                    f"{mover.min_points}: not the KITTI 00 scans 000000-000005 it was annotated on"
                )
            out[k][own] = mover.instance
    return out


# ----------------------------------------------------------------------------- placement


@dataclass
class _Placed:
    """An object placed in a sequence: its world pose in each scan and its points there.

    ``centres``: ``(F, 3) float64`` footprint centre on the ground, world frame [m];
    ``yaws``: ``(F,)`` world heading [rad] the template's axes are turned to;
    ``points``: per scan ``(M, 4) float32`` in that scan's LiDAR frame.
    """

    template: Template
    instance: int
    centres: F64
    yaws: F64
    points: list[F32]
    path: dict[str, Any]


def _scan_centre(centre_world: F64, pose: F64) -> F64:
    """``(3,)`` a world point [m] in the LiDAR frame of the scan with LiDAR pose ``pose``."""
    inv = _rigid_inverse(pose)
    return inv[:3, :3] @ centre_world + inv[:3, 3]


def _object_points(template: Template, centre: F64, yaw: float, pose: F64) -> F32:
    """``(M, 4) float32`` the template's points placed at ``centre`` (world [m]) turned to ``yaw``
    (world [rad]), in the LiDAR frame of the scan with LiDAR pose ``pose``: ``inv(T_k) . world``."""
    world = template.points[:, :3].astype(np.float64) @ _rot_z(yaw).T + centre
    out = np.empty((len(world), 4), dtype=np.float32)
    out[:, :3] = _transform(world, _rigid_inverse(pose))
    out[:, 3] = template.points[:, 3]
    return out


def _facing_yaw(template: Template, centre_world: F64, pose: F64) -> float:
    """World heading [rad] that turns the template so scan ``pose`` sees the side its source
    sensor saw: the turn about the sensor's z axis by the change of azimuth."""
    c = _scan_centre(centre_world, pose)
    return _yaw(pose) + math.atan2(c[1], c[0]) - template.azimuth


def _footprint_clear(
    bg: _Background, template: Template, centre: F64, yaw: float, margin: float = 0.15
) -> bool:
    """Whether no background point stands above the ground inside the object's footprint (its
    local x-y extent grown by ``margin`` [m]) at world pose ``centre`` [m], ``yaw`` [rad]."""
    local = template.points
    lo = local[:, :2].min(axis=0) - margin
    hi = local[:, :2].max(axis=0) + margin
    reach = float(np.hypot(np.abs(lo).max(), np.abs(hi).max()))
    pts = bg.world.near(centre[:2], reach)
    uv = (pts[:, :2] - centre[:2]) @ _rot_z(yaw)[:2, :2]  # world -> object axes (R^T p)
    inside = ((uv >= lo) & (uv <= hi)).all(axis=1)
    z = pts[inside, 2] - centre[2]
    solid = (z > 0.3) & (z < template.height + 0.3)
    return int(np.count_nonzero(solid)) <= 2


def _in_grid(points: F32, grid: BEVGrid, margin: float = 0.3) -> bool:
    """Whether every point ``(M, >=3)`` (LiDAR frame [m]) is in the grid's cells and height
    window, at least ``margin`` [m] inside its x-y edges."""
    x, y = points[:, 0], points[:, 1]
    return bool(
        (x.min() >= grid.x_range[0] + margin)
        & (x.max() < grid.x_range[1] - margin)
        & (y.min() >= grid.y_range[0] + margin)
        & (y.max() < grid.y_range[1] - margin)
        & grid.points_to_cells(points)[2].all()
    )


def _azimuth_span(points: F32) -> tuple[float, float]:
    """``(centre, half width)`` [rad] of the azimuths of ``points (M, >=3)`` (LiDAR frame)."""
    az = np.arctan2(points[:, 1], points[:, 0])
    mid = math.atan2(float(np.sin(az).mean()), float(np.cos(az).mean()))
    rel = np.angle(np.exp(1j * (az - mid)))
    return mid, float(np.abs(rel).max())


def _apart(a: list[F32], b: list[F32], margin: float = math.radians(1.0)) -> bool:
    """Whether two objects' azimuth spans are apart in every scan (neither hides the other)."""
    for pa, pb in zip(a, b, strict=True):
        (ma, wa), (mb, wb) = _azimuth_span(pa), _azimuth_span(pb)
        if abs(math.remainder(ma - mb, 2 * math.pi)) < wa + wb + margin:
            return False
    return True


def _try_place(
    rng: np.random.Generator,
    bg: _Background,
    template: Template,
    grid: BEVGrid,
    placed: Sequence[_Placed],
    instance: int,
    ref: int,
    range_jitter: float,
) -> _Placed | None:
    """One random placement of ``template`` (a walking person or a parked car), or None where
    it breaks a rule (module docstring)."""
    num = len(bg.poses)
    pose_ref = bg.poses[ref]
    rng_ref = template.range * rng.uniform(1.0 - range_jitter, 1.0 + range_jitter)
    # an azimuth whose ray at that range is inside the grid (x >= 0: the front half)
    half = math.asin(min(1.0, (grid.y_range[1] - grid.y_range[0]) / 2 / rng_ref))
    az = rng.uniform(-half, half)
    mid = pose_ref @ np.array([rng_ref * math.cos(az), rng_ref * math.sin(az), 0.0, 1.0])
    if template.kind == "person":
        speed = float(rng.uniform(*SPEED_RANGE))
        heading = float(rng.uniform(-math.pi, math.pi))
        turn = float(rng.uniform(-0.3, 0.3))  # yaw rate [rad/s]: at most ~10 deg over 6 scans
        step = speed * SCAN_PERIOD
        offsets = np.zeros((num, 2))
        for k in range(ref + 1, num):  # forward from the reference scan
            h = heading + turn * SCAN_PERIOD * (k - ref - 0.5)
            offsets[k] = offsets[k - 1] + step * np.array([math.cos(h), math.sin(h)])
        for k in range(ref - 1, -1, -1):  # and back
            h = heading + turn * SCAN_PERIOD * (k - ref + 0.5)
            offsets[k] = offsets[k + 1] - step * np.array([math.cos(h), math.sin(h)])
        path: dict[str, Any] = {
            "speed_mps": round(speed, 4),
            "step_m": round(step, 4),
            "heading_rad": round(heading, 4),
            "yaw_rate_radps": round(turn, 4),
        }
    else:
        offsets = np.zeros((num, 2))
        path = {"speed_mps": 0.0}
    centres = np.zeros((num, 3))
    centres[:, :2] = mid[:2] + offsets
    middle = centres[:, :2].mean(axis=0)
    radius = 1.5 + template.radius
    near = bg.world.near(middle, radius)
    ground = ground_height(near, middle, radius=radius)
    # a ground surface: many points at that height, about a sensor height below the sensor
    # (not the top of a hedge, a wall or a parked car)
    road = pose_ref[2, 3] - SENSOR_HEIGHT
    if ground is None or abs(ground - road) > MAX_GROUND_STEP:
        return None
    if np.count_nonzero(np.abs(near[:, 2] - ground) < 0.15) < 0.3 * len(near):
        return None
    centres[:, 2] = ground
    if template.kind == "person":
        yaws = np.array([_facing_yaw(template, centres[k], bg.poses[k]) for k in range(num)])
    else:  # parked: one world pose, turned for the reference scan
        yaws = np.full(num, _facing_yaw(template, centres[ref], pose_ref))
    points = []
    for k in range(num):
        pts = _object_points(template, centres[k], float(yaws[k]), bg.poses[k])
        if not _in_grid(pts, grid) or not _footprint_clear(bg, template, centres[k], yaws[k]):
            return None
        points.append(pts)
    if not all(_apart(points, other.points) for other in placed):
        return None
    return _Placed(template, instance, centres, yaws, points, path)


def _place_all(
    rng: np.random.Generator,
    bg: _Background,
    templates: Sequence[Template],
    grid: BEVGrid,
    num_persons: int,
    num_cars: int,
    tries: int,
    range_jitter: float,
) -> list[_Placed]:
    """Cars first (they are large: the harder fit), then persons; each template drawn at
    random, ``tries`` placements each before giving up on that object."""
    persons = [t for t in templates if t.kind == "person"]
    cars = [t for t in templates if t.kind == "car"]
    ref = len(bg.poses) // 2
    placed: list[_Placed] = []
    for pool, count in ((cars, num_cars), (persons, num_persons)):
        if not pool:
            continue
        for _ in range(count):
            for _ in range(tries):
                template = pool[int(rng.integers(len(pool)))]
                got = _try_place(
                    rng, bg, template, grid, placed, len(placed) + 1, ref, range_jitter
                )
                if got is not None:
                    placed.append(got)
                    break
    return placed


# ----------------------------------------------------------------------------- writing


def _compose_scan(
    background: F32,
    cells: tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], F64],
    objects: Sequence[tuple[_Placed, F32]],
    labelled: bool,
    mover_instance: npt.NDArray[np.uint16],
) -> tuple[F32, npt.NDArray[np.uint16], npt.NDArray[np.uint16], dict[str, int]]:
    """One composite scan: the background points not hidden by an object (file order), then
    each object's points.

    Args:
        background: ``(N, 4) float32`` the real scan (its LiDAR frame).
        cells: its ``range_image_cells``.
        objects: ``(placed object, its (M, 4) float32 points in this scan)``.
        labelled: whether movers (persons, the background's own) get their moving label
            (False in warm-up scans: 0).
        mover_instance: ``(N,) uint16`` the background's ``BackgroundMover`` instance per point
            (0: static background).

    Returns:
        ``points (P, 4)``, ``semantic (P,)``, ``instance (P,)``, and counts.
    """
    image = np.full(RANGE_IMAGE_SHAPE, np.inf)
    for _, pts in objects:  # hidden by any object = farther than the nearest one there
        np.minimum(image, footprint_image(pts), out=image)
    hidden = _hidden(cells, image)
    parts = [background[~hidden]]
    bg_inst = mover_instance[~hidden]
    bg_sem = np.full(len(parts[0]), BACKGROUND_SEMANTIC, dtype=np.uint16)
    bg_sem[bg_inst > 0] = BACKGROUND_MOVING if labelled else UNLABELED
    sem = [bg_sem]
    inst = [bg_inst]
    for obj, pts in objects:
        semantic = obj.template.semantic
        if semantic == PERSON and not labelled:
            semantic = UNLABELED
        parts.append(pts)
        sem.append(np.full(len(pts), semantic, dtype=np.uint16))
        inst.append(np.full(len(pts), obj.instance, dtype=np.uint16))
    semantic_all = np.concatenate(sem)
    counts = {
        "points": int(sum(len(p) for p in parts)),
        "background_hidden": int(np.count_nonzero(hidden)),
        # by the official MOS rule the scores use: persons and the background's mover
        "moving_points": int(
            np.count_nonzero(MotionLabelMap.default().motion(semantic_all) == MOVING)
        ),
    }
    return np.concatenate(parts), semantic_all, np.concatenate(inst), counts


def _object_record(obj: _Placed, bg: _Background) -> dict[str, Any]:
    scans = []
    for k, pts in enumerate(obj.points):
        c = _scan_centre(obj.centres[k], bg.poses[k])
        az = math.atan2(c[1], c[0])
        scans.append(
            {
                "frame": bg.seq.frame_ids[k],
                "centre_lidar_m": [round(float(v), 4) for v in c],
                "range_m": round(math.hypot(c[0], c[1]), 3),
                "azimuth_rad": round(az, 5),
                # the turn about the sensor's z axis, and the azimuth the sensor sees the object
                # at in the template's own axes (a person's: always the source's)
                "turn_rad": round(float(obj.yaws[k]) - _yaw(bg.poses[k]), 5),
                "view_azimuth_rad": round(
                    math.remainder(az - (obj.yaws[k] - _yaw(bg.poses[k])), 2 * math.pi), 5
                ),
                "points": len(pts),
            }
        )
    return {
        "instance": obj.instance,
        "semantic": obj.template.semantic,
        "moving": obj.template.kind == "person",
        "template": obj.template.source,
        **obj.path,
        "centre_world_m": [[round(float(v), 4) for v in c] for c in obj.centres],
        "scans": scans,
    }


def build_real_composite(
    out_root: str | os.PathLike[str],
    shared_data_dir: str | os.PathLike[str],
    seed: int = 0,
    num_sequences: int = 4,
    persons_per_sequence: int = 4,
    cars_per_sequence: int = 2,
    warmup_scans: int = 2,
    grid: BEVGrid | None = None,
    overwrite: bool = False,
    tries: int = 200,
    range_jitter: float = 0.15,
) -> dict[str, Any]:
    """Write the composite validation set (module docstring) to ``out_root``, atomically.

    Args:
        out_root: the dataset root to write (``ROOT/sequences/NN``, ``ROOT/composite.json``);
            built in a temporary folder beside it and renamed when complete.
        shared_data_dir: the folder holding ``BACKGROUND_DIR`` and ``OBJECTS_DIR``.
        seed: non-negative; the same seed and arguments give byte-identical files.
        num_sequences: sequences with persons; as many twins without persons follow them.
        persons_per_sequence / cars_per_sequence: objects to place in each (fewer where no free
            position is found in ``tries`` draws; ``composite.json`` says how many were).
        warmup_scans: first scans of a sequence where persons are labelled 0 (ignored), because
            their windows are padded with repeats of scan 0 (default 2: T = 3).
        grid: the BEV grid objects must stay inside in every scan (LiDAR frame of that scan);
            default ``BEVGrid()`` (x 0..48 m, y -16..16 m).
        overwrite: replace an existing ``out_root`` (else ``FileExistsError``).
        tries: placements tried per object.
        range_jitter: pasted range = source range times ``1 +- range_jitter`` (uniform).

    Returns:
        The ``composite.json`` content.
    """
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise CompositeError(f"seed must be a non-negative integer, got {seed!r}")
    if num_sequences < 1:
        raise CompositeError(f"num_sequences must be >= 1, got {num_sequences}")
    grid = grid or BEVGrid()
    shared = Path(shared_data_dir)
    for sub in (BACKGROUND_DIR, OBJECTS_DIR):
        if not (shared / sub).is_dir():
            raise CompositeError(f"{shared / sub}: source sequence folder not found")
    bg = _load_background(shared / BACKGROUND_DIR)
    if warmup_scans < 0 or warmup_scans >= len(bg.scans):
        raise CompositeError(
            f"warmup_scans must be in 0..{len(bg.scans) - 1} ({len(bg.scans)} scans), "
            f"got {warmup_scans}"
        )
    templates = load_templates(shared / OBJECTS_DIR)
    placements = []
    for k in range(num_sequences):
        rng = np.random.default_rng(np.random.SeedSequence([int(seed), k]))
        objs = _place_all(
            rng, bg, templates, grid, persons_per_sequence, cars_per_sequence, tries, range_jitter
        )
        if not any(o.template.kind == "person" for o in objs):
            raise CompositeError(
                f"{shared / BACKGROUND_DIR}: found no free position for a person in "
                f"{tries} tries (sequence {k:02d}, seed {seed})"
            )
        placements.append(objs)
    info: dict[str, Any] = {
        "format": 2,
        "seed": int(seed),
        "num_sequences": num_sequences,
        "scan_period_s": SCAN_PERIOD,
        "speed_range_mps": list(SPEED_RANGE),
        "warmup_scans": warmup_scans,
        "background_semantic": BACKGROUND_SEMANTIC,
        "labels": {
            str(BACKGROUND_SEMANTIC): "background: static (semantic-kitti-mos.yaml 'static'; "
            "never ignored, so false positives on it count)",
            str(BACKGROUND_MOVING): "the background's own mover (background_movers): moving",
            str(CAR): "pasted parked car: static",
            str(PERSON): "pasted walking person: moving",
            str(UNLABELED): f"a mover in the first {warmup_scans} scans: ignored "
            "(their windows are padded)",
        },
        "background_movers": [m.to_dict() for m in BACKGROUND_MOVERS],
        "grid": grid.to_dict(),
        "range_image": {
            "shape": list(RANGE_IMAGE_SHAPE),
            "fov_up_deg": FOV_UP_DEG,
            "fov_down_deg": FOV_DOWN_DEG,
        },
        "sources": {
            "background": {
                "path": BACKGROUND_DIR,
                "poses": BACKGROUND_POSES,
                "frames": bg.seq.frame_ids,
            },
            "objects": {"path": OBJECTS_DIR, "templates": [t.to_dict() for t in templates]},
        },
        "splits": {},
        "sequences": [],
    }
    movers = [f"{k:02d}" for k in range(num_sequences)]
    twins = [f"{k + num_sequences:02d}" for k in range(num_sequences)]
    info["splits"] = {
        "val": movers + twins,
        "test": movers + twins,
        "movers": movers,
        "static": twins,
    }
    with atomic_dir(out_root, overwrite=overwrite) as tmp:
        for with_persons, names in ((True, movers), (False, twins)):
            for k, (name, objs) in enumerate(zip(names, placements, strict=True)):
                kept = [o for o in objs if with_persons or o.template.kind != "person"]
                record = _write_sequence(tmp / "sequences" / name, bg, kept, warmup_scans, k)
                info["sequences"].append({**record, "movers": with_persons})
        text = json.dumps(info, indent=2) + "\n"
        (tmp / COMPOSITE_INFO).write_text(text, encoding="utf-8")
    return info


def _write_sequence(
    path: Path,
    bg: _Background,
    objs: Sequence[_Placed],
    warmup_scans: int,
    index: int,
) -> dict[str, Any]:
    """Write one composite sequence folder; its ``composite.json`` record."""
    scans = []
    for k, background in enumerate(bg.scans):
        name = f"{bg.seq.frame_ids[k]:06d}"
        points, sem, inst, counts = _compose_scan(
            background,
            bg.cells[k],
            [(o, o.points[k]) for o in objs],
            labelled=k >= warmup_scans,
            mover_instance=bg.instance[k],
        )
        write_scan(path / "velodyne" / f"{name}.bin", points)
        write_label(path / "labels" / f"{name}.label", sem, inst)
        scans.append({"frame": bg.seq.frame_ids[k], **counts})
    write_poses(path / "poses.txt", bg.poses_cam)
    write_calib(path / "calib.txt", bg.calib)
    return {
        "name": path.name,
        "placement": index,
        "objects": [_object_record(o, bg) for o in objs],
        "scans": scans,
    }


def read_composite_info(root: str | os.PathLike[str]) -> dict[str, Any]:
    """``ROOT/composite.json`` of a built composite; ``CompositeError`` naming the file (and
    saying how to build it) where it is missing or not such a record."""
    path = Path(root) / COMPOSITE_INFO
    if not path.is_file():
        raise CompositeError(
            f"{path}: not found; build the composite first: bevmtl-composite build {root}"
        )
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CompositeError(f"{path}: cannot read composite record ({err})") from err
    if not isinstance(info, dict) or not isinstance(info.get("sequences"), list):
        raise CompositeError(f"{path}: not a composite record (no 'sequences' list)")
    return info


# ----------------------------------------------------------------------------- scoring


@dataclass(frozen=True)
class CompositeScore:
    """Point-level scores of one sequence (or pooled), semantic-kitti-api's way.

    Attributes:
        scans: scans scored. ``tp`` / ``fp`` / ``fn``: moving points predicted moving / static
            points predicted moving / moving points predicted static, over every point whose
            label is not ignored (raw 0, 1). ``fp_in_grid``: false positives inside the BEV
            grid (LiDAR frame of their scan). ``moving``: ground-truth moving points.
    """

    scans: int
    tp: int
    fp: int
    fn: int
    fp_in_grid: int
    moving: int

    @property
    def moving_iou(self) -> float:
        """``tp / (tp + fp + fn)``; NaN where there is nothing moving, truly or predicted."""
        denom = self.tp + self.fp + self.fn
        return self.tp / denom if denom else float("nan")

    @property
    def fp_per_scan(self) -> float:
        """False-positive points per scan inside the grid."""
        return self.fp_in_grid / self.scans if self.scans else float("nan")

    def to_dict(self) -> dict[str, float | int]:
        return {
            "scans": self.scans,
            "tp": self.tp,
            "fp": self.fp,
            "fn": self.fn,
            "moving": self.moving,
            "fp_in_grid": self.fp_in_grid,
            "moving_iou": self.moving_iou,
            "fp_per_scan": self.fp_per_scan,
        }


def score_predictions(
    root: str | os.PathLike[str],
    predictions_root: str | os.PathLike[str],
    grid: BEVGrid | None = None,
    label_map: MotionLabelMap | None = None,
) -> dict[str, CompositeScore]:
    """Score ``.label`` predictions (as ``bevmtl-eval`` writes them) on a built composite.

    Args:
        root: the composite root (``ROOT/sequences/NN``, ``ROOT/composite.json``).
        predictions_root: ``bevmtl-eval``'s ``predictions_dir``: ``sequences/NN/predictions/
            NNNNNN.label``, one uint32 per point of the ``.bin`` (low 16 bits the raw id).
        grid: the BEV grid of the false-positive count (default ``BEVGrid()``, the paper's).
        label_map: raw id -> motion class, of truth and prediction alike (default: the official
            MOS rule, 251..259 moving, 0 and 1 ignored, everything else static).

    Returns:
        Per sequence scored (those with a ``predictions`` folder), a ``CompositeScore``.
        A sequence's every scan needs its prediction file (else ``CompositeError`` naming it).
    """
    info = read_composite_info(root)
    grid = grid or BEVGrid()
    lm = label_map or MotionLabelMap.default()
    preds = Path(predictions_root)
    out: dict[str, CompositeScore] = {}
    for record in info["sequences"]:
        name = str(record.get("name"))
        pred_dir = preds / "sequences" / name / "predictions"
        if not pred_dir.is_dir():
            continue
        seq = SemanticKITTISequence(Path(root) / "sequences" / name)
        tp = fp = fn = fp_grid = moving = 0
        for i in range(len(seq)):
            raw = read_scan(seq.scan_path(i))
            sem, _ = read_label(seq.label_path(i), num_points=len(raw))
            pred_path = pred_dir / f"{seq.frame_ids[i]:06d}.label"
            if not pred_path.is_file():
                raise CompositeError(
                    f"{pred_path}: prediction file not found (scan {seq.scan_path(i)})"
                )
            pred, _ = read_label(pred_path, num_points=len(raw))
            truth = lm.motion(sem)
            scored = truth != 255
            is_moving = truth == MOVING
            said_moving = lm.motion(pred) == MOVING
            _, _, inside = grid.points_to_cells(raw)
            false_pos = scored & ~is_moving & said_moving
            tp += int(np.count_nonzero(is_moving & said_moving))
            fn += int(np.count_nonzero(is_moving & ~said_moving))
            fp += int(np.count_nonzero(false_pos))
            fp_grid += int(np.count_nonzero(false_pos & inside))
            moving += int(np.count_nonzero(is_moving))
        out[name] = CompositeScore(len(seq), tp, fp, fn, fp_grid, moving)
    if not out:
        raise CompositeError(
            f"{preds}: no predictions for any composite sequence (expected "
            f"sequences/NN/predictions/*.label, as bevmtl-eval writes them)"
        )
    return out


def total_score(scores: Mapping[str, CompositeScore]) -> CompositeScore:
    """The pooled score of several sequences (sums of counts, as a dataset-level confusion)."""
    vals = list(scores.values())
    return CompositeScore(
        sum(s.scans for s in vals),
        sum(s.tp for s in vals),
        sum(s.fp for s in vals),
        sum(s.fn for s in vals),
        sum(s.fp_in_grid for s in vals),
        sum(s.moving for s in vals),
    )


# ----------------------------------------------------------------------------- data module


def composite_datamodule(
    root: str, splits: Mapping[str, Sequence[str]] | None = None, **kwargs: Any
) -> BEVDataModule:
    """The ``BEVDataModule`` of a built composite (``conf/data/real_composite.yaml``).

    Args:
        root: the composite root; where it has no ``sequences`` folder a ``CompositeError`` says
            to run ``bevmtl-composite build ROOT``.
        splits: split -> sequences; default from ``ROOT/composite.json``: ``val`` and ``test``
            every sequence, ``movers`` those with persons, ``static`` their twins without.
        kwargs: the other ``BEVDataModule`` arguments (checked against its signature first).
    """
    from bevmtl.config import check_config
    from bevmtl.data.datamodule import BEVDataModule

    if not (Path(root) / "sequences").is_dir():
        raise CompositeError(
            f"data.root={root}: no composite there (no 'sequences' folder); build it first: "
            f"bevmtl-composite build {root}"
        )
    if splits is None:
        splits = read_composite_info(root).get("splits")
        if not isinstance(splits, dict) or not splits:
            raise CompositeError(f"{Path(root) / COMPOSITE_INFO}: no 'splits' record")
    check_config({"_target_": f"{BEVDataModule.__module__}.BEVDataModule", **kwargs}, key="data")
    return BEVDataModule(root, splits=splits, **kwargs)
