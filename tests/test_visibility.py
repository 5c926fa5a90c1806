"""Free-space evidence (``bevmtl.data.visibility``, the ``free_space`` BEV channel): hand-built
walls, poles and walkers, the azimuth seam, frames, and the real-scan composite."""

from __future__ import annotations

import math
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from bevmtl.data.bev import BEVEncoder
from bevmtl.data.labels import MOVING, STATIC, MotionLabelMap
from bevmtl.data.motion import compensate, compensate_window, relative_transform
from bevmtl.data.semantickitti import Frame, SemanticKITTISequence, Window, load_window
from bevmtl.data.visibility import (
    AZIMUTH_STEP_DEG,
    FREE_MARGIN,
    FREE_MARGIN_PER_METRE,
    RangeImage,
)
from bevmtl.geometry import BEVGrid

F32 = npt.NDArray[np.float32]


def plane_x(x: float, y: tuple[float, float], z: tuple[float, float], step: float = 0.02) -> F32:
    """``(N, 4)`` points on the plane at ``x`` [m] over the given y and z spans, ``step`` apart,
    remission 0.5."""
    ys = np.arange(y[0], y[1] + step / 2, step)
    zs = np.arange(z[0], z[1] + step / 2, step)
    yy, zz = np.meshgrid(ys, zs)
    n = yy.size
    return np.column_stack([np.full(n, x), yy.ravel(), zz.ravel(), np.full(n, 0.5)]).astype(
        np.float32
    )


def at_azimuth(r: float, bins: float, behind: bool = False) -> list[float]:
    """A point at horizontal range ``r`` [m], z 0, ``bins`` azimuth bins left of the x axis (of
    the -x axis with ``behind``)."""
    a = math.radians(bins * AZIMUTH_STEP_DEG) + (math.pi if behind else 0.0)
    return [r * math.cos(a), r * math.sin(a), 0.0]


WALL = plane_x(10.0, (-3.0, 3.0), (-1.0, 1.0))


def test_free_in_front_of_a_wall_only() -> None:
    image = RangeImage.from_points(WALL)
    # the margin at range r is 0.3 + 0.01 r: 9.6 -> 9.996 < 10 (free); 9.75 -> 10.05 (not)
    assert FREE_MARGIN == 0.3 and FREE_MARGIN_PER_METRE == 0.01
    queries = np.array(
        [
            [5.0, 0.0, 0.0],  # in front: the wall's ray went on 5 m past it
            [9.6, 0.0, 0.0],
            [9.75, 0.0, 0.0],  # within the margin of the wall
            [11.0, 0.0, 0.0],  # behind the wall: hidden, not free
            [5.0, 8.0, 0.0],  # 58 deg left, where the scan has no return: unknown
            [0.5, 0.0, 0.0],  # within MIN_RANGE of the sensor
            [5.0, 0.0, 5.0],  # 45 deg up, outside the elevation window
            [np.nan, 0.0, 0.0],
        ]
    )
    np.testing.assert_array_equal(
        image.free(queries), [True, True, False, False, False, False, False, False]
    )


def test_a_depth_edge_is_never_free() -> None:
    """A pole at 5 m in front of the wall: a point beside it at its range, one azimuth bin from the
    pole's bins, is not free (the 3 x 3 neighbourhood holds the pole); three bins further on the
    wall's 10 m shows through."""
    pole = plane_x(5.0, (-0.02, 0.02), (-1.0, 1.0), step=0.005)
    image = RangeImage.from_points(np.vstack([WALL, pole]))
    # the pole covers azimuth bins 511 and 512 (-0.23 to +0.23 deg)
    beside, clear = at_azimuth(5.0, 1.5), at_azimuth(5.0, 3.5)
    np.testing.assert_array_equal(image.free(np.array([beside, clear])), [False, True])
    # without the pole both are free
    np.testing.assert_array_equal(
        RangeImage.from_points(WALL).free(np.array([beside, clear])), [True, True]
    )


def test_the_neighbourhood_wraps_around_the_azimuth_seam() -> None:
    """A wall behind the sensor (azimuth +-180 deg) and a pole just right of -180 deg (bin 0):
    a point just left of +180 deg (bin 1023) is beside the pole."""
    wall = plane_x(-10.0, (-3.0, 3.0), (-1.0, 1.0))
    pole = plane_x(-5.0, (-0.02, -0.005), (-1.0, 1.0), step=0.005)
    image = RangeImage.from_points(np.vstack([wall, pole]))
    left_of_seam = [-5.0, 0.01, 0.0]  # azimuth pi - 0.002: bin 1023
    further = at_azimuth(5.0, -3.5, behind=True)  # bin 1020
    np.testing.assert_array_equal(image.free(np.array([left_of_seam, further])), [False, True])


def test_transform_equals_transforming_the_points_first() -> None:
    rng = np.random.default_rng(0)
    pts = np.vstack([WALL, plane_x(-8.0, (-4.0, 4.0), (-1.5, 0.5), step=0.05)])
    a = math.radians(7.0)
    tf = np.eye(4)
    tf[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    tf[:3, 3] = [1.2, -0.3, 0.05]
    origin = np.array([1.2, -0.3, 0.05])  # the points' sensor, moved into the new frame
    moved = compensate(pts, tf, np.eye(4))
    direct = RangeImage.from_points(pts, origin, transform=tf)
    first = RangeImage.from_points(moved, origin)
    finite = np.isfinite(first.nearest)
    # float32 rounding may move a point across a bin edge: a handful of bins at most
    assert np.mean(np.isfinite(direct.nearest) != finite) < 1e-3
    both = finite & np.isfinite(direct.nearest)
    assert np.mean(np.abs(direct.nearest[both] - first.nearest[both]) > 1e-4) < 1e-3
    q = rng.uniform([-12, -5, -1], [12, 5, 1], size=(2000, 3))
    assert np.mean(direct.free(q) != first.free(q)) < 2e-3


# ---------------------------------------------------------------------- the BEV channel

GRID = BEVGrid(x_range=(0, 12), y_range=(-4, 4), z_range=(-2, 2), resolution=1.0)  # 12 x 8
CHANNELS = ("occupancy", "free_space")


def _frame(points: F32) -> Frame:
    return Frame(points=points, semantic=None, instance=None)


def walker_window() -> Window:
    """Scan t-1 is 1 m behind scan t (the car drove 1 m forward along x) and sees a wall 10 m
    ahead of it; scan t sees the wall 9 m ahead and a walker that arrived at x 6.5 m: 100
    points on its front (in cell row 6, col 4) plus 100 lower points in the same cell, 17 deg
    below the horizon, under everything scan t-1 saw (unknown, so not free)."""
    wall_t = plane_x(9.0, (-3.0, 3.0), (-1.0, 1.0), step=0.05)
    walker = plane_x(6.5, (0.05, 0.45), (-0.5, 0.45), step=0.05)[:100]  # 9 x 20, first 100
    low = plane_x(6.5, (0.05, 0.45), (-1.9, -1.85), step=0.05)
    low = np.resize(low, (100, 4))  # 9 x 2 points, repeated
    scan_t = np.vstack([wall_t, walker, low])
    scan_k = plane_x(10.0, (-3.0, 3.0), (-1.0, 1.0), step=0.05)
    pose_k = np.eye(4)
    pose_k[0, 3] = -1.0
    return Window(
        sequence="00",
        frame_ids=(1, 0),
        frames=(_frame(scan_t), _frame(scan_k)),
        poses=np.stack([np.eye(4), pose_k]),
        padded=(False, False),
    )


def test_free_space_channel_by_hand() -> None:
    enc = BEVEncoder(grid=GRID, channels=CHANNELS)
    window = walker_window()
    assert len(window.frames[0].points) == 121 * 41 + 100 + 100  # wall, walker, low points
    bev = enc.encode_window(window).bev  # (T, C, H, W)
    free = bev[:, 1]
    walker_cell = GRID.linear_index(np.array([[6.5, 0.2, 0.0]]))[0]
    row, col = divmod(int(walker_cell), GRID.shape[1])
    expected = np.zeros(GRID.shape, dtype=np.float32)
    expected[row, col] = 100 / 200  # the walker's front is free, the low points are unknown
    np.testing.assert_allclose(free[1], expected, atol=1e-6)
    np.testing.assert_allclose(free[0], expected, atol=1e-6)  # t's slot: any past frame
    # the wall cells are occupied in both frames but never free
    assert bev[0, 0].sum() > 1 and np.count_nonzero(free) == 2


def test_free_space_is_the_same_after_compensation() -> None:
    """Training (the augmentation pipeline) encodes compensated windows, deployment raw ones."""
    enc = BEVEncoder(grid=GRID, channels=CHANNELS)
    window = walker_window()
    np.testing.assert_array_equal(
        enc.encode_window(window).bev, enc.encode_window(compensate_window(window)).bev
    )


def test_free_space_zero_for_a_repeat_of_scan_t_and_a_single_scan() -> None:
    enc = BEVEncoder(grid=GRID, channels=CHANNELS)
    window = walker_window()
    first = Window(
        sequence="00",
        frame_ids=(1, 1),
        frames=(window.frames[0], window.frames[0]),
        poses=np.stack([np.eye(4), np.eye(4)]),
        padded=(False, True),
    )
    bev = enc.encode_window(first).bev
    assert bev[:, 0].sum() > 0 and not bev[:, 1].any()
    assert not enc.encode(window.frames[0].points).bev[1].any()


def test_vacated_marks_the_space_an_object_left() -> None:
    """Scan t-1 (1 m behind) saw the wall and, 5 m ahead of scan t, an object that has gone by
    scan t, which sees the wall through that space: the object's cell in t-1's slot is vacated
    (and so in t's slot, the largest of the past ones); nothing arrived, so no free space."""
    wall = plane_x(10.0, (-3.0, 3.0), (-1.0, 1.0), step=0.05)
    leaver = plane_x(6.0, (0.05, 0.45), (-0.5, 0.45), step=0.05)
    pose_k = np.eye(4)
    pose_k[0, 3] = -1.0
    window = Window(
        sequence="00",
        frame_ids=(1, 0),
        frames=(
            _frame(plane_x(9.0, (-3.0, 3.0), (-1.0, 1.0), step=0.05)),
            _frame(np.vstack([wall, leaver])),
        ),
        poses=np.stack([np.eye(4), pose_k]),
        padded=(False, False),
    )
    enc = BEVEncoder(grid=GRID, channels=("occupancy", "free_space", "vacated"))
    bev = enc.encode_window(window).bev
    cell = GRID.linear_index(np.array([[5.0, 0.2, 0.0]]))[0]
    expected = np.zeros(GRID.shape, dtype=np.float32)
    expected[divmod(int(cell), GRID.shape[1])] = 1.0
    np.testing.assert_array_equal(bev[1, 2], expected)
    np.testing.assert_array_equal(bev[0, 2], expected)
    assert not bev[:, 1].any()
    np.testing.assert_array_equal(bev, enc.encode_window(compensate_window(window)).bev)


# ---------------------------------------------------------------------- real scans

NEAR = BEVGrid(x_range=(0.0, 25.6), y_range=(-9.6, 9.6), z_range=(-2.73, 1.27), resolution=0.1)


@pytest.mark.realdata
def test_real_walkers_stand_in_free_space_real_background_does_not(
    composite: tuple[Path, dict[str, Any]],
) -> None:
    """On real KITTI scans with real walking persons pasted in (SemanticKITTI poses), a tenth to
    a quarter of the moving points lie where an earlier scan of the window saw through, and
    about one static point in a thousand (measured: 12 % against 0.12 % on this fixture, 22 %
    against 0.13 % on the default 8-sequence composite; the background's road user, driving
    away, shows none: only the ``vacated`` test sees it)."""
    root, info = composite
    lm = MotionLabelMap.default()
    flagged = {MOVING: 0, STATIC: 0}
    total = {MOVING: 0, STATIC: 0}
    for record in info["sequences"]:
        seq = SemanticKITTISequence(root / "sequences" / record["name"])
        for t in range(2, len(seq)):
            w = load_window(seq, t, 3)
            frame = w.frames[0]
            assert frame.semantic is not None
            sel = np.flatnonzero(NEAR.linear_index(frame.points) >= 0)
            free = np.zeros(len(sel), dtype=bool)
            for k in (1, 2):  # as the channel does it: scan k seen from its sensor in frame t
                rel = relative_transform(w.poses[k], w.poses[0])
                image = RangeImage.from_points(w.frames[k].points, rel[:3, 3], transform=rel)
                free |= image.free(frame.points[sel])
            motion = lm.motion(frame.semantic[sel])
            for cls in (MOVING, STATIC):
                flagged[cls] += int(np.count_nonzero(free[motion == cls]))
                total[cls] += int(np.count_nonzero(motion == cls))
    assert total[MOVING] > 500 and total[STATIC] > 100_000
    moving, static = (flagged[c] / total[c] for c in (MOVING, STATIC))
    assert moving > 0.08 and static < 0.003 and moving > 30 * static


def test_far_out_poses_stay_silent() -> None:
    """A past pose a 1e300 m away (hypothesis found it): no overflow warning, nothing free."""
    pose = np.eye(4)
    pose[0, 3] = 1e300
    window = walker_window()
    window = Window(
        sequence="00",
        frame_ids=(1, 0),
        frames=window.frames,
        poses=np.stack([np.eye(4), pose]),
        padded=(False, False),
    )
    enc = BEVEncoder(grid=GRID, channels=("occupancy", "free_space", "vacated"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        bev = enc.encode_window(window).bev
    assert not bev[:, 1:].any()
