"""Primitives (yaw-oriented boxes, vertical cylinders, ellipsoids) and their vectorised
intersection with the ray grid (LiDAR frame, metres)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from bevmtl.data.synth.config import F64, I64, Bool
from bevmtl.data.synth.sensor import _RayGrid

_EPS_T = 1e-6  # m; hits closer than this along a ray are ignored (ray starts inside a surface)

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


def _ray_pairs(
    grid: _RayGrid,
    prims: _Prims,
    kind: int,
    max_range: float,
    cols: tuple[I64, I64] | None = None,
) -> tuple[I64, I64]:
    """``(prim, ray)`` index pairs of the rays inside each primitive's angular window.

    Rows are the beams whose elevation lies between the lowest and highest elevation the
    primitive can subtend; columns the contiguous (wrapping) azimuth interval, one column of
    margin on each side; with ``cols = (c0, c1)`` (``(P,)`` each) only primitive j's columns
    ``c0[j] <= c < c1[j]`` (its sweep sector).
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
    if cols is not None:
        return _sector_pairs(grid, row0, n_rows, col0, n_cols, cols)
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


def _sector_pairs(
    grid: _RayGrid, row0: I64, n_rows: I64, col0: I64, n_cols: I64, cols: tuple[I64, I64]
) -> tuple[I64, I64]:
    """Pairs of primitives' windows (``row0, n_rows, col0, n_cols (P,)``; columns may wrap)
    clipped to the columns ``cols[0] <= c < cols[1]`` (``(P,)`` each): at most two pieces per
    window."""
    n_az = grid.num_azimuth
    c0, c1 = cols
    starts, lengths = [], []
    for shift in (0, n_az):  # the window unwrapped, against the sector and its copy one turn on
        lo = np.maximum(col0, c0 + shift)
        hi = np.minimum(col0 + n_cols, c1 + shift)
        starts.append(lo - shift)
        lengths.append(np.maximum(hi - lo, 0))
    prim_all = np.tile(np.arange(len(row0)), 2)
    start = np.concatenate(starts)
    width = np.concatenate(lengths)
    counts = np.tile(n_rows, 2) * width
    total = int(counts.sum())
    if total == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    piece = np.repeat(np.arange(len(counts)), counts)
    first = np.cumsum(counts) - counts
    local = np.arange(total, dtype=np.int64) - np.repeat(first, counts)
    row_off, col_off = np.divmod(local, width[piece])
    ray = (np.tile(row0, 2)[piece] + row_off) * n_az + start[piece] + col_off
    return prim_all[piece], ray


def _hit_boxes(grid: _RayGrid, prims: _Prims, prim: I64, ray: I64) -> tuple[I64, F64, F64]:
    """Slab test of yaw-oriented boxes in each box's frame.

    Returns the pair indices that hit, the range ``t`` (metres) and ``|cos|`` of the incidence
    angle at the hit face.
    """
    sel, t, _, cos = _box_spans(grid, prims, prim, ray)
    return sel, t, cos


def _box_spans(grid: _RayGrid, prims: _Prims, prim: I64, ray: I64) -> tuple[I64, F64, F64, F64]:
    """Like ``_hit_boxes``, with the exit range ``t_out`` (metres) after the entry."""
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
    return sel, t, t_far[sel], np.abs(d_face)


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
    sel, t, _, cos = _ellipsoid_spans(grid, prims, prim, ray)
    return sel, t, cos


def _ellipsoid_spans(
    grid: _RayGrid, prims: _Prims, prim: I64, ray: I64
) -> tuple[I64, F64, F64, F64]:
    """Like ``_hit_ellipsoids``, with the exit range ``t_out`` (metres) after the entry."""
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
    root = np.sqrt(np.maximum(disc, 0.0))
    t = (-qb - root) / qa
    sel = np.flatnonzero((disc >= 0) & (t > _EPS_T))
    t_out = ((-qb[sel] + root[sel]) / qa[sel]).astype(np.float64)
    t = t[sel]
    # normal in the local frame ~ p_unit / semi
    nx = (ox[sel] + t * ux[sel]) / sa[sel]
    ny = (oy[sel] + t * uy[sel]) / sb[sel]
    nz = (oz[sel] + t * uz[sel]) / sc[sel]
    cos = np.abs(nx * lx[sel] + ny * ly[sel] + nz * dz[sel]) / np.sqrt(nx * nx + ny * ny + nz * nz)
    return sel, t, t_out, cos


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


@dataclass
class _Surfaces:
    """Surfaces that are not solid (``_cast``): foliage (ellipsoids of ``foliage_sem``) with a
    mean free path ``free_path`` (metres, 0: solid) and building facades (boxes of
    ``facade_sem``) with windows when ``openings``; random draws from ``rng``."""

    rng: np.random.Generator
    free_path: float
    openings: bool
    foliage_sem: int
    facade_sem: int


#: Windows: floors of 3.2 m, panes from 0.9 to 2.3 m above each floor, 1.4 m wide every 2.8 m,
#: recessed 0.2 m; a ray on a pane passes through the glass (no return) with this probability.
_FLOOR, _PANE_Z, _PANE_PERIOD, _PANE_W, _RECESS, _GLASS_PASS = 3.2, (0.9, 2.3), 2.8, 1.4, 0.2, 0.6
NO_RETURN = -2  # owner of rays absorbed by glass (``_Hits.owner``)


def _foliage(
    grid: _RayGrid, p: _Prims, prim: I64, ray: I64, surf: _Surfaces, kind: int = _ELL
) -> tuple[I64, F64, F64]:
    """Ellipsoid (or box: hedges) hits where foliage scatters: each ray travels an exponential
    distance (mean ``free_path``, metres) into the crown and returns there, or passes if that is
    beyond the exit. Solid primitives (other semantics) keep their surface hit."""
    spans = _box_spans if kind == _BOX else _ellipsoid_spans
    sel, t, t_out, cos = spans(grid, p, prim, ray)
    leafy = np.flatnonzero(p.sem[prim[sel]] == surf.foliage_sem)
    depth = t[leafy] + surf.rng.exponential(surf.free_path, len(leafy))
    keep = np.ones(len(sel), dtype=bool)
    keep[leafy] = depth < t_out[leafy]
    t[leafy] = depth
    return sel[keep], t[keep], cos[keep]


def _facade_glass(
    grid: _RayGrid, p: _Prims, prim: I64, ray: I64, t: F64, cos: F64, surf: _Surfaces
) -> tuple[F64, Bool]:
    """Box hits ``(prim, ray) (n,)`` at range ``t`` on building walls that meet a window pane:
    recessed by ``_RECESS`` (ray range grows by ``_RECESS / cos``, at most 1 m), or through the
    glass. Returns the new ranges ``(n,)`` and which rays are absorbed ``(n,)``."""
    out_t, through = t.copy(), np.zeros(len(t), dtype=bool)
    on_wall = np.flatnonzero(p.sem[prim] == surf.facade_sem)
    if len(on_wall) == 0:
        return out_t, through
    prim, ray, t, cos = prim[on_wall], ray[on_wall], t[on_wall], cos[on_wall]
    c, s = np.cos(p.yaw[prim]), np.sin(p.yaw[prim])
    qx = t * grid.dx[ray] - p.center[prim, 0]
    qy = t * grid.dy[ray] - p.center[prim, 1]
    lx, ly = c * qx + s * qy, -s * qx + c * qy
    lz = t * grid.dz[ray] - p.center[prim, 2]
    hx, hy, hz = p.half[prim].T
    on_x = np.abs(lx) / hx > np.abs(ly) / hy  # on a face normal to the box's x (its ends)
    along = np.where(on_x, ly + hy, lx + hx)  # metres along the face, from its corner
    width = np.where(on_x, 2 * hy, 2 * hx)
    height = lz + hz  # above the box's bottom
    vertical = np.abs(lz) < hz - 1e-6
    phase = np.mod(hx * 7.13 + hy * 3.71 + hz * 1.37, 1.0) * _PANE_PERIOD  # fixed per building
    in_row = (np.mod(height, _FLOOR) > _PANE_Z[0]) & (np.mod(height, _FLOOR) < _PANE_Z[1])
    in_col = np.mod(along + phase, _PANE_PERIOD) < _PANE_W
    inside = (along > 0.6) & (along < width - 0.6) & (height < 2 * hz - 1.0)
    pane = vertical & in_row & in_col & inside
    glass = pane & (surf.rng.random(len(t)) < _GLASS_PASS)
    recess = np.minimum(_RECESS / np.maximum(cos, 0.2), 1.0)
    out_t[on_wall] = np.where(pane & ~glass, t + recess, t)
    through[on_wall] = glass
    return out_t, through


def _cast(
    grid: _RayGrid,
    prims: dict[int, _Prims],
    hits: _Hits,
    first_owner: int,
    max_range: float,
    copies: dict[int, tuple[int, I64, I64, I64]] | None = None,
    surfaces: _Surfaces | None = None,
) -> dict[int, int]:
    """Intersect LiDAR-frame primitives with the ray grid and keep the nearest hit per ray.

    ``hits`` (already holding e.g. the ground) is updated in place. Primitive ``j`` of kind ``k``
    gets owner id ``offsets[k] + j`` with offsets counted from ``first_owner``; returns offsets.
    ``copies``: per kind ``(P, original (C,), c0 (C,), c1 (C,))`` when ``prims`` holds C copies
    of P primitives (as each sweep sector sees them): copy j is of primitive ``original[j]``,
    casts only the columns ``c0[j] <= c < c1[j]`` and owner ids count the P originals.
    ``surfaces`` makes foliage porous and puts windows in facades (absorbed rays get owner
    ``NO_RETURN``).
    """
    offsets: dict[int, int] = {}
    found: list[tuple[int, I64, F64, I64, F64, I64]] = []
    next_owner = first_owner
    for kind in _KINDS:
        p = prims[kind]
        offsets[kind] = next_owner
        cols = None
        original = None
        if copies is not None:
            base, original, c0, c1 = copies[kind]
            cols = (c0, c1)
        else:
            base = len(p)
        next_owner += base
        if len(p) == 0:
            continue
        prim, ray = _ray_pairs(grid, p, kind, max_range, cols)
        owner_of = offsets[kind]
        if kind != _CYL and surfaces is not None and surfaces.free_path > 0:
            sel, t, cos = _foliage(grid, p, prim, ray, surfaces, kind)
        else:
            sel, t, cos = _HITTERS[kind](grid, p, prim, ray)
        ray_hit = ray[sel]
        owner = (prim[sel] if original is None else original[prim[sel]]) + owner_of
        np.minimum.at(hits.depth, ray_hit, t)
        found.append((kind, ray_hit, t, owner, cos, prim[sel]))
    for kind, ray_hit, t, owner, cos, prim in found:
        win = np.flatnonzero(t == hits.depth[ray_hit])
        ray_w, owner_w, cos_w = ray_hit[win], owner[win], cos[win]
        if kind == _BOX and surfaces is not None and surfaces.openings:
            # windows only where the facade is the nearest hit: a recess (< 1 m) deepens it
            t_w, through = _facade_glass(
                grid, prims[kind], prim[win], ray_w, t[win], cos_w, surfaces
            )
            hits.depth[ray_w] = t_w
            owner_w = np.where(through, NO_RETURN, owner_w)
        hits.owner[ray_w] = owner_w
        hits.cos[ray_w] = cos_w
    return offsets
