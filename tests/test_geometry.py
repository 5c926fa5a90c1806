"""BEVGrid: shapes, point -> cell, cell -> centre, validation."""

from __future__ import annotations

import numpy as np
import pytest

from bevmtl.geometry import BEVGrid, GridError


def test_default_grid_is_the_papers():
    g = BEVGrid()
    assert g.shape == (480, 320)
    assert (g.H, g.W) == (480, 320)
    assert g.num_cells == 480 * 320


def test_points_to_cells_hand_computed():
    g = BEVGrid()
    pts = np.array(
        [
            [0.0, -16.0, 0.0],  # first cell
            [0.05, -15.95, 0.0],  # still first cell
            [0.1001, -15.8999, 0.0],  # row 1, col 1
            [47.99, 15.99, 0.0],  # last cell
            [12.34, 0.01, -1.0],  # row 123, col 160
            [12.34, -0.01, -1.0],  # row 123, col 159
        ],
        dtype=np.float64,
    )
    rows, cols, inside = g.points_to_cells(pts)
    assert inside.all()
    assert rows.tolist() == [0, 0, 1, 479, 123, 123]
    assert cols.tolist() == [0, 0, 1, 319, 160, 159]
    assert g.linear_index(pts).tolist() == [
        0,
        0,
        321,
        480 * 320 - 1,
        123 * 320 + 160,
        123 * 320 + 159,
    ]


@pytest.mark.parametrize(
    "point",
    [
        [-0.01, 0.0, 0.0],  # behind
        [48.0, 0.0, 0.0],  # x_max is exclusive
        [10.0, 16.0, 0.0],  # y_max is exclusive
        [10.0, -16.01, 0.0],
        [10.0, 0.0, -2.74],  # below z_min
        [10.0, 0.0, 1.27],  # z_max is exclusive
        [np.nan, 0.0, 0.0],
        [np.inf, 0.0, 0.0],
    ],
)
def test_outside_points_are_flagged(point):
    g = BEVGrid()
    pts = np.array([point], dtype=np.float32)
    assert not g.points_to_cells(pts)[2][0]
    assert g.linear_index(pts)[0] == -1


def test_float32_and_float64_agree_away_from_boundaries():
    rng = np.random.default_rng(0)
    g = BEVGrid()
    # Keep points at least 1e-4 m away from a cell edge so that rounding cannot differ.
    pts = rng.uniform([-5, -20, -3], [55, 20, 2], size=(20000, 3))
    frac = np.abs(((pts[:, :2] - [0, -16]) / 0.1) % 1.0 - 0.5)
    pts = pts[(frac < 0.499).all(axis=1)]
    np.testing.assert_array_equal(g.linear_index(pts), g.linear_index(pts.astype(np.float32)))


def test_cell_centers_round_trip():
    g = BEVGrid(x_range=(-10, 30), y_range=(-8, 8), resolution=0.25)
    rows, cols = np.meshgrid(np.arange(g.H), np.arange(g.W), indexing="ij")
    x, y = g.cell_centers(rows.ravel(), cols.ravel())
    pts = np.stack([x, y, np.zeros_like(x)], axis=1)
    r2, c2, inside = g.points_to_cells(pts)
    assert inside.all()
    np.testing.assert_array_equal(r2, rows.ravel())
    np.testing.assert_array_equal(c2, cols.ravel())
    assert g.cell_centers([0], [0]) == (pytest.approx(-9.875), pytest.approx(-7.875))


def test_locate_with_transform_equals_transform_then_locate():
    rng = np.random.default_rng(1)
    g = BEVGrid()
    pts = rng.uniform([-10, -25, -3, 0], [60, 25, 2, 1], size=(5000, 4)).astype(np.float32)
    yaw = 0.3
    tf = np.eye(4)
    tf[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    tf[:3, 3] = [1.5, -0.7, 0.05]
    moved = (pts[:, :3].astype(np.float64) @ tf[:3, :3].T + tf[:3, 3]).astype(np.float32)
    sel_a, cell_a, z_a = g.locate(pts, transform=tf)
    sel_b, cell_b, z_b = g.locate(moved)
    # float32 arithmetic in a different order may move a point sitting on an edge by one cell
    common = np.intersect1d(sel_a, sel_b)
    assert len(common) >= 0.999 * max(len(sel_a), len(sel_b))
    same = np.isin(sel_a, common)
    assert (cell_a[same] == cell_b[np.isin(sel_b, common)]).mean() > 0.999
    np.testing.assert_allclose(z_a[same], z_b[np.isin(sel_b, common)], atol=1e-5)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"x_range": (0, 48.05)}, "not divisible by resolution"),
        ({"y_range": (-16, 16.03)}, "not divisible by resolution"),
        ({"x_range": (10, 0)}, "min < max"),
        ({"resolution": 0}, "positive"),
        ({"resolution": -0.1}, "positive"),
        ({"x_range": (0, float("nan"))}, "min < max"),
        ({"x_range": (0,)}, "two numbers"),
        ({"stride": 64}, "not divisible by the network stride 64"),
    ],
)
def test_invalid_grids_raise_clear_errors(kwargs, message):
    with pytest.raises(GridError, match=message):
        BEVGrid(**kwargs)


def test_stride_check():
    g = BEVGrid(stride=32)  # 480 and 320 are multiples of 32
    g.check_stride(16)
    with pytest.raises(GridError, match="stride 64"):
        g.check_stride(64)


def test_lists_from_config_become_tuples():
    g = BEVGrid(x_range=[0, 48], y_range=[-16, 16], z_range=[-2.73, 1.27], resolution=0.1)
    assert g.x_range == (0.0, 48.0)
    assert g == BEVGrid()
    assert g.to_dict()["shape"] == [480, 320]


def test_bad_point_shape():
    with pytest.raises(ValueError, match=r"\(N, >=3\)"):
        BEVGrid().points_to_cells(np.zeros((4, 2)))
