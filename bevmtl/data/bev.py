"""BEV rasterisation: points to per-cell channels, per-point labels to cell labels, and the
per-point cell indices that take cell predictions back to the points.

The same ``BEVEncoder`` serves training, evaluation and deployment, so that what a deployed model
sees cannot drift from what it was trained on. Everything here is in the LiDAR frame of the scan
being encoded (x forward, y left, z up, metres) on the grid of ``bevmtl.geometry.BEVGrid``.

Channels (each normalised to [0, 1], always finite; empty cells are 0):

* ``max_height``: ``(z_max_cell - z_min) / (z_max - z_min)`` over the grid's z window.
* ``max_intensity``: highest remission in the cell, clipped to [0, 1] (KITTI remission range).
* ``log_density``: ``min(1, ln(n + 1) / ln(density_norm))`` with ``n`` the points in the cell;
  ``density_norm = 64`` (one point per beam of a 64-beam sensor saturates), as in BirdNet.
* ``mean_height``, ``mean_intensity``, ``min_height``, ``occupancy`` (1 where any point) are
  available for ablations.
* ``semantic_vehicle``, ``semantic_person``, ``semantic_two_wheeler``: 1 where the cell holds a
  point of that semantic group, moving or not (``SEMANTIC_GROUPS``), from the scan's own labels:
  the paper's "single encoder with semantics" ablation. These are oracle inputs (a deployed
  model would take them from a semantic segmentation network) and need labelled scans.
* ``free_space``: the share of scan t's points in the cell that lie where this frame's scan saw
  through, i.e. its laser went on past them (``bevmtl.data.visibility``): space that was empty
  at that scan and is occupied now. In frame t's own slot, the share that lie in space any past
  frame saw through. It needs the whole window (``encode_window``): ``encode`` of a single scan
  leaves it 0, and so does a past slot that repeats scan t itself (a sequence's first scan).
  Unlike the other channels it compares two scans, so it tells a mover's new position (seen
  empty before) from a wall or pole seen from a new angle (new cells in the raster, but hidden
  before, not seen empty).
* ``vacated``: the other direction, in past frame k's slot: the share of scan k's points
  (compensated into frame t) in the cell that lie where scan t sees through: space an object
  has left. An object driving away from the sensor covers only space its own earlier body hid,
  so it shows no ``free_space``, but the space it left is ``vacated``. Frame t's slot holds the
  largest share of the past slots. Like ``free_space`` it needs the whole window.

Cell labels (``(H, W) uint8``): 0 static, 1 moving, 255 ignore = no labelled point in the cell
(empty, or only unlabeled/outlier points). ``label_rule="any"`` marks a cell moving if any of its
labelled points is moving; ``"majority"`` if more than half of them are.

Non-finite input: a point with NaN or inf in x, y, z or remission is dropped by the encoder itself
(it falls in no cell, its ``cells`` entry is -1, so it reads back as static) and counted in
``EncodedScan.dropped`` / ``EncodedWindow.dropped``; finite points far outside the grid (even
near the float limits) are simply outside. No channel can hold NaN or inf.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt

from bevmtl.data.labels import IGNORE, MOVING, STATIC, MotionLabelMap
from bevmtl.data.motion import relative_transform
from bevmtl.data.semantickitti import DataError, Window
from bevmtl.data.visibility import RangeImage
from bevmtl.errors import ConfigError
from bevmtl.geometry import BEVGrid

__all__ = [
    "CHANNELS",
    "DEFAULT_CHANNELS",
    "SEMANTIC_GROUPS",
    "VISIBILITY_CHANNELS",
    "BEVEncoder",
    "EncodedScan",
    "EncodedWindow",
]

DEFAULT_CHANNELS: tuple[str, ...] = ("max_height", "max_intensity", "log_density")
#: Raw SemanticKITTI ids of each semantic channel: static and moving ids together, so that the
#: channel says what an object is, never whether it moves.
SEMANTIC_GROUPS: dict[str, tuple[int, ...]] = {
    "semantic_vehicle": (10, 13, 16, 18, 20, 252, 256, 257, 258, 259),
    "semantic_person": (30, 254),
    "semantic_two_wheeler": (11, 15, 31, 32, 253, 255),
}
CHANNELS: tuple[str, ...] = (
    "max_height",
    "max_intensity",
    "log_density",
    "mean_height",
    "mean_intensity",
    "min_height",
    "occupancy",
    *SEMANTIC_GROUPS,
    "free_space",
    "vacated",
)
#: Channels that compare the scans of a window (``encode_window`` fills them).
VISIBILITY_CHANNELS = ("free_space", "vacated")


def _group_table(ids: Sequence[int]) -> npt.NDArray[np.bool_]:
    table = np.zeros(1 << 16, dtype=bool)
    table[list(ids)] = True
    return table


_GROUP_TABLES = {name: _group_table(ids) for name, ids in SEMANTIC_GROUPS.items()}
LabelRule = Literal["any", "majority"]


@dataclass(frozen=True)
class EncodedScan:
    """One scan on the grid.

    Attributes:
        bev: ``(C, H, W) float32`` channels in ``[0, 1]``.
        sel: ``(M,) int64`` indices of the input points that fall inside the grid (ascending).
        cell: ``(M,) int64`` flat cell index ``row * W + col`` of those points.
        num_points: ``N``, the number of input points.
        dropped: how many input points had a NaN or inf (x, y, z or remission) and were left
            out (they are outside: ``cells`` -1).
    """

    bev: npt.NDArray[np.float32]
    sel: npt.NDArray[np.int64]
    cell: npt.NDArray[np.int64]
    num_points: int
    dropped: int = 0

    @property
    def cells(self) -> npt.NDArray[np.int64]:
        """``(N,) int64`` flat cell index of every input point, ``-1`` outside the grid (for
        back-projecting cell predictions to points)."""
        out = np.full(self.num_points, -1, dtype=np.int64)
        out[self.sel] = self.cell
        return out

    @property
    def inside(self) -> npt.NDArray[np.bool_]:
        """``(N,) bool``: which input points fall inside the grid."""
        out = np.zeros(self.num_points, dtype=bool)
        out[self.sel] = True
        return out


@dataclass(frozen=True)
class EncodedWindow:
    """A preprocessed window: what the data pipeline hands to collate.

    Attributes:
        bev: ``(T, C, H, W) float32``, frames ordered ``[t, t-1, ...]``, past frames
            motion-compensated into frame t.
        motion: ``(H, W) uint8`` cell labels of frame t (0/1/255), or ``None`` without labels.
        cells: ``(N_t,) int64`` cell index of each point of frame t (``-1`` outside).
        point_motion: ``(N_t,) uint8`` per-point motion class of frame t (0/1/255), or ``None``.
        padded: ``(T,) bool`` which past frames repeat the earliest scan (sequence start).
        dropped: non-finite points of frame t left out by the encoder (``EncodedScan.dropped``;
            0 for frames read with ``SemanticKITTISequence``, which drops them first).
        heights: ``(N_t,) float32`` z [m] of each point of frame t in its own LiDAR frame (as
            ``cells``, one per input point; what a task's point back-projection may read), or
            ``None`` where a caller built the window without it.
    """

    bev: npt.NDArray[np.float32]
    motion: npt.NDArray[np.uint8] | None
    cells: npt.NDArray[np.int64]
    point_motion: npt.NDArray[np.uint8] | None
    padded: tuple[bool, ...]
    dropped: int = 0
    heights: npt.NDArray[np.float32] | None = None


@dataclass(frozen=True)
class BEVEncoder:
    """Points -> BEV channels and labels on ``grid``.

    Args:
        grid: the BEV grid (LiDAR frame, metres).
        channels: channel names, in order (see the module docstring).
        label_rule: ``"any"`` or ``"majority"`` (see the module docstring).
        density_norm: point count that saturates ``log_density``.
    """

    grid: BEVGrid = field(default_factory=BEVGrid)
    channels: Sequence[str] = DEFAULT_CHANNELS
    label_rule: LabelRule = "any"
    density_norm: float = 64.0

    def __post_init__(self) -> None:
        chans = tuple(self.channels)
        unknown = [c for c in chans if c not in CHANNELS]
        if unknown or not chans:
            raise ConfigError(
                f"BEVEncoder.channels: unknown {unknown or 'empty list'}; known {CHANNELS}"
            )
        if len(set(chans)) != len(chans):
            raise ConfigError(f"BEVEncoder.channels: duplicates in {chans}")
        if self.label_rule not in ("any", "majority"):
            raise ConfigError(
                f"BEVEncoder.label_rule must be 'any' or 'majority', got {self.label_rule!r}"
            )
        try:
            norm = float(self.density_norm)
        except (TypeError, ValueError):
            norm = math.nan
        if not 1 < norm < math.inf:
            raise ConfigError(
                f"BEVEncoder.density_norm must be a finite number > 1, got {self.density_norm!r}"
            )
        object.__setattr__(self, "channels", chans)

    @property
    def num_channels(self) -> int:
        return len(self.channels)

    @property
    def needs_semantics(self) -> bool:
        """Whether a channel is computed from the scans' semantic labels."""
        return any(c in SEMANTIC_GROUPS for c in self.channels)

    # ------------------------------------------------------------------ points -> cells

    def cell_index(self, points: npt.NDArray[np.floating]) -> npt.NDArray[np.int64]:
        """``(N,) int64`` flat cell index of each point ``(N, >=3)`` x, y, z [m] (LiDAR frame),
        ``-1`` outside the grid or where x, y or z is NaN/inf."""
        with np.errstate(over="ignore", invalid="ignore"):  # huge values: outside, no warning
            return self.grid.linear_index(points)

    def encode(
        self,
        points: npt.NDArray[np.floating],
        transform: npt.NDArray[np.float64] | None = None,
        out: npt.NDArray[np.float32] | None = None,
        semantic: npt.NDArray[np.uint16] | None = None,
    ) -> EncodedScan:
        """Rasterise one scan into ``(C, H, W)`` channels.

        Args:
            points: ``(N, 4)`` x, y, z [m], remission.
            transform: optional ``(4, 4)`` rigid transform from the points' frame into the grid's
                LiDAR frame, e.g. ``relative_transform(T_k, T_t)`` for a past scan: the same
                result as ``encode(compensate(points, T_k, T_t))`` without materialising the
                compensated points.
            out: optional ``(C, H, W) float32`` buffer to write into (it is overwritten).
            semantic: ``(N,) uint16`` raw semantic ids, needed by the ``semantic_*`` channels.
        """
        out = _zeroed(out, (self.num_channels, *self.grid.shape))
        return self._rasterise(points, transform, out, semantic)

    def _rasterise(
        self,
        points: npt.NDArray[np.floating],
        transform: npt.NDArray[np.float64] | None,
        out: npt.NDArray[np.float32],
        semantic: npt.NDArray[np.uint16] | None = None,
    ) -> EncodedScan:
        """``encode`` into ``out (C, H, W)``, which must be all zeros."""
        pts = np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] < 4:
            raise DataError(f"points must have shape (N, 4) (x, y, z, remission), got {pts.shape}")
        if self.needs_semantics and (semantic is None or len(semantic) != len(pts)):
            raise DataError(
                f"BEVEncoder.channels {list(self.channels)} include semantic channels, which need "
                "the scan's semantic labels (a labels/ folder); "
                + (
                    "none given"
                    if semantic is None
                    else f"got {len(semantic)} for {len(pts)} points"
                )
            )
        # One pass over the whole array (0.1 ms for 120k points); the per-row mask only for the
        # rare scan with non-finite values.
        finite: npt.NDArray[np.bool_] | None = None
        if not np.isfinite(pts[:, :4]).all():
            finite = np.asarray(np.isfinite(pts[:, :4]).all(axis=1), dtype=bool)
        dropped = 0 if finite is None else int(len(pts) - np.count_nonzero(finite))
        with np.errstate(over="ignore", invalid="ignore"):  # huge values overflow: outside
            sel, idx, z = self.grid.locate(pts, transform)
        if finite is not None:  # NaN/inf x, y, z are outside already; a bad remission is not
            ok = finite[sel]
            sel, idx, z = sel[ok], idx[ok], z[ok]
        n_cells = self.grid.num_cells
        z0, z1 = self.grid.z_range
        flat = out.reshape(self.num_channels, n_cells)
        count: npt.NDArray[np.int64] | None = None
        occupied: npt.NDArray[np.int64] | None = None

        def counts() -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
            nonlocal count, occupied
            if count is None or occupied is None:
                count = np.bincount(idx, minlength=n_cells)
                occupied = np.flatnonzero(count)
            return count, occupied

        f32 = np.float32
        height = intensity = None
        if any(c.endswith("height") for c in self.channels):
            height = z.astype(f32)
            height -= f32(z0)
            height *= f32(1.0 / (z1 - z0))
            np.clip(height, f32(0.0), f32(1.0), out=height)  # float32 rounding at z_max
        if any(c.endswith("intensity") for c in self.channels):
            intensity = np.clip(pts[sel, 3], 0.0, 1.0).astype(f32)

        for k, name in enumerate(self.channels):
            row = flat[k]
            if name in ("max_height", "max_intensity"):
                vals = height if name == "max_height" else intensity
                assert vals is not None
                np.maximum.at(row, idx, vals)  # values are >= 0, so the zero fill is neutral
            elif name == "min_height":
                assert height is not None
                row[:] = np.inf
                np.minimum.at(row, idx, height)
                row[np.isinf(row)] = 0.0
            elif name in ("mean_height", "mean_intensity"):
                vals = height if name == "mean_height" else intensity
                assert vals is not None
                c, occ = counts()
                sums = np.bincount(idx, weights=vals, minlength=n_cells)
                row[occ] = sums[occ] / c[occ]
            elif name == "log_density":
                c, occ = counts()
                row[occ] = np.minimum(1.0, np.log1p(c[occ]) / math.log(self.density_norm))
            elif name == "occupancy":
                _, occ = counts()
                row[occ] = 1.0
            elif name in _GROUP_TABLES:
                assert semantic is not None
                row[idx[_GROUP_TABLES[name][semantic[sel]]]] = 1.0
            # VISIBILITY_CHANNELS compare scans: encode_window fills them (zeros here)
        return EncodedScan(out, sel, idx, len(pts), dropped)

    # ------------------------------------------------------------------ labels -> cells

    def encode_labels(
        self, cells: npt.NDArray[np.int64], point_motion: npt.NDArray[np.uint8]
    ) -> npt.NDArray[np.uint8]:
        """Cell labels ``(H, W) uint8`` (0/1/255) from per-point motion classes.

        Args:
            cells: ``(N,)`` flat cell index per point (``-1`` outside), e.g. ``EncodedScan.cells``.
            point_motion: ``(N,)`` per-point class 0 static / 1 moving / 255 ignore.
        """
        if cells.shape != point_motion.shape:
            raise ValueError(
                f"cells {cells.shape} and point labels {point_motion.shape} differ in length"
            )
        inside = np.flatnonzero(cells >= 0)
        return self._cell_labels(cells[inside], point_motion[inside])

    def _cell_labels(
        self, cell: npt.NDArray[np.int64], motion: npt.NDArray[np.uint8]
    ) -> npt.NDArray[np.uint8]:
        """Cell labels from the cells ``(M,)`` and classes ``(M,)`` of in-grid points."""
        n_cells = self.grid.num_cells
        keep = motion != IGNORE
        idx = cell[keep]
        labelled = np.bincount(idx, minlength=n_cells)
        moving = np.bincount(idx[motion[keep] == MOVING], minlength=n_cells)
        is_moving = moving > 0 if self.label_rule == "any" else 2 * moving > labelled
        out = np.full(n_cells, IGNORE, dtype=np.uint8)
        out[labelled > 0] = STATIC
        out[is_moving] = MOVING
        return out.reshape(self.grid.shape)

    # ------------------------------------------------------------------ windows

    def encode_window(
        self,
        window: Window,
        label_map: MotionLabelMap | None = None,
        compensate: bool = True,
        out: npt.NDArray[np.float32] | None = None,
    ) -> EncodedWindow:
        """Rasterise a window into frame t's grid (past scans compensated on the fly) + labels.

        Args:
            window: T scans ``[t, t-1, ...]`` with their LiDAR poses (``load_window``), or a
                window already compensated (``compensate_window``, identity poses).
            label_map: raw semantic id -> motion class; the official MOS mapping by default.
            compensate: False rasterises every scan in its own frame (an ablation).
            out: optional ``(T, C, H, W) float32`` buffer to fill (a streaming caller reuses one;
                a fresh 5.5 MB array costs ~1,400 page faults, about a third of the time).

        Padded past frames (sequence start) reuse the raster of the scan they repeat.
        """
        pose_t = window.poses[0]
        bev = _zeroed(out, (window.num_frames, self.num_channels, *self.grid.shape))
        scans: dict[int, EncodedScan] = {}
        first: dict[int, int] = {}
        for k, frame in enumerate(window.frames):
            key = id(frame)  # a padded frame is the same object as the scan it repeats
            if key in scans:
                bev[k] = bev[first[key]]
                continue
            rel = relative_transform(window.poses[k], pose_t) if compensate and k else None
            if rel is not None and np.allclose(rel, np.eye(4), rtol=0.0, atol=1e-12):
                rel = None
            scans[key] = self._rasterise(frame.points, rel, bev[k], frame.semantic)
            first[key] = k
        current = scans[id(window.frames[0])]
        if any(c in VISIBILITY_CHANNELS for c in self.channels):
            self._visibility(window, scans, compensate, bev)
        motion = point_motion = None
        sem = window.frames[0].semantic
        if sem is not None:
            point_motion = (label_map or _DEFAULT_MAP).motion(sem)
            motion = self._cell_labels(current.cell, point_motion[current.sel])
        heights = np.ascontiguousarray(window.frames[0].points[:, 2], dtype=np.float32)
        return EncodedWindow(
            bev, motion, current.cells, point_motion, window.padded, current.dropped, heights
        )

    def _visibility(
        self,
        window: Window,
        scans: dict[int, EncodedScan],
        compensate: bool,
        bev: npt.NDArray[np.float32],
    ) -> None:
        """Fill the ``free_space`` and ``vacated`` channels of ``bev (T, C, H, W)`` (those that
        are configured) from the rasterised scans ``scans`` (frame object id -> its
        ``EncodedScan`` in frame t's grid).

        Per past frame k: ``free_space`` is the share of frame t's in-grid points in each cell
        that lie where scan k saw through, ``vacated`` the share of scan k's in-grid points that
        lie where scan t sees through; frame t's slot gets the share of its points seen through
        by any past frame, and the largest ``vacated`` share.

        Everything happens in the frame of scan t's points: scan k's points and sensor position
        (``Window.sensor_origins``) go there with ``inv(T_t) . T_k`` (identity without
        compensation, as for the raster), and range images are binned about frame t's axes.
        A raw window and the same window after ``compensate_window`` (as the augmentation
        pipeline hands it over) therefore give the same channels: bins about each scan's own
        axes would differ by the few degrees the car turned between the scans."""
        n_cells = self.grid.num_cells
        frame_t = window.frames[0]
        current = scans[id(frame_t)]
        origins = window.sensor_origins()
        pose_t = window.poses[0]
        xyz_t = frame_t.points[current.sel, :3]
        c_free = self.channels.index("free_space") if "free_space" in self.channels else None
        c_left = self.channels.index("vacated") if "vacated" in self.channels else None
        image_t = RangeImage.from_points(frame_t.points, origins[0]) if c_left is not None else None

        counts: dict[int, tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]] = {}

        def share(enc: EncodedScan, flags: npt.NDArray[np.bool_]) -> npt.NDArray[np.float32]:
            """``(H * W,)`` share of ``enc``'s in-grid points per cell with ``flags`` set."""
            if id(enc) not in counts:  # frame t's counts serve every slot
                count = np.bincount(enc.cell, minlength=n_cells)
                counts[id(enc)] = (count, np.flatnonzero(count))
            count, occupied = counts[id(enc)]
            out = np.zeros(n_cells, dtype=np.float32)
            out[occupied] = (
                np.bincount(enc.cell[flags], minlength=n_cells)[occupied] / count[occupied]
            )
            return out

        done: dict[int, tuple[npt.NDArray[np.bool_], npt.NDArray[np.float32] | None]] = {}
        any_free = np.zeros(len(xyz_t), dtype=bool)
        for k in range(1, window.num_frames):
            frame = window.frames[k]
            key = id(frame)
            if key not in done:
                if key == id(frame_t):  # a repeat of scan t: nothing moved
                    done[key] = (np.zeros(len(xyz_t), dtype=bool), None)
                else:
                    origin = origins[k]
                    rel = relative_transform(window.poses[k], pose_t) if compensate else None
                    if rel is not None and np.allclose(rel, np.eye(4), rtol=0.0, atol=1e-12):
                        rel = None
                    if rel is not None:
                        origin = rel[:3, :3] @ origin + rel[:3, 3]
                    free = np.zeros(len(xyz_t), dtype=bool)
                    if c_free is not None:
                        image = RangeImage.from_points(frame.points, origin, transform=rel)
                        free = image.free(xyz_t)
                    left = None
                    if image_t is not None:
                        enc_k = scans[key]
                        left = share(enc_k, image_t.free(frame.points[enc_k.sel], transform=rel))
                    done[key] = (free, left)
            free, left = done[key]
            if c_free is not None:
                any_free |= free
                bev[k, c_free].reshape(n_cells)[:] = share(current, free)
            if c_left is not None and left is not None:
                bev[k, c_left].reshape(n_cells)[:] = left
        if c_free is not None:
            bev[0, c_free].reshape(n_cells)[:] = share(current, any_free)
        if c_left is not None and window.num_frames > 1:
            np.max(bev[1:, c_left], axis=0, out=bev[0, c_left])


def _zeroed(out: npt.NDArray[np.float32] | None, shape: tuple[int, ...]) -> npt.NDArray[np.float32]:
    """A zero-filled float32 array of ``shape``: ``out`` cleared, or a new one."""
    if out is None:
        return np.zeros(shape, dtype=np.float32)
    if out.shape != shape or out.dtype != np.float32:
        raise ValueError(
            f"out must be a float32 array of shape {shape}, got {out.dtype} {out.shape}"
        )
    out.fill(0.0)
    return out


_DEFAULT_MAP = MotionLabelMap.default()
