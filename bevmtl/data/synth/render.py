"""One sequence's scene (``_Scene``) and the rendering of its scans: ground, primitives,
noise, dropout, remission, labels and boxes."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from bevmtl.data.boxes import Boxes
from bevmtl.data.labels import SEMANTIC
from bevmtl.data.synth.agents import (
    _SEM_MOVING,
    _SEM_STATIC,
    _Agent,
    _AgentSampler,
    _ego_path,
    _EgoPath,
    _quiet_windows,
    _template,
)
from bevmtl.data.synth.config import F64, I64, Bool, SynthConfig
from bevmtl.data.synth.raycast import (
    _KINDS,
    _bounds,
    _cast,
    _Hits,
    _PrimBuilder,
    _Prims,
    _Surfaces,
    _to_sensor,
    _wrap,
)
from bevmtl.data.synth.scene import (
    _GROUND_RHO,
    _GROUND_SEM,
    _MARKING_RHO,
    _PARKING,
    _ROAD,
    _SIDEWALK,
    _TERRAIN,
    _build_static,
    _Layout,
    _sample_street,
    _sample_terrain,
    _settle,
)
from bevmtl.data.synth.sensor import EgoShape, _RayGrid, ego_car_mask

_FOLIAGE_NOISE = 0.04  # m; extra range noise on tree crowns and bushes (leaves)


@dataclass
class _Scan:
    """One rendered scan: ``points (N, 4) float32`` (LiDAR frame, remission), ``semantic`` and
    ``instance (N,) uint16``, its ``boxes``."""

    points: npt.NDArray[np.float32]
    semantic: npt.NDArray[np.uint16]
    instance: npt.NDArray[np.uint16]
    boxes: Boxes


#: Azimuth sectors of a sweep cast each at its own time (``SynthConfig.sweep_motion``): 9 sectors
#: of 40 deg, 11 ms at 10 Hz (the ego at 10 m/s moves 11 cm per sector); odd, so that the
#: forward-looking sector is at the scan's time.
_SWEEP_SECTORS = 9
#: ``SynthConfig.remission_spread`` per raw semantic id: facades (paint, glass, brick) and
#: foliage vary more than the ground (KITTI seq 08: buildings spread over 0.1-0.85).
_SPREAD_SCALE = np.ones(260, dtype=np.float32)
_SPREAD_SCALE[SEMANTIC["building"]] = 1.8
_SPREAD_SCALE[SEMANTIC["vegetation"]] = 1.3
_SIGNAL_RANGE = 20.0  # m; range at which a head-on white surface has signal 1 (weak returns)
_SIGNAL_FLOOR = 0.05  # share of the signal that does not fall with the incidence cosine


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
        cfg = self.cfg
        self.grid = _RayGrid(cfg)
        self._cull_radius = {
            k: np.linalg.norm(p.half[:, :2], axis=1) for k, p in self.static.items()
        }
        n = cfg.num_frames
        self._tracks = np.array([a.track for a in self.agents]).reshape(-1, n + 1, 2)
        self._tracks_z = np.array([a.track_z for a in self.agents]).reshape(-1, n + 1)
        self._first = np.array([a.first for a in self.agents], dtype=np.int64)
        self._last = np.array([a.last for a in self.agents], dtype=np.int64)
        self._sem_static = np.array([_SEM_STATIC[a.cls] for a in self.agents], dtype=np.int64)
        self._sem_moving = np.array([_SEM_MOVING[a.cls] for a in self.agents], dtype=np.int64)
        self._yaw_agent = np.array([a.yaw for a in self.agents])
        self._sweep_sectors()
        srng = np.random.default_rng([self.seed, 3])  # the sensor's own, fixed per sequence
        spread = cfg.ring_dropout_spread
        self._ring_drop = np.exp(spread * srng.standard_normal(cfg.num_beams) - spread**2 / 2)
        self._ring_drop32 = self._ring_drop.astype(np.float32)
        # the ego car's own shape, fixed per sequence like the sensor (a stream of its own, so
        # that drawing it leaves every other draw as it was)
        self.ego_shape = EgoShape.draw(cfg, np.random.default_rng([self.seed, 7]))
        blocked = ego_car_mask(self.grid, cfg, self.ego_shape)  # rays the ego car hides
        self._ego_block = np.flatnonzero(blocked)
        # rays that may meet the ground within max_range: not hidden, descending faster than
        # the terrain's slope rises; primitives nearer than the ground's lowest possible range
        # along a ray hide it (``render``).
        # Along a ray, the ground (at most kerb + 3 x bumps + slope x range above the road below
        # the sensor) is no nearer than ``_ground_near`` (metres).
        drop = cfg.sensor_height - 0.16 - 3.0 * cfg.terrain_bumps - 0.05
        fall = cfg.terrain_slope - self.grid.dz  # > 0: descends faster than the slope rises
        near = np.where(fall > 1e-9, max(drop, 0.0) / np.maximum(fall, 1e-9), 0.0)
        self._ground_rays = ~blocked & (fall > 0) & (near <= cfg.max_range)
        self._ground_near = near
        self._dir32 = tuple(
            d.astype(np.float32) for d in (self.grid.dx, self.grid.dy, self.grid.dz)
        )

    def _sweep_sectors(self) -> None:
        """Sectors ``(c0, c1)`` of columns and their time offsets (frames, in [-0.5, 0.5]) from
        the scan's time: the sweep runs from column 0 (looking back, azimuth +pi) through the
        forward-looking middle column (the scan's time) to the last column, in 1/scan_rate_hz.
        Without ``sweep_motion``, one sector at offset 0."""
        n_az = self.grid.num_azimuth
        k = min(_SWEEP_SECTORS, n_az) if self.cfg.sweep_motion else 1
        bounds = np.linspace(0, n_az, k + 1).round().astype(np.int64)
        self._sectors = bounds  # (K + 1,) column bounds
        self._sector_time = (bounds[:-1] + bounds[1:]) / (2.0 * n_az) - 0.5  # (K,) frames
        col_sector = np.repeat(np.arange(k), np.diff(bounds))  # (A,)
        self._col_time = self._sector_time[col_sector]  # (A,) frames
        self._ray_sector = np.tile(col_sector, self.grid.num_beams)  # (R,)

    # -- per frame

    def _active(self, i: int) -> tuple[I64, Bool]:
        """Agents existing at frame ``i``: indices ``(n,)`` and moving flags ``(n,)``."""
        idx = np.flatnonzero((self._first <= i) & (i <= self._last))
        mov = np.array(
            [self.agents[k].moving[i - self.agents[k].first] for k in idx], dtype=bool
        ).reshape(-1)
        return idx.astype(np.int64), mov

    def _positions(self, idx: I64, time: float | F64) -> tuple[F64, F64]:
        """World ``xy (n, 2)`` and ground ``z (n,)`` of agents ``idx (n,)`` at fractional frame
        ``time`` (a number or ``(n,)``; linear between frames), metres."""
        time = np.broadcast_to(np.asarray(time, dtype=np.float64), idx.shape)
        i0 = np.clip(np.floor(time).astype(np.int64), 0, self.cfg.num_frames - 1)
        f = time - i0
        a, b = self._tracks[idx, i0], self._tracks[idx, i0 + 1]
        za, zb = self._tracks_z[idx, i0], self._tracks_z[idx, i0 + 1]
        return a + f[:, None] * (b - a), za + f * (zb - za)

    def _static_near(self, i: int) -> dict[int, _Prims]:
        """World-frame static primitives within reach of the sensor at frame ``i``."""
        ex, ey, _, _ = self.ego.pose(i)
        reach = self.cfg.max_range + (2.0 if self.cfg.sweep_motion else 1.0)
        out = {}
        for kind in _KINDS:
            st = self.static[kind]
            near = np.hypot(st.center[:, 0] - ex, st.center[:, 1] - ey)
            out[kind] = st.take(near - self._cull_radius[kind] <= reach)
        return out

    def _frame_prims(
        self,
        static: dict[int, _Prims],
        idx: I64,
        mov: Bool,
        time: float,
        pose: tuple[float, float, float, float] | None,
    ) -> dict[int, _Prims]:
        """Primitives at fractional frame ``time`` in the LiDAR frame of the ego ``pose`` (world
        ``x, y, z, yaw``): ``static`` ones and those of the agents ``idx`` at their positions
        then; agent primitives get the frame's semantic id (``mov``: moving or not)."""
        slot = np.full(len(self.agents), -1, dtype=np.int64)
        slot[idx] = np.arange(len(idx))
        xy, z = self._positions(idx, time)
        out: dict[int, _Prims] = {}
        for kind in _KINDS:
            parts = [static[kind]]
            tp = self.templates[kind]
            if len(tp) and len(idx):
                keep = slot[tp.agent] >= 0
                tp = tp.take(keep)
                j = slot[tp.agent]
                yaw = self._yaw_agent[tp.agent]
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
                sem = np.where(mov[j], self._sem_moving[tp.agent], self._sem_static[tp.agent])
                parts.append(dataclasses.replace(tp, center=center, yaw=tp.yaw + yaw, sem=sem))
            out[kind] = _Prims.concat(parts)
        return out if pose is None else {k: _to_sensor(p, pose) for k, p in out.items()}

    def _sector_copies(
        self, world: dict[int, _Prims], idx: I64, i: int, poses: F64
    ) -> tuple[dict[int, _Prims], dict[int, tuple[int, I64, I64, I64]]]:
        """The primitives as each sweep sector sees them, only where they can meet its columns.

        ``world``: world-frame primitives at the scan's time ``i`` (the middle sector's), agents
        ``idx``'s included; ``poses (K, 4)`` the world ego poses of the K sectors. A primitive gets
        a copy for every sector its azimuth window (seen at the scan's time, widened for 2 m of
        relative motion and 0.05 rad of ego yaw) overlaps: moved with its agent to the sector's
        time and put in that sector's LiDAR frame (metres, radians). Returns the copies per kind
        and, per kind, ``(P, original (C,), first column (C,), end column (C,))`` for ``_cast``.
        """
        g = self.grid
        n_az, k_sec = g.num_azimuth, len(poses)
        bounds = self._sectors
        mid = k_sec // 2
        n = len(idx)
        times = i + self._sector_time
        xy, z = self._positions(np.tile(idx, k_sec), np.repeat(times, n))
        dxy = xy.reshape(k_sec, n, 2) - xy.reshape(k_sec, n, 2)[mid]  # (K, n, 2) agent motion
        dz = z.reshape(k_sec, n) - z.reshape(k_sec, n)[mid]
        slot = np.full(len(self.agents) + 1, -1, dtype=np.int64)
        slot[idx] = np.arange(n)
        out: dict[int, _Prims] = {}
        copies: dict[int, tuple[int, I64, I64, I64]] = {}
        for kind in _KINDS:
            p = world[kind]
            ref = _to_sensor(p, tuple(poses[mid]))
            az_lo, az_hi, full, dmin, _, _, _ = _bounds(ref, kind)
            margin = np.minimum(2.0 / np.maximum(dmin, 1e-3), np.pi) + 0.05
            c0 = np.floor((np.pi - az_hi - margin) / g.az_step).astype(np.int64) - 1
            c1 = np.ceil((np.pi - az_lo + margin) / g.az_step).astype(np.int64) + 1
            width = c1 - c0
            every = full | (width >= n_az)
            c0 %= n_az
            c1 = c0 + np.minimum(width, n_az)
            hit = np.zeros((len(p), k_sec), dtype=bool)
            for shift in (0, n_az):  # the window unwrapped, against each sector and its copy
                hit |= (c0[:, None] < bounds[None, 1:] + shift) & (
                    c1[:, None] > bounds[None, :-1] + shift
                )
            hit |= every[:, None]
            orig, sec = np.nonzero(hit)
            q = p.take(orig)
            moved = q.agent >= 0
            j = slot[np.where(moved, q.agent, len(self.agents))]
            center = q.center.copy()
            center[moved, :2] += dxy[sec[moved], j[moved]]
            center[moved, 2] += dz[sec[moved], j[moved]]
            ex, ey, ez, eyaw = (poses[sec, m] for m in range(4))
            c, s_ = np.cos(eyaw), np.sin(eyaw)
            rx, ry = center[:, 0] - ex, center[:, 1] - ey
            local = np.stack([c * rx + s_ * ry, -s_ * rx + c * ry, center[:, 2] - ez], axis=1)
            out[kind] = dataclasses.replace(q, center=local, yaw=q.yaw - eyaw)
            copies[kind] = (len(p), orig, bounds[sec], bounds[sec + 1])
        return out, copies

    def _surface_range(
        self, levels: tuple[float, ...], o: tuple[Any, Any, Any], w: tuple[Any, Any, Any]
    ) -> list[F64]:
        """Ranges ``(R,)`` (metres) along rays from world origins ``o`` (``x, y, z``, each ``(R,)``
        or a number) in world directions ``w`` to the terrain's planar slope lifted by each of
        ``levels`` metres (bumps: ``_ground``); inf for rays that do not descend onto it."""
        lay = self.layout
        ox, oy, oz = o
        wdx, wdy, dz = w
        sx, sy = lay.slope
        dz_eff = dz - sx * wdx - sy * wdy if not lay.flat else dz
        down = dz_eff < -1e-9
        inv = 1.0 / np.where(down, dz_eff, -1.0)
        base = (sx * ox + sy * oy - oz) * inv
        return [np.where(down, base + level * inv, np.inf) for level in levels]

    def _ground(self, poses: F64, rays: I64) -> tuple[F64, I64, F64, F64, F64]:
        """Ground hits (road, parking, sidewalk top, terrain, kerb faces) of the rays ``rays (M,)``
        cast from the world ego ``poses (K, 4)`` (``x, y, z, yaw`` per sweep sector): range
        ``(M,)`` metres (inf: none), owner ``(M,)`` (ground class, -1: none), incidence cosine
        ``(M,)`` and the world ``x, y (M,)`` of each ray's ground hit (all float32)."""
        lay = self.layout
        ex: Any
        ey: Any
        ez: Any
        c: Any
        s: Any
        if len(poses) == 1:
            ex, ey, ez, eyaw = (float(v) for v in poses[0])
            c, s = math.cos(eyaw), math.sin(eyaw)
        else:
            sec = self._ray_sector[rays]
            p32 = poses.astype(np.float32)
            ex, ey, ez = (p32[:, j][sec] for j in range(3))
            c, s = np.cos(p32[:, 3])[sec], np.sin(p32[:, 3])[sec]
        # float32 (5 um at 90 m, 30 um at 500 m from the origin): half the memory traffic
        dx, dy, dz = self._dir32[0][rays], self._dir32[1][rays], self._dir32[2][rays]
        n = len(rays)
        wdx, wdy = c * dx - s * dy, s * dx + c * dy  # ray directions, world axes
        origin, direction = (ex, ey, ez), (wdx, wdy, dz)
        t_road, t_up = self._surface_range((0.0, lay.kerb), origin, direction)
        finite = np.isfinite(t_up)
        t_up = np.where(finite, t_up, 0.0)  # no inf x 0 below; ``finite`` says where it is
        t_road = np.where(finite, t_road, 0.0)
        up_x, up_y = ex + t_up * wdx, ey + t_up * wdy
        cls_up = np.full(n, _ROAD, dtype=np.int8)
        cls_up[finite] = lay.ground_class(up_x[finite], up_y[finite], bays=False)
        raised = finite & ((cls_up == _SIDEWALK) | (cls_up == _TERRAIN))
        rd_x, rd_y = ex + t_road * wdx, ey + t_road * wdy
        over_road = finite & ~raised
        cls_rd = np.full(n, _TERRAIN, dtype=np.int8)
        cls_rd[over_road] = lay.ground_class(rd_x[over_road], rd_y[over_road], bays=False)
        level = cls_rd == _ROAD  # parking bays are told apart later (``render``)
        kerb = over_road & ~level
        depth = np.where(raised, t_up, np.where(over_road & ~kerb, t_road, np.inf))
        owner = np.where(raised, cls_up, np.where(over_road & ~kerb, cls_rd, -1)).astype(np.int64)
        cos = np.abs(dz)
        k = np.flatnonzero(kerb)
        if len(k):
            kx, ky = (ex, ey) if len(poses) == 1 else (ex[k], ey[k])
            depth[k] = self._kerb_depth(t_up[k], t_road[k], wdx[k], wdy[k], kx, ky)
            owner[k] = _SIDEWALK
            cos[k] = 0.5
        x = np.where(raised, up_x, rd_x)
        y = np.where(raised, up_y, rd_y)
        if len(lay.waves):  # bumps: one fixed-point step from the planar hit (not on kerbs)
            on = np.flatnonzero(np.isfinite(depth) & ~kerb)
            sx, sy = lay.slope
            bump = lay.base_height(x[on], y[on]) - (sx * x[on] + sy * y[on])
            depth[on] += bump / (dz[on] - sx * wdx[on] - sy * wdy[on])
        return depth, owner, cos, x, y

    def _kerb_depth(
        self, t0: F64, t1: F64, wdx: F64, wdy: F64, ex: float | F64, ey: float | F64
    ) -> F64:
        """Range where rays that pass over the road at kerb height but land beside it meet the
        kerb face: bisection on the road boundary (rays are few, 16 steps give < 0.1 mm)."""
        lo, hi = t0.copy(), t1.copy()
        for _ in range(16):
            mid = 0.5 * (lo + hi)
            cls = self.layout.ground_class(ex + mid * wdx, ey + mid * wdy, bays=False)
            on_road = cls == _ROAD
            lo = np.where(on_road, mid, lo)
            hi = np.where(on_road, hi, mid)
        return hi

    def render(self, i: int, rng: np.random.Generator) -> _Scan:
        """Cast all rays of frame ``i`` (each sweep sector at its own time); noise, dropout and
        remission from ``rng``. Points are in the LiDAR frame of their own sector's time."""
        cfg, g = self.cfg, self.grid
        idx, mov = self._active(i)
        static = self._static_near(i)
        poses = np.array([self.ego.pose_at(i + float(f)) for f in self._sector_time])  # (K, 4)
        surfaces = None
        if cfg.foliage_free_path > 0 or cfg.facade_openings:
            surfaces = _Surfaces(
                rng=np.random.default_rng([self.seed, 5, i]),
                free_path=cfg.foliage_free_path,
                openings=cfg.facade_openings,
                foliage_sem=SEMANTIC["vegetation"],
                facade_sem=SEMANTIC["building"],
            )
        copies = None
        if len(poses) > 1:  # each sector's copies, cast in one go, each on its own columns
            world = self._frame_prims(static, idx, mov, float(i), None)
            prims, copies = self._sector_copies(world, idx, i, poses)
            ref = world
        else:
            prims = self._frame_prims(static, idx, mov, float(i), tuple(poses[0]))
            ref = prims
        n_rays = g.num_rays
        hits = _Hits(np.full(n_rays, np.inf), np.full(n_rays, -1, dtype=np.int64), np.zeros(n_rays))
        hits.depth[self._ego_block] = 0.0  # the ego car's body: range 0 beats every hit
        offsets = _cast(g, prims, hits, len(_GROUND_SEM), cfg.max_range, copies, surfaces)
        # the ground, on the rays where it can be nearer than the primitives and within range
        cand = np.flatnonzero(self._ground_rays & (hits.depth > self._ground_near))
        depth, owner, cos, gx, gy = self._ground(poses, cand)
        win = depth < hits.depth[cand]
        cand, gx, gy = cand[win], gx[win], gy[win]
        hits.depth[cand], hits.owner[cand], hits.cos[cand] = depth[win], owner[win], cos[win]
        tables = _owner_tables(ref, offsets, self.agents)
        rays = np.flatnonzero((hits.owner >= 0) & (hits.depth <= cfg.max_range))
        rays = rays[hits.depth[rays] >= cfg.min_range]
        t = hits.depth[rays]
        owner = hits.owner[rays]
        rho = tables["rho"][owner]
        marked = np.flatnonzero(owner == _ROAD)
        if len(marked):  # ground hits' world x, y: ``cand`` is sorted, ``rays`` too
            at = np.searchsorted(cand, rays[marked])
            mx, my = gx[at], gy[at]
            bay, lines = self.layout.road_details(mx, my)
            owner[marked[bay]] = _PARKING
            rho[marked[bay]] = _GROUND_RHO[_PARKING]
            rho[marked[lines]] = _MARKING_RHO
        # per-point draws and factors in float32 (dimensionless; ranges stay float64)
        cos = hits.cos[rays].astype(np.float32)
        rho32 = rho.astype(np.float32)
        t32 = t.astype(np.float32)
        ring = self._ring_drop32[rays // g.num_azimuth]
        p_drop = np.minimum(cfg.dropout * ring * (1.0 + np.square(t32 / cfg.max_range)), 0.95)
        if cfg.weak_return_level > 0:
            signal = (
                rho32
                * (_SIGNAL_FLOOR + (1.0 - _SIGNAL_FLOOR) * cos)
                * np.square(_SIGNAL_RANGE / t32)
            )
            p_drop = 1.0 - (1.0 - p_drop) * (1.0 - np.exp(signal * (-1.0 / cfg.weak_return_level)))
        keep = np.flatnonzero(rng.random(len(rays), dtype=np.float32) >= p_drop)
        rays, t, owner, rho32, cos, t32 = (
            rays[keep], t[keep], owner[keep], rho32[keep], cos[keep], t32[keep]
        )  # fmt: skip
        sem = tables["sem"][owner]
        noise = rng.standard_normal((2, len(rays)), dtype=np.float32)
        sigma: float | F64 = cfg.range_noise
        if cfg.foliage_free_path == 0:  # leaves as a solid surface: noisier
            sigma = np.where(sem == SEMANTIC["vegetation"], sigma + _FOLIAGE_NOISE, sigma)
        r = t + sigma * noise[0]
        k_inc = cfg.remission_incidence
        remission = rho32 * ((1.0 - k_inc) + k_inc * cos)
        remission *= 1.0 - (cfg.remission_falloff / cfg.max_range) * t32
        if cfg.remission_spread > 0:
            spread = cfg.remission_spread
            spread = spread * _SPREAD_SCALE[sem]  # (N,) per material
            remission *= np.exp(
                spread * rng.standard_normal(len(rays), dtype=np.float32) - 0.5 * spread * spread
            )
        remission += 0.015 * noise[1]
        np.clip(remission, 0.0, 1.0, out=remission)
        points = np.empty((len(rays), 4), dtype=np.float32)
        points[:, 0] = g.dx[rays] * r
        points[:, 1] = g.dy[rays] * r
        points[:, 2] = g.dz[rays] * r
        points[:, 3] = remission
        instance = tables["inst"][owner]
        boxes = self._boxes(i, idx, mov, instance)
        return _Scan(points, sem.astype(np.uint16), instance.astype(np.uint16), boxes)

    def _boxes(self, i: int, idx: I64, mov: Bool, instance: I64) -> Boxes:
        """Boxes of the agents ``idx (n,)`` within ``box_range`` of the sensor at frame ``i``, in
        the LiDAR frame; with sweep motion each as the sweep saw it (agent and ego at the time
        of the sector that looks at its centre)."""
        ex, ey, ez, eyaw = self.ego.pose(i)
        xy, z = self._positions(idx, float(i))
        dist = np.hypot(xy[:, 0] - ex, xy[:, 1] - ey) if len(idx) else np.zeros(0)
        sel = np.flatnonzero(dist <= self.cfg.box_range)
        idx, xy, z, mov = idx[sel], xy[sel], z[sel], mov[sel]
        when = np.zeros(len(idx))
        if len(self._sector_time) > 1 and len(idx):
            az = np.arctan2(xy[:, 1] - ey, xy[:, 0] - ex) - eyaw
            col = np.floor(np.mod(math.pi - az, 2 * math.pi) / self.grid.az_step).astype(np.int64)
            when = self._col_time[np.clip(col, 0, self.grid.num_azimuth - 1)]
            xy, z = self._positions(idx, i + when)
        counts = np.bincount(instance, minlength=len(self.agents) + 1)
        rows, names = [], []
        for j in range(len(idx)):
            a = self.agents[idx[j]]
            px, py, pz, pyaw = (
                self.ego.pose_at(i + float(when[j])) if when[j] else (ex, ey, ez, eyaw)
            )
            c, s = math.cos(pyaw), math.sin(pyaw)
            dx, dy = xy[j, 0] - px, xy[j, 1] - py
            zc = z[j] + a.size[2] / 2 - pz
            yaw = float(_wrap(np.array(a.yaw - pyaw)))
            rows.append([c * dx + s * dy, -s * dx + c * dy, zc, *a.size, yaw])
            names.append(a.cls)
        inst = idx + 1
        return Boxes(
            names=np.asarray(names, dtype=np.str_),
            boxes=np.asarray(rows, dtype=np.float64).reshape(-1, 7),
            instance=inst.astype(np.int64),
            moving=mov.astype(bool),
            num_points=counts[inst].astype(np.int64),
        )


def _owner_tables(
    prims: dict[int, _Prims], offsets: dict[int, int], agents: list[_Agent]
) -> dict[str, Any]:
    """Per-owner lookup tables (owners 0..3 are road, sidewalk, terrain, parking; then
    primitives)."""
    sem = [_GROUND_SEM]
    inst = [np.zeros(len(_GROUND_SEM), dtype=np.int64)]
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
    lanes = np.random.default_rng([seed, 9]).random(2) < cfg.bike_lane_share  # own stream
    main = _sample_street(rng, 0, 0.0, bool(lanes[0]))
    cross = _sample_street(rng, 1, 0.0, bool(lanes[1]))
    ego, junction = _ego_path(rng, cfg, main, cross)
    cross.center = junction
    margin = max(cfg.max_range, cfg.box_range) + 30.0
    main.lo, main.hi = float(ego.x.min()) - margin, max(float(ego.x.max()), junction) + margin
    main.junction, main.junction_half = junction, cross.half_width + cross.walk_w
    reach = float(np.abs(ego.y).max()) + margin
    cross.lo, cross.hi = -reach, reach
    cross.junction, cross.junction_half = main.center, main.half_width + main.walk_w
    layout = _Layout(main, cross, kerb=float(rng.uniform(0.10, 0.16)))
    # the realism features draw from their own streams: switching one leaves the rest alone
    layout.slope, layout.waves = _sample_terrain(
        np.random.default_rng([seed, 4]), cfg.terrain_slope, cfg.terrain_bumps
    )
    layout.bays, layout.thin_fences = cfg.parking_bays, cfg.thin_fences
    layout.verge, layout.gardens = cfg.verge_width, cfg.front_gardens
    layout.trees, layout.hedges = cfg.street_trees, cfg.hedge_share
    layout.shrubs = cfg.verge_shrubs
    ego.z = layout.base_height(ego.x, ego.y) + cfg.sensor_height
    builder = _PrimBuilder()
    obstacles = _build_static(rng, layout, builder, np.random.default_rng([seed, 6]))
    static = builder.build()
    _settle(static, layout)
    quiet = _quiet_windows(rng, cfg)
    agents = _AgentSampler(rng, cfg, layout, ego, obstacles, quiet).sample_all()
    tb = _PrimBuilder()
    for k, a in enumerate(agents):
        _template(a.cls, a.size, a.rho, k, tb)
    return _Scene(cfg, seed, layout, ego, static, agents, tb.build(), quiet)
