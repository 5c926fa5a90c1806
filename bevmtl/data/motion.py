"""Ego-motion compensation: map past scans into the LiDAR frame of the current scan.

The paper's Eq. 1, ``F_k->t = P_t^-1 . (P_k . F_k)``, with LiDAR-frame poses ``T`` (``(4, 4)``,
scan frame -> world/first-scan frame, metres). The relative transform is composed in float64 once
per scan; only then are the float32 points transformed.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import numpy.typing as npt

from bevmtl.data.semantickitti import Frame, Window
from bevmtl.geometry import rigid_transform_rows

__all__ = ["compensate", "compensate_window", "relative_transform"]


def _check_pose(name: str, pose: npt.NDArray[np.float64]) -> None:
    if pose.shape != (4, 4):
        raise ValueError(f"{name} must be a (4, 4) homogeneous transform, got {pose.shape}")
    if not np.isfinite(pose).all():
        raise ValueError(f"{name} holds NaN or inf")


def relative_transform(pose_k: npt.ArrayLike, pose_t: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """``inv(T_t) . T_k`` (float64 ``(4, 4)``): LiDAR frame of scan k -> LiDAR frame of scan t."""
    tk = np.asarray(pose_k, dtype=np.float64)
    tt = np.asarray(pose_t, dtype=np.float64)
    _check_pose("pose_k", tk)
    _check_pose("pose_t", tt)
    # inv of a rigid transform: [R^T, -R^T t]; exact and cheaper than a general inverse.
    r, p = tt[:3, :3], tt[:3, 3]
    inv_t = np.eye(4)
    inv_t[:3, :3] = r.T
    inv_t[:3, 3] = -r.T @ p
    return inv_t @ tk


def compensate(
    points_k: npt.NDArray[np.floating], pose_k: npt.ArrayLike, pose_t: npt.ArrayLike
) -> npt.NDArray[np.float32]:
    """Map points of scan k into the LiDAR frame of scan t: ``p_t = inv(T_t) . T_k . p_k``.

    Args:
        points_k: ``(N, >=3)`` x, y, z [m] in scan k's LiDAR frame; extra columns (remission)
            are copied unchanged.
        pose_k, pose_t: ``(4, 4)`` LiDAR poses of scans k and t (same world frame).

    Returns:
        ``(N, C) float32``, a new array (the input is not modified).
    """
    pts = np.asarray(points_k)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points_k must have shape (N, >=3), got {pts.shape}")
    return _apply(pts, relative_transform(pose_k, pose_t))


def _apply(pts: npt.NDArray[np.floating], rel: npt.NDArray[np.float64]) -> npt.NDArray[np.float32]:
    """``(N, C) float32`` copy of ``pts`` with x, y, z mapped by the rigid ``rel (4, 4)``."""
    # The poses were composed in float64 (world coordinates reach kilometres); the relative
    # transform is small (metres), so applying it in float32 costs < 1e-5 m and halves the time.
    out = np.array(pts, dtype=np.float32, copy=True)
    rows = np.array(out[:, :3].T, order="C")  # contiguous rows: elementwise work is ~10x faster
    out[:, :3] = rigid_transform_rows(rows, rel).T
    return out


def compensate_window(window: Window) -> Window:
    """The same window with every past scan mapped into the LiDAR frame of scan t (``frames[0]``).

    The current scan is returned as is. Every point is then expressed in frame t, so ``poses``
    (the pose of the frame each scan's points are in, relative to frame t) become identities and
    compensating twice is a no-op.
    """
    pose_t = window.poses[0]
    origins = window.sensor_origins().copy()
    frames = [window.frames[0]]
    done: dict[int, Frame] = {id(window.frames[0]): window.frames[0]}
    for frame, pose_k in zip(window.frames[1:], window.poses[1:], strict=True):
        rel = relative_transform(pose_k, pose_t)
        origins[len(frames)] = rel[:3, :3] @ origins[len(frames)] + rel[:3, 3]
        # Padded past frames are the same object as the scan they repeat: compensate it once,
        # and keep sharing it so later stages can also skip the repeat.
        if id(frame) not in done:
            moved = not np.allclose(rel, np.eye(4), rtol=0.0, atol=1e-12)
            done[id(frame)] = replace(frame, points=_apply(frame.points, rel)) if moved else frame
        frames.append(done[id(frame)])
    return replace(
        window,
        frames=tuple(frames),
        poses=np.tile(np.eye(4), (len(frames), 1, 1)),
        origins=origins,
    )
