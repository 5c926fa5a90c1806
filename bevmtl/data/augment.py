"""3-D augmentations of a window (T scans with labels, instance ids and boxes).

``Compose`` first motion-compensates the window (every scan into the LiDAR frame of scan t,
``bevmtl.data.motion.compensate_window``), then applies its transforms in order. Each geometric
transform draws one change and applies it to every frame of the window, to the boxes and to the
sensor origins alike, so motion stays motion. Every transform is a callable
``(window, rng) -> window`` that never modifies its input; the caller owns the random stream
(``WindowDataset`` seeds one per sample from ``Compose.seed``, the epoch and the sample's
position, whatever the worker or rank that loads it), so the same seed gives the same output.
``Compose`` draws which transforms apply first (``Compose.plan``), then their changes.

Coordinates: LiDAR frame of scan t, x forward, y left, z up, metres; yaw in radians about z from
the x axis. Padded past frames (sequence start) stay the same object as the scan they repeat
(``FrozenWindow``, which replaces every past scan by a fresh copy of scan t, excepted).

``CutPasteMotion`` is the paper's synthetic motion (LiMoSeg §3.2): in a window with no moving
point, the points of static cars are copied, translated by a uniform random offset that grows
along x from frame to frame, labelled moving-car with fresh instance ids and concatenated to the
scans. The original static car stays where it is (it is real static structure, and the network
should learn to tell a parked car from a moving one beside it); ``keep_original=False`` removes
it instead. Placements whose copy would land on occupied, non-ground BEV cells (the original car,
buildings, other objects, earlier copies) or on the ego vehicle in any frame are rejected and
redrawn.

``PastOcclusion`` makes the hard negatives of a car driving past: static structure that scan t
sees and the earlier scans did not (their rays stopped at something nearer), by removing the
static points in the shadows of unseen slabs from the past scans only; labels never change.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import replace
from typing import Any

import numpy as np
import numpy.typing as npt

from bevmtl.data.boxes import Boxes
from bevmtl.data.labels import MOVING, SEMANTIC, MotionLabelMap, as_static
from bevmtl.data.motion import compensate_window
from bevmtl.data.semantickitti import Frame, Window
from bevmtl.geometry import rigid_transform_rows

__all__ = [
    "GROUND_IDS",
    "Compose",
    "CutPasteMotion",
    "FrozenWindow",
    "PastOcclusion",
    "RandomFlip",
    "RandomPointDropout",
    "RandomRotation",
    "RandomScaling",
    "RandomTranslation",
    "WindowTransform",
    "moving_points",
]

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]

#: Raw ids of ground classes (road, parking, sidewalk, other-ground, lane-marking, terrain): a
#: pasted car may stand on them.
GROUND_IDS: tuple[int, ...] = tuple(
    SEMANTIC[n] for n in ("road", "parking", "sidewalk", "other-ground", "lane-marking", "terrain")
)

_DEFAULT_MAP = MotionLabelMap.default()


def moving_points(frame: Frame, label_map: MotionLabelMap = _DEFAULT_MAP) -> int:
    """Number of moving points of ``frame`` (0 for an unlabelled frame)."""
    if frame.semantic is None:
        return 0
    return int(np.count_nonzero(label_map.motion(frame.semantic) == MOVING))


def _id_table(ids: Sequence[int]) -> npt.NDArray[np.bool_]:
    """``(65536,) bool`` lookup of raw semantic ids (a gather is faster than ``np.isin``)."""
    table = np.zeros(1 << 16, dtype=bool)
    table[list(ids)] = True
    return table


def _rows(frame: Frame, keep: npt.NDArray[np.bool_]) -> Frame:
    """``frame`` with only the points ``keep`` selects, and their labels."""
    return replace(
        frame,
        points=frame.points[keep],
        semantic=None if frame.semantic is None else frame.semantic[keep],
        instance=None if frame.instance is None else frame.instance[keep],
    )


def _map_frames(window: Window, fn: Callable[[Frame, int], Frame]) -> tuple[Frame, ...]:
    """``fn(frame, k)`` on each distinct frame object (``k`` its first index); sharing kept."""
    done: dict[int, Frame] = {}
    out = []
    for k, frame in enumerate(window.frames):
        if id(frame) not in done:
            done[id(frame)] = fn(frame, k)
        out.append(done[id(frame)])
    return tuple(out)


def _wrap(angle: F64) -> F64:
    """Angles [rad] wrapped to ``[-pi, pi)``."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class WindowTransform(ABC):
    """Base of the transforms: ``p`` is the probability of applying it to a window; subclasses
    implement ``apply`` (the transform itself, without the probability draw)."""

    p: float = 1.0

    def __call__(self, window: Window, rng: np.random.Generator) -> Window:
        if not self.draw(rng):
            return window
        return self.apply(window, rng)

    def draw(self, rng: np.random.Generator) -> bool:
        """Whether to apply it to a window (one uniform draw, true with probability ``p``)."""
        return bool(rng.random() < self.p)

    @abstractmethod
    def apply(self, window: Window, rng: np.random.Generator) -> Window:
        """The transformed window (a new object; ``window`` is left as it is)."""

    def __repr__(self) -> str:
        # public attributes only: the parameters (private ones are derived lookup tables)
        args = ", ".join(f"{k}={v!r}" for k, v in sorted(vars(self).items()) if k[0] != "_")
        return f"{type(self).__name__}({args})"


def _check_probability(name: str, p: float) -> float:
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"{name}.p must be in [0, 1], got {p}")
    return float(p)


class RandomFlip(WindowTransform):
    """Mirror the window about the x axis (y -> -y, yaw -> -yaw) with probability ``p``."""

    def __init__(self, p: float = 0.5) -> None:
        self.p = _check_probability("RandomFlip", p)

    def apply(self, window: Window, rng: np.random.Generator) -> Window:
        def flip(frame: Frame, k: int) -> Frame:
            pts = frame.points.copy()
            pts[:, 1] *= -1.0
            return replace(frame, points=pts)

        boxes = window.boxes
        if boxes is not None:
            arr = boxes.boxes.copy()
            arr[:, 1] *= -1.0
            arr[:, 6] = _wrap(-arr[:, 6])
            boxes = replace(boxes, boxes=arr)
        origins = window.sensor_origins() * np.array([1.0, -1.0, 1.0])
        return replace(window, frames=_map_frames(window, flip), boxes=boxes, origins=origins)


class RandomRotation(WindowTransform):
    """Rotate the window about the z axis through the sensor of scan t.

    Args:
        max_angle_deg: the angle is uniform in ``[-max_angle_deg, max_angle_deg]`` degrees.
        p: probability of rotating a window.
    """

    def __init__(self, max_angle_deg: float = 5.0, p: float = 1.0) -> None:
        if not 0.0 <= max_angle_deg <= 180.0:
            raise ValueError(
                f"RandomRotation.max_angle_deg must be in [0, 180], got {max_angle_deg}"
            )
        self.max_angle_deg = float(max_angle_deg)
        self.p = _check_probability("RandomRotation", p)

    def apply(self, window: Window, rng: np.random.Generator) -> Window:
        angle = math.radians(rng.uniform(-self.max_angle_deg, self.max_angle_deg))
        c, s = math.cos(angle), math.sin(angle)
        tf = np.eye(4)
        tf[:2, :2] = [[c, -s], [s, c]]

        def rotate(frame: Frame, k: int) -> Frame:
            pts = frame.points.copy()
            pts[:, :3] = rigid_transform_rows(np.ascontiguousarray(frame.points[:, :3].T), tf).T
            return replace(frame, points=pts)

        boxes = window.boxes
        if boxes is not None:
            arr = boxes.boxes.copy()
            arr[:, :3] = arr[:, :3] @ tf[:3, :3].T
            arr[:, 6] = _wrap(arr[:, 6] + angle)
            boxes = replace(boxes, boxes=arr)
        origins = window.sensor_origins() @ tf[:3, :3].T
        return replace(window, frames=_map_frames(window, rotate), boxes=boxes, origins=origins)


class RandomScaling(WindowTransform):
    """Scale the window about the sensor of scan t by a factor uniform in ``[low, high]``."""

    def __init__(self, low: float = 0.95, high: float = 1.05, p: float = 1.0) -> None:
        if not 0.0 < low <= high:
            raise ValueError(f"RandomScaling needs 0 < low <= high, got low={low}, high={high}")
        self.low, self.high = float(low), float(high)
        self.p = _check_probability("RandomScaling", p)

    def apply(self, window: Window, rng: np.random.Generator) -> Window:
        factor = rng.uniform(self.low, self.high)

        def scale(frame: Frame, k: int) -> Frame:
            pts = frame.points.copy()
            pts[:, :3] *= np.float32(factor)
            return replace(frame, points=pts)

        boxes = window.boxes
        if boxes is not None:
            arr = boxes.boxes.copy()
            arr[:, :6] *= factor
            boxes = replace(boxes, boxes=arr)
        origins = window.sensor_origins() * factor
        return replace(window, frames=_map_frames(window, scale), boxes=boxes, origins=origins)


class RandomTranslation(WindowTransform):
    """Shift the whole window by one random vector [m] in the LiDAR frame of scan t.

    Every frame, box and sensor origin moves by the same ``d``, ``d_i ~ N(0, std_i^2)`` per axis
    (x forward, y left, z up), so motion between the scans is unchanged while the absolute
    position is not. A shift in z is a sensor mounted higher or lower, or a road that rises or
    falls under the car; a network trained at one sensor height alone may read absolute heights
    as a cue (``scripts/input_shift.py`` measures how much). A shift in x or y moves the content
    against the grid's edges.

    Args:
        std: standard deviation [m] of the shift along x, y, z; each >= 0.
        p: probability of shifting a window.
    """

    def __init__(self, std: Sequence[float] = (0.0, 0.0, 0.15), p: float = 1.0) -> None:
        try:
            values = tuple(float(v) for v in std) if not isinstance(std, str) else ()
        except (TypeError, ValueError):
            values = ()
        if len(values) != 3 or not all(math.isfinite(v) and v >= 0.0 for v in values):
            raise ValueError(
                "RandomTranslation.std must be three finite values >= 0 (x, y, z in m), "
                f"got {std!r}"
            )
        self.std = values
        self.p = _check_probability("RandomTranslation", p)

    def apply(self, window: Window, rng: np.random.Generator) -> Window:
        shift = rng.normal(0.0, 1.0, 3) * np.asarray(self.std)  # (3,) [m]

        def move(frame: Frame, k: int) -> Frame:
            pts = frame.points.copy()
            pts[:, :3] += shift.astype(np.float32)
            return replace(frame, points=pts)

        boxes = window.boxes
        if boxes is not None:
            arr = boxes.boxes.copy()
            arr[:, :3] += shift
            boxes = replace(boxes, boxes=arr)
        origins = window.sensor_origins() + shift
        return replace(window, frames=_map_frames(window, move), boxes=boxes, origins=origins)


class RandomPointDropout(WindowTransform):
    """Drop a random share of the points of each scan (labels dropped with them).

    Args:
        max_rate: each scan loses a share uniform in ``[0, max_rate]`` of its points.
        p: probability of applying it to a window.

    Boxes keep the ``num_points`` of the file.
    """

    def __init__(self, max_rate: float = 0.1, p: float = 0.5) -> None:
        if not 0.0 <= max_rate < 1.0:
            raise ValueError(f"RandomPointDropout.max_rate must be in [0, 1), got {max_rate}")
        self.max_rate = float(max_rate)
        self.p = _check_probability("RandomPointDropout", p)

    def apply(self, window: Window, rng: np.random.Generator) -> Window:
        def drop(frame: Frame, k: int) -> Frame:
            keep = rng.random(len(frame.points)) >= rng.uniform(0.0, self.max_rate)
            return _rows(frame, keep) if keep.any() else frame

        return replace(window, frames=_map_frames(window, drop))


class FrozenWindow(WindowTransform):
    """A window in which nothing moved: every past scan becomes a fresh look at scan t.

    A network that calls a wall or a standing person moving when the past scans show it in the
    same place has learnt what movers look like, not how they move. In such a window the past
    scans ``k >= 1`` are replaced by copies of scan t (already in frame t, as ``Compose``
    compensates first), so every object is where scan t has it and every label becomes static
    (``bevmtl.data.labels.as_static``: moving-person -> person, ...). Each copy differs from scan
    t as a second look at a static world does: it keeps each point with probability ``1 - r``
    (``r`` uniform in ``[0, max_dropout]``, drawn per copy), every point moves by Gaussian noise
    of ``point_noise`` metres per axis (isotropic, of the order of the sensor's range noise),
    and the whole copy by one horizontal shift of ``pose_noise`` metres per axis (the pose error
    of SLAM poses, 1-3 cm a scan). Boxes stay, marked not moving; the copies' sensor origins are
    scan t's, and every pose the identity (the window is in frame t).

    The copies share scan t's viewpoint: they show a static world as an ego car standing still
    sees it, not the occlusion changes of one driving past. Only the default motion rule is
    undone: raw ids 251..259 become static; a ``learning_map`` that calls other ids moving keeps
    them moving.

    Args:
        p: probability of freezing a window.
        max_dropout: largest share of scan t's points a copy loses, in ``[0, 1)``.
        point_noise, pose_noise: standard deviations [m] of the per-point and per-copy offsets.
    """

    def __init__(
        self,
        p: float = 0.1,
        max_dropout: float = 0.3,
        point_noise: float = 0.01,
        pose_noise: float = 0.02,
    ) -> None:
        if not 0.0 <= max_dropout < 1.0:
            raise ValueError(f"FrozenWindow.max_dropout must be in [0, 1), got {max_dropout}")
        for name, value in (("point_noise", point_noise), ("pose_noise", pose_noise)):
            if not 0.0 <= value < 1.0:
                raise ValueError(f"FrozenWindow.{name} must be in [0, 1) metres, got {value}")
        self.p = _check_probability("FrozenWindow", p)
        self.max_dropout = float(max_dropout)
        self.point_noise = float(point_noise)
        self.pose_noise = float(pose_noise)

    def apply(self, window: Window, rng: np.random.Generator) -> Window:
        current = window.frames[0]
        semantic = None if current.semantic is None else as_static(current.semantic)
        frames = [replace(current, semantic=semantic)]
        for _ in range(1, window.num_frames):
            keep = rng.random(len(current.points)) >= rng.uniform(0.0, self.max_dropout)
            pts = current.points[keep].copy()  # (M, 4) x, y, z [m] in frame t, remission
            shift = np.zeros(3)
            shift[:2] = rng.normal(0.0, self.pose_noise, 2)
            pts[:, :3] += (rng.normal(0.0, self.point_noise, (len(pts), 3)) + shift).astype(
                np.float32
            )
            frames.append(
                replace(
                    current,
                    points=pts,
                    semantic=None if semantic is None else semantic[keep],
                    instance=None if current.instance is None else current.instance[keep],
                )
            )
        boxes = window.boxes
        if boxes is not None:
            boxes = replace(boxes, moving=np.zeros(len(boxes), dtype=bool))
        origins = np.repeat(window.sensor_origins()[:1], window.num_frames, axis=0)
        poses = np.tile(np.eye(4), (window.num_frames, 1, 1))
        return replace(window, frames=tuple(frames), boxes=boxes, origins=origins, poses=poses)


class PastOcclusion(WindowTransform):
    """Static structure that scan t sees and the earlier scans did not: the occlusion changes of
    a car driving past, as hard negatives.

    On real streets much of the false motion sits on static objects whose visible part grows as
    the car passes (a van beside the lane, a hedge behind a parked car; 43 % of the main job's
    false-positive cells on the real composite are occupied in scan t only), yet nothing moved;
    the earlier scans' rays were stopped short of them, so the ``free_space`` test finds no
    evidence there. A ray-cast synthetic street has few such reveals. This transform makes them:
    it places ``n`` (uniform in ``[1, max_occluders]``) occluders that only the past scans see,
    and removes from each past scan ``k >= 1`` the static points in the occluder's shadow as
    seen from that scan's own sensor. Scan t and every moving point are left as they are, so
    every label stays right: the revealed points are static, and a mover keeps its evidence.

    An occluder is a vertical slab ``w`` metres wide (uniform in ``width``) facing the sensor,
    whose top is ``h`` metres above the ground (uniform in ``height``; the ground lies
    ``sensor_height`` below scan t's sensor). It stands on the ray from the oldest scan's sensor
    to a random static non-ground point ``P`` of scan t (inside ``x_range`` x ``y_range``, the
    BEV grid), at a share ``f`` (uniform in ``fraction``) of the way, so ``P``'s surroundings are
    hidden from the oldest scan and less and less from the newer ones, as they are when a car
    drives past. A point of scan k is in the shadow when its azimuth from sensor k lies within
    the slab's half-angle ``atan(w / 2 / r)`` (``r`` the slab's horizontal distance from sensor
    k), it is farther than ``r``, and it lies below the line from sensor k over the slab's top.
    The occluder itself has no points (something that has gone by scan t, or is not rendered);
    the bins it would fill read as no return, which the ``free_space`` test counts as unknown,
    as it counts a return from the occluder.

    Coordinates: frame t (``Compose`` compensates first), metres; each scan's sensor from
    ``Window.sensor_origins``. Moving is the default motion rule (raw ids 251..259). A window
    whose scan t is unlabelled, or has no eligible point, is returned as it is; padded past
    scans that repeat scan t stay scan t.

    Args:
        p: probability of applying it to a window.
        max_occluders: the most occluders per window (>= 1).
        width: ``[low, high]`` slab width [m].
        height: ``[low, high]`` height of the slab's top above the ground [m].
        fraction: ``[low, high]`` in ``(0, 1)``: where on the ray from the oldest sensor to
            ``P`` the slab stands.
        sensor_height: height of the sensor above the ground [m] (HDL-64E on KITTI: 1.73).
        ground_ids: raw ids of ground classes, never chosen as ``P`` (they are shadowed).
        x_range, y_range: optional area [m] of frame t that ``P`` lies in.
    """

    def __init__(
        self,
        p: float = 0.5,
        max_occluders: int = 3,
        width: Sequence[float] = (0.5, 3.0),
        height: Sequence[float] = (0.5, 2.5),
        fraction: Sequence[float] = (0.3, 0.8),
        sensor_height: float = 1.73,
        ground_ids: Sequence[int] = GROUND_IDS,
        x_range: Sequence[float] | None = None,
        y_range: Sequence[float] | None = None,
    ) -> None:
        if max_occluders < 1:
            raise ValueError(f"PastOcclusion.max_occluders must be >= 1, got {max_occluders}")
        for name, pair in (("width", width), ("height", height)):
            if len(pair) != 2 or not 0.0 < pair[0] <= pair[1]:
                raise ValueError(
                    f"PastOcclusion.{name} must be [low, high] > 0 m, got {list(pair)}"
                )
        if len(fraction) != 2 or not 0.0 < fraction[0] <= fraction[1] < 1.0:
            raise ValueError(
                f"PastOcclusion.fraction must be [low, high] in (0, 1), got {list(fraction)}"
            )
        if sensor_height <= 0:
            raise ValueError(f"PastOcclusion.sensor_height must be > 0 m, got {sensor_height}")
        self.p = _check_probability("PastOcclusion", p)
        self.max_occluders = int(max_occluders)
        self.width = (float(width[0]), float(width[1]))
        self.height = (float(height[0]), float(height[1]))
        self.fraction = (float(fraction[0]), float(fraction[1]))
        self.sensor_height = float(sensor_height)
        self.ground_ids = tuple(int(g) for g in ground_ids)
        self.x_range = None if x_range is None else (float(x_range[0]), float(x_range[1]))
        self.y_range = None if y_range is None else (float(y_range[0]), float(y_range[1]))
        self._ground = _id_table(self.ground_ids)

    def _targets(self, frame: Frame) -> npt.NDArray[np.int64]:
        """Rows of ``frame`` that may be ``P``: static, not ground, inside the area."""
        assert frame.semantic is not None
        ok = ~self._ground[frame.semantic] & (_DEFAULT_MAP.motion(frame.semantic) != MOVING)
        for axis, bounds in ((0, self.x_range), (1, self.y_range)):
            if bounds is not None:
                c = frame.points[:, axis]
                ok &= (c >= bounds[0]) & (c < bounds[1])
        return np.flatnonzero(ok)

    @staticmethod
    def shadowed(points: F32, sensor: F64, slabs: F64, tops: F64) -> npt.NDArray[np.bool_]:
        """``(N,) bool``: which of ``points`` (``(N, >=3)`` x, y, z [m]) the slabs hide from a
        sensor at ``sensor`` (``(3,)`` [m]); ``slabs`` ``(n, 3)`` centre x, y and width [m],
        ``tops`` ``(n,)`` z of each slab's top [m], all in the points' frame."""
        d = points[:, :3].astype(np.float64) - sensor
        dist = np.hypot(d[:, 0], d[:, 1])
        azimuth = np.arctan2(d[:, 1], d[:, 0])
        hidden = np.zeros(len(points), dtype=bool)
        for (cx, cy, w), top in zip(slabs, tops, strict=True):
            r = math.hypot(cx - sensor[0], cy - sensor[1])
            if r <= 0.5 * w:  # the sensor stands in the slab: no defined shadow
                continue
            half = math.atan(0.5 * w / r)
            centre = math.atan2(cy - sensor[1], cx - sensor[0])
            inside = np.abs(_wrap(azimuth - centre)) <= half
            # below the line from the sensor over the top: z - z_s < (top - z_s) * dist / r
            hidden |= inside & (dist > r) & (d[:, 2] * r < (top - sensor[2]) * dist)
        return hidden

    def apply(self, window: Window, rng: np.random.Generator) -> Window:
        current = window.frames[0]
        if current.semantic is None or window.num_frames < 2:
            return window
        rows = self._targets(current)
        if not len(rows):
            return window
        n = int(rng.integers(1, self.max_occluders + 1))
        origins = window.sensor_origins()  # (T, 3) [m], frame t
        target = current.points[rng.choice(rows, size=n), :2].astype(np.float64)  # (n, 2)
        far = origins[-1, :2]
        share = rng.uniform(*self.fraction, n)[:, None]
        slabs = np.column_stack([far + share * (target - far), rng.uniform(*self.width, n)])
        tops = origins[0, 2] - self.sensor_height + rng.uniform(*self.height, n)

        def hide(frame: Frame, k: int) -> Frame:
            if k == 0:
                return frame
            hidden = self.shadowed(frame.points, origins[k], slabs, tops)
            if frame.semantic is not None:
                hidden &= _DEFAULT_MAP.motion(frame.semantic) != MOVING
            return _rows(frame, ~hidden) if hidden.any() else frame

        return replace(window, frames=_map_frames(window, hide))


class _Occupancy:
    """Occupied non-ground cells of one scan on a square grid centred on the sensor of scan t.

    Cells are ``resolution`` metres; points farther than ``extent`` metres along x or y are left
    out, and a placement reaching beyond it counts as a collision.
    """

    def __init__(self, points: F32, free: npt.NDArray[np.bool_], resolution: float, extent: float):
        self.resolution, self.extent = resolution, extent
        self.size = math.ceil(2.0 * extent / resolution)
        self.grid = np.zeros((self.size, self.size), dtype=bool)
        # cells of all points on contiguous float32 columns first: cheaper than fancy-indexing
        # the strided (N, 4) array and converting to float64
        scale = np.float32(1.0 / resolution)
        i = np.floor((points[:, 0] + np.float32(extent)) * scale).astype(np.int64)
        j = np.floor((points[:, 1] + np.float32(extent)) * scale).astype(np.int64)
        ok = ~free & (i >= 0) & (i < self.size) & (j >= 0) & (j < self.size)
        self.grid[i[ok], j[ok]] = True

    def cells(self, xy: npt.NDArray[np.floating]) -> tuple[npt.NDArray[np.int64], ...]:
        ij = np.floor((np.asarray(xy, dtype=np.float64) + self.extent) / self.resolution)
        return ij[:, 0].astype(np.int64), ij[:, 1].astype(np.int64)

    def add(self, xy: npt.NDArray[np.floating]) -> None:
        i, j = self.cells(xy)
        ok = (i >= 0) & (i < self.size) & (j >= 0) & (j < self.size)
        self.grid[i[ok], j[ok]] = True

    def collides(self, xy: npt.NDArray[np.floating], margin: int) -> bool:
        i, j = self.cells(xy)
        if i.min() - margin < 0 or j.min() - margin < 0:
            return True
        if i.max() + margin >= self.size or j.max() + margin >= self.size:
            return True
        lin = np.unique(i * self.size + j)
        i, j = lin // self.size, lin % self.size
        for di in range(-margin, margin + 1):
            for dj in range(-margin, margin + 1):
                if self.grid[i + di, j + dj].any():
                    return True
        return False


class CutPasteMotion(WindowTransform):
    """Synthetic motion from static cars (LiMoSeg §3.2), for windows with no moving point.

    For up to ``max_objects`` static cars of scan t (instances with at least ``min_points``
    points), a copy is placed at a uniform random offset ``(dx, dy)`` from the car in scan t and
    moved back by ``v`` metres along x per frame into the past: the copy in the scan of age ``k``
    (``k = 0`` is t) is displaced by ``(dx - k v, dy)``, so its displacement grows along x from
    frame to frame, and it exists in the ``num_frames`` most recent scans only (the paper's N).
    Each past scan's copy is made from that scan's own points of the car (from scan t's when
    the car is not seen there). The copies are labelled ``moving_id`` (moving-car) with fresh
    instance ids and get a moving box where the window has boxes.

    Args:
        num_frames: N, the frames the synthetic object moves through (4 in the paper).
        p: probability of trying to paste into a window without moving points.
        max_objects: copies per window at most.
        min_points: points an instance needs in scan t to be copied.
        offset_x, offset_y: ranges [m] of the uniform offset of the copy in scan t.
        speed: range [m per frame] of ``v`` (10 Hz scans: 0.3-1.5 m is 3-15 m/s).
        reverse_prob: probability of moving towards -x instead (oncoming traffic).
        car_ids: raw semantic ids of the cars to copy; moving_id: raw id of the copies.
        ground_ids: raw ids a copy may overlap (the road it drives on).
        keep_original: keep the static car (True) or remove it from every scan.
        resolution, margin: collision test on ``resolution``-metre cells, dilated by ``margin``
            cells; ego_half_size: half length and half width [m] of the ego vehicle's keep-out
            rectangle around each scan's sensor; extent: half size [m] of the area tested.
        x_range, y_range: optional area [m] the copy in scan t must lie in (the BEV grid, so
            that no copy is wasted outside it).
        max_tries: placements drawn per car before giving up on it.
    """

    def __init__(
        self,
        num_frames: int = 4,
        p: float = 1.0,
        max_objects: int = 3,
        min_points: int = 30,
        offset_x: Sequence[float] = (-8.0, 8.0),
        offset_y: Sequence[float] = (-4.0, 4.0),
        speed: Sequence[float] = (0.3, 1.5),
        reverse_prob: float = 0.0,
        car_ids: Sequence[int] = (SEMANTIC["car"],),
        moving_id: int = SEMANTIC["moving-car"],
        ground_ids: Sequence[int] = GROUND_IDS,
        keep_original: bool = True,
        resolution: float = 0.2,
        margin: int = 1,
        ego_half_size: Sequence[float] = (2.7, 1.2),
        extent: float = 80.0,
        x_range: Sequence[float] | None = None,
        y_range: Sequence[float] | None = None,
        max_tries: int = 10,
    ) -> None:
        if num_frames < 1:
            raise ValueError(f"CutPasteMotion.num_frames must be >= 1, got {num_frames}")
        if max_objects < 0 or min_points < 1 or max_tries < 1 or margin < 0:
            raise ValueError(
                "CutPasteMotion needs max_objects >= 0, min_points >= 1, max_tries >= 1 and "
                f"margin >= 0, got {max_objects}, {min_points}, {max_tries}, {margin}"
            )
        for name, rng_ in (("offset_x", offset_x), ("offset_y", offset_y), ("speed", speed)):
            if len(rng_) != 2 or rng_[0] > rng_[1]:
                raise ValueError(f"CutPasteMotion.{name} must be [low, high], got {list(rng_)}")
        if speed[0] < 0:
            raise ValueError(f"CutPasteMotion.speed must be >= 0 m per frame, got {list(speed)}")
        if resolution <= 0 or extent <= 0:
            raise ValueError("CutPasteMotion.resolution and extent must be positive")
        self.num_frames = int(num_frames)
        self.p = _check_probability("CutPasteMotion", p)
        self.reverse_prob = _check_probability("CutPasteMotion.reverse_prob", reverse_prob)
        self.max_objects, self.min_points, self.max_tries = max_objects, min_points, max_tries
        self.offset_x = (float(offset_x[0]), float(offset_x[1]))
        self.offset_y = (float(offset_y[0]), float(offset_y[1]))
        self.speed = (float(speed[0]), float(speed[1]))
        self.car_ids = tuple(int(c) for c in car_ids)
        self.moving_id = int(moving_id)
        self.ground_ids = tuple(int(g) for g in ground_ids)
        self.keep_original = bool(keep_original)
        self.resolution, self.margin, self.extent = float(resolution), int(margin), float(extent)
        self.ego_half_size = (float(ego_half_size[0]), float(ego_half_size[1]))
        self.x_range = None if x_range is None else (float(x_range[0]), float(x_range[1]))
        self.y_range = None if y_range is None else (float(y_range[0]), float(y_range[1]))
        self._cars, self._ground = _id_table(self.car_ids), _id_table(self.ground_ids)

    # -------------------------------------------------------------- helpers

    def _car_rows(self, frame: Frame) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.uint16]]:
        """``(rows, instance ids)`` of the car points of ``frame`` that belong to an instance."""
        assert frame.semantic is not None and frame.instance is not None
        rows = np.flatnonzero(self._cars[frame.semantic] & (frame.instance > 0))
        return rows, frame.instance[rows]

    def _inside(self, xy: F64) -> bool:
        for axis, bounds in ((0, self.x_range), (1, self.y_range)):
            if bounds is not None and (
                xy[:, axis].min() < bounds[0] or xy[:, axis].max() >= bounds[1]
            ):
                return False
        return True

    def _hits_ego(self, xy: F64, origin: F64) -> bool:
        hx, hy = self.ego_half_size
        d = np.abs(xy - origin[:2])
        return bool(((d[:, 0] <= hx) & (d[:, 1] <= hy)).any())

    # -------------------------------------------------------------- transform

    def apply(self, window: Window, rng: np.random.Generator) -> Window:
        first = window.frames[0]
        if first.semantic is None or first.instance is None or self.max_objects == 0:
            return window
        if any(moving_points(f) for f in window.frames):
            return window  # the paper leaves windows with real motion alone
        rows_t, inst_t = self._car_rows(first)
        ids, counts = np.unique(inst_t, return_counts=True)
        candidates = ids[counts >= self.min_points]
        if len(candidates) == 0:
            return window
        # distinct scans in window order, with their age k (0 = scan t) and sensor origin
        ages: dict[int, int] = {}
        for k, f in enumerate(window.frames):
            ages.setdefault(id(f), k)
        scans = {key: window.frames[k] for key, k in ages.items()}
        origins = window.sensor_origins()
        occupancy = {}
        cars = {}
        for key, f in scans.items():
            free = np.zeros(len(f.points), bool) if f.semantic is None else self._ground[f.semantic]
            occupancy[key] = _Occupancy(f.points, free, self.resolution, self.extent)
            if f is first:
                cars[key] = (rows_t, inst_t)
            elif f.semantic is not None and f.instance is not None:
                cars[key] = self._car_rows(f)
        used = [key for key, k in ages.items() if k < self.num_frames]
        next_id = 1 + max(
            int(f.instance.max(initial=0)) for f in scans.values() if f.instance is not None
        )

        pasted: dict[int, list[tuple[F32, int]]] = {key: [] for key in scans}
        removed: list[int] = []
        new_boxes: list[tuple[int, int, F64]] = []  # (original instance, new instance, shift)
        for inst in rng.permutation(candidates):
            if len(new_boxes) >= self.max_objects or next_id > 0xFFFF:
                break
            own = {}
            for key in used:
                rows, inst_k = cars.get(key, (rows_t, inst_t))
                sel = rows[inst_k == inst]
                # a car hidden in a past scan is copied from scan t (it stands still)
                own[key] = (
                    scans[key].points[sel] if len(sel) else first.points[rows_t[inst_t == inst]]
                )
            shift = self._place(rng, own, ages, occupancy, origins)
            if shift is None:
                continue
            for key in used:
                moved = own[key].copy()
                moved[:, 0] += np.float32(shift[0] - ages[key] * shift[2])
                moved[:, 1] += np.float32(shift[1])
                pasted[key].append((moved, next_id))
                occupancy[key].add(moved[:, :2])
            if not self.keep_original:
                removed.append(int(inst))
            new_boxes.append((int(inst), next_id, shift))
            next_id += 1
        if not new_boxes:
            return window

        def paste(frame: Frame, k: int) -> Frame:
            key = id(frame)
            assert frame.semantic is not None and frame.instance is not None
            keep = ~np.isin(frame.instance, removed) if removed else slice(None)
            parts = [frame.points[keep]] + [m for m, _ in pasted[key]]
            sem = [frame.semantic[keep]] + [
                np.full(len(m), self.moving_id, np.uint16) for m, _ in pasted[key]
            ]
            ins = [frame.instance[keep]] + [np.full(len(m), i, np.uint16) for m, i in pasted[key]]
            return replace(
                frame,
                points=np.concatenate(parts),
                semantic=np.concatenate(sem),
                instance=np.concatenate(ins),
            )

        frames = _map_frames(window, paste)
        return replace(window, frames=frames, boxes=self._boxes(window.boxes, new_boxes, frames[0]))

    def _place(
        self,
        rng: np.random.Generator,
        own: Mapping[int, F32],
        ages: Mapping[int, int],
        occupancy: Mapping[int, _Occupancy],
        origins: F64,
    ) -> F64 | None:
        """``(dx, dy, v)`` of a collision-free placement, or None after ``max_tries`` draws."""
        for _ in range(self.max_tries):
            dx = rng.uniform(*self.offset_x)
            dy = rng.uniform(*self.offset_y)
            v = rng.uniform(*self.speed) * (-1.0 if rng.random() < self.reverse_prob else 1.0)
            ok = True
            for key, pts in own.items():
                k = ages[key]
                xy = pts[:, :2].astype(np.float64) + np.array([dx - k * v, dy])
                ok = (k > 0 or self._inside(xy)) and not (
                    self._hits_ego(xy, origins[k]) or occupancy[key].collides(xy, self.margin)
                )
                if not ok:
                    break
            if ok:
                return np.array([dx, dy, v])
        return None

    def _boxes(
        self, boxes: Boxes | None, new: Iterable[tuple[int, int, F64]], current: Frame
    ) -> Boxes | None:
        """The window's boxes plus one moving box per copy (originals removed if asked)."""
        if boxes is None:
            return None
        new = list(new)
        removed = [inst for inst, _, _ in new] if not self.keep_original else []
        keep = ~np.isin(boxes.instance, removed)
        names, arr = list(boxes.names[keep]), [boxes.boxes[keep]]
        inst, moving, count = [boxes.instance[keep]], [boxes.moving[keep]], [boxes.num_points[keep]]
        assert current.instance is not None
        for src, dst, shift in new:
            row = boxes.boxes[boxes.instance == src]
            if len(row) == 0:
                continue
            moved = row[:1].copy()
            moved[0, :2] += shift[:2]
            names.append("car")
            arr.append(moved)
            inst.append(np.array([dst]))
            moving.append(np.array([True]))
            count.append(np.array([int(np.count_nonzero(current.instance == dst))]))
        return Boxes(
            names=np.asarray(names, dtype=np.str_),
            boxes=np.concatenate(arr).reshape(-1, 7),
            instance=np.concatenate(inst).astype(np.int64),
            moving=np.concatenate(moving).astype(bool),
            num_points=np.concatenate(count).astype(np.int64),
        )


Transform = Callable[[Window, np.random.Generator], Window]


class Compose:
    """Motion-compensate a window, then apply ``transforms`` in order.

    Args:
        transforms: the transforms, as a list or as a name -> transform mapping (applied in its
            order; a ``None`` entry is skipped, so ``data.augment.transforms.flip=null``
            switches one off from the command line).
        seed: base of the per-sample random streams ``WindowDataset`` derives.
    """

    def __init__(
        self,
        transforms: Mapping[str, Transform | None] | Sequence[Transform | None] = (),
        seed: int = 0,
    ) -> None:
        items = transforms.values() if isinstance(transforms, Mapping) else transforms
        self.transforms: list[Transform] = [t for t in items if t is not None]
        for t in self.transforms:
            if not callable(t):
                raise TypeError(f"augment transform {t!r} is not callable")
        self.seed = int(seed)

    def __call__(self, window: Window, rng: np.random.Generator | None = None) -> Window:
        rng = np.random.default_rng(self.seed) if rng is None else rng
        return self.run(window, rng, self.plan(rng))

    def plan(self, rng: np.random.Generator) -> tuple[bool, ...]:
        """Which transforms apply to a window, drawn before it is read: a ``WindowTransform``'s
        ``draw``, in order; any other callable always runs (it draws for itself). A plan of
        nothing but False leaves the window as ``compensate_window`` makes it, so a data set
        may use its cached unaugmented sample instead of reading and rasterising the scans."""
        return tuple(
            t.draw(rng) if isinstance(t, WindowTransform) else True for t in self.transforms
        )

    def run(self, window: Window, rng: np.random.Generator, plan: Sequence[bool]) -> Window:
        """Motion-compensate ``window``, then apply the transforms that ``plan`` (from
        ``plan(rng)``) selects, with their own draws from ``rng``."""
        if len(plan) != len(self.transforms):
            raise ValueError(
                f"Compose.run: a plan of {len(plan)} flags for {len(self.transforms)} transforms"
            )
        window = compensate_window(window)
        for t, chosen in zip(self.transforms, plan, strict=True):
            if chosen:
                window = t.apply(window, rng) if isinstance(t, WindowTransform) else t(window, rng)
        return window

    def __repr__(self) -> str:
        return f"Compose({self.transforms!r}, seed={self.seed})"

    def describe(self) -> dict[str, Any]:
        """A stable description (for cache fingerprints): the transforms' reprs, the seed and
        the order of the draws (every transform's probability draw first, since 2026-12-17)."""
        return {
            "transforms": [repr(t) for t in self.transforms],
            "seed": self.seed,
            "draws": "plan",
        }
