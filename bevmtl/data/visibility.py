"""Free-space evidence between the scans of a window: is a point of scan t where an earlier
scan's laser went through?

A point of scan t that lies in space an earlier scan k saw *through* (k's ray in that direction
came back from further away) is in space that was empty at k: something arrived there, or moved
in. A point that k saw *at* the same range, or that k could not see (its ray stopped short, or
came back from nowhere), carries no such evidence. This is the cue that a bird's-eye raster of
each scan alone cannot give: a wall seen from a new angle occupies new cells in the current
scan's raster (its footprint and shadow change as the car passes), but those cells were hidden
from k, not seen empty; a walker's new position was seen empty.

``RangeImage`` is one scan as its sensor saw it: the nearest return per (elevation, azimuth) bin,
then the nearest over each bin's 3 x 3 neighbourhood, so that a depth edge (a pole against a far
façade, the ground at a grazing angle, where neighbouring beams land metres apart) never reads as
free space. Bins are a little coarser than an HDL-64E's beams: 0.4 deg in elevation from -30 to
+30 deg, and 1024 in azimuth (0.35 deg, about two returns per bin and ring). A point outside
them, within ``MIN_RANGE`` of the sensor, or in a direction where no return lies nearby, is
"unknown" and counts as not free.

The ``vacated`` channel runs the same test the other way round: scan k's points that lie where
scan t sees through mark space an object has left, which is the only evidence an object moving
straight away from the sensor leaves (it covers space its own earlier body hid).

Frames: every function works in one frame ``F`` (metres) in which the scan's points (or the
transform that takes them there) and its sensor position are given. The ``free_space`` and
``vacated`` channels (``bevmtl.data.bev``) use frame t for every scan of a window, with each
sensor's position from ``Window.sensor_origins``, so bins are about frame t's axes: the few
degrees a car turns between scans only shift azimuths, and its pitch and roll change far less
than a bin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

__all__ = [
    "AZIMUTH_STEP_DEG",
    "ELEVATION_RANGE_DEG",
    "ELEVATION_STEP_DEG",
    "FREE_MARGIN",
    "FREE_MARGIN_PER_METRE",
    "MIN_RANGE",
    "RangeImage",
    "free_space_fingerprint",
]

ELEVATION_RANGE_DEG = (-30.0, 30.0)
ELEVATION_STEP_DEG = 0.4
#: 1024 bins around the sensor (0.35 deg).
AZIMUTH_STEP_DEG = 360.0 / 1024
#: A point is in free space when the scan's nearest return in its direction is further than
#: ``FREE_MARGIN + FREE_MARGIN_PER_METRE * range`` beyond it [m]: above range noise (2 cm),
#: SLAM pose noise (1-3 cm, 0.05 deg: 2 cm at 25 m) and a rolling sweep's smear; a walker's
#: new position is mostly seen against a background metres behind it (see the module note).
FREE_MARGIN = 0.3
FREE_MARGIN_PER_METRE = 0.01
#: Returns and points nearer than this to the sensor [m] are ignored (the ego car's own body).
MIN_RANGE = 1.0

_ROWS = round((ELEVATION_RANGE_DEG[1] - ELEVATION_RANGE_DEG[0]) / ELEVATION_STEP_DEG)
_COLS = round(360.0 / AZIMUTH_STEP_DEG)


def free_space_fingerprint() -> dict[str, float]:
    """The constants that shape the free-space test (for sample-cache fingerprints)."""
    return {
        "elevation_min": ELEVATION_RANGE_DEG[0],
        "elevation_max": ELEVATION_RANGE_DEG[1],
        "elevation_step": ELEVATION_STEP_DEG,
        "azimuth_step": AZIMUTH_STEP_DEG,
        "margin": FREE_MARGIN,
        "margin_per_metre": FREE_MARGIN_PER_METRE,
        "min_range": MIN_RANGE,
    }


_EL0 = math.radians(ELEVATION_RANGE_DEG[0])
_EL1 = math.radians(ELEVATION_RANGE_DEG[1])
_ROWS_PER_RAD = _ROWS / (_EL1 - _EL0)
_COLS_PER_RAD = _COLS / (2.0 * math.pi)


def _polar(
    xyz: npt.NDArray[np.floating],
    origin: npt.NDArray[np.float64],
    transform: npt.NDArray[np.float64] | None = None,
) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.int64]]:
    """Range ``(N,) float32`` [m] from ``origin`` and flat bin ``(N,) int64`` (``row * _COLS +
    col``; -1 outside the elevation window, within ``MIN_RANGE`` or not finite) of the points
    ``xyz (N, >=3)``, mapped first by the rigid ``transform (4, 4)`` if given. ``origin`` is in
    the frame after the transform."""
    # far-out and non-finite coordinates overflow or turn NaN on the way: they end up not ok
    with np.errstate(over="ignore", invalid="ignore"):
        pts = np.asarray(xyz, dtype=np.float32)  # no copy for float32 scans
        f32 = np.float32
        cols = [pts[:, i] for i in range(3)]  # strided views: each op below writes a fresh row
        if transform is None:
            x, y, z = (c - f32(o) for c, o in zip(cols, origin, strict=True))
        else:
            m = np.asarray(transform, dtype=np.float64)
            off = m[:3, 3] - origin
            x, y, z = (
                cols[0] * f32(m[i, 0])
                + cols[1] * f32(m[i, 1])
                + cols[2] * f32(m[i, 2])
                + f32(off[i])
                for i in range(3)
            )
        horizontal = np.sqrt(x * x + y * y)
        rng = np.sqrt(horizontal * horizontal + z * z)
        el = np.arctan2(z, horizontal)
        az = np.arctan2(y, x)
        ok = (el >= f32(_EL0)) & (el < f32(_EL1)) & (rng >= f32(MIN_RANGE)) & np.isfinite(rng)
        el -= f32(_EL0)
        el *= f32(_ROWS_PER_RAD)
        az += f32(math.pi)
        az *= f32(_COLS_PER_RAD)
        row = np.minimum(np.where(ok, el, 0).astype(np.int64), _ROWS - 1)
        col = np.minimum(np.where(ok, az, 0).astype(np.int64), _COLS - 1)  # az = +pi: last bin
    return rng, np.where(ok, row * _COLS + col, -1)


@dataclass(frozen=True)
class RangeImage:
    """One scan as its sensor saw it.

    Attributes:
        nearest: ``(R, A) float32`` [m] the nearest return over each bin's 3 x 3 neighbourhood
            (wrapping in azimuth), ``inf`` where none; rows ascend in elevation from
            ``ELEVATION_RANGE_DEG[0]``, columns in azimuth from -180 deg.
        origin: ``(3,) float64`` the sensor position [m] in the frame ``F`` of the points.
    """

    nearest: npt.NDArray[np.float32]
    origin: npt.NDArray[np.float64]

    @classmethod
    def from_points(
        cls,
        points: npt.NDArray[np.floating],
        origin: npt.ArrayLike | None = None,
        transform: npt.ArrayLike | None = None,
    ) -> RangeImage:
        """The range image of a scan seen from ``origin (3,)`` [m] in frame ``F`` (default:
        ``F``'s origin, a scan in its own LiDAR frame).

        Args:
            points: ``(N, >=3)`` x, y, z [m], in ``F``, or in the scan's own frame when
                ``transform`` is given.
            origin: the sensor position in ``F``.
            transform: optional rigid ``(4, 4)`` from the points' frame into ``F`` (the same
                image as transforming the points first, without materialising them).
        """
        o = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64).reshape(3)
        tf = None if transform is None else np.asarray(transform, dtype=np.float64)
        rng, flat = _polar(points, o, tf)
        keep = flat >= 0
        img = np.full(_ROWS * _COLS, np.inf, dtype=np.float32)
        np.minimum.at(img, flat[keep], rng[keep])
        img2 = img.reshape(_ROWS, _COLS)
        # 3 x 3 minimum: azimuth wraps around, elevation does not.
        h = np.minimum(img2, np.roll(img2, 1, axis=1))
        np.minimum(h, np.roll(img2, -1, axis=1), out=h)
        v = h.copy()
        np.minimum(v[1:], h[:-1], out=v[1:])
        np.minimum(v[:-1], h[1:], out=v[:-1])
        return cls(v, o)

    def free(
        self, xyz: npt.NDArray[np.floating], transform: npt.ArrayLike | None = None
    ) -> npt.NDArray[np.bool_]:
        """``(M,) bool``: which points ``(M, >=3)`` [m] (frame ``F``, or mapped there by the
        rigid ``transform (4, 4)``) lie in space this scan saw through, i.e. its nearest return
        about their direction is more than ``FREE_MARGIN + FREE_MARGIN_PER_METRE * range``
        beyond them. Unknown directions are False."""
        tf = None if transform is None else np.asarray(transform, dtype=np.float64)
        rng, flat = _polar(xyz, self.origin, tf)
        out = np.zeros(len(rng), dtype=bool)
        ok = np.flatnonzero(flat >= 0)
        if ok.size:
            r = rng[ok]
            seen = self.nearest.reshape(-1)[flat[ok]]
            beyond = seen > r * np.float32(1.0 + FREE_MARGIN_PER_METRE) + np.float32(FREE_MARGIN)
            out[ok] = beyond & np.isfinite(seen)  # no return nearby: unknown, not free
        return out
