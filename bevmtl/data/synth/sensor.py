"""The scanner: beam elevations and the organised ray grid (LiDAR frame: x forward, y left,
z up; angles in radians)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from bevmtl.data.synth.config import F64, SynthConfig


def beam_elevations(
    num_beams: int = 64,
    fov_up_deg: float = 2.0,
    fov_down_deg: float = -24.9,
    layout: str = "hdl64e",
) -> F64:
    """Elevation of each beam, ``(B,) float64`` radians, descending (row 0 is the top beam).

    ``"hdl64e"``: an upper block of ``B // 2`` beams and a lower block, the lower spacing 1.555
    times the upper one and a gap of 1.5 upper spacings between the blocks (for 64 beams over
    +2.0..-24.9 deg: 1/3 deg, 0.5 deg gap at -8.33/-8.83 deg, 0.518 deg). ``"uniform"``: evenly
    spaced.
    """
    up, down = math.radians(fov_up_deg), math.radians(fov_down_deg)
    if layout == "uniform" or num_beams < 4:
        return np.linspace(up, down, num_beams)
    n_up = num_beams // 2
    n_low = num_beams - n_up
    ratio_low, ratio_gap = 1.555, 1.5
    step = (up - down) / ((n_up - 1) + ratio_gap + (n_low - 1) * ratio_low)
    upper = up - step * np.arange(n_up)
    lower = upper[-1] - ratio_gap * step - ratio_low * step * np.arange(n_low)
    lower[-1] = down  # exact bottom despite rounding
    return np.concatenate([upper, lower])


class _RayGrid:
    """Unit ray directions of the organised scan, flattened row-major ``(B * A,)``."""

    def __init__(self, cfg: SynthConfig) -> None:
        self.num_beams = cfg.num_beams
        self.num_azimuth = cfg.num_azimuth
        self.elevation = beam_elevations(
            cfg.num_beams, cfg.fov_up_deg, cfg.fov_down_deg, cfg.beam_layout
        )
        self.elevation_ascending = self.elevation[::-1].copy()
        self.az_step = 2.0 * math.pi / cfg.num_azimuth
        self.azimuth = math.pi - (np.arange(cfg.num_azimuth) + 0.5) * self.az_step
        ce, se = np.cos(self.elevation), np.sin(self.elevation)
        self.dx = (ce[:, None] * np.cos(self.azimuth)[None, :]).ravel()
        self.dy = (ce[:, None] * np.sin(self.azimuth)[None, :]).ravel()
        self.dz = np.repeat(se, cfg.num_azimuth)
        self.horizontal2 = np.repeat(ce * ce, cfg.num_azimuth)  # dx^2 + dy^2 per ray

    @property
    def num_rays(self) -> int:
        return self.num_beams * self.num_azimuth


_BODY_BOTTOM = 0.25  # m above the road


def _slab_hit(
    dx: F64, dy: F64, dz: F64, lo: tuple[float, float, float], hi: tuple[float, float, float]
) -> npt.NDArray[np.bool_]:
    """Whether rays from the origin along ``(dx, dy, dz) (R,)`` meet the axis-aligned box
    ``lo..hi`` (LiDAR frame, metres) at a positive range (a ray starting inside counts)."""
    t_near = np.zeros(len(dx))
    t_far = np.full(len(dx), np.inf)
    for d, a, b in ((dx, lo[0], hi[0]), (dy, lo[1], hi[1]), (dz, lo[2], hi[2])):
        safe = np.where(np.abs(d) < 1e-12, 1e-12, d)
        t1, t2 = a / safe, b / safe
        np.maximum(t_near, np.minimum(t1, t2), out=t_near)
        np.minimum(t_far, np.maximum(t1, t2), out=t_far)
    return t_near <= t_far


def _disc_hit(
    dx: F64, dy: F64, dz: F64, z: float, centre_x: float, half_x: float, half_y: float
) -> npt.NDArray[np.bool_]:
    """Whether descending rays from the origin along ``(dx, dy, dz) (R,)`` cross the plane
    ``z < 0`` (LiDAR frame, metres) inside the ellipse centred ``(centre_x, 0)`` with half-axes
    ``half_x, half_y``. With the origin above the ellipse, a ray's horizontal distance only
    grows as it descends, so a ray that misses the top misses the solid below it too."""
    down = dz < -1e-12
    t = np.where(down, z / np.where(down, dz, -1.0), 0.0)
    u = (t * dx - centre_x) / half_x
    v = t * dy / half_y
    return down & (u * u + v * v <= 1.0)


@dataclass(frozen=True)
class EgoShape:
    """The ego car's body, roof and roof fixtures for one sequence (LiDAR frame, metres; the
    road at ``z = -sensor_height``). ``fixtures`` are boxes ``(lo_xyz, hi_xyz)``."""

    front: float
    roof_centre_x: float
    roof_half_length: float
    roof_half_width: float
    fixtures: tuple[tuple[tuple[float, float, float], tuple[float, float, float]], ...] = ()

    @staticmethod
    def nominal(cfg: SynthConfig) -> EgoShape:
        """The configured shape without jitter or fixtures."""
        return EgoShape(
            cfg.ego_car_front, cfg.ego_roof_centre_x, cfg.ego_roof_half_length,
            cfg.ego_roof_half_width,
        )  # fmt: skip

    @staticmethod
    def draw(cfg: SynthConfig, rng: np.random.Generator) -> EgoShape:
        """One car's shape: the nominal one jittered by ``ego_shape_jitter`` plus
        ``0..roof_fixtures`` fixtures (see ``SynthConfig``)."""
        j = cfg.ego_shape_jitter
        scale = 1.0 + rng.uniform(-j, j, size=4)
        roof_z = cfg.ego_roof_height - cfg.sensor_height
        fixtures = []
        for _ in range(int(rng.integers(0, cfg.roof_fixtures + 1))):
            dist, az = rng.uniform(0.3, 0.55), rng.uniform(-math.pi, math.pi)
            half = rng.uniform(0.025, 0.1, size=2)
            top = -rng.uniform(0.12, 0.25)
            cx, cy = dist * math.cos(az), dist * math.sin(az)
            lo = (cx - half[0], cy - half[1], min(roof_z, top) - 0.05)
            fixtures.append((lo, (cx + half[0], cy + half[1], top)))
        return EgoShape(
            front=cfg.ego_car_front * scale[0],
            roof_centre_x=cfg.ego_roof_centre_x + (scale[1] - 1.0) * cfg.ego_roof_half_length,
            roof_half_length=cfg.ego_roof_half_length * scale[2],
            roof_half_width=cfg.ego_roof_half_width * scale[3],
            fixtures=tuple(fixtures),
        )


def ego_car_mask(
    grid: _RayGrid, cfg: SynthConfig, shape: EgoShape | None = None
) -> npt.NDArray[np.bool_]:
    """``(R,) bool``: rays of ``grid`` that meet the ego car's body, roof or roof fixtures
    (``shape``, default ``EgoShape.nominal(cfg)``), which return nothing. LiDAR frame (x
    forward, y left, z up), metres: the road is at ``z = -sensor_height``; the body spans ``x``
    from ``front - ego_car_length`` to ``front``; all False without ``ego_car``."""
    if not cfg.ego_car:
        return np.zeros(grid.num_rays, dtype=bool)
    shape = EgoShape.nominal(cfg) if shape is None else shape
    h = cfg.sensor_height
    half_w = cfg.ego_car_width / 2
    hit = _slab_hit(
        grid.dx,
        grid.dy,
        grid.dz,
        (shape.front - cfg.ego_car_length, -half_w, _BODY_BOTTOM - h),
        (shape.front, half_w, cfg.ego_car_height - h),
    )
    hit |= _disc_hit(
        grid.dx, grid.dy, grid.dz, cfg.ego_roof_height - h,
        shape.roof_centre_x, shape.roof_half_length, shape.roof_half_width,
    )  # fmt: skip
    for lo, hi in shape.fixtures:
        hit |= _slab_hit(grid.dx, grid.dy, grid.dz, lo, hi)
    return hit
