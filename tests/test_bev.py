"""BEV rasterisation: channels, labels to cells, back-projection indices, windows."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bevmtl.data.bev import CHANNELS, BEVEncoder
from bevmtl.data.labels import IGNORE, MOVING, STATIC
from bevmtl.data.motion import compensate_window
from bevmtl.data.semantickitti import Frame, Window
from bevmtl.geometry import BEVGrid

GRID = BEVGrid(x_range=(0, 4), y_range=(-2, 2), z_range=(-2, 2), resolution=1.0)  # 4 x 4


def cell_points() -> np.ndarray:
    """Points in cells (0, 0) x3, (1, 2) x1, (3, 3) x2, and two outside the grid."""
    return np.array(
        [
            [0.2, -1.8, -1.0, 0.1],  # (0, 0)
            [0.5, -1.5, 0.0, 0.7],  # (0, 0)
            [0.9, -1.1, 1.0, 0.3],  # (0, 0)
            [1.5, 0.5, -2.0, 1.5],  # (1, 2) z at z_min; remission above 1 is clipped
            [3.1, 1.9, 0.5, 0.2],  # (3, 3)
            [3.9, 1.2, 1.5, 0.4],  # (3, 3)
            [5.0, 0.0, 0.0, 0.9],  # outside (x)
            [1.0, 0.0, 2.5, 0.9],  # outside (z)
        ],
        dtype=np.float32,
    )


def test_default_channels_hand_computed():
    enc = BEVEncoder(grid=GRID)
    scan = enc.encode(cell_points())
    assert scan.bev.shape == (3, 4, 4) and scan.bev.dtype == np.float32
    height, intensity, density = scan.bev
    assert height[0, 0] == pytest.approx((1.0 + 2) / 4)
    assert height[1, 2] == pytest.approx(0.0)  # the lowest possible point reads like an empty cell
    assert height[3, 3] == pytest.approx((1.5 + 2) / 4)
    assert intensity[0, 0] == pytest.approx(0.7)
    assert intensity[1, 2] == pytest.approx(1.0)
    assert intensity[3, 3] == pytest.approx(0.4)
    assert density[0, 0] == pytest.approx(math.log(4) / math.log(64))
    assert density[1, 2] == pytest.approx(math.log(2) / math.log(64))
    assert density[3, 3] == pytest.approx(math.log(3) / math.log(64))
    occupied = np.zeros((4, 4), bool)
    occupied[[0, 1, 3], [0, 2, 3]] = True
    assert (scan.bev[:, ~occupied] == 0).all()
    assert scan.cells.tolist() == [0, 0, 0, 6, 15, 15, -1, -1]
    assert scan.inside.tolist() == [True] * 6 + [False] * 2


def test_all_channels_in_range_and_order():
    enc = BEVEncoder(grid=GRID, channels=list(reversed(CHANNELS)))
    pts = cell_points()
    bev = enc.encode(pts, semantic=np.full(len(pts), 10, dtype=np.uint16)).bev
    by_name = dict(zip(reversed(CHANNELS), bev, strict=True))
    assert by_name["occupancy"].sum() == 3
    assert by_name["mean_height"][0, 0] == pytest.approx((1.0 + 2.0 + 3.0) / 3 / 4)
    assert by_name["min_height"][0, 0] == pytest.approx(1.0 / 4)
    assert by_name["mean_intensity"][3, 3] == pytest.approx(0.3)
    assert ((bev >= 0) & (bev <= 1)).all()


def test_density_saturates():
    enc = BEVEncoder(grid=GRID, channels=["log_density"], density_norm=8)
    pts = np.tile([[0.5, -1.5, 0.0, 0.0]], (100, 1)).astype(np.float32)
    assert enc.encode(pts).bev[0, 0, 0] == 1.0


def test_out_buffer_is_overwritten():
    enc = BEVEncoder(grid=GRID)
    buf = np.full((3, 4, 4), 7.0, dtype=np.float32)
    scan = enc.encode(cell_points(), out=buf)
    assert scan.bev is buf
    np.testing.assert_array_equal(buf, enc.encode(cell_points()).bev)
    with pytest.raises(ValueError, match="out must be"):
        enc.encode(cell_points(), out=np.zeros((2, 4, 4), np.float32))


@pytest.mark.parametrize(
    ("rule", "expected"),
    [
        ("any", {(0, 0): MOVING, (1, 2): IGNORE, (3, 3): MOVING, (2, 2): STATIC}),
        ("majority", {(0, 0): STATIC, (1, 2): IGNORE, (3, 3): MOVING, (2, 2): STATIC}),
    ],
)
def test_labels_to_cells(rule, expected):
    enc = BEVEncoder(grid=GRID, label_rule=rule)
    pts = np.array(
        [
            [0.5, -1.5, 0, 0],
            [0.5, -1.5, 0, 0],
            [0.5, -1.5, 0, 0],  # (0,0): 1 moving, 2 static
            [1.5, 0.5, 0, 0],  # (1,2): only an ignored point
            [3.5, 1.5, 0, 0],
            [3.5, 1.5, 0, 0],
            [3.5, 1.5, 0, 0],  # (3,3): 2 moving, 1 ignored -> moving under both rules
            [2.5, 0.5, 0, 0],
            [2.5, 0.5, 0, 0],  # (2,2): 1 moving, 1 static -> a tie is not a majority
            [9.0, 0.0, 0, 0],  # outside: its label must not leak anywhere
        ],
        dtype=np.float32,
    )
    motion = np.array([1, 0, 0, 255, 1, 1, 255, 1, 0, 1], dtype=np.uint8)
    if rule == "any":
        expected = {**expected, (2, 2): MOVING}
    labels = enc.encode_labels(enc.encode(pts).cells, motion)
    assert labels.shape == (4, 4) and labels.dtype == np.uint8
    for (r, c), v in expected.items():
        assert labels[r, c] == v, (r, c)
    empty = np.ones((4, 4), bool)
    empty[[0, 1, 3, 2], [0, 2, 3, 2]] = False
    assert (labels[empty] == IGNORE).all()


def test_back_projection_indices():
    enc = BEVEncoder(grid=GRID)
    scan = enc.encode(cell_points())
    pred = np.zeros(16, dtype=bool)
    pred[15] = True  # cell (3, 3) predicted moving
    per_point = np.zeros(len(scan.cells), bool)
    per_point[scan.inside] = pred[scan.cells[scan.inside]]
    assert per_point.tolist() == [False] * 4 + [True, True] + [False, False]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"channels": ["max_height", "colour"]}, "unknown"),
        ({"channels": []}, "empty"),
        ({"channels": ["max_height", "max_height"]}, "duplicates"),
        ({"label_rule": "most"}, "label_rule"),
        ({"density_norm": 1.0}, "density_norm"),
    ],
)
def test_bad_encoder_config(kwargs, message):
    with pytest.raises(ValueError, match=message):
        BEVEncoder(grid=GRID, **kwargs)


def _pose(yaw, t):
    m = np.eye(4)
    m[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    m[:3, 3] = t
    return m


def _window(padded_tail: bool) -> Window:
    rng = np.random.default_rng(3)

    def frame():
        pts = rng.uniform([-5, -20, -2.5, 0], [55, 20, 1.0, 1], (4000, 4)).astype(np.float32)
        sem = rng.choice([40, 50, 252, 0], size=len(pts)).astype(np.uint16)
        return Frame(pts, sem, np.zeros_like(sem))

    f0, f1, f2 = frame(), frame(), frame()
    poses = [_pose(0.05, (2.0, 0.3, 0)), _pose(0.02, (1.0, 0.1, 0)), _pose(0, (0, 0, 0))]
    frames = (f0, f1, f1) if padded_tail else (f0, f1, f2)
    if padded_tail:
        poses[2] = poses[1]
    return Window("00", (2, 1, 0), frames, np.stack(poses), (False, False, padded_tail))


def test_encode_window_folds_compensation():
    enc = BEVEncoder()
    win = _window(padded_tail=False)
    fused = enc.encode_window(win)
    comp = compensate_window(win)
    ref = np.stack([enc.encode(f.points).bev for f in comp.frames])
    assert fused.bev.shape == (3, 3, 480, 320)
    # the fused path rounds in a different order: allow a handful of edge points to move cell
    assert (np.abs(fused.bev - ref) > 1e-5).mean() < 1e-4
    np.testing.assert_array_equal(fused.bev[0], ref[0])
    # labels are those of frame t
    cur = enc.encode(win.frames[0].points)
    np.testing.assert_array_equal(fused.cells, cur.cells)
    assert fused.point_motion is not None and fused.motion is not None
    assert fused.point_motion.tolist() == [
        {0: 255, 252: 1}.get(int(s), 0) for s in win.frames[0].semantic
    ]
    np.testing.assert_array_equal(fused.motion, enc.encode_labels(cur.cells, fused.point_motion))
    # compensate=False rasterises each scan in its own frame
    raw = enc.encode_window(win, compensate=False)
    np.testing.assert_array_equal(raw.bev[1], enc.encode(win.frames[1].points).bev)


def test_encode_window_padded_frames_repeat():
    enc = BEVEncoder()
    out = enc.encode_window(_window(padded_tail=True))
    np.testing.assert_array_equal(out.bev[2], out.bev[1])
    assert out.padded == (False, False, True)


def test_unlabelled_window_has_no_labels():
    win = _window(False)
    frames = tuple(Frame(f.points, None, None) for f in win.frames)
    out = BEVEncoder().encode_window(Window("00", win.frame_ids, frames, win.poses, win.padded))
    assert out.motion is None and out.point_motion is None


def test_semantic_channels_hand_computed():
    """Group masks from raw ids: a parked and a moving car both light the vehicle channel."""
    grid = BEVGrid(x_range=(0, 4), y_range=(-2, 2), z_range=(-2, 2), resolution=1.0)
    enc = BEVEncoder(
        grid=grid,
        channels=("occupancy", "semantic_vehicle", "semantic_person", "semantic_two_wheeler"),
    )
    pts = np.array(
        [
            [0.5, -1.5, 0, 0],
            [1.5, -0.5, 0, 0],
            [2.5, 0.5, 0, 0],
            [3.5, 1.5, 0, 0],
            [0.5, 1.5, 0, 0],
        ],
        dtype=np.float32,
    )
    sem = np.array(
        [10, 252, 254, 253, 40], dtype=np.uint16
    )  # car, moving car, person, cyclist, road
    bev = enc.encode(pts, semantic=sem).bev
    occupied = np.zeros((4, 4))
    occupied[[0, 1, 2, 3, 0], [0, 1, 2, 3, 3]] = 1
    np.testing.assert_array_equal(bev[0], occupied)
    vehicle = np.zeros((4, 4))
    vehicle[[0, 1], [0, 1]] = 1
    np.testing.assert_array_equal(bev[1], vehicle)
    assert bev[2].sum() == 1 and bev[2, 2, 2] == 1
    assert bev[3].sum() == 1 and bev[3, 3, 3] == 1
    with pytest.raises(ValueError, match="semantic labels"):
        enc.encode(pts)
