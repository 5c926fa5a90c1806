"""LiDAR odometry as a pose source: KISS-ICP poses for sequences and streams without SLAM poses.

A robot has no SLAM poses while it drives; ``LidarOdometry`` registers each scan against a local
map with KISS-ICP (Vizzo et al., RA-L 2023; the optional extra ``bevmtl[odometry]``, imported
only when an odometry is built) and returns its pose, so that motion compensation
(``bevmtl.data.motion``) runs on the scans alone.

Frames (KITTI velodyne, ``bevmtl.geometry``: x forward, y left, z up, metres):

* ``LidarOdometry.step`` and ``OdometryRun.poses_lidar``: ``(4, 4) float64`` pose of scan i's
  LiDAR frame in the LiDAR frame of the first scan (``T_0 = I``), the poses ``compensate`` takes.
* ``OdometryRun.poses_cam`` and the files written: the KITTI / SemanticKITTI ``poses.txt``
  convention, camera 0 of scan i in the camera-0 frame of scan 0, ``P_i = Tr . T_i . Tr^-1`` with
  ``Tr`` (LiDAR -> camera 0) from ``calib.txt`` (``velo_to_cam_poses``), so that
  ``SemanticKITTISequence(poses_file=...)`` reads them back as these LiDAR poses.

``compare_pose_sources`` measures pose files against a reference: the per-step translation [cm]
and rotation [deg] difference of the LiDAR-frame steps ``inv(T_{t-1}) . T_t``, and the BEV
occupancy IoU of the non-ground cells of scan t and of a past scan compensated into frame t.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from bevmtl.data.bev import BEVEncoder
from bevmtl.data.motion import compensate, relative_transform
from bevmtl.data.semantickitti import (
    SemanticKITTISequence,
    read_calib_tr,
    velo_to_cam_poses,
    write_poses,
)
from bevmtl.errors import BEVMTLError
from bevmtl.geometry import BEVGrid

__all__ = [
    "DEFAULT_POSES_NAME",
    "INSTALL_HINT",
    "NON_GROUND_Z",
    "NO_POSES",
    "LidarOdometry",
    "OdometryError",
    "OdometryRun",
    "PoseSourceReport",
    "compare_pose_sources",
    "odometry_poses",
    "require_kiss_icp",
    "step_differences",
    "write_odometry_poses",
]

#: How to install the optional dependency (named in every "kiss_icp is missing" error).
INSTALL_HINT = 'pip install "bevmtl[odometry]"'
#: The file ``bevmtl-odometry`` writes in the sequence folder unless told otherwise.
DEFAULT_POSES_NAME = "poses_kiss_icp.txt"
#: The pose source name of ``compare_pose_sources`` that means identity poses (no compensation).
NO_POSES = "none"
#: Non-ground rule of the occupancy IoU: the sensor is 1.73 m above the road, so z > -1.4 m in
#: the LiDAR frame keeps walls, poles, trunks and cars and drops the road surface.
NON_GROUND_Z = -1.4


class OdometryError(BEVMTLError):
    """LiDAR odometry cannot run: kiss_icp is missing, a setting or a scan is unusable."""


def require_kiss_icp() -> Any:
    """The ``kiss_icp`` package, imported now; ``OdometryError`` with the install hint where it
    is missing (``bevmtl[odometry]`` is an optional extra)."""
    try:
        import kiss_icp
        import kiss_icp.config
        import kiss_icp.kiss_icp
    except ImportError as err:
        raise OdometryError(
            f"LiDAR odometry needs the kiss_icp package, which is not installed ({err}); "
            f"install it with: {INSTALL_HINT}"
        ) from err
    return kiss_icp


def _positive(name: str, value: float) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise OdometryError(f"LidarOdometry.{name} must be a finite number > 0, got {value!r}")
    return v


class LidarOdometry:
    """Scan-by-scan KISS-ICP odometry in the LiDAR frame (x forward, y left, z up, metres).

    Args:
        voxel_size: edge [m] of the local map's voxels (KISS-ICP ``mapping.voxel_size``; its own
            default is ``max_range / 100``, 1 m for KITTI).
        max_range / min_range: points farther / nearer than this [m] from the sensor are not
            registered.
        deskew: undo the motion within a scan (KISS-ICP's constant-velocity deskew); needs the
            per-point ``timestamps`` in ``step``. Off by default: KITTI scans are published
            without timestamps.
        max_points_per_voxel: map points kept per voxel.
        threads: threads of the registration; ``1`` (default) gives the same poses bit for bit
            on every run, ``0`` uses every core.

    Raises ``OdometryError`` for a bad setting or when kiss_icp is not installed.
    """

    def __init__(
        self,
        voxel_size: float = 1.0,
        max_range: float = 100.0,
        min_range: float = 0.0,
        deskew: bool = False,
        max_points_per_voxel: int = 20,
        threads: int = 1,
    ) -> None:
        self.voxel_size = _positive("voxel_size", voxel_size)
        self.max_range = _positive("max_range", max_range)
        self.min_range = float(min_range)
        if not (math.isfinite(self.min_range) and 0 <= self.min_range < self.max_range):
            raise OdometryError(
                f"LidarOdometry.min_range must be in [0, max_range={self.max_range:g}), got "
                f"{min_range!r}"
            )
        if int(max_points_per_voxel) < 1:
            raise OdometryError(
                f"LidarOdometry.max_points_per_voxel must be >= 1, got {max_points_per_voxel!r}"
            )
        if int(threads) < 0:
            raise OdometryError(f"LidarOdometry.threads must be >= 0 (0: all), got {threads!r}")
        self.deskew = bool(deskew)
        self.max_points_per_voxel = int(max_points_per_voxel)
        self.threads = int(threads)
        self._kiss = require_kiss_icp()
        self._icp: Any = None
        self.reset()

    def __repr__(self) -> str:
        return (
            f"LidarOdometry(voxel_size={self.voxel_size:g}, max_range={self.max_range:g}, "
            f"min_range={self.min_range:g}, deskew={self.deskew}, threads={self.threads}, "
            f"scans={self.num_scans})"
        )

    def config(self) -> Any:
        """The ``kiss_icp.config.KISSConfig`` of these settings."""
        return self._kiss.config.KISSConfig(
            data={"max_range": self.max_range, "min_range": self.min_range, "deskew": self.deskew},
            mapping={
                "voxel_size": self.voxel_size,
                "max_points_per_voxel": self.max_points_per_voxel,
            },
            registration={"max_num_threads": self.threads},
        )

    def reset(self) -> None:
        """Forget the map and the poses: the next scan is the first one again (``T_0 = I``)."""
        self._icp = self._kiss.kiss_icp.KissICP(self.config())
        self._poses: list[npt.NDArray[np.float64]] = []

    @property
    def num_scans(self) -> int:
        """How many scans were registered since the last ``reset``."""
        return len(self._poses)

    @property
    def poses(self) -> npt.NDArray[np.float64]:
        """``(F, 4, 4) float64`` LiDAR pose of every registered scan in the first scan's LiDAR
        frame (metres); ``(0, 4, 4)`` before the first ``step``."""
        if not self._poses:
            return np.zeros((0, 4, 4))
        return np.stack(self._poses)

    @property
    def pose(self) -> npt.NDArray[np.float64] | None:
        """``(4, 4) float64`` LiDAR pose of the last scan in the first scan's LiDAR frame [m],
        or None before the first ``step``."""
        return self._poses[-1].copy() if self._poses else None

    def step(
        self, points_xyz: npt.ArrayLike, timestamps: npt.ArrayLike | None = None
    ) -> npt.NDArray[np.float64]:
        """Register one scan; returns its pose.

        Args:
            points_xyz: ``(N, >=3)`` x, y, z [m] in this scan's LiDAR frame (extra columns such
                as remission are ignored); rows with a NaN or inf are left out.
            timestamps: ``(N,)`` per-point time within the scan, in [0, 1], for ``deskew``
                (ignored without it).

        Returns:
            ``(4, 4) float64`` pose of this scan's LiDAR frame in the first scan's LiDAR frame
            (metres; the identity for the first scan).

        Raises:
            OdometryError: a wrong shape or no finite point (the odometry is then unchanged).
        """
        pts = np.asarray(points_xyz)
        if pts.ndim != 2 or pts.shape[1] < 3:
            raise OdometryError(f"points_xyz must have shape (N, >=3) x, y, z; got {pts.shape}")
        finite = np.isfinite(pts[:, :3]).all(axis=1)
        if not finite.any():
            raise OdometryError(
                f"scan of {len(pts)} points has no finite x, y, z: nothing to register (a "
                "sensor or file fault); the odometry was not advanced"
            )
        xyz = np.ascontiguousarray(pts[finite, :3] if not finite.all() else pts[:, :3], "f8")
        if self.deskew:
            if timestamps is None:
                raise OdometryError(
                    "LidarOdometry(deskew=True) needs the per-point timestamps (N,) of each scan"
                )
            ts = np.asarray(timestamps, dtype=np.float64).ravel()
            if ts.shape != (len(pts),):
                raise OdometryError(f"timestamps must have shape ({len(pts)},), got {ts.shape}")
            ts = np.ascontiguousarray(ts[finite])
        else:
            ts = np.zeros(0)
        self._icp.register_frame(xyz, ts)
        pose = np.array(self._icp.last_pose, dtype=np.float64)
        self._poses.append(pose)
        return pose.copy()


# ----------------------------------------------------------------------------- sequences


@dataclass(frozen=True)
class OdometryRun:
    """KISS-ICP over a sequence folder.

    Attributes:
        sequence: the sequence folder (``.../sequences/NN``).
        frame_ids: ``(F,)`` file numbers of the scans, in order.
        poses_lidar: ``(F, 4, 4) float64`` LiDAR poses in the first scan's LiDAR frame [m].
        tr: ``(4, 4) float64`` LiDAR -> camera 0 of the sequence's ``calib.txt``.
        seconds: ``(F,)`` wall time of each scan's registration [s] (reading excluded).
    """

    sequence: Path
    frame_ids: tuple[int, ...]
    poses_lidar: npt.NDArray[np.float64]
    tr: npt.NDArray[np.float64]
    seconds: npt.NDArray[np.float64]

    @property
    def poses_cam(self) -> npt.NDArray[np.float64]:
        """``(F, 4, 4) float64`` camera-0 poses in the camera-0 frame of the first scan
        (SemanticKITTI ``poses.txt`` convention), ``Tr . T . Tr^-1``."""
        return velo_to_cam_poses(self.poses_lidar, self.tr)

    @property
    def ms_per_scan(self) -> float:
        """Mean registration time per scan [ms]."""
        return float(1e3 * self.seconds.mean()) if len(self.seconds) else 0.0

    def file_poses(self) -> npt.NDArray[np.float64]:
        """``(max(frame_ids) + 1, 4, 4)`` camera poses, one per file number, as ``poses.txt``
        holds them: a file number without a scan (a cropped or gapped sequence) repeats the
        pose of the scan before it (the first scan's before the first), a placeholder that
        ``SemanticKITTISequence`` never reads."""
        cam = self.poses_cam
        out = np.empty((self.frame_ids[-1] + 1, 4, 4))
        pos = np.searchsorted(np.asarray(self.frame_ids), np.arange(len(out)), side="right") - 1
        out[:] = cam[np.maximum(pos, 0)]
        return out


def odometry_poses(
    sequence_dir: str | os.PathLike[str],
    odometry: LidarOdometry | None = None,
    calib_file: str = "calib.txt",
    limit: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> OdometryRun:
    """Run ``odometry`` (default ``LidarOdometry()``, reset first) over the velodyne scans of a
    sequence folder, in file order.

    Args:
        sequence_dir: a SemanticKITTI / KITTI sequence folder with ``velodyne/*.bin`` and
            ``calib.txt`` (read first, for ``Tr``: the poses file convention needs it).
        limit: only the first ``limit`` scans.
        progress: called ``progress(done, total)`` after each scan.

    Returns:
        ``OdometryRun`` with the LiDAR poses (first scan's LiDAR frame, metres).

    Raises:
        DataError: no sequence folder, no scans, a broken scan or calibration file (the message
            names it); OdometryError: kiss_icp missing.
    """
    seq = SemanticKITTISequence(sequence_dir, calib_file=calib_file)
    tr = read_calib_tr(seq.path / calib_file)
    n = len(seq) if limit is None else max(0, min(len(seq), int(limit)))
    if n == 0:
        raise OdometryError(f"{seq.path}: no scan to register (limit={limit})")
    odo = odometry if odometry is not None else LidarOdometry()
    odo.reset()
    seconds = np.zeros(n)
    for i in range(n):
        points = seq.scan(i)  # (N, 4), non-finite rows dropped
        t0 = time.perf_counter()
        odo.step(points)
        seconds[i] = time.perf_counter() - t0
        if progress is not None:
            progress(i + 1, n)
    return OdometryRun(seq.path, tuple(seq.frame_ids[:n]), odo.poses, tr, seconds)


def write_odometry_poses(
    path: str | os.PathLike[str], run: OdometryRun, overwrite: bool = False
) -> Path:
    """Write ``run``'s camera poses as a SemanticKITTI ``poses.txt`` (12 numbers a line, one line
    per file number, ``OdometryRun.file_poses``), atomically (a temporary file, then a rename).

    Raises ``OdometryError`` where ``path`` exists and ``overwrite`` is False.
    """
    out = Path(path)
    if out.exists() and not overwrite:
        raise OdometryError(f"{out}: file exists (pass overwrite=True / --overwrite to replace it)")
    write_poses(out, run.file_poses())
    return out


# ----------------------------------------------------------------------------- comparison


def _rotation_angle_deg(rot: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """``(...)`` rotation angle [deg] of ``(..., 3, 3)`` rotations; atan2 of the sine and cosine
    parts, accurate for small angles too (arccos of the trace is not)."""
    sin = 0.5 * np.linalg.norm(
        np.stack(
            [
                rot[..., 2, 1] - rot[..., 1, 2],
                rot[..., 0, 2] - rot[..., 2, 0],
                rot[..., 1, 0] - rot[..., 0, 1],
            ],
            axis=-1,
        ),
        axis=-1,
    )
    cos = 0.5 * (np.trace(rot, axis1=-2, axis2=-1) - 1.0)
    return np.degrees(np.arctan2(sin, cos))


def step_differences(
    poses: npt.NDArray[np.float64], reference: npt.NDArray[np.float64]
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Per-step difference of two pose sequences of the same scans.

    Args:
        poses, reference: ``(F, 4, 4) float64`` LiDAR poses [m] (each in its own fixed frame).

    Returns:
        ``(F - 1,)`` translation [m] and ``(F - 1,)`` rotation [deg] of
        ``inv(S_ref) . S`` for each step ``S = inv(T_{t-1}) . T_t`` (scan t in scan t-1's LiDAR
        frame): how far the two sources disagree on each scan-to-scan motion.
    """
    a = np.asarray(poses, dtype=np.float64)
    b = np.asarray(reference, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 3 or a.shape[1:] != (4, 4):
        raise ValueError(f"poses {a.shape} and reference {b.shape} must both be (F, 4, 4)")
    diff = [
        relative_transform(relative_transform(b[t], b[t - 1]), relative_transform(a[t], a[t - 1]))
        for t in range(1, len(a))
    ]
    if not diff:
        return np.zeros(0), np.zeros(0)
    d = np.stack(diff)
    return np.linalg.norm(d[:, :3, 3], axis=1), _rotation_angle_deg(d[:, :3, :3])


@dataclass(frozen=True)
class PoseSourceReport:
    """How one pose source does on a sequence, against the reference (the first source).

    Attributes:
        name: the source as given (a poses file name or ``"none"``).
        path: the file read, or None for ``"none"`` (identity poses).
        step_translation_cm / step_rotation_deg: ``(F - 1,)`` per-step difference against the
            reference (``step_differences``), in cm and degrees.
        iou: gap ``g`` -> ``(F - g,)`` BEV IoU of the occupied non-ground cells of scan t and of
            scan t-g compensated into frame t with this source's poses (t = g .. F-1).
    """

    name: str
    path: Path | None
    step_translation_cm: npt.NDArray[np.float64]
    step_rotation_deg: npt.NDArray[np.float64]
    iou: dict[int, npt.NDArray[np.float64]]


def _source_poses(seq_dir: Path, name: str) -> tuple[Path | None, npt.NDArray[np.float64] | None]:
    """The file of a pose source and its LiDAR poses ``(F, 4, 4)`` (None for ``"none"``)."""
    if name == NO_POSES:
        return None, None
    # A name is looked up in the sequence folder first (poses.txt), then as a path.
    path = seq_dir / name if (seq_dir / name).is_file() else Path(name)
    seq = SemanticKITTISequence(seq_dir, poses_file=str(path.resolve()))
    return path, seq.poses


def _occupied(encoder: BEVEncoder, points: npt.NDArray[np.float32], z_min: float) -> Any:
    """``(H, W) bool`` cells holding a point ``(N, 4)`` with z > ``z_min`` (LiDAR frame, m)."""
    return encoder.encode(points[points[:, 2] > z_min]).bev[0] > 0


def _iou(a: npt.NDArray[np.bool_], b: npt.NDArray[np.bool_]) -> float:
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / union) if union else math.nan


def compare_pose_sources(
    sequence_dir: str | os.PathLike[str],
    sources: Sequence[str],
    grid: BEVGrid | None = None,
    gaps: Sequence[int] = (1, 2),
    non_ground_z: float = NON_GROUND_Z,
    limit: int | None = None,
) -> list[PoseSourceReport]:
    """Compare pose sources of a sequence's scans; the first source is the reference.

    Args:
        sequence_dir: the sequence folder (``velodyne/``, ``calib.txt``).
        sources: poses file names, each looked up in ``sequence_dir`` first and then as a path
            (KITTI camera-0 convention, converted to LiDAR poses with the folder's ``Tr``), or
            ``"none"`` for identity poses (scans not compensated).
        grid: the BEV grid of the IoU (LiDAR frame of scan t, metres); default ``BEVGrid()``,
            the paper's 0.1 m grid, 48 m ahead and 16 m to each side.
        gaps: the past scans compensated into frame t: t-1 -> t, t-2 -> t, ...
        non_ground_z: points with z [m] above it (in frame t) count as non-ground.
        limit: only the first ``limit`` scans.

    Returns:
        one ``PoseSourceReport`` per source, in order.

    Raises:
        DataError: a missing or broken folder or poses file, too few poses (names the file).
    """
    if not sources:
        raise OdometryError("compare_pose_sources: no pose source given")
    if any(int(g) < 1 for g in gaps):
        raise OdometryError(f"compare_pose_sources: gaps must be >= 1, got {list(gaps)}")
    seq = SemanticKITTISequence(sequence_dir)
    n = len(seq) if limit is None else max(1, min(len(seq), int(limit)))
    loaded = [_source_poses(seq.path, name) for name in sources]
    ref = loaded[0][1]
    encoder = BEVEncoder(grid=grid or BEVGrid(), channels=("occupancy",))
    scans = [seq.scan(i) for i in range(n)]
    current = [_occupied(encoder, s, non_ground_z) for s in scans]
    reports = []
    for name, (path, poses) in zip(sources, loaded, strict=True):
        lidar = np.tile(np.eye(4), (n, 1, 1)) if poses is None else poses[:n]
        ref_lidar = np.tile(np.eye(4), (n, 1, 1)) if ref is None else ref[:n]
        dt, dr = step_differences(lidar, ref_lidar)
        iou: dict[int, npt.NDArray[np.float64]] = {}
        for g in (int(g) for g in gaps):
            values = [
                _iou(
                    current[t],
                    _occupied(
                        encoder, compensate(scans[t - g], lidar[t - g], lidar[t]), non_ground_z
                    ),
                )
                for t in range(g, n)
            ]
            iou[g] = np.asarray(values, dtype=np.float64)
        reports.append(PoseSourceReport(name, path, 100.0 * dt, dr, iou))
    return reports
