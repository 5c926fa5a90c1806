"""The static street scene: two streets meeting at a junction, ground classes and heights,
buildings, vegetation, fences, lamps and signs (world frame: z up, road at z = 0, metres)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from bevmtl.data.labels import SEMANTIC
from bevmtl.data.synth.config import F64, Bool
from bevmtl.data.synth.raycast import _ELL, _PrimBuilder, _Prims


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


_ROAD, _SIDEWALK, _TERRAIN, _PARKING = 0, 1, 2, 3
_GROUND_SEM = np.array(
    [SEMANTIC["road"], SEMANTIC["sidewalk"], SEMANTIC["terrain"], SEMANTIC["parking"]]
)
#: Albedo of road, sidewalk, terrain, parking: KITTI means 0.26, 0.30, 0.37 (seq 08) after the
#: grazing-incidence factor of about 0.83 (``SynthConfig.remission_incidence``).
_GROUND_RHO = np.array([0.345, 0.39, 0.47, 0.36])
_MARKING_RHO = 0.68
_BAY_PERIOD, _BAY_SHARE = 48.0, 0.6  # m; parking-lane stretches with bays
_FOOTING = 0.3  # m; static structures reach this far below the terrain (no gaps on slopes)


@dataclass
class _Layout:
    """The two streets, the kerb height and the terrain (metres, world frame).

    The terrain's base height is ``slope . (x, y)`` plus waves ``amp * sin(kx x + ky y + phase)``
    (``waves (K, 4)`` rows ``kx, ky, phase, amp``; rad/m, rad, m); the road lies on it and
    sidewalks and terrain ``kerb`` higher. ``bays``: parking-lane stretches are parking;
    ``thin_fences``: fences are posts and rails. ``verge``: grass strip between the kerb and
    the sidewalk (metres). ``gardens``, ``trees``, ``hedges``: share of buildings behind a front
    garden, chance of a tree per kerb-side slot, chance of a hedge per gap between buildings,
    share of verge stretches with shrubs (``SynthConfig.front_gardens``, ``street_trees``,
    ``hedge_share``, ``verge_shrubs``).
    """

    main: _Street
    cross: _Street
    kerb: float
    slope: tuple[float, float] = (0.0, 0.0)
    waves: F64 = field(default_factory=lambda: np.zeros((0, 4)))
    bays: bool = False
    thin_fences: bool = False
    verge: float = 0.0
    gardens: float = 0.0
    trees: float = 0.45
    hedges: float = 0.0
    shrubs: float = 0.0

    @property
    def flat(self) -> bool:
        return self.slope == (0.0, 0.0) and not len(self.waves)

    def base_height(self, x: Any, y: Any) -> Any:
        """Terrain base height at world ``x, y`` (same shapes), metres."""
        h = self.slope[0] * x + self.slope[1] * y
        if not len(self.waves):
            return h
        # the waves in float32: errors of about 1e-5 m at 1 km
        x32, y32 = np.asarray(x, dtype=np.float32), np.asarray(y, dtype=np.float32)
        bumps = np.zeros(x32.shape, dtype=np.float32)
        for kx, ky, phase, amp in self.waves.astype(np.float32):
            bumps += amp * np.sin(kx * x32 + ky * y32 + phase)
        return h + bumps

    def base_gradient(self, x: F64, y: F64) -> tuple[F64, F64]:
        """``(dh/dx, dh/dy)`` of the base height at world ``x, y (N,)``, metres per metre."""
        gx = np.full(x.shape, self.slope[0])
        gy = np.full(x.shape, self.slope[1])
        for kx, ky, phase, amp in self.waves:
            c = amp * np.cos(kx * x + ky * y + phase)
            gx = gx + kx * c
            gy = gy + ky * c
        return gx, gy

    def ground_class(self, x: F64, y: F64, bays: bool = True) -> npt.NDArray[np.int8]:
        """``_ROAD``, ``_SIDEWALK``, ``_TERRAIN`` or ``_PARKING`` (unless not ``bays``) at world
        points ``(N,)``."""
        ay = np.abs(y - self.main.center)
        ax = np.abs(x - self.cross.center)
        road = (ay <= self.main.half_width) | (ax <= self.cross.half_width)
        walk = (ay <= self.main.half_width + self.main.walk_w) | (
            ax <= self.cross.half_width + self.cross.walk_w
        )
        out = np.full(x.shape, _TERRAIN, dtype=np.int8)
        out[walk] = _SIDEWALK
        if self.verge > 0:
            verge = (ay <= self.main.half_width + self.verge) | (
                ax <= self.cross.half_width + self.verge
            )
            out[verge] = _TERRAIN
        out[road] = _ROAD
        if self.bays and bays:
            on = np.flatnonzero(road)
            out[on[self._bay(x[on], y[on])]] = _PARKING
        return out

    def road_details(self, x: F64, y: F64) -> tuple[Bool, Bool]:
        """``bay (N,)`` and ``lane_marking (N,)`` of world road points ``(N,)`` (metres) at once,
        each street's work done only on the points near its bays and lines."""
        bay = np.zeros(x.shape, dtype=bool)
        marks = np.zeros(x.shape, dtype=bool)
        for st, other in ((self.main, self.cross), (self.cross, self.main)):
            u = np.abs(st.lateral(x, y))
            near = np.flatnonzero((u < 0.07) | (np.abs(u - st.lane_w) < 0.06))
            if len(near):
                a, un = st.along(x[near], y[near]), u[near]
                inside = np.abs(a - st.junction) > other.half_width
                centre = (un < 0.07) & (np.mod(a, 6.0) < 3.0)
                edge = np.abs(un - st.lane_w) < 0.06
                marks[near] |= inside & (centre | edge)
            if not self.bays:
                continue
            lane = np.flatnonzero((u >= st.lane_w + st.bike_w) & (u <= st.half_width))
            if len(lane):
                a = st.along(x[lane], y[lane])
                away = np.abs(a - st.junction) > other.half_width + other.walk_w
                stretch = np.mod(a - st.junction, _BAY_PERIOD) < _BAY_SHARE * _BAY_PERIOD
                bay[lane] |= away & stretch
        if self.bays:  # lines between the bays, every 6 m
            on = np.flatnonzero(bay)
            for st in (self.main, self.cross):
                marks[on] |= np.mod(st.along(x[on], y[on]), 6.0) < 0.1
        return bay, marks

    def _bay(self, x: F64, y: F64) -> Bool:
        """Whether world points ``(N,)`` lie in a parking bay of either street."""
        bay = np.zeros(x.shape, dtype=bool)
        for st, other in ((self.main, self.cross), (self.cross, self.main)):
            a, u = st.along(x, y), np.abs(st.lateral(x, y))
            lane = (u >= st.lane_w + st.bike_w) & (u <= st.half_width)
            away = np.abs(a - st.junction) > other.half_width + other.walk_w
            stretch = np.mod(a - st.junction, _BAY_PERIOD) < _BAY_SHARE * _BAY_PERIOD
            bay |= lane & away & stretch
        return bay

    def ground_height(self, x: F64, y: F64) -> F64:
        """Ground surface height at world ``x, y (N,)`` (kerb on raised classes), metres."""
        raised = np.isin(self.ground_class(x, y), (_SIDEWALK, _TERRAIN))
        flat = np.where(raised, self.kerb, 0.0)
        return flat if self.flat else flat + self.base_height(x, y)

    def lane_marking(self, x: F64, y: F64, bay: Bool | None = None) -> Bool:
        """Dashed centre lines and solid lane edges of both streets, outside the junction, at
        world points ``(N,)`` (metres); ``bay (N,)``: ``_bay`` of the points if known."""
        marks = np.zeros(x.shape, dtype=bool)
        for st, other in ((self.main, self.cross), (self.cross, self.main)):
            a, u = st.along(x, y), np.abs(st.lateral(x, y))
            inside = np.abs(a - st.junction) > other.half_width
            centre = (u < 0.07) & (np.mod(a, 6.0) < 3.0)
            edge = np.abs(u - st.lane_w) < 0.06
            marks |= inside & (centre | edge)
        if self.bays:  # lines between the bays, every 6 m
            bay = self._bay(x, y) if bay is None else bay
            for st in (self.main, self.cross):
                marks |= bay & (np.mod(st.along(x, y), 6.0) < 0.1)
        return marks


def _sample_terrain(
    rng: np.random.Generator, slope: float, bumps: float
) -> tuple[tuple[float, float], F64]:
    """A planar slope of gradient up to ``slope`` in a random direction and 3 waves of 6-40 m
    wavelength whose amplitudes add up to about ``bumps`` metres."""
    grad = float(rng.uniform(0.3, 1.0)) * slope
    direction = float(rng.uniform(0, 2 * math.pi))
    waves = np.zeros((0, 4))
    if bumps > 0:
        k = 2 * math.pi / rng.uniform(6.0, 40.0, 3)
        angle = rng.uniform(0, 2 * math.pi, 3)
        amp = bumps * rng.uniform(0.2, 0.45, 3)
        waves = np.stack(
            [k * np.cos(angle), k * np.sin(angle), rng.uniform(0, 2 * math.pi, 3), amp], axis=1
        )
    return (grad * math.cos(direction), grad * math.sin(direction)), waves


def _settle(prims: dict[int, _Prims], lay: _Layout) -> None:
    """Put world-frame static primitives on the terrain (in place): lift each by the base height
    at its centre; boxes and cylinders standing on the ground reach ``_FOOTING`` below it."""
    if lay.flat:
        return
    for kind, p in prims.items():
        if not len(p):
            continue
        lift = lay.base_height(p.center[:, 0], p.center[:, 1])
        if kind != _ELL:
            bottom = p.center[:, 2] - p.half[:, 2]
            grounded = np.abs(bottom - lay.kerb) < 0.05
            p.half[grounded, 2] += _FOOTING / 2
            p.center[grounded, 2] -= _FOOTING / 2
        p.center[:, 2] += lift


def _sample_street(
    rng: np.random.Generator, axis: int, center: float, bike_lane: bool = True
) -> _Street:
    """A street's cross-section (metres): a lane per direction, a bike lane (without one the
    kerb is 1.2-1.6 m nearer the traffic), parking, sidewalk."""
    lane_w, bike_w = float(rng.uniform(3.0, 3.5)), float(rng.uniform(1.2, 1.6))
    park_w, walk_w = float(rng.uniform(2.0, 2.4)), float(rng.uniform(3.0, 4.5))
    return _Street(
        axis=axis,
        center=center,
        lane_w=lane_w,
        bike_w=bike_w if bike_lane else 0.0,
        park_w=park_w,
        walk_w=walk_w,
    )


# ----------------------------------------------------------------------------- static scene


def _build_static(
    rng: np.random.Generator, lay: _Layout, out: _PrimBuilder, veg: np.random.Generator
) -> F64:
    """Buildings, vegetation, fences, lamps and signs along both streets (world frame); ``veg``
    draws the front gardens and hedges (their own stream).

    Returns ``(K, 4)`` footprints ``xmin, xmax, ymin, ymax`` of poles and trunks on the sidewalks,
    which walking agents must avoid.
    """
    obstacles: list[tuple[float, float, float, float]] = []
    for st, other in ((lay.main, lay.cross), (lay.cross, lay.main)):
        for side in (1, -1):
            _frontage(rng, lay, st, other, side, out, veg)
            obstacles += _furniture(rng, lay, st, other, side, out, veg)
    return np.asarray(obstacles, dtype=np.float64).reshape(-1, 4)


def _frontage(
    rng: np.random.Generator,
    lay: _Layout,
    st: _Street,
    other: _Street,
    side: int,
    out: _PrimBuilder,
    veg: np.random.Generator,
) -> None:
    """Buildings with gaps along one side of a street; bushes, hedges, trees and fences in the
    gaps; front gardens (grass behind a hedge) before some buildings (world frame, metres)."""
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
                if veg.random() < lay.hedges:
                    _hedge(veg, lay, st, side, a, min(a + gap, seg_hi), front + 2.6, out)
                a += gap
                continue
            length = min(float(rng.uniform(8.0, 28.0)), seg_hi - a)
            depth, height = float(rng.uniform(8.0, 16.0)), float(rng.uniform(4.5, 22.0))
            setback = float(rng.uniform(0.0, 2.5))
            garden = veg.random() < lay.gardens
            if garden:  # grass (terrain) behind a hedge along the back of the sidewalk
                setback = float(veg.uniform(3.0, 9.0))
                _hedge(veg, lay, st, side, a, a + length, front + 0.6, out)
            u = side * (front + setback + depth / 2)
            x, y = st.world(a + length / 2, u)
            rho = float(rng.uniform(0.32, 0.55))
            out.box(
                (x, y, base + height / 2),
                (length, depth, height),
                heading,
                SEMANTIC["building"],
                rho,
            )
            if not garden and setback > 1.3 and rng.random() < 0.5:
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
        if lay.thin_fences:
            _thin_fence(lay, st, side * (front + 0.3), a0, a1, h, out)
        else:
            out.box(
                (x, y, lay.kerb + h / 2),
                (a1 - a0, 0.08, h),
                st.heading(1),
                SEMANTIC["fence"],
                0.3,
            )
    for _ in range(int(rng.integers(0, 3))):
        a = float(rng.uniform(a0, a1))
        _tree(rng, lay, *st.world(a, side * (front + rng.uniform(2.0, 7.0))), out)
    _bush_row(rng, lay, st, side, a0, a1, front + 1.2, 1.0, out)


def _hedge(
    rng: np.random.Generator,
    lay: _Layout,
    st: _Street,
    side: int,
    a0: float,
    a1: float,
    u_front: float,
    out: _PrimBuilder,
) -> None:
    """A trimmed hedge along ``a0..a1`` of ``st``: one box 0.7-1.2 m deep and 1.4-2.6 m high
    (porous like foliage, ``SynthConfig.foliage_free_path``), its street-side face ``u_front``
    metres from the centre line (world frame)."""
    if a1 - a0 < 1.0:
        return
    height = float(rng.uniform(1.4, 2.6))
    depth = float(rng.uniform(0.7, 1.2))
    rho = float(rng.uniform(0.28, 0.52))
    x, y = st.world((a0 + a1) / 2, side * (u_front + depth / 2))
    out.box(
        (x, y, lay.kerb + height / 2),
        (a1 - a0 - 0.4, depth, height),
        st.heading(1),
        SEMANTIC["vegetation"],
        rho,
    )


def _shrubs(
    rng: np.random.Generator,
    lay: _Layout,
    st: _Street,
    side: int,
    a0: float,
    a1: float,
    out: _PrimBuilder,
) -> None:
    """Low shrubs (0.6-1.3 m high) along ``a0..a1`` in the verge of ``st`` (world frame,
    metres), within it: semi-axes across at most half the verge."""
    u_mid = st.half_width + lay.verge / 2
    a = a0
    while a < a1 - 0.6:
        semi_a = float(rng.uniform(0.4, 0.9))
        semi_u = float(rng.uniform(0.25, max(0.3, lay.verge / 2 - 0.05)))
        semi_z = float(rng.uniform(0.3, 0.65))
        x, y = st.world(a + semi_a, side * u_mid)
        rho = float(rng.uniform(0.28, 0.52))
        out.ellipsoid(
            (x, y, lay.kerb + semi_z * 0.9),
            (semi_a, semi_u, semi_z),
            st.heading(1),
            SEMANTIC["vegetation"],
            rho,
        )
        a += 2 * semi_a + float(rng.uniform(0.0, 1.0))


def _thin_fence(
    lay: _Layout, st: _Street, u: float, a0: float, a1: float, height: float, out: _PrimBuilder
) -> None:
    """A fence of posts (4 cm radius, about every 2.5 m) and three rails (5 x 6 cm) along
    ``a0..a1`` at lateral ``u`` of ``st`` (world frame, metres); rays pass between them."""
    n_posts = max(2, round((a1 - a0) / 2.5) + 1)
    for a in np.linspace(a0 + 0.05, a1 - 0.05, n_posts):
        x, y = st.world(float(a), u)
        out.cylinder(x, y, lay.kerb, lay.kerb + height, 0.04, SEMANTIC["fence"], 0.3)
    x, y = st.world((a0 + a1) / 2, u)
    for z in (0.12, 0.55 * height, height - 0.03):
        out.box((x, y, lay.kerb + z), (a1 - a0, 0.05, 0.06), st.heading(1), SEMANTIC["fence"], 0.3)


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
        out.ellipsoid(center, (semi_a, semi_u, semi_z), st.heading(1), SEMANTIC["vegetation"], 0.38)
        a += 2 * semi_a + float(rng.uniform(0.0, 3.0))


def _tree(rng: np.random.Generator, lay: _Layout, x: float, y: float, out: _PrimBuilder) -> None:
    """Trunk cylinder plus ellipsoid crown (albedo 0.3-0.52); the crown starts >= 1.6 m above the
    ground (world frame, metres)."""
    r = float(rng.uniform(0.12, 0.25))
    crown_r, crown_h = float(rng.uniform(1.2, 2.8)), float(rng.uniform(1.3, 2.8))
    trunk_h = float(rng.uniform(1.6, 2.6)) + 0.4 * crown_h
    crown_z = lay.kerb + trunk_h + 0.6 * crown_h
    leaf_rho = float(rng.uniform(0.3, 0.52))
    out.cylinder(x, y, lay.kerb, crown_z, r, SEMANTIC["trunk"], 0.43)
    semi = (crown_r, crown_r * float(rng.uniform(0.8, 1.0)), crown_h)
    out.ellipsoid(
        (x, y, crown_z), semi, float(rng.uniform(0, math.pi)), SEMANTIC["vegetation"], leaf_rho
    )


def _furniture(
    rng: np.random.Generator,
    lay: _Layout,
    st: _Street,
    other: _Street,
    side: int,
    out: _PrimBuilder,
    veg: np.random.Generator,
) -> list[tuple[float, float, float, float]]:
    """Trees (``lay.trees`` of the slots), street lamps and traffic signs in a band 0.45-0.8 m
    behind the kerb, and shrubs in the verge between them (``lay.shrubs`` of the stretches;
    ``veg`` draws them): world frame, metres."""
    obstacles = []
    keep = other.half_width + other.walk_w + 1.5
    a = st.lo + float(rng.uniform(0.0, 8.0))
    while a < st.hi:
        a_here, a = a, a + float(rng.uniform(7.0, 16.0))
        if abs(a_here - st.junction) < keep:
            continue
        if lay.verge > 0.5 and veg.random() < lay.shrubs and abs(a - st.junction) >= keep:
            _shrubs(veg, lay, st, side, a_here + 1.0, a - 1.0, out)
        x, y = st.world(a_here, side * (st.half_width + rng.uniform(0.45, 0.8)))
        kind = rng.random()
        rest = (kind - lay.trees) / max(1.0 - lay.trees, 1e-9)  # lamps, signs, nothing: 20/15/20
        if kind < lay.trees:
            _tree(rng, lay, x, y, out)
            r = 0.3
        elif rest < 20 / 55:
            _lamp(rng, lay, st, side, x, y, out)
            r = 0.15
        elif rest < 35 / 55:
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
        x, y, lay.kerb, lay.kerb + h, float(rng.uniform(0.07, 0.12)), SEMANTIC["pole"], 0.32
    )
    # arm reaching over the parking lane
    ax, ay = st.world(st.along(x, y), st.lateral(x, y) - side * 0.7)
    out.box((ax, ay, lay.kerb + h - 0.1), (0.25, 1.4, 0.15), st.heading(1), SEMANTIC["pole"], 0.32)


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
        x, y, lay.kerb, lay.kerb + h, float(rng.uniform(0.035, 0.05)), SEMANTIC["pole"], 0.32
    )
    size = float(rng.uniform(0.6, 0.75))
    # plate faces the traffic of its side (normal along the street), retro-reflective
    out.box(
        (x, y, lay.kerb + h + size / 2),
        (0.04, size, size),
        st.heading(1),
        SEMANTIC["traffic-sign"],
        0.7,
    )
