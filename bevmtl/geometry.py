"""The house conventions for frames, units and the BEV grid, written once.

Frames and units
----------------
* LiDAR frame (KITTI velodyne): x forward, y left, z up, metres. Every point array in bevmtl is in
  this frame unless its docstring says otherwise.
* KITTI camera-0 frame (``poses.txt``): x right, y down, z forward, metres. Only the SemanticKITTI
  reader and the synthetic writer see it; they convert with ``T_velo = Tr^-1 . P . Tr``.

The BEV grid
------------
``BEVGrid`` is the single source of the grid. Rows are indexed by x (row grows with x, forward),
columns by y (column grows with y, left); ``row = floor((x - x_min) / res)``,
``col = floor((y - y_min) / res)``. A point belongs to the grid when its row and column are inside
``[0, H) x [0, W)`` and ``z_min <= z < z_max``. Images are flipped to forward-up only when drawn.

Tensors are ``(B, C, H, W)``; a frame stack is ``(B, T, C, H, W)`` ordered ``[t, t-1, ...]``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from bevmtl.errors import BEVMTLError

__all__ = ["BEVGrid", "GridError", "rigid_transform_rows"]

_TOL = 1e-6


def rigid_transform_rows(
    xyz: npt.NDArray[np.floating], transform: npt.ArrayLike
) -> npt.NDArray[np.floating]:
    """Apply a rigid ``(4, 4)`` transform to coordinates stored as rows ``(3, N)`` (metres).

    Written as 9 multiply-adds on contiguous rows rather than a BLAS product: a 3x3 @ 3xN
    product is too small for multi-threaded BLAS, which then costs several times more than it
    saves (and fights data-loader workers for cores). Returns a new ``(3, N)`` array of
    ``xyz``'s dtype; the transform is rounded to that dtype after being composed in float64.
    """
    tf = np.asarray(transform, dtype=np.float64)
    if tf.shape != (4, 4):
        raise ValueError(f"transform must be (4, 4), got {tf.shape}")
    m = tf.astype(xyz.dtype)
    out = np.empty_like(xyz)
    tmp = np.empty_like(xyz[0])
    for i in range(3):
        row = out[i]
        np.multiply(xyz[0], m[i, 0], out=row)
        np.multiply(xyz[1], m[i, 1], out=tmp)
        row += tmp
        np.multiply(xyz[2], m[i, 2], out=tmp)
        row += tmp
        row += m[i, 3]
    return out


class GridError(BEVMTLError):
    """A BEV grid whose ranges, resolution or stride do not fit together."""


def _as_range(name: str, value: Sequence[float]) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError) as err:
        raise GridError(f"BEVGrid.{name} must be two numbers (min, max), got {value!r}") from err
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        raise GridError(f"BEVGrid.{name} must satisfy min < max (finite), got {value!r}")
    return lo, hi


def _cells(name: str, rng: tuple[float, float], res: float) -> int:
    n = (rng[1] - rng[0]) / res
    if abs(n - round(n)) > _TOL * max(1.0, n):
        raise GridError(
            f"BEVGrid.{name}={rng} is not divisible by resolution={res} m "
            f"({rng[1] - rng[0]:g} m / {res:g} m = {n:g} cells)"
        )
    return round(n)


@dataclass(frozen=True)
class BEVGrid:
    """A metric bird's-eye-view grid in the LiDAR frame.

    Args:
        x_range: (min, max) forward extent in metres; rows, ``H = (max - min) / resolution``.
        y_range: (min, max) lateral extent in metres (y left); columns, ``W``.
        z_range: (min, max) height window in metres; points outside are not in the grid and the
            height channel is normalised over it.
        resolution: cell edge in metres.
        stride: if given, ``H`` and ``W`` must be divisible by it (the network's total stride).
    """

    x_range: tuple[float, float] = (0.0, 48.0)
    y_range: tuple[float, float] = (-16.0, 16.0)
    z_range: tuple[float, float] = (-2.73, 1.27)
    resolution: float = 0.1
    stride: int | None = None
    H: int = field(init=False)
    W: int = field(init=False)

    def __post_init__(self) -> None:
        res = float(self.resolution)
        if not math.isfinite(res) or res <= 0:
            raise GridError(
                f"BEVGrid.resolution must be a positive number, got {self.resolution!r}"
            )
        xr = _as_range("x_range", self.x_range)
        yr = _as_range("y_range", self.y_range)
        zr = _as_range("z_range", self.z_range)
        object.__setattr__(self, "resolution", res)
        object.__setattr__(self, "x_range", xr)
        object.__setattr__(self, "y_range", yr)
        object.__setattr__(self, "z_range", zr)
        object.__setattr__(self, "H", _cells("x_range", xr, res))
        object.__setattr__(self, "W", _cells("y_range", yr, res))
        if self.stride is not None:
            self.check_stride(int(self.stride))

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)``: rows along x, columns along y."""
        return self.H, self.W

    @property
    def num_cells(self) -> int:
        return self.H * self.W

    def check_stride(self, stride: int) -> None:
        """Raise ``GridError`` unless ``H`` and ``W`` are divisible by ``stride`` (cells)."""
        if stride < 1:
            raise GridError(f"stride must be a positive integer, got {stride}")
        if self.H % stride or self.W % stride:
            raise GridError(
                f"BEV grid shape (H, W)={self.shape} is not divisible by the network stride "
                f"{stride}; choose ranges that give multiples of {stride} cells"
            )

    def _columns(
        self, points: npt.ArrayLike, transform: npt.ArrayLike | None = None
    ) -> tuple[
        npt.NDArray[np.floating],
        npt.NDArray[np.floating],
        npt.NDArray[np.floating],
        npt.NDArray[np.bool_],
    ]:
        """``rx, ry`` (fractional row/column), ``z`` [m] (grid frame), ``inside``; all ``(N,)``.

        ``transform`` (``(4, 4)`` rigid, optional) first maps the points into the grid's frame.
        """
        pts = np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] < 3:
            raise ValueError(f"points must have shape (N, >=3), got {pts.shape}")
        dtype = pts.dtype if pts.dtype in (np.float32, np.float64) else np.dtype(np.float64)
        f = dtype.type
        # Work on a contiguous (3, N) copy: elementwise work on strided (N, 4) columns is ~10x
        # slower. A transform is folded into that copy (one 3x3 @ 3xN product). Scans stay
        # float32 (half the memory traffic); multiplying by 1/res equals dividing up to rounding
        # exactly at cell boundaries.
        xyz = np.array(pts[:, :3].T, dtype=dtype, order="C")
        if transform is not None:
            xyz = rigid_transform_rows(xyz, transform)
        inv = f(1.0 / self.resolution)
        rx, ry, z = xyz[0], xyz[1], xyz[2]
        rx -= f(self.x_range[0])
        rx *= inv
        ry -= f(self.y_range[0])
        ry *= inv
        # NaN compares False everywhere, so non-finite points end up outside.
        inside = rx >= 0
        inside &= rx < self.H
        inside &= ry >= 0
        inside &= ry < self.W
        inside &= z >= f(self.z_range[0])
        inside &= z < f(self.z_range[1])
        return rx, ry, z, inside

    def points_to_cells(
        self, points: npt.ArrayLike
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
        """Cells of points.

        Args:
            points: ``(N, >=3)`` x, y, z in the LiDAR frame, metres (extra columns ignored).

        Returns:
            ``rows (N,)``, ``cols (N,)`` int64 (``floor``; meaningless where outside), and
            ``inside (N,)`` bool.
        """
        rx, ry, _, inside = self._columns(points)
        with np.errstate(invalid="ignore"):
            rows = np.floor(rx).astype(np.int64)
            cols = np.floor(ry).astype(np.int64)
        return rows, cols, inside

    def locate(
        self, points: npt.ArrayLike, transform: npt.ArrayLike | None = None
    ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.floating]]:
        """Points inside the grid, their cells and heights: ``sel, cell, z`` each ``(M,)``.

        Args:
            points: ``(N, >=3)`` x, y, z [m].
            transform: optional ``(4, 4)`` rigid transform from the points' frame into the
                grid's LiDAR frame (motion compensation folded into the rasterisation).

        Returns:
            ``sel`` int64 indices into ``points`` (ascending); ``cell = row * W + col`` int64;
            ``z`` the selected points' heights in the grid frame [m].
        """
        rx, ry, z, inside = self._columns(points, transform)
        sel = np.flatnonzero(inside)
        # Inside points have non-negative coordinates, where truncation equals floor.
        cell = rx[sel].astype(np.int64)
        cell *= self.W
        cell += ry[sel].astype(np.int64)
        return sel, cell, z[sel]

    def linear_index(self, points: npt.ArrayLike) -> npt.NDArray[np.int64]:
        """Flat cell index ``row * W + col`` of each point, ``-1`` where outside. ``(N,) int64``."""
        sel, cell, _ = self.locate(points)
        out = np.full(np.shape(points)[0], -1, dtype=np.int64)
        out[sel] = cell
        return out

    def cell_centers(
        self, rows: npt.ArrayLike, cols: npt.ArrayLike
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Metric centres ``(x, y)`` (LiDAR frame, metres) of cells given by row/col arrays."""
        r = np.asarray(rows, dtype=np.float64)
        c = np.asarray(cols, dtype=np.float64)
        x = self.x_range[0] + (r + 0.5) * self.resolution
        y = self.y_range[0] + (c + 0.5) * self.resolution
        return x, y

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> BEVGrid:
        """The grid a plain description holds (``to_dict``'s output, or a stored Hydra node
        with ``_target_``); ``GridError`` naming a missing or unknown key."""
        known = {"x_range", "y_range", "z_range", "resolution", "stride"}
        ignored = {"_target_", "shape"}
        unknown = sorted(set(values) - known - ignored)
        if unknown:
            raise GridError(f"BEVGrid has no field(s) {unknown}")
        missing = sorted({"x_range", "y_range", "resolution"} - set(values))
        if missing:
            raise GridError(f"BEVGrid description lacks {missing}")
        grid = cls(**{k: v for k, v in values.items() if k in known})
        shape = values.get("shape")
        if shape is not None and list(shape) != list(grid.shape):
            raise GridError(
                f"BEVGrid description says shape {list(shape)}, its ranges give {list(grid.shape)}"
            )
        return grid

    def to_dict(self) -> dict[str, object]:
        """Plain-python description (for manifests and checkpoints)."""
        return {
            "x_range": list(self.x_range),
            "y_range": list(self.y_range),
            "z_range": list(self.z_range),
            "resolution": self.resolution,
            "shape": list(self.shape),
        }
