"""Synthetic LiDAR sequences in the SemanticKITTI layout: bevmtl's built-in default dataset.

A 64-beam HDL-64E-like scanner rides on an ego car through a procedural street scene and every
ray is cast against the scene (first hit along the ray, so occlusion and shadows are real).

Scene (world frame: z up, road surface at z = 0, metres)
--------------------------------------------------------
* A main street along world x and a cross street along world y meet at one four-way junction.
  Each street has two driving lanes (right-hand traffic), bike lanes, parking lanes, raised
  sidewalks (kerb 10-16 cm) and terrain beyond; lane markings are brighter in remission.
* Buildings (boxes of random length, depth, height and setback, with gaps), fences and bushes in
  the gaps, trees (cylinder trunk + ellipsoid crown), street lamps (pole + arm) and traffic signs
  (pole + plate) along the sidewalks.
* Things (instance id > 0, consistent across frames): parked cars (10), moving cars (252) in both
  directions of both streets (oncoming and crossing traffic), pedestrians standing (30) or walking
  (254) along the sidewalks or across the road, cyclists standing (31) or riding (253) in the bike
  lanes. A car is a body box, a cabin box and four wheel boxes; a person two cylinders and a head
  ellipsoid; a cyclist two wheel plates, a frame, legs, a torso cylinder and a head.
* The ego drives in the right lane of the main street, brakes, turns left or right at the junction
  into the cross street and speeds up again; its pitch and roll are zero.
* "Quiet" stretches (``SynthConfig.quiet_stretches`` x ``quiet_length`` frames): every agent
  stands still, so those scans hold no moving point; agents may also pause on their own. The
  stretches together cover at most half of a sequence (``MAX_QUIET_SHARE``; a shorter sequence
  gets shorter stretches), so a short sequence is never quiet from end to end.

An object is *moving* in frame ``i`` when its world box differs between frames ``i - 1`` and
``i`` (frame 0 uses frames 0 and 1); moving objects advance by ``speed * 0.1 s`` per scan. Each
sweep is taken at one instant: the motion of the ego and of the objects during the 0.1 s sweep
(rolling shutter) is ignored.

Sensor (LiDAR frame: x forward, y left, z up, metres; mounted 1.73 m above the road)
-------------------------------------------------------------------------------------
Rays form an organised grid of ``num_beams`` beams x ``num_azimuth`` azimuth steps (by default
64 x 2000, which gives about 107k-123k points per scan). Beams cover +2.0 deg to -24.9 deg, by
default spaced like the real sensor (``beam_layout="hdl64e"``: an upper block of 32 beams about
1/3 deg apart and a lower block of 32 about 0.52 deg apart), or uniformly (``"uniform"``).
Column ``c`` looks at azimuth ``pi - (c + 0.5) * 2 pi / num_azimuth``. Ranges get gaussian noise
(``range_noise``, more on foliage), returns drop at random (``dropout``, more at long range), and
remission in [0, 1] follows material albedo, incidence angle and range. The ego car itself is not
modelled; returns closer than ``min_range`` are dropped.

Ray casting is vectorised numpy: each primitive is culled to the beam rows and the contiguous
(wrapping) azimuth interval it can subtend, only those rays are intersected (slab test for
yaw-oriented boxes, quadratic for vertical cylinders and ellipsoids, analytic planes for road,
sidewalk and kerb), and the nearest hit per ray is kept.

Output (``root/sequences/NN/``)
-------------------------------
``velodyne/NNNNNN.bin``, ``labels/NNNNNN.label``, ``poses.txt`` (camera-0 poses
``P_i = Tr . T_velo_i . Tr^-1`` with ``T_velo_i`` the LiDAR pose of scan i in the frame of scan 0),
``calib.txt`` (KITTI sequence 00's P0..P3 and Tr) and, as bevmtl's extension,
``boxes/NNNNNN.txt`` (see ``write_boxes``).

Output is deterministic per seed: the same seed and config give byte-identical files on the same
platform and numpy version.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from bevmtl.data.boxes import BOX_CLASSES, Boxes, read_boxes, write_boxes
from bevmtl.data.labels import SEMANTIC
from bevmtl.data.semantickitti import (
    KITTI_TR_SEQ00,
    velo_to_cam_poses,
    write_calib,
    write_label,
    write_poses,
    write_scan,
)
from bevmtl.fileio import atomic_dir, atomic_write_text

__all__ = [
    "BOX_CLASSES",
    "KITTI_P_SEQ00",
    "Boxes",
    "SynthConfig",
    "SynthSequenceInfo",
    "beam_elevations",
    "generate_dataset",
    "generate_sequence",
    "read_boxes",
    "sequence_seed",
    "write_boxes",
]

log = logging.getLogger(__name__)

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
Bool = npt.NDArray[np.bool_]

#: Rectified projection matrices P0..P3 (3x4) of KITTI odometry sequence 00 (``calib.txt``).
KITTI_P_SEQ00: dict[str, F64] = {
    "P0": np.array(
        [[718.856, 0.0, 607.1928, 0.0], [0.0, 718.856, 185.2157, 0.0], [0.0, 0.0, 1.0, 0.0]]
    ),
    "P1": np.array(
        [[718.856, 0.0, 607.1928, -386.1448], [0.0, 718.856, 185.2157, 0.0], [0.0, 0.0, 1.0, 0.0]]
    ),
    "P2": np.array(
        [
            [718.856, 0.0, 607.1928, 45.38225],
            [0.0, 718.856, 185.2157, -0.1130887],
            [0.0, 0.0, 1.0, 0.003779761],
        ]
    ),
    "P3": np.array(
        [
            [718.856, 0.0, 607.1928, -337.2877],
            [0.0, 718.856, 185.2157, 2.369057],
            [0.0, 0.0, 1.0, 0.004915215],
        ]
    ),
}

_SEM_STATIC = {
    "car": SEMANTIC["car"],
    "pedestrian": SEMANTIC["person"],
    "cyclist": SEMANTIC["bicyclist"],
}
_SEM_MOVING = {
    "car": SEMANTIC["moving-car"],
    "pedestrian": SEMANTIC["moving-person"],
    "cyclist": SEMANTIC["moving-bicyclist"],
}

_V_MIN = 0.3  # m/s; slower agents stand still, so a moving object moves >= 3 cm per scan
_EPS_T = 1e-6  # m; hits closer than this along a ray are ignored (ray starts inside a surface)
_FOLIAGE_NOISE = 0.04  # m; extra range noise on tree crowns and bushes (leaves)
_RAMP = 5  # frames over which traffic slows down before (and speeds up after) a quiet stretch
#: Largest share of a sequence's frames its quiet stretches may cover together: longer stretches
#: are shortened (with the default 15-frame stretch, in sequences under 30 frames), so that
#: traffic moves in the rest (``SynthConfig.quiet_frames``).
MAX_QUIET_SHARE = 0.5
_EGO_KEEP_OUT = (10.0, 2.2)  # m; around the sensor: the ego car plus a following gap


# ----------------------------------------------------------------------------- config


@dataclass
class SynthConfig:
    """What the synthetic generator builds (plain types, so Hydra can instantiate it).

    Sensor:
        num_beams, num_azimuth: ray grid (rows x columns); 64 x 2000 gives about 122k points.
        beam_layout: ``"hdl64e"`` (two blocks, denser at the top, like the real sensor) or
            ``"uniform"``.
        fov_up_deg, fov_down_deg: elevation of the top and bottom beams, degrees.
        scan_rate_hz: scans per second (10 Hz: objects move ``speed * 0.1 s`` per scan).
        min_range, max_range: returns outside [min, max] metres are dropped.
        range_noise: gaussian sigma of the measured range, metres.
        dropout: probability that a return is lost (grows to twice that at max range).
        sensor_height: LiDAR origin above the road, metres (the road is at z = -height).

    Scene:
        num_sequences, num_frames: sequences written by ``generate_dataset`` and scans in each.
        ego_speed: mean cruise speed of the ego car, m/s (it slows down for the turn).
        num_parked_cars, num_moving_cars, num_pedestrians, num_cyclists: objects per 100 frames
            (10 s of driving); shorter sequences get the full count, longer ones proportionally
            more. Objects that cannot be placed without collisions are left out.
        walking_fraction, moving_cyclist_fraction: share of pedestrians / cyclists that move.
        stop_probability: chance that a moving agent pauses once during the sequence.
        quiet_stretches, quiet_length: windows of ``quiet_length`` frames in which nothing moves;
            together at most half of the sequence (``quiet_frames`` says how long each is).
        box_range: objects within this horizontal distance of the sensor (metres) are listed in
            the boxes files, seen or not.
        seed: base seed of ``generate_dataset``; sequence k uses a seed derived from (seed, k).
    """

    num_sequences: int = 2
    num_frames: int = 100
    num_beams: int = 64
    num_azimuth: int = 2000
    beam_layout: str = "hdl64e"
    fov_up_deg: float = 2.0
    fov_down_deg: float = -24.9
    scan_rate_hz: float = 10.0
    min_range: float = 2.5
    max_range: float = 90.0
    range_noise: float = 0.015
    dropout: float = 0.03
    sensor_height: float = 1.73
    ego_speed: float = 9.0
    num_parked_cars: int = 16
    num_moving_cars: int = 12
    num_pedestrians: int = 14
    num_cyclists: int = 5
    walking_fraction: float = 0.6
    moving_cyclist_fraction: float = 0.7
    stop_probability: float = 0.25
    quiet_stretches: int = 1
    quiet_length: int = 15
    box_range: float = 100.0
    seed: int = 0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ``ValueError`` naming the first field whose value is out of range."""
        ints = {
            "num_sequences": 1,
            "num_frames": 1,
            "num_beams": 2,
            "num_azimuth": 16,
            "num_parked_cars": 0,
            "num_moving_cars": 0,
            "num_pedestrians": 0,
            "num_cyclists": 0,
            "quiet_stretches": 0,
            "quiet_length": 0,
            "seed": 0,
        }
        for name, low in ints.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer):
                raise ValueError(f"SynthConfig.{name} must be an integer, got {value!r}")
            if value < low:
                raise ValueError(f"SynthConfig.{name} must be >= {low}, got {value}")
        floats = {
            "fov_up_deg": (-90.0, 90.0),
            "fov_down_deg": (-90.0, 90.0),
            "scan_rate_hz": (1e-3, 1e3),
            "min_range": (0.0, 1e4),
            "max_range": (1e-3, 1e4),
            "range_noise": (0.0, 1.0),
            "dropout": (0.0, 0.999),
            "sensor_height": (0.5, 10.0),
            "ego_speed": (0.0, 40.0),
            "walking_fraction": (0.0, 1.0),
            "moving_cyclist_fraction": (0.0, 1.0),
            "stop_probability": (0.0, 1.0),
            "box_range": (1.0, 1e4),
        }
        for name, (lo, hi) in floats.items():
            value = getattr(self, name)
            ok = isinstance(value, int | float | np.number) and not isinstance(value, bool)
            if not ok or not math.isfinite(float(value)) or not lo <= float(value) <= hi:
                raise ValueError(
                    f"SynthConfig.{name} must be a number in [{lo}, {hi}], got {value!r}"
                )
        if self.fov_down_deg >= self.fov_up_deg:
            raise ValueError(
                f"SynthConfig.fov_down_deg ({self.fov_down_deg}) must be below fov_up_deg "
                f"({self.fov_up_deg})"
            )
        if self.min_range >= self.max_range:
            raise ValueError(
                f"SynthConfig.min_range ({self.min_range}) must be below max_range "
                f"({self.max_range})"
            )
        if self.beam_layout not in ("hdl64e", "uniform"):
            raise ValueError(
                f"SynthConfig.beam_layout must be 'hdl64e' or 'uniform', got {self.beam_layout!r}"
            )

    def to_dict(self) -> dict[str, Any]:
        """The config as a plain dict (JSON/YAML-safe)."""
        return dataclasses.asdict(self)

    @property
    def quiet_frames(self) -> int:
        """Frames per quiet stretch actually generated: ``quiet_length``, shortened so that the
        stretches cover at most ``MAX_QUIET_SHARE`` of the ``num_frames`` and leave at least one
        frame-to-frame step with motion (0: no stretch; a 2-frame sequence has none)."""
        if self.quiet_stretches == 0:
            return 0
        cap = min(int(self.num_frames * MAX_QUIET_SHARE), self.num_frames - 2)
        return min(self.quiet_length, max(cap, 0) // self.quiet_stretches)


@dataclass
class SynthSequenceInfo:
    """What ``generate_sequence`` wrote.

    Attributes:
        path: the sequence folder.
        seed: the seed it was generated from.
        poses: ``(F, 4, 4) float64`` LiDAR poses ``T_velo_i`` (scan i -> frame of scan 0), metres.
        num_points: ``(F,)`` points per scan; ``num_moving_points``: ``(F,)`` of them moving.
        quiet_windows: inclusive frame ranges ``(first, last)`` in which nothing moves.
        num_objects: things (instances) in the sequence.
        seconds: wall time spent generating and writing it.
    """

    path: Path
    seed: int
    poses: F64
    num_points: I64
    num_moving_points: I64
    quiet_windows: list[tuple[int, int]]
    num_objects: int
    seconds: float

    @property
    def num_frames(self) -> int:
        return len(self.poses)


# ----------------------------------------------------------------------------- sensor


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


# ----------------------------------------------------------------------------- primitives

_BOX, _CYL, _ELL = 0, 1, 2
_KINDS = (_BOX, _CYL, _ELL)


@dataclass
class _Prims:
    """Primitives of one shape kind.

    ``center (P, 3)`` geometric centre; ``half (P, 3)``: box half extents along its local x, y,
    z, cylinder ``(r, r, half height)``, ellipsoid semi-axes; ``yaw (P,)`` about z (radians);
    ``sem (P,)`` raw semantic id (static primitives); ``agent (P,)`` owning agent or -1;
    ``rho (P,)`` albedo in [0, 1].
    """

    center: F64
    half: F64
    yaw: F64
    sem: I64
    agent: I64
    rho: F64

    def __len__(self) -> int:
        return len(self.yaw)

    def take(self, idx: I64 | Bool) -> _Prims:
        return _Prims(*(getattr(self, f.name)[idx] for f in dataclasses.fields(self)))

    @staticmethod
    def empty() -> _Prims:
        z3, z1 = np.zeros((0, 3)), np.zeros(0)
        zi = np.zeros(0, dtype=np.int64)
        return _Prims(z3, z3.copy(), z1, zi, zi.copy(), z1.copy())

    @staticmethod
    def concat(parts: list[_Prims]) -> _Prims:
        if not parts:
            return _Prims.empty()
        return _Prims(
            *(
                np.concatenate([getattr(p, f.name) for p in parts])
                for f in dataclasses.fields(_Prims)
            )
        )


class _PrimBuilder:
    """Collects primitives one by one and stacks them into ``_Prims`` per kind."""

    def __init__(self) -> None:
        self.rows: dict[int, list[tuple[float, ...]]] = {k: [] for k in _KINDS}

    def add(
        self,
        kind: int,
        center: tuple[float, float, float],
        half: tuple[float, float, float],
        yaw: float,
        sem: int,
        rho: float,
        agent: int = -1,
    ) -> None:
        self.rows[kind].append((*center, *half, yaw, sem, agent, rho))

    def box(
        self,
        center: tuple[float, float, float],
        size: tuple[float, float, float],
        yaw: float,
        sem: int,
        rho: float,
        agent: int = -1,
    ) -> None:
        """Box from its centre and full size (l along its yaw, w, h)."""
        half = (size[0] / 2, size[1] / 2, size[2] / 2)
        self.add(_BOX, center, half, yaw, sem, rho, agent)

    def cylinder(
        self,
        x: float,
        y: float,
        z0: float,
        z1: float,
        radius: float,
        sem: int,
        rho: float,
        agent: int = -1,
    ) -> None:
        """Vertical cylinder of ``radius`` from height ``z0`` to ``z1``."""
        self.add(_CYL, (x, y, (z0 + z1) / 2), (radius, radius, (z1 - z0) / 2), 0.0, sem, rho, agent)

    def ellipsoid(
        self,
        center: tuple[float, float, float],
        semi: tuple[float, float, float],
        yaw: float,
        sem: int,
        rho: float,
        agent: int = -1,
    ) -> None:
        self.add(_ELL, center, semi, yaw, sem, rho, agent)

    def build(self) -> dict[int, _Prims]:
        out: dict[int, _Prims] = {}
        for kind, rows in self.rows.items():
            if not rows:
                out[kind] = _Prims.empty()
                continue
            a = np.asarray(rows, dtype=np.float64)
            out[kind] = _Prims(
                center=a[:, 0:3].copy(),
                half=a[:, 3:6].copy(),
                yaw=a[:, 6].copy(),
                sem=a[:, 7].astype(np.int64),
                agent=a[:, 8].astype(np.int64),
                rho=a[:, 9].copy(),
            )
        return out


def _to_sensor(prims: _Prims, ego: tuple[float, float, float, float]) -> _Prims:
    """World-frame primitives -> LiDAR frame of an ego pose ``(x, y, z, yaw)`` (no pitch/roll)."""
    ex, ey, ez, eyaw = ego
    c, s = math.cos(eyaw), math.sin(eyaw)
    dx = prims.center[:, 0] - ex
    dy = prims.center[:, 1] - ey
    center = np.stack([c * dx + s * dy, -s * dx + c * dy, prims.center[:, 2] - ez], axis=1)
    return dataclasses.replace(prims, center=center, yaw=prims.yaw - eyaw)


# ----------------------------------------------------------------------------- ray casting


def _wrap(angle: F64) -> F64:
    """Angles wrapped to [-pi, pi)."""
    return (angle + np.pi) % (2.0 * np.pi) - np.pi


def _bounds(prims: _Prims, kind: int) -> tuple[F64, F64, Bool, F64, F64, F64, F64]:
    """Angular extent of each primitive seen from the sensor (LiDAR frame).

    Returns ``az_lo, az_hi`` (radians, ``az_lo <= az_hi``, may leave [-pi, pi)), ``full`` (the
    sensor's vertical line passes through the footprint: all azimuths), ``dmin, dmax`` (horizontal
    distance range of the footprint, metres) and ``z_lo, z_hi`` (height range, metres).
    """
    cx, cy = prims.center[:, 0], prims.center[:, 1]
    hx, hy = prims.half[:, 0], prims.half[:, 1]
    az_c = np.arctan2(cy, cx)
    if kind == _BOX:
        c, s = np.cos(prims.yaw), np.sin(prims.yaw)
        sx = np.array([1.0, 1.0, -1.0, -1.0])
        sy = np.array([1.0, -1.0, 1.0, -1.0])
        px = cx[:, None] + c[:, None] * hx[:, None] * sx - s[:, None] * hy[:, None] * sy
        py = cy[:, None] + s[:, None] * hx[:, None] * sx + c[:, None] * hy[:, None] * sy
        delta = _wrap(np.arctan2(py, px) - az_c[:, None])
        az_lo, az_hi = az_c + delta.min(axis=1), az_c + delta.max(axis=1)
        # the sensor in the box frame; its distance to the footprint rectangle
        qx, qy = -(c * cx + s * cy), s * cx - c * cy
        ex = np.maximum(np.abs(qx) - hx, 0.0)
        ey = np.maximum(np.abs(qy) - hy, 0.0)
        dmin = np.hypot(ex, ey)
        dmax = np.hypot(px, py).max(axis=1)
        full = (ex == 0.0) & (ey == 0.0)
    else:
        radius = np.maximum(hx, hy)
        dist = np.hypot(cx, cy)
        full = dist <= radius * 1.0001
        half_width = np.arcsin(np.clip(radius / np.maximum(dist, 1e-9), 0.0, 1.0))
        az_lo, az_hi = az_c - half_width, az_c + half_width
        dmin, dmax = np.maximum(dist - radius, 0.0), dist + radius
    z_lo = prims.center[:, 2] - prims.half[:, 2]
    z_hi = prims.center[:, 2] + prims.half[:, 2]
    return az_lo, az_hi, full, dmin, dmax, z_lo, z_hi


def _ray_pairs(grid: _RayGrid, prims: _Prims, kind: int, max_range: float) -> tuple[I64, I64]:
    """``(prim, ray)`` index pairs of the rays inside each primitive's angular window.

    Rows are the beams whose elevation lies between the lowest and highest elevation the
    primitive can subtend; columns the contiguous (wrapping) azimuth interval, one column of
    margin on each side.
    """
    az_lo, az_hi, full, dmin, dmax, z_lo, z_hi = _bounds(prims, kind)
    el_hi = np.arctan2(z_hi, np.where(z_hi > 0, dmin, dmax))
    el_lo = np.arctan2(z_lo, np.where(z_lo > 0, dmax, dmin))
    i_lo = np.searchsorted(grid.elevation_ascending, el_lo, side="left")
    i_hi = np.searchsorted(grid.elevation_ascending, el_hi, side="right") - 1
    n_rows = np.maximum(i_hi - i_lo + 1, 0)
    row0 = grid.num_beams - 1 - i_hi
    n_az = grid.num_azimuth
    f_lo = (np.pi - az_hi) / grid.az_step - 0.5
    f_hi = (np.pi - az_lo) / grid.az_step - 0.5
    col0 = np.floor(f_lo).astype(np.int64)
    n_cols = np.minimum(np.floor(f_hi).astype(np.int64) - col0 + 2, n_az)
    col0 = np.where(full, 0, col0 % n_az)
    n_cols = np.where(full, n_az, n_cols)
    n_rows = np.where(dmin > max_range, 0, n_rows)
    counts = n_rows * n_cols
    total = int(counts.sum())
    if total == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    prim = np.repeat(np.arange(len(prims)), counts)
    start = np.cumsum(counts) - counts
    local = np.arange(total, dtype=np.int64) - np.repeat(start, counts)
    row_off, col_off = np.divmod(local, n_cols[prim])
    col = col0[prim] + col_off
    col -= (col >= n_az) * n_az
    ray = (row0[prim] + row_off) * n_az + col
    return prim, ray


def _hit_boxes(grid: _RayGrid, prims: _Prims, prim: I64, ray: I64) -> tuple[I64, F64, F64]:
    """Slab test of yaw-oriented boxes in each box's frame.

    Returns the pair indices that hit, the range ``t`` (metres) and ``|cos|`` of the incidence
    angle at the hit face.
    """
    c, s = np.cos(prims.yaw), np.sin(prims.yaw)
    cx, cy, cz = prims.center.T
    origin = np.stack([-(c * cx + s * cy), s * cx - c * cy, -cz], axis=1)  # sensor, box frame
    lo, hi = -prims.half - origin, prims.half - origin
    dx, dy, dz = grid.dx[ray], grid.dy[ray], grid.dz[ray]
    cp, sp = c[prim], s[prim]
    local = (cp * dx + sp * dy, cp * dy - sp * dx, dz)
    t_in: list[F64] = []
    t_near = np.full(len(ray), -np.inf)
    t_far = np.full(len(ray), np.inf)
    for axis, d in enumerate(local):
        inv = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)
        t1 = lo[prim, axis] * inv
        t2 = hi[prim, axis] * inv
        entry = np.minimum(t1, t2)
        np.maximum(t_near, entry, out=t_near)
        np.minimum(t_far, np.maximum(t1, t2), out=t_far)
        t_in.append(entry)
    sel = np.flatnonzero((t_near <= t_far) & (t_near > _EPS_T))
    t = t_near[sel]
    face = np.argmax(np.stack([e[sel] for e in t_in]), axis=0)
    d_face = np.choose(face, [d[sel] for d in local])
    return sel, t, np.abs(d_face)


def _hit_cylinders(grid: _RayGrid, prims: _Prims, prim: I64, ray: I64) -> tuple[I64, F64, F64]:
    """Vertical capped cylinders: side by the horizontal quadratic, top cap by its plane."""
    cx, cy = prims.center[:, 0], prims.center[:, 1]
    r = prims.half[:, 0]
    z0 = prims.center[:, 2] - prims.half[:, 2]
    z1 = prims.center[:, 2] + prims.half[:, 2]
    cc = cx * cx + cy * cy - r * r
    dx, dy, dz, a = grid.dx[ray], grid.dy[ray], grid.dz[ray], grid.horizontal2[ray]
    pcx, pcy = cx[prim], cy[prim]
    b = dx * pcx + dy * pcy
    disc = b * b - a * cc[prim]
    t_side = (b - np.sqrt(np.maximum(disc, 0.0))) / np.maximum(a, 1e-12)
    z_side = t_side * dz
    side = (disc >= 0) & (t_side > _EPS_T) & (z_side >= z0[prim]) & (z_side <= z1[prim])
    top = z1[prim]
    t_cap = top / np.where(dz < 0, dz, -1.0)
    ux, uy = t_cap * dx - pcx, t_cap * dy - pcy
    cap = (dz < 0) & (top < 0) & (ux * ux + uy * uy <= r[prim] ** 2) & (t_cap > _EPS_T)
    use_cap = cap & (~side | (t_cap < t_side))
    sel = np.flatnonzero(side | cap)
    capped = use_cap[sel]
    t = np.where(capped, t_cap[sel], t_side[sel])
    # side normal is horizontal, radial: |n . d| = |(p - c)_h . d_h| / r
    radial = ((t * dx[sel] - pcx[sel]) * dx[sel] + (t * dy[sel] - pcy[sel]) * dy[sel]) / r[
        prim[sel]
    ]
    cos = np.where(capped, np.abs(dz[sel]), np.abs(radial))
    return sel, t, cos


def _hit_ellipsoids(grid: _RayGrid, prims: _Prims, prim: I64, ray: I64) -> tuple[I64, F64, F64]:
    """Yaw-oriented ellipsoids, intersected as unit spheres in their scaled frame."""
    c, s = np.cos(prims.yaw), np.sin(prims.yaw)
    cx, cy, cz = prims.center.T
    semi = prims.half
    origin = np.stack([-(c * cx + s * cy), s * cx - c * cy, -cz], axis=1) / semi
    oo = (origin * origin).sum(axis=1) - 1.0
    dx, dy, dz = grid.dx[ray], grid.dy[ray], grid.dz[ray]
    cp, sp = c[prim], s[prim]
    lx, ly = cp * dx + sp * dy, cp * dy - sp * dx
    sa, sb, sc = semi[prim, 0], semi[prim, 1], semi[prim, 2]
    ux, uy, uz = lx / sa, ly / sb, dz / sc
    ox, oy, oz = origin[prim, 0], origin[prim, 1], origin[prim, 2]
    qa = ux * ux + uy * uy + uz * uz
    qb = ox * ux + oy * uy + oz * uz
    disc = qb * qb - qa * oo[prim]
    t = (-qb - np.sqrt(np.maximum(disc, 0.0))) / qa
    sel = np.flatnonzero((disc >= 0) & (t > _EPS_T))
    t = t[sel]
    # normal in the local frame ~ p_unit / semi
    nx = (ox[sel] + t * ux[sel]) / sa[sel]
    ny = (oy[sel] + t * uy[sel]) / sb[sel]
    nz = (oz[sel] + t * uz[sel]) / sc[sel]
    cos = np.abs(nx * lx[sel] + ny * ly[sel] + nz * dz[sel]) / np.sqrt(nx * nx + ny * ny + nz * nz)
    return sel, t, cos


_HITTERS: dict[int, Callable[[_RayGrid, _Prims, I64, I64], tuple[I64, F64, F64]]] = {
    _BOX: _hit_boxes,
    _CYL: _hit_cylinders,
    _ELL: _hit_ellipsoids,
}


@dataclass
class _Hits:
    """Nearest hit per ray: ``depth (R,)`` metres (inf: none), ``owner (R,)`` (-1: none),
    ``cos (R,)`` incidence cosine."""

    depth: F64
    owner: I64
    cos: F64


def _cast(
    grid: _RayGrid, prims: dict[int, _Prims], hits: _Hits, first_owner: int, max_range: float
) -> dict[int, int]:
    """Intersect LiDAR-frame primitives with the ray grid and keep the nearest hit per ray.

    ``hits`` (already holding e.g. the ground) is updated in place. Primitive ``j`` of kind ``k``
    gets owner id ``offsets[k] + j`` with offsets counted from ``first_owner``; returns offsets.
    """
    offsets: dict[int, int] = {}
    found: list[tuple[I64, F64, I64, F64]] = []
    next_owner = first_owner
    for kind in _KINDS:
        p = prims[kind]
        offsets[kind] = next_owner
        next_owner += len(p)
        if len(p) == 0:
            continue
        prim, ray = _ray_pairs(grid, p, kind, max_range)
        sel, t, cos = _HITTERS[kind](grid, p, prim, ray)
        ray_hit = ray[sel]
        np.minimum.at(hits.depth, ray_hit, t)
        found.append((ray_hit, t, prim[sel] + offsets[kind], cos))
    for ray_hit, t, owner, cos in found:
        win = t == hits.depth[ray_hit]
        hits.owner[ray_hit[win]] = owner[win]
        hits.cos[ray_hit[win]] = cos[win]
    return offsets


# ----------------------------------------------------------------------------- street layout


@dataclass
class _Street:
    """One straight street. ``axis`` 0 runs along world x (centre line y = center), 1 along world
    y (centre line x = center). Along-coordinate ``a`` and lateral ``u`` (positive to the left of
    the +a direction), metres."""

    axis: int
    center: float
    lane_w: float
    bike_w: float
    park_w: float
    walk_w: float
    lo: float = -100.0
    hi: float = 100.0
    junction: float = 0.0  # along-coordinate of the crossing street's centre line
    junction_half: float = 10.0  # half width of the crossing street incl. sidewalks

    @property
    def half_width(self) -> float:
        return self.lane_w + self.bike_w + self.park_w

    def world(self, a: Any, u: Any) -> tuple[Any, Any]:
        """World ``(x, y)`` of along/lateral coordinates (scalars or arrays)."""
        if self.axis == 0:
            return a, self.center + u
        return self.center - u, a

    def heading(self, direction: int) -> float:
        """World yaw of travel along ``+a`` (direction 1) or ``-a`` (-1)."""
        base = 0.0 if self.axis == 0 else math.pi / 2
        return base if direction > 0 else base + math.pi

    def along(self, x: Any, y: Any) -> Any:
        return x if self.axis == 0 else y

    def lateral(self, x: Any, y: Any) -> Any:
        return y - self.center if self.axis == 0 else self.center - x


_ROAD, _SIDEWALK, _TERRAIN = 0, 1, 2
_GROUND_SEM = np.array([SEMANTIC["road"], SEMANTIC["sidewalk"], SEMANTIC["terrain"]])
_GROUND_RHO = np.array([0.22, 0.30, 0.38])
_MARKING_RHO = 0.68


@dataclass
class _Layout:
    """The two streets and the kerb height (metres, world frame)."""

    main: _Street
    cross: _Street
    kerb: float

    def ground_class(self, x: F64, y: F64) -> npt.NDArray[np.int8]:
        """``_ROAD``, ``_SIDEWALK`` or ``_TERRAIN`` at world points ``(N,)``."""
        ay = np.abs(y - self.main.center)
        ax = np.abs(x - self.cross.center)
        road = (ay <= self.main.half_width) | (ax <= self.cross.half_width)
        walk = (ay <= self.main.half_width + self.main.walk_w) | (
            ax <= self.cross.half_width + self.cross.walk_w
        )
        out = np.full(x.shape, _TERRAIN, dtype=np.int8)
        out[walk] = _SIDEWALK
        out[road] = _ROAD
        return out

    def ground_height(self, x: F64, y: F64) -> F64:
        return np.where(self.ground_class(x, y) == _ROAD, 0.0, self.kerb)

    def lane_marking(self, x: F64, y: F64) -> Bool:
        """Dashed centre lines and solid lane edges of both streets, outside the junction."""
        marks = np.zeros(x.shape, dtype=bool)
        for st, other in ((self.main, self.cross), (self.cross, self.main)):
            a, u = st.along(x, y), np.abs(st.lateral(x, y))
            inside = np.abs(a - st.junction) > other.half_width
            centre = (u < 0.07) & (np.mod(a, 6.0) < 3.0)
            edge = np.abs(u - st.lane_w) < 0.06
            marks |= inside & (centre | edge)
        return marks


def _sample_street(rng: np.random.Generator, axis: int, center: float) -> _Street:
    return _Street(
        axis=axis,
        center=center,
        lane_w=float(rng.uniform(3.0, 3.5)),
        bike_w=float(rng.uniform(1.2, 1.6)),
        park_w=float(rng.uniform(2.0, 2.4)),
        walk_w=float(rng.uniform(3.0, 4.5)),
    )


# ----------------------------------------------------------------------------- ego path


@dataclass
class _EgoPath:
    """Ego LiDAR pose per frame in the world: ``x, y, yaw (F,)``; ``street (F,)`` 0 main / 1
    cross; ``direction (F,)`` +-1 along that street."""

    x: F64
    y: F64
    yaw: F64
    street: I64
    direction: I64

    def pose(self, i: int, height: float) -> tuple[float, float, float, float]:
        return float(self.x[i]), float(self.y[i]), height, float(self.yaw[i])

    def matrix(self, i: int, height: float) -> F64:
        """``(4, 4)`` LiDAR -> world transform of frame ``i``."""
        c, s = math.cos(self.yaw[i]), math.sin(self.yaw[i])
        m = np.eye(4)
        m[:2, :2] = [[c, -s], [s, c]]
        m[:3, 3] = (self.x[i], self.y[i], height)
        return m


def _ego_path(
    rng: np.random.Generator, cfg: SynthConfig, main: _Street, cross: _Street
) -> tuple[_EgoPath, float]:
    """Drive the right lane of ``main`` along +x, turn at the junction, continue on ``cross``.

    Returns the path and the junction position (world x of the cross street's centre line).
    """
    n, dt = cfg.num_frames, 1.0 / cfg.scan_rate_hz
    left = bool(rng.random() < 0.5)
    radius = float(rng.uniform(10.0, 14.0) if left else rng.uniform(6.0, 8.0))
    v1 = cfg.ego_speed * float(rng.uniform(0.8, 1.2))
    v2 = cfg.ego_speed * float(rng.uniform(0.8, 1.2))
    v_turn = min(float(rng.uniform(3.5, 5.5)), v1)
    s_turn = n * dt * cfg.ego_speed * float(rng.uniform(0.3, 0.5))
    arc = radius * math.pi / 2
    a_plan, a_brake, a_acc = 1.8, 3.0, 1.5
    wobble = float(rng.uniform(0, 2 * math.pi))
    s = np.zeros(n)
    pos, v = 0.0, min(v1, math.sqrt(v_turn**2 + 2 * a_plan * s_turn))
    for i in range(n):
        s[i] = pos
        if pos < s_turn:
            cruise = v1 * (1.0 + 0.08 * math.sin(2 * math.pi * i * dt / 7.0 + wobble))
            target = min(cruise, math.sqrt(v_turn**2 + 2 * a_plan * (s_turn - pos)))
        elif pos < s_turn + arc:
            target = v_turn
        else:
            target = v2
        v = min(max(target, v - a_brake * dt), v + a_acc * dt)
        pos += v * dt
    y0 = main.center - main.lane_w / 2
    sign = 1.0 if left else -1.0
    theta = np.clip((s - s_turn) / radius, 0.0, math.pi / 2)
    after = np.maximum(s - s_turn - arc, 0.0)
    x = np.minimum(s, s_turn) + radius * np.sin(theta)
    y = y0 + sign * (radius * (1.0 - np.cos(theta)) + after)
    yaw = sign * theta
    junction = s_turn + radius - sign * cross.lane_w / 2
    on_cross = s >= s_turn + arc / 2
    path = _EgoPath(
        x=x,
        y=y,
        yaw=yaw,
        street=on_cross.astype(np.int64),
        direction=np.where(on_cross, int(sign), 1).astype(np.int64),
    )
    return path, junction


# ----------------------------------------------------------------------------- static scene


def _build_static(rng: np.random.Generator, lay: _Layout, out: _PrimBuilder) -> F64:
    """Buildings, vegetation, fences, lamps and signs along both streets (world frame).

    Returns ``(K, 4)`` footprints ``xmin, xmax, ymin, ymax`` of poles and trunks on the sidewalks,
    which walking agents must avoid.
    """
    obstacles: list[tuple[float, float, float, float]] = []
    for st, other in ((lay.main, lay.cross), (lay.cross, lay.main)):
        for side in (1, -1):
            _frontage(rng, lay, st, other, side, out)
            obstacles += _furniture(rng, lay, st, other, side, out)
    return np.asarray(obstacles, dtype=np.float64).reshape(-1, 4)


def _frontage(
    rng: np.random.Generator,
    lay: _Layout,
    st: _Street,
    other: _Street,
    side: int,
    out: _PrimBuilder,
) -> None:
    """Buildings with gaps along one side of a street; bushes, trees and fences in the gaps."""
    front = st.half_width + st.walk_w
    # keep the junction corners free; cross-street blocks start behind the main-street ones
    keep = other.half_width + other.walk_w + (0.5 if st.axis == 0 else 19.0)
    base = lay.kerb
    heading = st.heading(1)
    for seg_lo, seg_hi in ((st.lo, st.junction - keep), (st.junction + keep, st.hi)):
        a = seg_lo
        while a < seg_hi - 4.0:
            if rng.random() < 0.3:
                gap = float(rng.uniform(4.0, 14.0))
                _gap_vegetation(rng, lay, st, side, a, min(a + gap, seg_hi), out)
                a += gap
                continue
            length = min(float(rng.uniform(8.0, 28.0)), seg_hi - a)
            depth, height = float(rng.uniform(8.0, 16.0)), float(rng.uniform(4.5, 22.0))
            setback = float(rng.uniform(0.0, 2.5))
            u = side * (front + setback + depth / 2)
            x, y = st.world(a + length / 2, u)
            rho = float(rng.uniform(0.15, 0.55))
            out.box(
                (x, y, base + height / 2),
                (length, depth, height),
                heading,
                SEMANTIC["building"],
                rho,
            )
            if setback > 1.3 and rng.random() < 0.5:
                _bush_row(rng, lay, st, side, a, a + length, front + setback / 2, setback / 2, out)
            a += length + float(rng.uniform(0.2, 1.5))


def _gap_vegetation(
    rng: np.random.Generator,
    lay: _Layout,
    st: _Street,
    side: int,
    a0: float,
    a1: float,
    out: _PrimBuilder,
) -> None:
    front = st.half_width + st.walk_w
    if rng.random() < 0.4:  # a fence along the back of the sidewalk
        x, y = st.world((a0 + a1) / 2, side * (front + 0.3))
        h = float(rng.uniform(0.9, 1.8))
        out.box(
            (x, y, lay.kerb + h / 2), (a1 - a0, 0.08, h), st.heading(1), SEMANTIC["fence"], 0.35
        )
    for _ in range(int(rng.integers(0, 3))):
        a = float(rng.uniform(a0, a1))
        _tree(rng, lay, *st.world(a, side * (front + rng.uniform(2.0, 7.0))), out)
    _bush_row(rng, lay, st, side, a0, a1, front + 1.2, 1.0, out)


def _bush_row(
    rng: np.random.Generator,
    lay: _Layout,
    st: _Street,
    side: int,
    a0: float,
    a1: float,
    u_mid: float,
    u_half: float,
    out: _PrimBuilder,
) -> None:
    a = a0 + float(rng.uniform(0.5, 2.0))
    while a < a1 - 0.8:
        semi_a = float(rng.uniform(0.5, 1.4))
        semi_u = float(rng.uniform(0.35, max(0.4, u_half - 0.05)))
        semi_z = float(rng.uniform(0.35, 0.9))
        x, y = st.world(a + semi_a, side * u_mid)
        center = (x, y, lay.kerb + semi_z * 0.8)
        out.ellipsoid(center, (semi_a, semi_u, semi_z), st.heading(1), SEMANTIC["vegetation"], 0.42)
        a += 2 * semi_a + float(rng.uniform(0.0, 3.0))


def _tree(rng: np.random.Generator, lay: _Layout, x: float, y: float, out: _PrimBuilder) -> None:
    """Trunk cylinder plus ellipsoid crown; the crown starts >= 2 m above the ground."""
    r = float(rng.uniform(0.12, 0.25))
    crown_r, crown_h = float(rng.uniform(1.2, 2.8)), float(rng.uniform(1.3, 2.8))
    trunk_h = float(rng.uniform(2.0, 3.0)) + 0.4 * crown_h
    crown_z = lay.kerb + trunk_h + 0.6 * crown_h
    out.cylinder(x, y, lay.kerb, crown_z, r, SEMANTIC["trunk"], 0.32)
    semi = (crown_r, crown_r * float(rng.uniform(0.8, 1.0)), crown_h)
    out.ellipsoid(
        (x, y, crown_z), semi, float(rng.uniform(0, math.pi)), SEMANTIC["vegetation"], 0.45
    )


def _furniture(
    rng: np.random.Generator,
    lay: _Layout,
    st: _Street,
    other: _Street,
    side: int,
    out: _PrimBuilder,
) -> list[tuple[float, float, float, float]]:
    """Trees, street lamps and traffic signs in a band 0.45-0.8 m behind the kerb."""
    obstacles = []
    keep = other.half_width + other.walk_w + 1.5
    a = st.lo + float(rng.uniform(0.0, 8.0))
    while a < st.hi:
        a_here, a = a, a + float(rng.uniform(7.0, 16.0))
        if abs(a_here - st.junction) < keep:
            continue
        x, y = st.world(a_here, side * (st.half_width + rng.uniform(0.45, 0.8)))
        kind = rng.random()
        if kind < 0.45:
            _tree(rng, lay, x, y, out)
            r = 0.3
        elif kind < 0.65:
            _lamp(rng, lay, st, side, x, y, out)
            r = 0.15
        elif kind < 0.8:
            _sign(rng, lay, st, side, x, y, out)
            r = 0.4
        else:
            continue
        obstacles.append((x - r, x + r, y - r, y + r))
    return obstacles


def _lamp(
    rng: np.random.Generator,
    lay: _Layout,
    st: _Street,
    side: int,
    x: float,
    y: float,
    out: _PrimBuilder,
) -> None:
    h = float(rng.uniform(5.0, 8.0))
    out.cylinder(
        x, y, lay.kerb, lay.kerb + h, float(rng.uniform(0.07, 0.12)), SEMANTIC["pole"], 0.4
    )
    # arm reaching over the parking lane
    ax, ay = st.world(st.along(x, y), st.lateral(x, y) - side * 0.7)
    out.box((ax, ay, lay.kerb + h - 0.1), (0.25, 1.4, 0.15), st.heading(1), SEMANTIC["pole"], 0.4)


def _sign(
    rng: np.random.Generator,
    lay: _Layout,
    st: _Street,
    side: int,
    x: float,
    y: float,
    out: _PrimBuilder,
) -> None:
    h = float(rng.uniform(2.0, 2.6))
    out.cylinder(
        x, y, lay.kerb, lay.kerb + h, float(rng.uniform(0.035, 0.05)), SEMANTIC["pole"], 0.4
    )
    size = float(rng.uniform(0.6, 0.75))
    # plate faces the traffic of its side (normal along the street), retro-reflective
    out.box(
        (x, y, lay.kerb + h + size / 2),
        (0.04, size, size),
        st.heading(1),
        SEMANTIC["traffic-sign"],
        0.9,
    )


# ----------------------------------------------------------------------------- agents


@dataclass
class _Agent:
    """A thing with a trajectory over frames ``first .. first + len(xy) - 1`` (world frame):
    ``xy (n, 2)``, ground height ``z (n,)``, ``moving (n,)``; yaw and size fixed."""

    cls: str
    size: tuple[float, float, float]
    yaw: float
    first: int
    xy: F64
    z: F64
    moving: Bool
    aabb: F64  # (n, 4) xmin, xmax, ymin, ymax
    rho: float

    @property
    def last(self) -> int:
        return self.first + len(self.xy) - 1


def _aabb(xy: F64, length: float, width: float, yaw: Any) -> F64:
    """``(n, 4)`` axis-aligned footprints of boxes ``length x width`` at ``xy (n, 2)``."""
    c, s = np.abs(np.cos(yaw)), np.abs(np.sin(yaw))
    hx = c * length / 2 + s * width / 2
    hy = s * length / 2 + c * width / 2
    return np.stack([xy[:, 0] - hx, xy[:, 0] + hx, xy[:, 1] - hy, xy[:, 1] + hy], axis=1)


def _overlap(a: F64, b: F64, margin: float) -> Bool:
    """Row-wise overlap of AABBs ``(n, 4)`` grown by ``margin`` metres."""
    return (
        (a[..., 0] < b[..., 1] + margin)
        & (b[..., 0] < a[..., 1] + margin)
        & (a[..., 2] < b[..., 3] + margin)
        & (b[..., 2] < a[..., 3] + margin)
    )


def _slow_windows(num: int, windows: list[tuple[int, int]]) -> F64:
    """Speed factor per frame ``(num + 1,)``: 0 inside windows, linear ramps of ``_RAMP`` frames.

    Entry ``i`` scales the displacement from frame ``i - 1`` to frame ``i``.
    """
    factor = np.ones(num + 1)
    idx = np.arange(num + 1)
    for a, b in windows:
        before = np.clip((a - idx) / (_RAMP + 1), 0.0, 1.0)
        after = np.clip((idx - b) / (_RAMP + 1), 0.0, 1.0)
        factor = np.minimum(factor, np.maximum(before, after))
    return factor


def _quiet_windows(rng: np.random.Generator, cfg: SynthConfig) -> list[tuple[int, int]]:
    """``quiet_stretches`` non-overlapping windows of ``cfg.quiet_frames`` frames in 1..F-1."""
    n, k, length = cfg.num_frames, cfg.quiet_stretches, cfg.quiet_frames
    if n < 2 or k == 0 or length == 0:
        return []
    if length < cfg.quiet_length:
        log.info(
            "SynthConfig: quiet stretches shortened from %d to %d frames (%d of %d at most "
            "quiet; MAX_QUIET_SHARE)",
            cfg.quiet_length,
            length,
            k * length,
            n,
        )
    bounds = np.linspace(1, n, k + 1)
    out = []
    for j in range(k):
        lo, hi = int(bounds[j]), int(bounds[j + 1]) - 1
        if hi < lo:
            continue
        span = min(length, hi - lo + 1)
        start = int(rng.integers(lo, hi - span + 2))
        out.append((start, start + span - 1))
    return out


def _line_positions(
    start: float,
    direction: int,
    speed: float,
    factor: F64,
    meet: int,
    dt: float,
    clamp: tuple[float, float],
) -> F64:
    """1-D positions ``(F + 1,)`` of an agent at ``start`` at frame ``meet``, moving at
    ``speed * factor`` (m/s), clamped to ``clamp``; speeds below ``_V_MIN`` are standstill."""
    v = speed * factor
    step = np.where(v >= _V_MIN, direction * v * dt, 0.0)
    step[0] = 0.0
    travelled = np.cumsum(step)
    return np.clip(start + travelled - travelled[meet], clamp[0], clamp[1])


class _AgentSampler:
    """Places agents near the ego's route by rejection sampling against collisions."""

    def __init__(
        self,
        rng: np.random.Generator,
        cfg: SynthConfig,
        lay: _Layout,
        ego: _EgoPath,
        obstacles: F64,
        quiet: list[tuple[int, int]],
    ) -> None:
        self.rng, self.cfg, self.lay, self.ego = rng, cfg, lay, ego
        self.obstacles = obstacles
        self.n = cfg.num_frames
        self.dt = 1.0 / cfg.scan_rate_hz
        self.quiet_factor = _slow_windows(self.n, quiet)
        self.exist_range = cfg.box_range + 10.0
        ego_xy = np.stack([ego.x, ego.y], axis=1)
        self.ego_xy = ego_xy
        self.ego_aabb = _aabb(ego_xy, _EGO_KEEP_OUT[0], _EGO_KEEP_OUT[1], ego.yaw)
        self.agents: list[_Agent] = []

    # -- helpers

    def _street(self, k: int) -> _Street:
        return self.lay.main if k == 0 else self.lay.cross

    def _spot(self, p_other: float, ahead: tuple[float, float]) -> tuple[int, _Street, float]:
        """A random frame ``m`` and a place near the ego at that frame: ``(m, street, a)``.

        With probability ``1 - p_other`` on the ego's street, ``ahead`` (min, max) metres in front
        of the ego along its direction; otherwise on the crossing street within 30 m of the point
        where the ego's street meets it (crossing traffic).
        """
        rng = self.rng
        m = int(rng.integers(0, self.n))
        k = int(self.ego.street[m])
        ex, ey = self.ego.x[m], self.ego.y[m]
        if rng.random() < p_other:
            st = self._street(1 - k)
            return m, st, float(st.along(ex, ey)) + float(rng.uniform(-30.0, 30.0))
        st = self._street(k)
        offset = int(self.ego.direction[m]) * float(rng.uniform(*ahead))
        return m, st, float(st.along(ex, ey)) + offset

    def _factor(self, moving: bool) -> F64:
        factor = self.quiet_factor.copy()
        if moving and self.rng.random() < self.cfg.stop_probability:
            start = int(self.rng.integers(1, max(2, self.n)))
            factor = np.minimum(
                factor, _slow_windows(self.n, [(start, start + int(self.rng.integers(5, 26)))])
            )
        return factor

    def try_add(
        self,
        cls: str,
        size: tuple[float, float, float],
        yaw: float,
        xy_all: F64,
        rho: float,
        avoid_obstacles: bool,
    ) -> bool:
        """Accept the agent at world positions ``xy_all (F + 1, 2)`` unless it collides."""
        n = self.n
        moving_all = np.zeros(n + 1, dtype=bool)
        moving_all[1:] = np.any(xy_all[1:] != xy_all[:-1], axis=1)
        moving_all[0] = moving_all[1]
        xy = xy_all[:n]
        near = np.flatnonzero(np.hypot(*(xy - self.ego_xy).T) <= self.exist_range)
        if len(near) == 0:
            return False
        f0, f1 = int(near[0]), int(near[-1])
        box = _aabb(xy[f0 : f1 + 1], size[0], size[1], yaw)
        if _overlap(box, self.ego_aabb[f0 : f1 + 1], 0.5).any():
            return False
        if avoid_obstacles and len(self.obstacles):
            ext = np.array([box[:, 0].min(), box[:, 1].max(), box[:, 2].min(), box[:, 3].max()])
            close = self.obstacles[_overlap(self.obstacles, ext, 0.2)]
            if len(close) and _overlap(box[:, None, :], close[None, :, :], 0.2).any():
                return False
        for other in self.agents:
            lo, hi = max(f0, other.first), min(f1, other.last)
            if lo > hi:
                continue
            mine = box[lo - f0 : hi - f0 + 1]
            theirs = other.aabb[lo - other.first : hi - other.first + 1]
            if _overlap(mine, theirs, 0.3).any():
                return False
        seg = xy[f0 : f1 + 1]
        z = self.lay.ground_height(seg[:, 0], seg[:, 1])
        moving = moving_all[f0 : f1 + 1]
        self.agents.append(_Agent(cls, size, yaw, f0, seg.copy(), z, moving, box, rho))
        return True

    def _place(self, make: Callable[[], bool], tries: int = 12) -> bool:
        """Call ``make`` until it places its agent, at most ``tries`` times."""
        return any(make() for _ in range(tries))

    # -- agent kinds; each draws one candidate and returns whether it was accepted

    def parked_car(self) -> bool:
        rng = self.rng
        _, st, a = self._spot(0.3, (-30.0, 80.0))
        if abs(a - st.junction) < st.junction_half + 2.0:
            return False
        side = 1 if rng.random() < 0.5 else -1
        u = side * (st.lane_w + st.bike_w + st.park_w / 2)
        yaw = st.heading(-side) + float(rng.normal(0.0, 0.015))  # facing its side's traffic
        x, y = st.world(a, u)
        xy = np.tile([x, y], (self.n + 1, 1))
        return self.try_add("car", _car_size(rng), yaw, xy, _car_rho(rng), False)

    def moving_car(self) -> bool:
        rng = self.rng
        m, st, a = self._spot(0.3, (-20.0, 50.0))
        d = 1 if rng.random() < 0.5 else -1  # along or against the ego: oncoming traffic
        speed = float(rng.uniform(5.0, 14.0))
        pos = _line_positions(a, d, speed, self._factor(True), m, self.dt, (-np.inf, np.inf))
        xy = np.stack(st.world(pos, np.full_like(pos, -d * st.lane_w / 2)), axis=1)
        return self.try_add("car", _car_size(rng), st.heading(d), xy, _car_rho(rng), False)

    def cyclist(self, moving: bool) -> bool:
        rng = self.rng
        m, st, a = self._spot(0.2, (-10.0, 45.0))
        d = 1 if rng.random() < 0.5 else -1
        size = (1.8, 0.5, float(rng.uniform(1.65, 1.8)))
        if moving or rng.random() < 0.5:  # riding, or waiting in the bike lane
            u = -d * (st.lane_w + st.bike_w / 2)
            speed = float(rng.uniform(2.5, 7.0)) if moving else 0.0
        else:  # parked on the sidewalk
            u = d * (st.half_width + float(rng.uniform(1.2, st.walk_w - 0.5)))
            speed = 0.0
        pos = _line_positions(a, d, speed, self._factor(moving), m, self.dt, (st.lo, st.hi))
        xy = np.stack(st.world(pos, np.full_like(pos, u)), axis=1)
        return self.try_add("cyclist", size, st.heading(d), xy, float(rng.uniform(0.25, 0.5)), True)

    def pedestrian(self, walking: bool) -> bool:
        rng = self.rng
        radius = float(rng.uniform(0.18, 0.24))
        size = (2 * radius, 2 * radius, float(rng.uniform(1.55, 1.9)))
        rho = float(rng.uniform(0.15, 0.45))
        d = 1 if rng.random() < 0.5 else -1
        if walking and rng.random() < 0.25:  # crossing the road, waiting at both kerbs
            m, st, a = self._spot(0.2, (8.0, 35.0))
            reach = st.half_width + 1.0
            u0 = float(rng.uniform(-st.half_width, st.half_width))
            speed = float(rng.uniform(1.0, 1.6))
            pos = _line_positions(u0, d, speed, self._factor(True), m, self.dt, (-reach, reach))
            xy = np.stack(st.world(np.full_like(pos, a), pos), axis=1)
            return self.try_add("pedestrian", size, st.heading(1) + d * math.pi / 2, xy, rho, True)
        m, st, a = self._spot(0.2, (-10.0, 50.0))
        side = 1 if rng.random() < 0.5 else -1
        u = side * (st.half_width + float(rng.uniform(1.3, max(1.4, st.walk_w - 0.4))))
        if walking:
            speed, yaw = float(rng.uniform(0.9, 1.8)), st.heading(d)
        else:
            speed, yaw = 0.0, float(rng.uniform(-math.pi, math.pi))
        pos = _line_positions(a, d, speed, self._factor(walking), m, self.dt, (st.lo, st.hi))
        xy = np.stack(st.world(pos, np.full_like(pos, u)), axis=1)
        return self.try_add("pedestrian", size, yaw, xy, rho, True)

    def sample_all(self) -> list[_Agent]:
        """Place the configured numbers of each kind (per 100 frames); returns all accepted."""
        cfg, rng = self.cfg, self.rng
        scale = max(1.0, cfg.num_frames / 100.0)
        for _ in range(round(cfg.num_parked_cars * scale)):
            self._place(self.parked_car)
        for _ in range(round(cfg.num_moving_cars * scale)):
            self._place(self.moving_car)
        for _ in range(round(cfg.num_cyclists * scale)):
            self._place(
                functools.partial(self.cyclist, bool(rng.random() < cfg.moving_cyclist_fraction))
            )
        for _ in range(round(cfg.num_pedestrians * scale)):
            self._place(
                functools.partial(self.pedestrian, bool(rng.random() < cfg.walking_fraction))
            )
        return self.agents


def _car_size(rng: np.random.Generator) -> tuple[float, float, float]:
    if rng.random() < 0.15:  # vans
        return (
            float(rng.uniform(4.8, 5.3)),
            float(rng.uniform(1.85, 1.95)),
            float(rng.uniform(1.8, 1.95)),
        )
    return float(rng.uniform(3.8, 4.9)), float(rng.uniform(1.65, 1.9)), float(rng.uniform(1.4, 1.6))


def _car_rho(rng: np.random.Generator) -> float:
    return float(rng.uniform(0.05, 0.8))


def _template(
    cls: str, size: tuple[float, float, float], rho: float, agent: int, out: _PrimBuilder
) -> None:
    """Primitives of one agent in its own frame (x along the heading, z up from its ground)."""
    length, width, height = size
    if cls == "car":
        van = height > 1.75
        top = 0.62 * height if not van else 0.5 * height
        out.box((0.0, 0.0, (0.22 + top) / 2), (length, width, top - 0.22), 0.0, 0, rho, agent)
        cab_l = (0.8 if van else 0.5) * length
        cab_x = (-0.08 if van else -0.06) * length
        out.box(
            (cab_x, 0.0, (top + height) / 2),
            (cab_l, width - 0.16, height - top),
            0.0,
            0,
            0.6 * rho,
            agent,
        )
        for sx in (1, -1):
            for sy in (1, -1):
                out.box(
                    (sx * 0.32 * length, sy * (width / 2 - 0.11), 0.31),
                    (0.62, 0.22, 0.62),
                    0.0,
                    0,
                    0.06,
                    agent,
                )
    elif cls == "pedestrian":
        r = length / 2
        out.cylinder(0.0, 0.0, 0.0, 0.48 * height, 0.75 * r, 0, rho, agent)
        out.cylinder(0.0, 0.0, 0.48 * height, height - 0.21, r, 0, rho, agent)
        out.ellipsoid((0.0, 0.0, height - 0.11), (0.09, 0.08, 0.11), 0.0, 0, 0.3, agent)
    else:  # cyclist
        for sx in (1, -1):
            out.box((sx * 0.52, 0.0, 0.34), (0.68, 0.05, 0.68), 0.0, 0, 0.2, agent)
        out.box((0.0, 0.0, 0.62), (0.9, 0.05, 0.16), 0.0, 0, 0.3, agent)
        out.box((-0.05, 0.0, 0.75), (0.25, 0.32, 0.5), 0.0, 0, rho, agent)
        out.cylinder(-0.1, 0.0, 0.98, height - 0.21, 0.2, 0, rho, agent)
        out.ellipsoid((-0.05, 0.0, height - 0.11), (0.09, 0.08, 0.11), 0.0, 0, 0.3, agent)


# ----------------------------------------------------------------------------- the scene


@dataclass
class _Scan:
    """One rendered scan: ``points (N, 4) float32`` (LiDAR frame, remission), ``semantic`` and
    ``instance (N,) uint16``, its ``boxes``."""

    points: npt.NDArray[np.float32]
    semantic: npt.NDArray[np.uint16]
    instance: npt.NDArray[np.uint16]
    boxes: Boxes


@dataclass
class _Scene:
    """Everything of one sequence, ready to render frame by frame."""

    cfg: SynthConfig
    seed: int
    layout: _Layout
    ego: _EgoPath
    static: dict[int, _Prims]
    agents: list[_Agent]
    templates: dict[int, _Prims]
    quiet: list[tuple[int, int]]
    grid: _RayGrid = field(init=False)
    _cull_radius: dict[int, F64] = field(init=False)

    def __post_init__(self) -> None:
        self.grid = _RayGrid(self.cfg)
        self._cull_radius = {
            k: np.linalg.norm(p.half[:, :2], axis=1) for k, p in self.static.items()
        }
        self._ground_rays()

    def _ground_rays(self) -> None:
        """Per-ray hits with the road plane and the raised (sidewalk/terrain) plane, LiDAR frame."""
        g, h = self.grid, self.cfg.sensor_height
        down = g.dz < -1e-9
        dz = np.where(down, g.dz, -1.0)
        self._t_road = np.where(down, -h / dz, np.inf)
        self._t_raised = np.where(down, -(h - self.layout.kerb) / dz, np.inf)

    # -- per frame

    def _active(self, i: int) -> tuple[I64, F64, F64, Bool]:
        """Agents existing at frame ``i``: indices, world ``xy (n, 2)``, ground ``z (n,)``,
        moving flags."""
        idx = [k for k, a in enumerate(self.agents) if a.first <= i <= a.last]
        xy = np.array([self.agents[k].xy[i - self.agents[k].first] for k in idx]).reshape(-1, 2)
        z = np.array([self.agents[k].z[i - self.agents[k].first] for k in idx])
        mov = np.array([self.agents[k].moving[i - self.agents[k].first] for k in idx], dtype=bool)
        return np.asarray(idx, dtype=np.int64), xy, z, mov

    def _frame_prims(self, i: int) -> tuple[dict[int, _Prims], tuple[I64, F64, F64, Bool]]:
        """Primitives of frame ``i`` in its LiDAR frame; agent primitives get this frame's
        semantic id (moving or not)."""
        pose = self.ego.pose(i, self.cfg.sensor_height)
        active = self._active(i)
        idx, xy, z, mov = active
        slot = np.full(len(self.agents), -1, dtype=np.int64)
        slot[idx] = np.arange(len(idx))
        sem_static = np.array([_SEM_STATIC[a.cls] for a in self.agents], dtype=np.int64)
        sem_moving = np.array([_SEM_MOVING[a.cls] for a in self.agents], dtype=np.int64)
        yaw_agent = np.array([a.yaw for a in self.agents])
        reach = self.cfg.max_range + 1.0
        out: dict[int, _Prims] = {}
        for kind in _KINDS:
            st = self.static[kind]
            near = np.hypot(st.center[:, 0] - pose[0], st.center[:, 1] - pose[1])
            parts = [st.take(near - self._cull_radius[kind] <= reach)]
            tp = self.templates[kind]
            if len(tp) and len(idx):
                keep = slot[tp.agent] >= 0
                tp = tp.take(keep)
                j = slot[tp.agent]
                yaw = yaw_agent[tp.agent]
                c, s = np.cos(yaw), np.sin(yaw)
                lx, ly = tp.center[:, 0], tp.center[:, 1]
                center = np.stack(
                    [
                        xy[j, 0] + c * lx - s * ly,
                        xy[j, 1] + s * lx + c * ly,
                        z[j] + tp.center[:, 2],
                    ],
                    axis=1,
                )
                sem = np.where(mov[j], sem_moving[tp.agent], sem_static[tp.agent])
                parts.append(dataclasses.replace(tp, center=center, yaw=tp.yaw + yaw, sem=sem))
            out[kind] = _to_sensor(_Prims.concat(parts), pose)
        return out, active

    def _ground(self, i: int) -> tuple[_Hits, F64, F64]:
        """Ground hits of frame ``i`` (road, sidewalk top, terrain, kerb faces) and the world
        ``x, y`` of each ray's ground hit."""
        g, lay = self.grid, self.layout
        ex, ey, _, eyaw = self.ego.pose(i, self.cfg.sensor_height)
        c, s = math.cos(eyaw), math.sin(eyaw)
        wdx, wdy = c * g.dx - s * g.dy, s * g.dx + c * g.dy  # ray directions, world axes
        t_road, t_up = self._t_road, self._t_raised
        up_x, up_y = ex + t_up * wdx, ey + t_up * wdy
        finite = np.isfinite(t_up)
        cls_up = np.full(g.num_rays, _ROAD, dtype=np.int8)
        cls_up[finite] = lay.ground_class(up_x[finite], up_y[finite])
        raised = finite & (cls_up != _ROAD)
        rd_x, rd_y = ex + t_road * wdx, ey + t_road * wdy
        over_road = finite & ~raised
        cls_rd = np.full(g.num_rays, _TERRAIN, dtype=np.int8)
        cls_rd[over_road] = lay.ground_class(rd_x[over_road], rd_y[over_road])
        kerb = over_road & (cls_rd != _ROAD)
        depth = np.where(raised, t_up, np.where(over_road & ~kerb, t_road, np.inf))
        owner = np.where(raised, cls_up, np.where(over_road & ~kerb, _ROAD, -1)).astype(np.int64)
        cos = np.abs(g.dz).copy()
        k = np.flatnonzero(kerb)
        if len(k):
            depth[k] = self._kerb_depth(t_up[k], t_road[k], wdx[k], wdy[k], ex, ey)
            owner[k] = _SIDEWALK
            cos[k] = 0.5
        x = np.where(raised, up_x, rd_x)
        y = np.where(raised, up_y, rd_y)
        return _Hits(depth, owner, cos), x, y

    def _kerb_depth(self, t0: F64, t1: F64, wdx: F64, wdy: F64, ex: float, ey: float) -> F64:
        """Range where rays that pass over the road at kerb height but land beside it meet the
        kerb face: bisection on the road boundary (rays are few, 16 steps give < 0.1 mm)."""
        lo, hi = t0.copy(), t1.copy()
        for _ in range(16):
            mid = 0.5 * (lo + hi)
            on_road = self.layout.ground_class(ex + mid * wdx, ey + mid * wdy) == _ROAD
            lo = np.where(on_road, mid, lo)
            hi = np.where(on_road, hi, mid)
        return hi

    def render(self, i: int, rng: np.random.Generator) -> _Scan:
        """Cast all rays of frame ``i``; noise, dropout and remission from ``rng``."""
        cfg, g = self.cfg, self.grid
        prims, active = self._frame_prims(i)
        hits, gx, gy = self._ground(i)
        offsets = _cast(g, prims, hits, 3, cfg.max_range)
        tables = _owner_tables(prims, offsets, self.agents)
        rays = np.flatnonzero((hits.depth >= cfg.min_range) & (hits.depth <= cfg.max_range))
        t = hits.depth[rays]
        keep = rng.random(len(rays)) >= cfg.dropout * (1.0 + (t / cfg.max_range) ** 2)
        rays, t = rays[keep], t[keep]
        owner = hits.owner[rays]
        sem = tables["sem"][owner]
        rho = tables["rho"][owner]
        road = owner == _ROAD
        rho[road] = np.where(
            self.layout.lane_marking(gx[rays[road]], gy[rays[road]]), _MARKING_RHO, rho[road]
        )
        noise = rng.standard_normal((2, len(rays)))
        sigma = np.where(
            sem == SEMANTIC["vegetation"], cfg.range_noise + _FOLIAGE_NOISE, cfg.range_noise
        )
        r = t + sigma * noise[0]
        remission = rho * (0.35 + 0.65 * hits.cos[rays]) * (1.0 - 0.25 * t / cfg.max_range)
        remission = np.clip(remission + 0.015 * noise[1], 0.0, 1.0)
        points = np.stack([g.dx[rays] * r, g.dy[rays] * r, g.dz[rays] * r, remission], axis=1)
        instance = tables["inst"][owner]
        boxes = self._boxes(i, active, instance)
        return _Scan(
            points.astype(np.float32), sem.astype(np.uint16), instance.astype(np.uint16), boxes
        )

    def _boxes(self, i: int, active: tuple[I64, F64, F64, Bool], instance: I64) -> Boxes:
        """Boxes of the agents within ``box_range`` of the sensor at frame ``i`` (LiDAR frame)."""
        idx, xy, z, mov = active
        ex, ey, ez, eyaw = self.ego.pose(i, self.cfg.sensor_height)
        dist = np.hypot(xy[:, 0] - ex, xy[:, 1] - ey) if len(idx) else np.zeros(0)
        sel = np.flatnonzero(dist <= self.cfg.box_range)
        counts = np.bincount(instance, minlength=len(self.agents) + 1)
        c, s = math.cos(eyaw), math.sin(eyaw)
        rows, names = [], []
        for j in sel:
            a = self.agents[idx[j]]
            dx, dy = xy[j, 0] - ex, xy[j, 1] - ey
            zc = z[j] + a.size[2] / 2 - ez
            yaw = float(_wrap(np.array(a.yaw - eyaw)))
            rows.append([c * dx + s * dy, -s * dx + c * dy, zc, *a.size, yaw])
            names.append(a.cls)
        inst = idx[sel] + 1
        return Boxes(
            names=np.asarray(names, dtype=np.str_),
            boxes=np.asarray(rows, dtype=np.float64).reshape(-1, 7),
            instance=inst.astype(np.int64),
            moving=mov[sel].astype(bool),
            num_points=counts[inst].astype(np.int64),
        )


def _owner_tables(
    prims: dict[int, _Prims], offsets: dict[int, int], agents: list[_Agent]
) -> dict[str, Any]:
    """Per-owner lookup tables (owners 0..2 are road, sidewalk, terrain; then primitives)."""
    sem = [_GROUND_SEM]
    inst = [np.zeros(3, dtype=np.int64)]
    rho = [_GROUND_RHO]
    for kind in _KINDS:
        p = prims[kind]
        sem.append(p.sem)
        inst.append(np.where(p.agent >= 0, p.agent + 1, 0))
        rho.append(p.rho)
    return {"sem": np.concatenate(sem), "inst": np.concatenate(inst), "rho": np.concatenate(rho)}


def _build_scene(cfg: SynthConfig, seed: int) -> _Scene:
    """Lay out streets, ego path, static scene and agents of one sequence from ``seed``."""
    rng = np.random.default_rng([seed, 0])
    main = _sample_street(rng, 0, 0.0)
    cross = _sample_street(rng, 1, 0.0)
    ego, junction = _ego_path(rng, cfg, main, cross)
    cross.center = junction
    margin = max(cfg.max_range, cfg.box_range) + 30.0
    main.lo, main.hi = float(ego.x.min()) - margin, max(float(ego.x.max()), junction) + margin
    main.junction, main.junction_half = junction, cross.half_width + cross.walk_w
    reach = float(np.abs(ego.y).max()) + margin
    cross.lo, cross.hi = -reach, reach
    cross.junction, cross.junction_half = main.center, main.half_width + main.walk_w
    layout = _Layout(main, cross, kerb=float(rng.uniform(0.10, 0.16)))
    builder = _PrimBuilder()
    obstacles = _build_static(rng, layout, builder)
    quiet = _quiet_windows(rng, cfg)
    agents = _AgentSampler(rng, cfg, layout, ego, obstacles, quiet).sample_all()
    tb = _PrimBuilder()
    for k, a in enumerate(agents):
        _template(a.cls, a.size, a.rho, k, tb)
    return _Scene(cfg, seed, layout, ego, builder.build(), agents, tb.build(), quiet)


# ----------------------------------------------------------------------------- writing


def _sequence_frames(scene: _Scene) -> Iterator[tuple[int, _Scan]]:
    for i in range(scene.cfg.num_frames):
        yield i, scene.render(i, np.random.default_rng([scene.seed, 1, i]))


def generate_sequence(
    out_dir: str | os.PathLike[str], cfg: SynthConfig, seed: int, overwrite: bool = False
) -> SynthSequenceInfo:
    """Generate and write one sequence folder (SemanticKITTI layout plus ``boxes/``).

    The folder is built under a temporary name and renamed when complete (``atomic_dir``).

    Args:
        out_dir: the sequence folder, e.g. ``root/sequences/00``.
        cfg: the config (``num_sequences`` and ``seed`` are not used here).
        seed: non-negative seed; the same seed and config give byte-identical files.
        overwrite: replace an existing folder (otherwise ``FileExistsError``).

    Returns:
        A ``SynthSequenceInfo`` with the LiDAR poses ``(F, 4, 4)`` relative to scan 0 and counts.
    """
    cfg.validate()
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    start = time.perf_counter()
    scene = _build_scene(cfg, int(seed))
    h = cfg.sensor_height
    world0_inv = np.linalg.inv(scene.ego.matrix(0, h))
    poses = np.stack([world0_inv @ scene.ego.matrix(i, h) for i in range(cfg.num_frames)])
    num_points = np.zeros(cfg.num_frames, dtype=np.int64)
    num_moving = np.zeros(cfg.num_frames, dtype=np.int64)
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        for sub in ("velodyne", "labels", "boxes"):
            (tmp / sub).mkdir()
        for i, scan in _sequence_frames(scene):
            name = f"{i:06d}"
            write_scan(tmp / "velodyne" / f"{name}.bin", scan.points)
            write_label(tmp / "labels" / f"{name}.label", scan.semantic, scan.instance)
            write_boxes(tmp / "boxes" / f"{name}.txt", scan.boxes)
            num_points[i] = len(scan.points)
            num_moving[i] = int(np.count_nonzero(scan.semantic >= 251))
        write_poses(tmp / "poses.txt", velo_to_cam_poses(poses, KITTI_TR_SEQ00))
        write_calib(tmp / "calib.txt", {**KITTI_P_SEQ00, "Tr": KITTI_TR_SEQ00[:3]})
    return SynthSequenceInfo(
        path=Path(out_dir),
        seed=int(seed),
        poses=poses,
        num_points=num_points,
        num_moving_points=num_moving,
        quiet_windows=list(scene.quiet),
        num_objects=len(scene.agents),
        seconds=time.perf_counter() - start,
    )


def sequence_seed(base_seed: int, index: int) -> int:
    """Seed of sequence ``index`` of a dataset generated with ``base_seed`` (a 32-bit int)."""
    return int(np.random.SeedSequence([base_seed, index]).generate_state(1)[0])


def generate_dataset(
    root: str | os.PathLike[str],
    cfg: SynthConfig,
    overwrite: bool = False,
    progress: Callable[[SynthSequenceInfo], None] | None = None,
) -> list[SynthSequenceInfo]:
    """Write ``cfg.num_sequences`` sequences ``root/sequences/00, 01, ...`` and
    ``root/synth_config.json`` (the config used).

    Each sequence is written atomically (see ``generate_sequence``); ``progress`` is called after
    each one.
    """
    cfg.validate()
    root = Path(root)
    infos = []
    for k in range(cfg.num_sequences):
        info = generate_sequence(
            root / "sequences" / f"{k:02d}", cfg, sequence_seed(cfg.seed, k), overwrite
        )
        infos.append(info)
        if progress is not None:
            progress(info)
    atomic_write_text(
        root / "synth_config.json", json.dumps(cfg.to_dict(), indent=2, sort_keys=True) + "\n"
    )
    written = {info.path.name for info in infos}
    stale = sorted(p.name for p in (root / "sequences").iterdir() if p.name not in written)
    if stale:  # left alone: they may be someone's data, but they do not match this config
        log.warning("%s: sequences %s were not written by this run", root / "sequences", stale)
    return infos
