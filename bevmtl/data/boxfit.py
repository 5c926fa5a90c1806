"""Oriented boxes fitted to the SemanticKITTI instances of one scan (issue 5 §3a).

SemanticKITTI has no boxes; its instance labels (high 16 bits of the ``.label`` words) group the
points of each object. Per instance, the box is the minimum-area rectangle around its points in
BEV (convex hull + rotating calipers) plus their z extent. The result is a ``Boxes`` in the
scan's LiDAR frame (x forward, y left, z up; metres), z = box centre.

A fitted box has no front or back: its yaw is the direction of the long side wrapped to
``[-pi/2, pi/2)``. Points only cover the sides facing the sensor, so the box of a partly seen
object is smaller than the object; that is what the current frame's points support.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import numpy.typing as npt

from bevmtl.data.boxes import Boxes

__all__ = [
    "INSTANCE_CLASSES",
    "convex_hull",
    "fit_instance_boxes",
    "min_area_rectangle",
]

F64 = npt.NDArray[np.float64]

#: Box class -> raw SemanticKITTI ids (static and moving together). Names follow
#: ``bevmtl.data.boxes.BOX_CLASSES`` where one exists (car, pedestrian, cyclist); truck,
#: other-vehicle (buses included) and motorcyclist keep their SemanticKITTI names.
INSTANCE_CLASSES: dict[str, tuple[int, ...]] = {
    "car": (10, 252),
    "truck": (18, 258),
    "other-vehicle": (13, 20, 257, 259),
    "pedestrian": (30, 254),
    "cyclist": (31, 253),
    "motorcyclist": (32, 255),
}

_RAW_MOVING_MIN, _RAW_MOVING_MAX = 251, 259


def convex_hull(xy: npt.ArrayLike) -> F64:
    """Convex hull of 2-D points, counter-clockwise, without collinear or repeated vertices.

    Quickhull with an explicit stack; each step is one vectorised pass over the points still
    outside the hull, so there is no Python loop over points.

    Args:
        xy: ``(N, 2)`` points (any unit).

    Returns:
        ``(H, 2) float64`` hull vertices, starting at the lowest-x (then lowest-y) point.
        ``H = 1`` for a single distinct point and ``H = 2`` for collinear points (the two ends).
    """
    pts = np.unique(np.asarray(xy, dtype=np.float64).reshape(-1, 2), axis=0)
    if len(pts) == 0:
        raise ValueError("convex_hull needs at least one point")
    if len(pts) == 1:
        return pts
    # np.unique sorts rows lexicographically: the first is the leftmost, the last the rightmost.
    a, b = pts[0], pts[-1]
    span = float(np.abs(pts - pts.mean(axis=0)).max())
    eps = 1e-12 * max(span, 1e-300) ** 2  # cross products below this count as collinear

    def right_of(p: F64, q: F64, cand: F64) -> F64:
        d = q - p
        cross = d[0] * (cand[:, 1] - p[1]) - d[1] * (cand[:, 0] - p[0])
        return cand[cross < -eps]

    hull: list[F64] = []
    # Items are either a vertex to emit or a segment (p, q, points right of p->q) to expand;
    # pushing children in reverse order keeps the output in counter-clockwise order.
    stack: list[tuple[F64, F64, F64] | F64] = [(b, a, right_of(b, a, pts)), b]
    stack.append((a, b, right_of(a, b, pts)))
    stack.append(a)
    while stack:
        item = stack.pop()
        if not isinstance(item, tuple):
            hull.append(item)
            continue
        p, q, cand = item
        if len(cand) == 0:
            continue
        d = q - p
        dist = d[1] * (cand[:, 0] - p[0]) - d[0] * (cand[:, 1] - p[1])
        f = cand[int(np.argmax(dist))]
        stack.append((f, q, right_of(f, q, cand)))
        stack.append(f)
        stack.append((p, f, right_of(p, f, cand)))
    return np.asarray(hull, dtype=np.float64)


def _wrap_half_pi(yaw: float) -> float:
    """Angle wrapped to ``[-pi/2, pi/2)`` (a fitted box's heading is defined modulo pi)."""
    wrapped = (yaw + math.pi / 2) % math.pi - math.pi / 2
    return -math.pi / 2 if wrapped >= math.pi / 2 else wrapped


def min_area_rectangle(
    xy: npt.ArrayLike, min_size: float = 0.1
) -> tuple[float, float, float, float, float]:
    """Minimum-area rectangle enclosing 2-D (BEV) points.

    Rotating calipers: one side of the optimal rectangle lies on a hull edge, so every hull edge
    direction is tried at once (a ``(H, E)`` projection per axis) and the smallest area wins.

    Args:
        xy: ``(N, 2)`` points, x and y in metres (LiDAR frame).
        min_size: smallest length and width returned [m]; a single point or collinear points
            give a box of this width (and length) instead of a zero or NaN size.

    Returns:
        ``(cx, cy, length, width, yaw)``: centre [m], sizes [m] with ``length >= width``, and
        yaw [rad] of the long side from the x axis, wrapped to ``[-pi/2, pi/2)``.
    """
    hull = convex_hull(xy)
    if len(hull) == 1:
        return float(hull[0, 0]), float(hull[0, 1]), min_size, min_size, 0.0
    if len(hull) == 2:
        d = hull[1] - hull[0]
        cx, cy = hull.mean(axis=0)
        length = max(float(np.hypot(d[0], d[1])), min_size)
        return float(cx), float(cy), length, min_size, _wrap_half_pi(math.atan2(d[1], d[0]))
    edges = np.roll(hull, -1, axis=0) - hull
    theta = np.arctan2(edges[:, 1], edges[:, 0])  # (E,)
    u = np.stack([np.cos(theta), np.sin(theta)], axis=1)  # along each edge
    v = np.stack([-u[:, 1], u[:, 0]], axis=1)  # its normal
    pu, pv = hull @ u.T, hull @ v.T  # (H, E) projections
    lo_u, hi_u, lo_v, hi_v = pu.min(0), pu.max(0), pv.min(0), pv.max(0)
    k = int(np.argmin((hi_u - lo_u) * (hi_v - lo_v)))
    mid_u, mid_v = 0.5 * (lo_u[k] + hi_u[k]), 0.5 * (lo_v[k] + hi_v[k])
    cx, cy = mid_u * u[k] + mid_v * v[k]
    ext_u, ext_v = float(hi_u[k] - lo_u[k]), float(hi_v[k] - lo_v[k])
    yaw = float(theta[k]) if ext_u >= ext_v else float(theta[k]) + math.pi / 2
    length, width = max(ext_u, ext_v), min(ext_u, ext_v)
    return float(cx), float(cy), max(length, min_size), max(width, min_size), _wrap_half_pi(yaw)


def _group_table(classes: Mapping[str, Sequence[int]]) -> npt.NDArray[np.int16]:
    """``(65536,) int16`` raw semantic id -> index of its class group in ``classes``, or -1."""
    table = np.full(1 << 16, -1, dtype=np.int16)
    for g, (name, ids) in enumerate(classes.items()):
        for raw in ids:
            if not 0 <= int(raw) < (1 << 16):
                raise ValueError(f"classes[{name!r}]: {raw} is not a 16-bit semantic id")
            if table[int(raw)] >= 0:
                raise ValueError(f"classes[{name!r}]: raw id {raw} is already in another class")
            table[int(raw)] = g
    return table


def fit_instance_boxes(
    points: npt.ArrayLike,
    semantic: npt.ArrayLike,
    instance: npt.ArrayLike,
    classes: Mapping[str, Sequence[int]] = INSTANCE_CLASSES,
    min_points: int = 5,
    min_size: float = 0.1,
) -> Boxes:
    """One oriented box per labelled instance of a scan.

    An instance is an instance id > 0. Only its points whose raw id is in one of ``classes``
    count; when they fall into several class groups (label noise), the group with most points
    wins (ties: the group listed first) and only its points are used.

    Args:
        points: ``(N, >=3)`` x, y, z [m] in the scan's LiDAR frame (extra columns ignored).
        semantic: ``(N,)`` raw SemanticKITTI semantic ids (uint16, the low 16 label bits).
        instance: ``(N,)`` instance ids (uint16, the high 16 label bits).
        classes: box class name -> raw semantic ids (static and moving).
        min_points: instances with fewer (used) points are skipped.
        min_size: smallest length, width and height of a box [m].

    Returns:
        ``Boxes`` sorted by instance id: ``boxes (M, 7)`` x, y, z (centre), l, w, h, yaw (BEV
        minimum-area rectangle, z extent of the points, yaw in ``[-pi/2, pi/2)``); ``moving``
        True where most of the used points have a moving raw id (251..259); ``num_points`` the
        used point count.
    """
    pts = np.asarray(points)
    sem = np.asarray(semantic).astype(np.int64) & 0xFFFF
    inst = np.asarray(instance).astype(np.int64)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must have shape (N, >=3), got {pts.shape}")
    if sem.shape != (len(pts),) or inst.shape != (len(pts),):
        raise ValueError(
            f"semantic {sem.shape} and instance {inst.shape} must be ({len(pts)},) like points"
        )
    names = list(classes)
    group = _group_table(classes)[sem].astype(np.int64)
    sel = np.flatnonzero((inst > 0) & (group >= 0))
    # Majority group per instance: count (instance, group) pairs, then keep the largest count
    # of each instance (lexsort: by instance, then count descending, then group ascending).
    pair_key = inst[sel] * len(names) + group[sel]
    pairs, pair_counts = np.unique(pair_key, return_counts=True)
    pair_inst, pair_group = pairs // len(names), pairs % len(names)
    order = np.lexsort((pair_group, -pair_counts, pair_inst))
    first = np.unique(pair_inst[order], return_index=True)[1]
    chosen = order[first]
    chosen = chosen[pair_counts[chosen] >= min_points]
    keep = sel[np.isin(pair_key, pairs[chosen])]
    keep = keep[np.argsort(inst[keep], kind="stable")]
    ids, starts, counts = np.unique(inst[keep], return_index=True, return_counts=True)

    boxes = np.zeros((len(ids), 7), dtype=np.float64)
    moving = np.zeros(len(ids), dtype=bool)
    box_names: list[str] = []
    raw_moving = (sem >= _RAW_MOVING_MIN) & (sem <= _RAW_MOVING_MAX)
    for k, (start, count) in enumerate(zip(starts, counts, strict=True)):
        idx = keep[start : start + count]
        xyz = pts[idx, :3].astype(np.float64)
        cx, cy, length, width, yaw = min_area_rectangle(xyz[:, :2], min_size=min_size)
        z_lo, z_hi = float(xyz[:, 2].min()), float(xyz[:, 2].max())
        boxes[k] = (cx, cy, 0.5 * (z_lo + z_hi), length, width, max(z_hi - z_lo, min_size), yaw)
        moving[k] = 2 * int(np.count_nonzero(raw_moving[idx])) > count
        box_names.append(names[int(group[idx[0]])])
    return Boxes(
        names=np.asarray(box_names, dtype=np.str_),
        boxes=boxes,
        instance=ids.astype(np.int64),
        moving=moving,
        num_points=counts.astype(np.int64),
    )
