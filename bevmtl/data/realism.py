"""How close synthetic scans come to real ones: per-dataset statistics and overlap scores.

Statistics of one scan (``scan_statistics``), pooled over the scans of a sequence folder
(``dataset_statistics``, ``pool``), and a comparison of two such pools (``compare``) as rows of a
markdown table (``format_table``). Everything is plain, vectorised numpy.

Coordinates are in the scan's LiDAR frame (x forward, y left, z up, metres; KITTI velodyne).

What is measured
----------------
* Points per scan.
* Points per ring. The ring (laser index, 0 = top beam, 63 = bottom beam) is estimated from the
  elevation angle ``asin(z / r)``: the elevation axis is cut into ``NUM_RINGS`` bins at the
  midpoints between the nominal HDL-64E beam elevations (``hdl64e_elevations``: an upper block of
  32 beams 1/3 deg apart from +2.0 deg, a 0.5 deg gap, a lower block of 32 beams 0.518 deg apart
  down to -24.9 deg); points above the top or below the bottom beam go to ring 0 or 63. The same
  estimator is used for every dataset. Real KITTI elevations spread by about 0.4 deg (1 sigma)
  within one laser (the lasers sit off the sensor origin and KITTI is motion-corrected), so on
  real scans the estimate smears points over neighbouring rings, mostly in the denser upper block.
* Missing returns: the share of empty cells of a ``NUM_RINGS x NUM_AZIMUTH_BINS`` (64 x 2048)
  range image, per ring. Column ``c`` covers azimuths ``pi - [c, c + 1) * 2 pi / 2048`` (the
  synthetic sensor's convention). A spinning HDL-64E fires about 2000 times per turn at 10 Hz,
  so even a scan without a single lost return leaves a few per cent of its 2048 columns empty.
* Range histogram, ``sqrt(x^2 + y^2 + z^2)`` in 0-80 m (1 m bins); farther points are counted
  in ``beyond_range`` only.
* Height histogram of non-ground points (z, metres, -3..5 m in 0.1 m bins, values clipped to the
  edge bins). Non-ground by labels: a labelled point (raw id not 0/1) outside ``GROUND_IDS``. By
  rule (every dataset, labelled or not): ``z > NON_GROUND_Z`` (-1.4 m; the sensor is 1.73 m above
  the road). ``compare`` uses the labels where both datasets have them, else the rule for both.
* Remission histogram (0..1 in 0.05 bins, edges offset by half a KITTI quantum of 0.01 so that
  quantised values never sit on an edge), overall and per label group (``GROUPS``).
* Share of points per label group (ground, vegetation, building, vehicle, other, unlabeled).

Scores (``compare``): the histogram intersection ``sum_i min(p_i, q_i)`` of the two normalised
histograms (1 = identical, 0 = disjoint); points per scan as the relative difference
``(synthetic - real) / real``. Goals (issue 14): every overlap >= ``OVERLAP_GOAL`` (0.8), points
per scan within ``POINTS_GOAL`` (10 %).
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from bevmtl.data.labels import SEMANTIC
from bevmtl.data.semantickitti import SemanticKITTISequence
from bevmtl.data.synth.sensor import beam_elevations
from bevmtl.errors import BEVMTLError

__all__ = [
    "GROUND_IDS",
    "GROUPS",
    "NON_GROUND_Z",
    "NUM_AZIMUTH_BINS",
    "NUM_RINGS",
    "OVERLAP_GOAL",
    "POINTS_GOAL",
    "Histogram",
    "RealismError",
    "RealismStatistics",
    "Row",
    "azimuth_bins",
    "compare",
    "dataset_statistics",
    "empty_cells_per_ring",
    "estimate_rings",
    "format_table",
    "hdl64e_elevations",
    "histogram_overlap",
    "pool",
    "scan_statistics",
]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

NUM_RINGS = 64
NUM_AZIMUTH_BINS = 2048
#: Non-ground rule for unlabelled scans: z above this [m, LiDAR frame] (road at about -1.73 m).
NON_GROUND_Z = -1.4
OVERLAP_GOAL = 0.8
POINTS_GOAL = 0.10

RANGE_EDGES = np.linspace(0.0, 80.0, 81)  # m, 1 m bins
HEIGHT_EDGES = np.linspace(-3.0, 5.0, 81)  # m, 0.1 m bins
#: Horizontal range of the near field, where the ego car's own blind zone ends (KITTI: 3.7-4.6 m
#: ahead and to the sides) and the densest ground rings lie; 0.25 m bins.
NEAR_EDGES = np.linspace(0.0, 10.0, 41)
REMISSION_EDGES = np.linspace(0.0, 1.0, 21) - 0.005  # 0.05 bins, half a 0.01 quantum off

_S = SEMANTIC
#: Raw SemanticKITTI ids of each label group; a labelled id in none of them is "other".
GROUPS: dict[str, tuple[int, ...]] = {
    "ground": (
        _S["road"],
        _S["parking"],
        _S["sidewalk"],
        _S["other-ground"],
        _S["lane-marking"],
        _S["terrain"],
    ),
    "vegetation": (_S["vegetation"], _S["trunk"]),
    "building": (_S["building"],),
    "vehicle": (
        _S["car"],
        _S["bicycle"],
        _S["bus"],
        _S["motorcycle"],
        16,  # on-rails
        _S["truck"],
        _S["other-vehicle"],
        _S["moving-car"],
        _S["moving-on-rails"],
        _S["moving-bus"],
        _S["moving-truck"],
        _S["moving-other-vehicle"],
    ),
}
GROUND_IDS: tuple[int, ...] = GROUPS["ground"]
_UNLABELED_IDS = (_S["unlabeled"], _S["outlier"])
#: Groups of the share rows, in table order (``other``: labelled, in no group).
_SHARE_GROUPS = (*GROUPS, "other", "unlabeled")


class RealismError(BEVMTLError):
    """A scan or sequence the realism statistics cannot use; the message names it."""


# ----------------------------------------------------------------------------- histograms


@dataclass(frozen=True)
class Histogram:
    """Counts of values in fixed bins.

    Attributes:
        edges: ``(B + 1,) float64`` bin edges (units of the values).
        counts: ``(B,) int64`` samples per bin.
        total: sum of the counted values (before clipping to the edges), for an exact mean.
    """

    edges: F64
    counts: I64
    total: float = 0.0

    @classmethod
    def of(cls, values: npt.ArrayLike, edges: F64, clip: bool = False) -> Histogram:
        """Histogram of ``values (N,)``; outside ``edges`` they are dropped (or, with ``clip``,
        counted in the first / last bin)."""
        v = np.asarray(values, dtype=np.float64).ravel()
        if clip:
            kept = v
            v = np.clip(v, edges[0], edges[-1])
        else:
            v = v[(v >= edges[0]) & (v <= edges[-1])]
            kept = v
        counts, _ = np.histogram(v, bins=edges)
        return cls(np.asarray(edges, dtype=np.float64), counts.astype(np.int64), float(kept.sum()))

    @classmethod
    def empty(cls, edges: F64) -> Histogram:
        return cls(np.asarray(edges, dtype=np.float64), np.zeros(len(edges) - 1, np.int64), 0.0)

    def __add__(self, other: Histogram) -> Histogram:
        if not np.array_equal(self.edges, other.edges):
            raise ValueError("histograms with different bin edges cannot be added")
        return Histogram(self.edges, self.counts + other.counts, self.total + other.total)

    @property
    def n(self) -> int:
        return int(self.counts.sum())

    @property
    def mean(self) -> float:
        """Mean of the counted values (NaN for an empty histogram)."""
        return self.total / self.n if self.n else math.nan

    def to_dict(self) -> dict[str, Any]:
        return {"edges": self.edges.tolist(), "counts": self.counts.tolist(), "total": self.total}

    @classmethod
    def from_dict(cls, doc: Mapping[str, Any]) -> Histogram:
        return cls(
            np.asarray(doc["edges"], dtype=np.float64),
            np.asarray(doc["counts"], dtype=np.int64),
            float(doc["total"]),
        )


def histogram_overlap(p: npt.ArrayLike, q: npt.ArrayLike) -> float:
    """Histogram intersection ``sum_i min(p_i, q_i)`` of ``p (B,)`` and ``q (B,)``, each
    normalised to sum 1 first: 1 for identical shapes, 0 for disjoint ones.

    Two empty histograms (all zeros) overlap fully (1.0); an empty and a non-empty one not at all.
    """
    a = np.asarray(p, dtype=np.float64).ravel()
    b = np.asarray(q, dtype=np.float64).ravel()
    if a.shape != b.shape:
        raise ValueError(f"histograms must have the same bins, got {a.shape} and {b.shape}")
    if (a < 0).any() or (b < 0).any() or not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise ValueError("histogram counts must be finite and non-negative")
    sa, sb = a.sum(), b.sum()
    if sa == 0 or sb == 0:
        return 1.0 if sa == sb else 0.0
    return float(np.minimum(a / sa, b / sb).sum())


# ----------------------------------------------------------------------------- rings, image


def hdl64e_elevations(
    num_beams: int = NUM_RINGS, fov_up_deg: float = 2.0, fov_down_deg: float = -24.9
) -> F64:
    """Nominal HDL-64E beam elevations, ``(B,) float64`` degrees, descending (ring 0 on top).

    The synthetic sensor's layout (``bevmtl.data.synth.beam_elevations``, ``"hdl64e"``): an
    upper block of ``B // 2`` beams and a lower block whose spacing is 1.555 times the upper
    one, with a gap of 1.5 upper spacings between the blocks: for 64 beams over +2.0..-24.9 deg,
    1/3 deg, a 0.5 deg gap at -8.33 / -8.83 deg, then 0.518 deg.
    """
    if num_beams < 2:
        raise ValueError(f"num_beams must be >= 2, got {num_beams}")
    return np.degrees(beam_elevations(num_beams, fov_up_deg, fov_down_deg, layout="hdl64e"))


def estimate_rings(points: npt.ArrayLike, elevations_deg: npt.ArrayLike | None = None) -> I64:
    """Ring (laser index) of each point from its elevation angle, ``(N,) int64``.

    Args:
        points: ``(N, >=3)`` x, y, z [m] in the LiDAR frame (sensor at the origin).
        elevations_deg: ``(R,)`` beam elevations [deg], strictly descending; default
            ``hdl64e_elevations()``.

    Returns:
        Ring ``0..R-1`` (0 = top beam) of the nearest beam in elevation: the cut between two
        rings is the midpoint of their elevations; beyond the outer beams, ring 0 or R - 1.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must have shape (N, >=3), got {pts.shape}")
    beams = hdl64e_elevations() if elevations_deg is None else np.asarray(elevations_deg, float)
    if beams.ndim != 1 or len(beams) < 2 or not (np.diff(beams) < 0).all():
        raise ValueError("elevations_deg must be a strictly descending (R,) array, R >= 2")
    xyz = pts[:, :3].astype(np.float64)
    horizontal = np.hypot(xyz[:, 0], xyz[:, 1])
    elevation = np.degrees(np.arctan2(xyz[:, 2], horizontal))
    cuts = 0.5 * (beams[:-1] + beams[1:])  # descending
    # ring = number of cuts above the point's elevation
    ring = len(cuts) - np.searchsorted(cuts[::-1], elevation, side="right")
    return ring.astype(np.int64)


def azimuth_bins(points: npt.ArrayLike, num_bins: int = NUM_AZIMUTH_BINS) -> I64:
    """Range-image column of each point, ``(N,) int64`` in ``0..num_bins-1``.

    ``points``: ``(N, >=2)`` x, y [m] in the LiDAR frame. Column ``c`` covers azimuths
    ``pi - [c, c + 1) * 2 pi / num_bins`` (column 0 looks backwards, columns grow clockwise seen
    from above, the middle column looks forward along +x).
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 2:
        raise ValueError(f"points must have shape (N, >=2), got {pts.shape}")
    az = np.arctan2(pts[:, 1].astype(np.float64), pts[:, 0].astype(np.float64))
    col = np.floor((np.pi - az) / (2 * np.pi) * num_bins).astype(np.int64)
    return np.mod(col, num_bins)


def empty_cells_per_ring(
    rings: npt.ArrayLike,
    cols: npt.ArrayLike,
    num_rings: int = NUM_RINGS,
    num_cols: int = NUM_AZIMUTH_BINS,
) -> I64:
    """Empty cells per row of a ``(num_rings, num_cols)`` range image, ``(num_rings,) int64``.

    ``rings (N,)`` and ``cols (N,)`` are the integer cell of each point (``estimate_rings``,
    ``azimuth_bins``); a cell is empty when no point falls in it.
    """
    r = np.asarray(rings, dtype=np.int64).ravel()
    c = np.asarray(cols, dtype=np.int64).ravel()
    if r.shape != c.shape:
        raise ValueError(f"rings {r.shape} and cols {c.shape} must have the same length")
    if r.size and (r.min() < 0 or r.max() >= num_rings or c.min() < 0 or c.max() >= num_cols):
        raise ValueError(f"cells must lie in the {num_rings} x {num_cols} image")
    hit = np.bincount(r * num_cols + c, minlength=num_rings * num_cols) > 0
    return num_cols - hit.reshape(num_rings, num_cols).sum(axis=1).astype(np.int64)


# ----------------------------------------------------------------------------- statistics


@dataclass(frozen=True)
class RealismStatistics:
    """Statistics of one scan or pooled over the scans of a dataset (counts add up).

    Attributes:
        name: the scan or sequence they were measured on.
        points_per_scan: ``(S,) int64`` finite points of each scan.
        ring_points: ``(R,) int64`` points per estimated ring, summed over the scans.
        ring_empty: ``(R,) int64`` empty range-image cells per ring, summed over the scans (each
            scan has ``NUM_AZIMUTH_BINS`` cells per ring).
        range: 3-D range [m] in 0-80 m; ``beyond_range``: points farther than 80 m.
        near_range: horizontal range [m] of the points within 10 m (``NEAR_EDGES``): the blind
            zone's edge and the near ground rings.
        height_rule: z [m, LiDAR frame] of the points with ``z > NON_GROUND_Z``.
        height_labels: z [m] of the labelled non-ground points; None without labels.
        remission: remission of every point; ``remission_groups``: per label group (None
            without labels).
        group_points: points per group of ``_SHARE_GROUPS`` (None without labels).
        class_points / class_remission: points and summed remission per raw semantic id (None
            without labels), for per-class remission means.
    """

    name: str
    points_per_scan: I64
    ring_points: I64
    ring_empty: I64
    range: Histogram
    beyond_range: int
    height_rule: Histogram
    remission: Histogram
    near_range: Histogram
    height_labels: Histogram | None = None
    remission_groups: dict[str, Histogram] | None = None
    group_points: dict[str, int] | None = None
    class_points: dict[int, int] | None = None
    class_remission: dict[int, float] | None = None

    @property
    def num_scans(self) -> int:
        return len(self.points_per_scan)

    @property
    def labelled(self) -> bool:
        return self.group_points is not None

    @property
    def num_points(self) -> int:
        return int(self.points_per_scan.sum())

    @property
    def empty_share(self) -> F64:
        """``(R,) float64`` share of empty range-image cells per ring."""
        return self.ring_empty / float(NUM_AZIMUTH_BINS * max(self.num_scans, 1))

    def group_shares(self) -> dict[str, float] | None:
        """Share of all points per label group, or None without labels."""
        if self.group_points is None:
            return None
        n = max(self.num_points, 1)
        return {g: c / n for g, c in self.group_points.items()}

    def class_remission_mean(self) -> dict[int, float] | None:
        """Mean remission per raw semantic id, or None without labels."""
        if self.class_points is None or self.class_remission is None:
            return None
        return {k: self.class_remission[k] / n for k, n in self.class_points.items() if n}

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (arrays as lists)."""

        def hists(d: dict[str, Histogram] | None) -> dict[str, Any] | None:
            return None if d is None else {k: h.to_dict() for k, h in d.items()}

        return {
            "name": self.name,
            "num_scans": self.num_scans,
            "points_per_scan": self.points_per_scan.tolist(),
            "ring_points": self.ring_points.tolist(),
            "ring_empty": self.ring_empty.tolist(),
            "azimuth_bins": NUM_AZIMUTH_BINS,
            "range_m": self.range.to_dict(),
            "beyond_range": self.beyond_range,
            "height_rule_m": self.height_rule.to_dict(),
            "height_labels_m": None if self.height_labels is None else self.height_labels.to_dict(),
            "remission": self.remission.to_dict(),
            "near_range_m": self.near_range.to_dict(),
            "remission_groups": hists(self.remission_groups),
            "group_points": self.group_points,
            "class_points": None
            if self.class_points is None
            else {str(k): v for k, v in self.class_points.items()},
            "class_remission_mean": None
            if (means := self.class_remission_mean()) is None
            else {str(k): v for k, v in means.items()},
        }


def _check_points(points: npt.ArrayLike, name: str) -> npt.NDArray[np.float64]:
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 4:
        raise RealismError(
            f"{name}: points must have shape (N, 4) (x, y, z, remission), got {pts.shape}"
        )
    if len(pts) == 0:
        raise RealismError(f"{name}: empty scan (0 points)")
    return pts.astype(np.float64)


def scan_statistics(
    points: npt.ArrayLike, labels: npt.ArrayLike | None = None, name: str = "<scan>"
) -> RealismStatistics:
    """Statistics of one scan.

    Args:
        points: ``(N, 4)`` x, y, z [m] in the scan's LiDAR frame and remission [0, 1]. Rows with
            a NaN or inf are left out (with their labels).
        labels: ``(N,)`` raw SemanticKITTI label words (uint32: semantic id in the low 16 bits;
            uint16 semantic ids work as well), or None for an unlabelled scan.
        name: what the scan is called in error messages (its file).

    Raises:
        RealismError: not ``(N, 4)``, no finite point, or a label count other than ``N``.
    """
    pts = _check_points(points, name)
    sem: npt.NDArray[np.int64] | None = None
    if labels is not None:
        lab = np.asarray(labels).ravel()
        if len(lab) != len(pts):
            raise RealismError(f"{name}: {len(lab)} labels for {len(pts)} points")
        sem = (lab.astype(np.int64) & 0xFFFF).astype(np.int64)
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all():
        pts = pts[finite]
        sem = None if sem is None else sem[finite]
    if len(pts) == 0:
        raise RealismError(f"{name}: no finite points")
    xyz, remission = pts[:, :3], pts[:, 3]
    z = xyz[:, 2]
    rng = np.linalg.norm(xyz, axis=1)
    flat = np.hypot(xyz[:, 0], xyz[:, 1])
    rings = estimate_rings(xyz)
    cols = azimuth_bins(xyz)
    stats: dict[str, Any] = {
        "name": name,
        "points_per_scan": np.array([len(pts)], dtype=np.int64),
        "ring_points": np.bincount(rings, minlength=NUM_RINGS).astype(np.int64),
        "ring_empty": empty_cells_per_ring(rings, cols),
        "range": Histogram.of(rng[rng <= RANGE_EDGES[-1]], RANGE_EDGES),
        "beyond_range": int(np.count_nonzero(rng > RANGE_EDGES[-1])),
        "height_rule": Histogram.of(z[z > NON_GROUND_Z], HEIGHT_EDGES, clip=True),
        "remission": Histogram.of(remission, REMISSION_EDGES, clip=True),
        "near_range": Histogram.of(flat[flat < NEAR_EDGES[-1]], NEAR_EDGES),
    }
    if sem is not None:
        group = np.full(len(sem), _SHARE_GROUPS.index("other"), dtype=np.int64)
        for k, group_ids in enumerate(GROUPS.values()):
            group[np.isin(sem, group_ids)] = k
        group[np.isin(sem, _UNLABELED_IDS)] = _SHARE_GROUPS.index("unlabeled")
        counts = np.bincount(group, minlength=len(_SHARE_GROUPS))
        non_ground = ~np.isin(sem, GROUND_IDS) & ~np.isin(sem, _UNLABELED_IDS)
        ids, inverse = np.unique(sem, return_inverse=True)
        class_n = np.bincount(inverse, minlength=len(ids))
        class_r = np.bincount(inverse, weights=remission, minlength=len(ids))
        stats.update(
            height_labels=Histogram.of(z[non_ground], HEIGHT_EDGES, clip=True),
            remission_groups={
                g: Histogram.of(remission[group == k], REMISSION_EDGES, clip=True)
                for k, g in enumerate(GROUPS)
            },
            group_points={g: int(counts[k]) for k, g in enumerate(_SHARE_GROUPS)},
            class_points={int(i): int(n) for i, n in zip(ids, class_n, strict=True)},
            class_remission={int(i): float(r) for i, r in zip(ids, class_r, strict=True)},
        )
    return RealismStatistics(**stats)


def _add_dicts(a: Mapping[Any, Any] | None, b: Mapping[Any, Any] | None) -> dict[Any, Any] | None:
    if a is None or b is None:
        return None
    return {k: a.get(k, 0) + b.get(k, 0) for k in (*a, *(k for k in b if k not in a))}


def pool(stats: Iterable[RealismStatistics], name: str) -> RealismStatistics:
    """The statistics of several scans together (counts summed, ``points_per_scan`` joined).

    Label-based fields stay only if every scan has labels.
    """
    items = list(stats)
    if not items:
        raise RealismError(f"{name}: no scans to pool")
    out = items[0]
    for s in items[1:]:
        groups = (
            None
            if out.remission_groups is None or s.remission_groups is None
            else {g: out.remission_groups[g] + s.remission_groups[g] for g in out.remission_groups}
        )
        out = RealismStatistics(
            name=name,
            points_per_scan=np.concatenate([out.points_per_scan, s.points_per_scan]),
            ring_points=out.ring_points + s.ring_points,
            ring_empty=out.ring_empty + s.ring_empty,
            range=out.range + s.range,
            beyond_range=out.beyond_range + s.beyond_range,
            height_rule=out.height_rule + s.height_rule,
            remission=out.remission + s.remission,
            near_range=out.near_range + s.near_range,
            height_labels=None
            if out.height_labels is None or s.height_labels is None
            else out.height_labels + s.height_labels,
            remission_groups=groups,
            group_points=_add_dicts(out.group_points, s.group_points),
            class_points=_add_dicts(out.class_points, s.class_points),
            class_remission=_add_dicts(out.class_remission, s.class_remission),
        )
    return RealismStatistics(**{**out.__dict__, "name": name})


def dataset_statistics(
    sequence_dir: str | os.PathLike[str], frames: int | Sequence[int] | None = None
) -> RealismStatistics:
    """Statistics pooled over the scans of one sequence folder (``.../sequences/NN``).

    Args:
        sequence_dir: folder with ``velodyne/NNNNNN.bin`` (and ``labels/`` if labelled).
        frames: which scans: None for all, an int ``n`` for the first ``n``, or positions.

    Raises:
        BEVMTLError: ``DataError`` for a folder without ``velodyne/``, an empty or truncated scan
            or a label file of another length (naming the file); ``RealismError`` for a bad
            ``frames``.
    """
    seq = SemanticKITTISequence(sequence_dir)
    if frames is None:
        positions = list(range(len(seq)))
    elif isinstance(frames, int | np.integer):
        if frames < 1:
            raise RealismError(f"{seq.path}: frames must be >= 1, got {frames}")
        positions = list(range(min(int(frames), len(seq))))
    else:
        positions = [int(p) for p in frames]
        bad = [p for p in positions if not -len(seq) <= p < len(seq)]
        if bad or not positions:
            raise RealismError(f"{seq.path}: scan positions {bad or '[]'} not in 0..{len(seq) - 1}")
    per_scan = []
    for p in positions:
        frame = seq.frame(p)
        per_scan.append(scan_statistics(frame.points, frame.semantic, str(seq.scan_path(p))))
    return pool(per_scan, str(seq.path))


# ----------------------------------------------------------------------------- comparison


@dataclass(frozen=True)
class Row:
    """One line of a comparison table.

    Attributes:
        statistic: what is compared.
        synthetic / real: the value of each side, as text ("n/a" where it has none).
        score: histogram overlap in [0, 1], or the relative difference of points per scan; None
            where it cannot be computed (a side without labels) or for an informational row.
        goal: the target as text ("" for an informational row).
        passed: whether the score meets the goal; None without score or goal.
    """

    statistic: str
    synthetic: str
    real: str
    score: float | None = None
    goal: str = ""
    passed: bool | None = None
    relative: bool = False

    @property
    def score_text(self) -> str:
        """The score as text: a signed percentage for a relative difference, else 3 decimals."""
        if self.score is None:
            return "n/a" if self.goal else ""
        return f"{self.score:+.1%}" if self.relative else f"{self.score:.3f}"

    @property
    def result(self) -> str:
        if self.passed is None:
            return "n/a" if self.goal else ""
        return "PASS" if self.passed else "FAIL"

    def to_dict(self) -> dict[str, Any]:
        return {
            "statistic": self.statistic,
            "synthetic": self.synthetic,
            "real": self.real,
            "score": self.score,
            "goal": self.goal,
            "result": self.result,
        }


_OVERLAP_GOAL_TEXT = f">= {OVERLAP_GOAL:.2f}"


def _overlap_row(
    name: str, a: str, b: str, p: npt.ArrayLike | None, q: npt.ArrayLike | None
) -> Row:
    if p is None or q is None:
        return Row(name, a, b, None, _OVERLAP_GOAL_TEXT, None)
    score = histogram_overlap(p, q)
    return Row(name, a, b, score, _OVERLAP_GOAL_TEXT, score >= OVERLAP_GOAL)


def _ring_text(s: RealismStatistics) -> str:
    per = s.ring_points / max(s.num_scans, 1)
    half = NUM_RINGS // 2
    return f"{per[:half].mean():,.0f} / {per[half:].mean():,.0f} per ring (upper / lower)"


def _near_text(s: RealismStatistics) -> str:
    """Points per scan within 10 m and the blind zone's edge (horizontal range below which
    0.5 % of them lie)."""
    h = s.near_range
    if not h.n:
        return "no points"
    cum = np.cumsum(h.counts) / h.n
    edge = float(h.edges[1:][np.searchsorted(cum, 0.005)])
    return f"{h.n / max(s.num_scans, 1):,.0f}/scan, edge {edge:.2f} m"


def _mean_text(h: Histogram | None, unit: str, digits: int = 2) -> str:
    if h is None:
        return "n/a"
    return f"mean {h.mean:.{digits}f}{unit}" if h.n else "no points"


def compare(synthetic: RealismStatistics, real: RealismStatistics) -> list[Row]:
    """The comparison table of a synthetic and a real dataset, one ``Row`` per statistic."""
    syn, rea = synthetic, real
    rows: list[Row] = []
    ps, pr = float(syn.points_per_scan.mean()), float(real.points_per_scan.mean())
    rel = (ps - pr) / pr
    rows.append(
        Row(
            "points per scan",
            f"{ps:,.0f}",
            f"{pr:,.0f}",
            rel,
            f"within {POINTS_GOAL:.0%}",
            abs(rel) <= POINTS_GOAL,
            relative=True,
        )
    )
    rows.append(
        _overlap_row(
            "points per ring", _ring_text(syn), _ring_text(rea), syn.ring_points, rea.ring_points
        )
    )
    rows.append(
        _overlap_row(
            f"missing returns per ring ({NUM_RINGS}x{NUM_AZIMUTH_BINS} image)",
            f"{syn.empty_share.mean():.1%} empty",
            f"{rea.empty_share.mean():.1%} empty",
            syn.ring_empty,
            rea.ring_empty,
        )
    )
    beyond = f", {{:.1%}} beyond {RANGE_EDGES[-1]:.0f} m"
    rows.append(
        _overlap_row(
            f"range 0-{RANGE_EDGES[-1]:.0f} m",
            _mean_text(syn.range, " m", 1) + beyond.format(syn.beyond_range / syn.num_points),
            _mean_text(rea.range, " m", 1) + beyond.format(rea.beyond_range / rea.num_points),
            syn.range.counts,
            rea.range.counts,
        )
    )
    rows.append(
        _overlap_row(
            f"near field, horizontal range 0-{NEAR_EDGES[-1]:.0f} m (blind zone, near rings)",
            _near_text(syn),
            _near_text(rea),
            syn.near_range.counts,
            rea.near_range.counts,
        )
    )
    if syn.height_labels is not None and rea.height_labels is not None:
        hs, hr, how = syn.height_labels, rea.height_labels, "labels"
    else:
        hs, hr, how = syn.height_rule, rea.height_rule, f"z > {NON_GROUND_Z} m"
    rows.append(
        _overlap_row(
            f"height of non-ground points ({how})",
            _mean_text(hs, " m"),
            _mean_text(hr, " m"),
            hs.counts,
            hr.counts,
        )
    )
    rows.append(
        _overlap_row(
            "remission, all points",
            _mean_text(syn.remission, ""),
            _mean_text(rea.remission, ""),
            syn.remission.counts,
            rea.remission.counts,
        )
    )
    for g in GROUPS:
        a = None if syn.remission_groups is None else syn.remission_groups[g]
        b = None if rea.remission_groups is None else rea.remission_groups[g]
        rows.append(
            _overlap_row(
                f"remission, {g}",
                _mean_text(a, ""),
                _mean_text(b, ""),
                None if a is None or b is None else a.counts,
                None if a is None or b is None else b.counts,
            )
        )
    sa, sb = syn.group_shares(), rea.group_shares()
    for g in _SHARE_GROUPS:
        rows.append(
            Row(
                f"share of points: {g}",
                "n/a" if sa is None else f"{sa[g]:.1%}",
                "n/a" if sb is None else f"{sb[g]:.1%}",
            )
        )
    rows.append(
        _overlap_row(
            "label-group shares (all groups)",
            "n/a" if sa is None else "see above",
            "n/a" if sb is None else "see above",
            None if sa is None else [sa[g] for g in _SHARE_GROUPS],
            None if sb is None else [sb[g] for g in _SHARE_GROUPS],
        )
    )
    return rows


def format_table(rows: Sequence[Row]) -> str:
    """The rows as a markdown table: statistic, synthetic, real, score, goal, result."""
    head = ("statistic", "synthetic", "real", "score", "goal", "result")
    body = [(r.statistic, r.synthetic, r.real, r.score_text, r.goal, r.result) for r in rows]
    widths = [max(len(h), *(len(b[i]) for b in body)) for i, h in enumerate(head)]

    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(c.ljust(w) for c, w in zip(cells, widths, strict=True)) + " |"

    sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    return "\n".join([line(head), sep, *(line(b) for b in body)])
