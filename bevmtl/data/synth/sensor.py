"""The scanner: beam elevations and the organised ray grid (LiDAR frame: x forward, y left,
z up; angles in radians)."""

from __future__ import annotations

import math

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


#: The ego car's roof around the sensor (``SynthConfig.ego_car``): from 0.6 m behind to 0.5 m
#: ahead of the sensor and 0.65 m to each side, metres.
_ROOF_X, _ROOF_HALF_Y = (-0.6, 0.5), 0.65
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


def ego_car_mask(grid: _RayGrid, cfg: SynthConfig) -> npt.NDArray[np.bool_]:
    """``(R,) bool``: rays of ``grid`` that meet the ego car's body or roof (``SynthConfig.
    ego_car*``), which return nothing. LiDAR frame (x forward, y left, z up), metres: the road
    is at ``z = -sensor_height``; the body spans ``x`` from ``ego_car_front - ego_car_length``
    to ``ego_car_front``; all False without ``ego_car``."""
    if not cfg.ego_car:
        return np.zeros(grid.num_rays, dtype=bool)
    h = cfg.sensor_height
    half_w = cfg.ego_car_width / 2
    front = cfg.ego_car_front
    body = _slab_hit(
        grid.dx,
        grid.dy,
        grid.dz,
        (front - cfg.ego_car_length, -half_w, _BODY_BOTTOM - h),
        (front, half_w, cfg.ego_car_height - h),
    )
    roof = _slab_hit(
        grid.dx,
        grid.dy,
        grid.dz,
        (_ROOF_X[0], -_ROOF_HALF_Y, _BODY_BOTTOM - h),
        (_ROOF_X[1], _ROOF_HALF_Y, cfg.ego_roof_height - h),
    )
    return body | roof
