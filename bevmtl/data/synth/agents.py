"""Movers: the ego path and the agents (cars, pedestrians, cyclists) with their trajectories
(world frame, metres, one position per frame) and primitive templates."""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from bevmtl.data.labels import SEMANTIC
from bevmtl.data.synth.config import F64, I64, Bool, SynthConfig
from bevmtl.data.synth.raycast import _PrimBuilder
from bevmtl.data.synth.scene import _Layout, _Street

log = logging.getLogger(__name__)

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
_RAMP = 5  # frames over which traffic slows down before (and speeds up after) a quiet stretch
_EGO_KEEP_OUT = (10.0, 2.2)  # m; around the sensor: the ego car plus a following gap


@dataclass
class _EgoPath:
    """Ego LiDAR pose per frame in the world: ``x, y, yaw (F,)``, LiDAR origin height ``z (F,)``
    (metres, radians); ``street (F,)`` 0 main / 1 cross; ``direction (F,)`` +-1 along that
    street."""

    x: F64
    y: F64
    yaw: F64
    street: I64
    direction: I64
    z: F64

    def pose(self, i: int) -> tuple[float, float, float, float]:
        """World ``(x, y, z, yaw)`` of the LiDAR at frame ``i`` (metres, radians)."""
        return float(self.x[i]), float(self.y[i]), float(self.z[i]), float(self.yaw[i])

    def pose_at(self, time: float) -> tuple[float, float, float, float]:
        """World ``(x, y, z, yaw)`` at fractional frame ``time`` (frames; linear between frames,
        extrapolated beyond the first and last)."""
        n = len(self.x)
        if n == 1:
            return self.pose(0)
        i = min(max(math.floor(time), 0), n - 2)
        f = time - i
        return tuple(  # type: ignore[return-value]
            float(a[i] + f * (a[i + 1] - a[i])) for a in (self.x, self.y, self.z, self.yaw)
        )

    def matrix(self, i: int) -> F64:
        """``(4, 4)`` LiDAR -> world transform of frame ``i`` (metres)."""
        c, s = math.cos(self.yaw[i]), math.sin(self.yaw[i])
        m = np.eye(4)
        m[:2, :2] = [[c, -s], [s, c]]
        m[:3, 3] = (self.x[i], self.y[i], self.z[i])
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
    # a red light: the ego stands for the first ``wait`` scans, then pulls away (both numbers
    # are drawn whatever the share, so that changing it leaves every other draw as it was)
    stops, share = rng.random() < cfg.ego_stop_share, float(rng.uniform(0.3, 1.0))
    wait = round(n * share) if stops else 0
    s = np.zeros(n)
    pos, v = 0.0, 0.0 if wait else min(v1, math.sqrt(v_turn**2 + 2 * a_plan * s_turn))
    for i in range(n):
        s[i] = pos
        if i < wait:
            continue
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
        z=np.full(n, cfg.sensor_height),
    )
    return path, junction


# ----------------------------------------------------------------------------- agents


@dataclass
class _Agent:
    """A thing with a trajectory over frames ``first .. first + len(xy) - 1`` (world frame):
    ``xy (n, 2)``, ground height ``z (n,)``, ``moving (n,)``; yaw and size fixed. ``track
    (F + 1, 2)`` and ``track_z (F + 1,)`` hold its position at every frame of the sequence and one
    beyond (for positions within a sweep), metres."""

    cls: str
    size: tuple[float, float, float]
    yaw: float
    first: int
    xy: F64
    z: F64
    moving: Bool
    aabb: F64  # (n, 4) xmin, xmax, ymin, ymax
    rho: float
    track: F64
    track_z: F64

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
    speed: float | F64,
    factor: F64,
    meet: int,
    dt: float,
    clamp: tuple[float, float],
) -> F64:
    """1-D positions ``(F + 1,)`` of an agent at ``start`` at frame ``meet``, moving at
    ``speed * factor`` (m/s; ``speed`` a number or per frame ``(F + 1,)``), clamped to ``clamp``;
    speeds below ``_V_MIN`` are standstill."""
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
        clearance = self.cfg.car_clearance
        if cls == "car" and not moving_all.any() and self.cfg.parked_clearance is not None:
            clearance = self.cfg.parked_clearance
        margin = max(clearance, 0.5) if cls == "car" else 0.5
        if _overlap(box, self.ego_aabb[f0 : f1 + 1], margin).any():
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
        track_z = self.lay.ground_height(xy_all[:, 0], xy_all[:, 1])
        z = track_z[f0 : f1 + 1]
        moving = moving_all[f0 : f1 + 1]
        self.agents.append(
            _Agent(cls, size, yaw, f0, seg.copy(), z, moving, box, rho, xy_all.copy(), track_z)
        )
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
        u = -d * st.lane_w / 2
        speed: float | F64 = float(rng.uniform(5.0, 14.0))
        if self.cfg.slow_car_fraction > 0 and rng.random() < self.cfg.slow_car_fraction:
            speed, parking = self._manoeuvre()
            if parking:  # creeping along the parking lane, into or out of a space
                u = -d * (st.lane_w + st.bike_w + st.park_w / 2)
        pos = _line_positions(a, d, speed, self._factor(True), m, self.dt, (-np.inf, np.inf))
        xy = np.stack(st.world(pos, np.full_like(pos, u)), axis=1)
        return self.try_add("car", _car_size(rng), st.heading(d), xy, _car_rho(rng), False)

    def _manoeuvre(self) -> tuple[F64, bool]:
        """Speed profile ``(F + 1,)`` (m/s, 0-3) of a slow car and whether it is parking: it
        starts from a standstill, stops, or creeps (then in the parking lane)."""
        rng = self.rng
        v_top = float(rng.uniform(1.0, 3.0))
        accel = float(rng.uniform(0.5, 1.5))  # m/s^2
        t = (np.arange(self.n + 1) - int(rng.integers(0, max(1, self.n)))) * self.dt  # s
        mode = rng.random()
        if mode < 0.35:  # starting: stands until t = 0, then accelerates
            return np.clip(accel * t, 0.0, v_top), False
        if mode < 0.7:  # stopping: brakes from t = 0 to a halt
            return np.clip(v_top - accel * t, 0.0, v_top), False
        return np.full(self.n + 1, float(rng.uniform(0.5, 2.0))), True

    def cyclist(self, moving: bool) -> bool:
        rng = self.rng
        m, st, a = self._spot(0.2, (-10.0, 45.0))
        d = 1 if rng.random() < 0.5 else -1
        size = (1.8, 0.5, float(rng.uniform(1.65, 1.8)))
        if moving or rng.random() < 0.5:  # in the bike lane, else at the traffic lane's edge
            u = -d * (st.lane_w + st.bike_w / 2 if st.bike_w > 0 else st.lane_w - 0.6)
            lo, hi = self.cfg.cyclist_speed_min, self.cfg.cyclist_speed_max
            speed = float(rng.uniform(lo, hi)) if moving else 0.0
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
        rho = float(rng.uniform(0.25, 0.55))
        d = 1 if rng.random() < 0.5 else -1
        if walking and rng.random() < 0.25:  # crossing the road, waiting at both kerbs
            m, st, a = self._spot(0.2, (8.0, 35.0))
            reach = st.half_width + 1.0
            u0 = float(rng.uniform(-st.half_width, st.half_width))
            speed = float(rng.uniform(self.cfg.walk_speed_min, self.cfg.walk_speed_max))
            pos = _line_positions(u0, d, speed, self._factor(True), m, self.dt, (-reach, reach))
            xy = np.stack(st.world(np.full_like(pos, a), pos), axis=1)
            return self.try_add("pedestrian", size, st.heading(1) + d * math.pi / 2, xy, rho, True)
        m, st, a = self._spot(0.2, (-10.0, 50.0))
        side = 1 if rng.random() < 0.5 else -1
        u = side * (st.half_width + float(rng.uniform(1.3, max(1.4, st.walk_w - 0.4))))
        if walking:
            speed = float(rng.uniform(self.cfg.walk_speed_min, self.cfg.walk_speed_max))
            yaw = st.heading(d)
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


#: Albedo of a car's cabin (windows) and tyres: KITTI car returns pile up near remission 0.
_GLASS_RHO = 0.03


def _car_size(rng: np.random.Generator) -> tuple[float, float, float]:
    if rng.random() < 0.15:  # vans
        return (
            float(rng.uniform(4.8, 5.3)),
            float(rng.uniform(1.85, 1.95)),
            float(rng.uniform(1.8, 1.95)),
        )
    return float(rng.uniform(3.8, 4.9)), float(rng.uniform(1.65, 1.9)), float(rng.uniform(1.4, 1.6))


def _car_rho(rng: np.random.Generator) -> float:
    """Albedo of a car's paint: 10 % dark (0.02-0.04), 10 % bright (0.8-1), else 0.15-0.8."""
    kind = rng.random()
    if kind < 0.1:
        return float(rng.uniform(0.02, 0.04))
    if kind < 0.2:
        return float(rng.uniform(0.8, 1.0))
    return float(rng.uniform(0.15, 0.8))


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
            _GLASS_RHO,
            agent,
        )
        for sx in (1, -1):
            for sy in (1, -1):
                out.box(
                    (sx * 0.32 * length, sy * (width / 2 - 0.11), 0.31),
                    (0.62, 0.22, 0.62),
                    0.0,
                    0,
                    _GLASS_RHO,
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
