"""Augmentations of a window: cut-and-paste motion, frozen windows, flip / rotation / scaling /
dropout, configs, the frame filter after augmentation, and the before/after picture."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest
from hydra import compose, initialize_config_module
from hydra.core.global_hydra import GlobalHydra

from bevmtl.config import build, register_resolvers
from bevmtl.data.augment import (
    Compose,
    CutPasteMotion,
    FrozenWindow,
    PastOcclusion,
    RandomFlip,
    RandomPointDropout,
    RandomRotation,
    RandomScaling,
    RandomTranslation,
    moving_points,
)
from bevmtl.data.boxes import Boxes
from bevmtl.data.datamodule import BEVDataModule
from bevmtl.data.motion import compensate_window
from bevmtl.data.semantickitti import Frame, Window
from bevmtl.geometry import BEVGrid

register_resolvers()

CAR, MOVING_CAR, ROAD, BUILDING, VEGETATION = 10, 252, 40, 50, 70
CAR_BOX = np.array([10.0, 3.0, -0.9, 4.0, 1.8, 1.5, 0.3])  # x, y, z, l, w, h, yaw


def _box_points(box: npt.NDArray[np.float64], step: float = 0.3) -> npt.NDArray[np.float32]:
    """Points filling an oriented box (LiDAR frame, metres), remission 0.5."""
    x, y, z, length, width, height, yaw = box
    u, v, w = np.meshgrid(
        np.arange(-length / 2 + 0.05, length / 2, step),
        np.arange(-width / 2 + 0.05, width / 2, step),
        np.arange(-height / 2 + 0.05, height / 2, step),
        indexing="ij",
    )
    c, s = math.cos(yaw), math.sin(yaw)
    u, v, w = u.ravel(), v.ravel(), w.ravel()
    pts = np.stack([x + c * u - s * v, y + s * u + c * v, z + w, np.full_like(u, 0.5)], axis=1)
    return pts.astype(np.float32)


def _inside(
    points: npt.NDArray[np.floating], box: npt.NDArray[np.float64]
) -> npt.NDArray[np.bool_]:
    """Which points lie in the oriented box (1 cm tolerance)."""
    x, y, z, length, width, height, yaw = box
    dx, dy = points[:, 0] - x, points[:, 1] - y
    c, s = math.cos(yaw), math.sin(yaw)
    u, v = c * dx + s * dy, -s * dx + c * dy
    tol = 0.01
    return (
        (np.abs(u) <= length / 2 + tol)
        & (np.abs(v) <= width / 2 + tol)
        & (np.abs(points[:, 2] - z) <= height / 2 + tol)
    )


def _frame(extra: npt.NDArray[np.float32] | None = None, clutter: bool = False) -> Frame:
    """A static street scene in frame t: road grid, a wall at y = 14 m, car instance 7."""
    gx, gy = np.meshgrid(np.arange(-20.0, 40.0, 0.5), np.arange(-15.0, 15.0, 0.5), indexing="ij")
    road = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, -1.73), np.zeros(gx.size)], 1)
    wx, wz = np.meshgrid(np.arange(-20.0, 40.0, 0.2), np.arange(-1.6, 2.0, 0.4), indexing="ij")
    wall = np.stack([wx.ravel(), np.full(wx.size, 14.0), wz.ravel(), np.ones(wx.size)], 1)
    car = _box_points(CAR_BOX)
    parts = [road, wall, car]
    sem = [np.full(len(road), ROAD), np.full(len(wall), BUILDING), np.full(len(car), CAR)]
    inst = [np.zeros(len(road)), np.zeros(len(wall)), np.full(len(car), 7)]
    if clutter:  # bushes on every free cell: nowhere to paste
        bx, by = np.meshgrid(np.arange(-20, 40, 0.2), np.arange(-15, 15, 0.2), indexing="ij")
        bush = np.stack([bx.ravel(), by.ravel(), np.full(bx.size, -1.2), np.zeros(bx.size)], 1)
        parts.append(bush)
        sem.append(np.full(len(bush), VEGETATION))
        inst.append(np.zeros(len(bush)))
    if extra is not None:
        parts.append(extra)
        sem.append(np.full(len(extra), BUILDING))
        inst.append(np.zeros(len(extra)))
    return Frame(
        np.concatenate(parts).astype(np.float32),
        np.concatenate(sem).astype(np.uint16),
        np.concatenate(inst).astype(np.uint16),
    )


def _window(num_frames: int = 3, padded_last: bool = False, **kwargs: bool) -> Window:
    """A compensated window (identity poses) of a static scene with the car's box."""
    frames = [_frame(**kwargs) for _ in range(num_frames)]
    padded = [False] * num_frames
    if padded_last:
        frames[-1], padded[-1] = frames[-2], True
    boxes = Boxes(
        names=np.array(["car"]),
        boxes=CAR_BOX[None].copy(),
        instance=np.array([7]),
        moving=np.array([False]),
        num_points=np.array([len(_box_points(CAR_BOX))]),
    )
    return Window(
        sequence="00",
        frame_ids=tuple(range(num_frames - 1, -1, -1)),
        frames=tuple(frames),
        poses=np.tile(np.eye(4), (num_frames, 1, 1)),
        padded=tuple(padded),
        boxes=boxes,
    )


def _cutpaste(**kwargs: object) -> CutPasteMotion:
    args: dict[str, object] = {"max_objects": 1, "offset_y": (-3.0, 3.0), "speed": (0.5, 1.5)}
    args.update(kwargs)
    return CutPasteMotion(**args)  # type: ignore[arg-type]


def _centroid(frame: Frame, instance: int) -> npt.NDArray[np.float64]:
    assert frame.instance is not None
    return frame.points[frame.instance == instance, :3].astype(np.float64).mean(axis=0)


# ----------------------------------------------------------------------------- cut and paste


def test_cutpaste_labels_only_pasted_points_moving() -> None:
    window = _window()
    out = _cutpaste()(window, np.random.default_rng(0))
    for before, after in zip(window.frames, out.frames, strict=True):
        n = len(before.points)
        assert after.semantic is not None and after.instance is not None
        # the original points come first, unchanged, with their labels
        np.testing.assert_array_equal(after.points[:n], before.points)
        np.testing.assert_array_equal(after.semantic[:n], before.semantic)
        np.testing.assert_array_equal(after.instance[:n], before.instance)
        # every appended point is a moving car of the one fresh instance
        assert len(after.points) - n == len(_box_points(CAR_BOX))
        assert set(after.semantic[n:].tolist()) == {MOVING_CAR}
        assert set(after.instance[n:].tolist()) == {8}
        assert moving_points(after) == len(after.points) - n


def test_cutpaste_displacement_grows_along_x() -> None:
    for seed in range(5):
        out = _cutpaste()(_window(), np.random.default_rng(seed))
        shift = [_centroid(f, 8) - _centroid(f, 7) for f in out.frames]
        dx = [s[0] for s in shift]
        # oldest frame (last) to current (first): displacement grows along x by v per frame
        assert dx[2] < dx[1] < dx[0]
        v = dx[0] - dx[1]
        assert 0.5 - 1e-4 <= v <= 1.5 + 1e-4
        assert dx[1] - dx[2] == pytest.approx(v, abs=1e-4)
        assert [s[1] for s in shift] == pytest.approx([shift[0][1]] * 3, abs=1e-4)
        assert [s[2] for s in shift] == pytest.approx([0.0] * 3, abs=1e-5)


def test_cutpaste_only_in_the_n_most_recent_frames() -> None:
    out = _cutpaste(num_frames=2)(_window(), np.random.default_rng(1))
    counts = [moving_points(f) for f in out.frames]
    assert counts[0] > 0 and counts[1] > 0 and counts[2] == 0


def test_cutpaste_no_duplicate_points() -> None:
    out = _cutpaste(max_objects=3)(_window(), np.random.default_rng(2))
    for frame in out.frames:
        assert len(np.unique(frame.points[:, :3], axis=0)) == len(frame.points)


def test_cutpaste_boxes_and_instances() -> None:
    window = _window()
    out = _cutpaste()(window, np.random.default_rng(3))
    assert out.boxes is not None and window.boxes is not None
    assert out.boxes.instance.tolist() == [7, 8]
    assert out.boxes.moving.tolist() == [False, True]
    np.testing.assert_array_equal(out.boxes.boxes[0], CAR_BOX)
    moved = out.boxes.boxes[1]
    # the moving box holds the copy in scan t and has the original's size and heading
    np.testing.assert_allclose(moved[2:], CAR_BOX[2:])
    assert out.frames[0].instance is not None
    assert _inside(out.frames[0].points[out.frames[0].instance == 8], moved).all()
    assert out.boxes.num_points[1] == np.count_nonzero(out.frames[0].instance == 8)
    assert window.boxes.instance.tolist() == [7]  # the input is not modified


def test_cutpaste_can_remove_the_original() -> None:
    out = _cutpaste(keep_original=False)(_window(), np.random.default_rng(4))
    for frame in out.frames:
        assert frame.instance is not None
        assert not (frame.instance == 7).any() and (frame.instance == 8).any()
    assert out.boxes is not None
    assert out.boxes.instance.tolist() == [8]


def test_cutpaste_rejects_colliding_placements() -> None:
    window = _window(clutter=True)
    out = _cutpaste(max_tries=20)(window, np.random.default_rng(5))
    assert out is window  # every placement lands on a bush


def test_cutpaste_rejects_the_ego_vehicle() -> None:
    # the only offset puts the copy in scan t onto the sensor (x = 0, y = 0)
    fixed = {"offset_x": (-10.0, -10.0), "offset_y": (-3.0, -3.0), "speed": (1.0, 1.0)}
    window = _window()
    assert _cutpaste(**fixed)(window, np.random.default_rng(6)) is window
    out = _cutpaste(**fixed, ego_half_size=(0.01, 0.01))(window, np.random.default_rng(6))
    assert moving_points(out.frames[0]) > 0  # the same placement is free without the ego car
    # past sensors count too: copies at x = 8, 7, 6 m clear the sensor of scan t, but not a
    # sensor of scan t-1 placed at x = 7 m
    moved = replace(window, origins=np.array([[0.0, 0.0, 0.0], [7.0, 0.0, 0.0], [0, 0, 0]]))
    away = {"offset_x": (-2.0, -2.0), "offset_y": (-3.0, -3.0), "speed": (1.0, 1.0)}
    assert moving_points(_cutpaste(**away)(window, np.random.default_rng(0)).frames[0]) > 0
    assert _cutpaste(**away)(moved, np.random.default_rng(0)) is moved


def test_cutpaste_keeps_the_copy_in_the_grid() -> None:
    window = _window()
    out = _cutpaste(x_range=(0.0, 48.0), y_range=(-16.0, 16.0), offset_x=(-15.0, -14.0))(
        window, np.random.default_rng(7)
    )
    assert out is window  # the copy would be behind the sensor, outside the grid


def test_cutpaste_leaves_windows_with_motion_alone() -> None:
    window = _window()
    frames = list(window.frames)
    sem = frames[1].semantic.copy()  # type: ignore[union-attr]
    sem[-1] = 254  # one moving person in a past scan
    frames[1] = replace(frames[1], semantic=sem)
    moving = replace(window, frames=tuple(frames))
    assert _cutpaste()(moving, np.random.default_rng(0)) is moving


def test_cutpaste_keeps_padded_frames_shared() -> None:
    window = _window(padded_last=True)
    out = _cutpaste()(window, np.random.default_rng(8))
    assert out.frames[2] is out.frames[1]
    assert moving_points(out.frames[0]) > 0


# ----------------------------------------------------------------------------- frozen windows


def _moving_window() -> Window:
    """``_window()`` whose car moves 1 m along x a scan (raw 252, box moving), sensors apart."""
    frames = []
    for k in range(3):
        f = _frame()
        assert f.semantic is not None and f.instance is not None
        car = f.instance == 7
        pts = f.points.copy()
        pts[car, 0] -= k  # the car was 1 m further back in each older scan
        frames.append(replace(f, points=pts, semantic=np.where(car, MOVING_CAR, f.semantic)))
    window = replace(_window(), frames=tuple(frames))
    assert window.boxes is not None
    boxes = replace(window.boxes, moving=np.array([True]))
    origins = np.array([[0.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [-2.0, 0.0, 0.0]])
    return replace(window, boxes=boxes, origins=origins)


def test_frozen_window_copies_scan_t_and_labels_it_static() -> None:
    window = _moving_window()
    out = FrozenWindow(p=1.0, max_dropout=0.3, point_noise=0.01, pose_noise=0.02)(
        window, np.random.default_rng(3)
    )
    current = window.frames[0]
    assert current.semantic is not None
    # scan t keeps its points; its moving car becomes a static car, nothing else changes
    np.testing.assert_array_equal(out.frames[0].points, current.points)
    expected = np.where(current.semantic == MOVING_CAR, CAR, current.semantic)
    np.testing.assert_array_equal(out.frames[0].semantic, expected)
    assert all(moving_points(f) == 0 for f in out.frames)
    car_t = _centroid(current, 7)
    grown = CAR_BOX + np.array([0, 0, 0, 0.3, 0.3, 0.3, 0])  # the box, 15 cm more on each side
    for copy in out.frames[1:]:
        assert copy.semantic is not None and copy.instance is not None
        assert 0.65 * len(current.points) <= len(copy.points) < len(current.points)
        # the car sits where scan t has it (not 1 or 2 m back), give or take the noise
        np.testing.assert_allclose(_centroid(copy, 7), car_t, atol=0.1)
        assert set(np.unique(copy.semantic)) <= set(np.unique(expected))
        # labels travel with their points: every car point of the copy lies in the car's box
        assert _inside(copy.points[copy.instance == 7], grown).all()
    # the copies are new looks, not the same points: noise of about point_noise per axis
    # (plus one shift per copy), and no two copies alike
    a, b = out.frames[1], out.frames[2]
    road_z = a.points[a.semantic == ROAD, 2]  # type: ignore[operator]
    assert 0.005 < float(np.std(road_z)) < 0.02
    assert len(a.points) != len(b.points) or not np.array_equal(a.points, b.points)
    assert out.boxes is not None and not out.boxes.moving.any()
    np.testing.assert_array_equal(out.origins, np.zeros((3, 3)))
    # the input is left as it is
    assert moving_points(window.frames[1]) > 0 and window.boxes is not None
    assert window.boxes.moving.all()


def test_frozen_window_without_noise_is_exact_copies() -> None:
    out = FrozenWindow(p=1.0, max_dropout=0.0, point_noise=0.0, pose_noise=0.0).apply(
        _moving_window(), np.random.default_rng(0)
    )
    for copy in out.frames[1:]:
        np.testing.assert_array_equal(copy.points, out.frames[0].points)
        np.testing.assert_array_equal(copy.semantic, out.frames[0].semantic)


def test_frozen_window_probability_and_parameters() -> None:
    window = _moving_window()
    assert FrozenWindow(p=0.0)(window, np.random.default_rng(0)) is window
    with pytest.raises(ValueError, match=r"FrozenWindow\.max_dropout"):
        FrozenWindow(max_dropout=1.0)
    with pytest.raises(ValueError, match=r"FrozenWindow\.pose_noise"):
        FrozenWindow(pose_noise=-0.1)
    with pytest.raises(ValueError, match=r"FrozenWindow\.p"):
        FrozenWindow(p=2.0)


# ----------------------------------------------------------------------------- past occlusion

MOVING_PERSON = 254
#: wall points at x = 10 m of the occlusion window: y [m] (at z = -1.5 and z = +0.5 m)
WALL_Y = (0.0, 1.9, 2.1, 2.3, 3.0)


def _occlusion_window() -> Window:
    """Sensors at x = 0, -1, -2 m (frame t, z = 0); scan t holds one eligible point, the wall's
    (10, 0, -1) building point; every past scan holds the wall, a moving person at (10, 0.1, -1)
    and a road point at (8, 0, -1.73)."""
    wall = [(10.0, y, z) for z in (-1.5, 0.5) for y in WALL_Y]
    past_xyz = [*wall, (10.0, 0.1, -1.0), (8.0, 0.0, -1.73)]
    past_sem = [BUILDING] * len(wall) + [MOVING_PERSON, ROAD]

    def frame(xyz: list[tuple[float, float, float]], sem: list[int]) -> Frame:
        pts = np.column_stack([np.array(xyz), np.full(len(xyz), 0.5)]).astype(np.float32)
        inst = np.arange(len(xyz), dtype=np.uint16)  # one id per point: rows stay traceable
        return Frame(pts, np.array(sem, dtype=np.uint16), inst)

    current = frame([(10.0, 0.0, -1.0), (10.0, 0.1, -1.0), (5.0, 0.0, -1.73)],
                    [BUILDING, MOVING_PERSON, ROAD])  # fmt: skip
    return Window(
        sequence="00",
        frame_ids=(2, 1, 0),
        frames=(current, frame(past_xyz, past_sem), frame(past_xyz, past_sem)),
        poses=np.tile(np.eye(4), (3, 1, 1)),
        padded=(False, False, False),
        origins=np.array([[0.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [-2.0, 0.0, 0.0]]),
    )


def test_past_occlusion_shadow_by_hand() -> None:
    # a slab 2 m wide at (4, 0), top at z = -0.5, seen from sensors at x = -2 and -1 m:
    # half-angles atan(1/6) and atan(1/5), so at x = 10 m (12 and 11 m away) it hides |y| <= 2
    # and |y| <= 2.2; of the two heights only z = -1.5 lies below the line over its top
    slabs, tops = np.array([[4.0, 0.0, 2.0]]), np.array([-0.5])
    wall = np.array([(10.0, y, z) for z in (-1.5, 0.5) for y in WALL_Y], dtype=np.float32)
    near = np.array([[3.0, 0.0, -1.5]], dtype=np.float32)  # in front of the slab: never hidden
    for sensor, hidden_y in (((-2.0, 0, 0), (0.0, 1.9)), ((-1.0, 0, 0), (0.0, 1.9, 2.1))):
        got = PastOcclusion.shadowed(np.vstack([wall, near]), np.array(sensor), slabs, tops)
        expected = [z == -1.5 and y in hidden_y for z in (-1.5, 0.5) for y in WALL_Y] + [False]
        assert got.tolist() == expected
    # the line from the sensor at x = -2 (z = 0) over the top, 6 m away at z = -0.5, is at
    # z = -1.0 12 m away (x = 10): a point just above it stays, one just below goes
    probe = np.array([[10.0, 0.0, -0.99], [10.0, 0.0, -1.01]], dtype=np.float32)
    assert PastOcclusion.shadowed(probe, np.array([-2.0, 0, 0]), slabs, tops).tolist() == [
        False,
        True,
    ]


def test_past_occlusion_hides_static_points_of_past_scans_only() -> None:
    # one eligible point and fixed draws: the slab is halfway from the oldest sensor (-2, 0) to
    # (10, 0), at (4, 0), 2 m wide, its top 1.23 m above the ground 1.73 m below the sensor
    transform = PastOcclusion(
        p=1.0, max_occluders=1, width=(2.0, 2.0), height=(1.23, 1.23), fraction=(0.5, 0.5)
    )
    window = _occlusion_window()
    out = transform.apply(window, np.random.default_rng(0))
    assert out.frames[0] is window.frames[0]  # scan t as it was
    for k, hidden_y in ((1, (0.0, 1.9, 2.1)), (2, (0.0, 1.9))):
        before, after = window.frames[k], out.frames[k]
        assert before.instance is not None and after.instance is not None
        assert after.semantic is not None
        gone = sorted(set(before.instance.tolist()) - set(after.instance.tolist()))
        # rows: the wall at z = -1.5 first (one per WALL_Y), ..., the road point last
        expected = [WALL_Y.index(y) for y in hidden_y] + [len(before.points) - 1]
        assert gone == expected  # the low wall points in the shadow and the road point
        # the moving person in the shadow stays, and every label stays with its point
        assert MOVING_PERSON in after.semantic.tolist()
        rows = after.instance.astype(np.int64)
        np.testing.assert_array_equal(after.points, before.points[rows])
        np.testing.assert_array_equal(after.semantic, before.semantic[rows])  # type: ignore[index]
    # the same draws give the same window
    again = transform.apply(window, np.random.default_rng(0))
    for a, b in zip(out.frames, again.frames, strict=True):
        np.testing.assert_array_equal(a.points, b.points)


def test_past_occlusion_invariants_on_a_scene() -> None:
    window = _moving_window()  # a car moving 1 m a scan beside a wall and a road, sensors apart
    transform = PastOcclusion(p=1.0, max_occluders=3, x_range=(0.0, 30.0), y_range=(-15.0, 15.0))
    removed = 0
    for seed in range(10):
        out = transform.apply(window, np.random.default_rng(seed))
        assert out.frames[0] is window.frames[0]
        for before, after in zip(window.frames[1:], out.frames[1:], strict=True):
            assert before.semantic is not None and after.semantic is not None
            removed += len(before.points) - len(after.points)
            # moving points are never removed
            assert np.count_nonzero(after.semantic == MOVING_CAR) == np.count_nonzero(
                before.semantic == MOVING_CAR
            )
            assert len(after.semantic) == len(after.points) == len(after.instance)  # type: ignore[arg-type]
    assert removed > 0


def test_past_occlusion_leaves_what_it_cannot_label_alone() -> None:
    window = _occlusion_window()
    unlabelled = replace(window, frames=(replace(window.frames[0], semantic=None),
                                         *window.frames[1:]))  # fmt: skip
    transform = PastOcclusion(p=1.0)
    assert transform.apply(unlabelled, np.random.default_rng(0)) is unlabelled
    outside = PastOcclusion(p=1.0, x_range=(20.0, 30.0))  # no eligible point in the area
    assert outside.apply(window, np.random.default_rng(0)) is window
    # a padded past scan that repeats scan t stays scan t
    padded = replace(window, frames=(window.frames[0],) * 3, padded=(False, True, True))
    out = PastOcclusion(p=1.0, fraction=(0.5, 0.5)).apply(padded, np.random.default_rng(0))
    assert all(f is window.frames[0] for f in out.frames)
    assert PastOcclusion(p=0.0)(window, np.random.default_rng(0)) is window


def test_past_occlusion_parameters_name_the_field() -> None:
    with pytest.raises(ValueError, match=r"PastOcclusion\.width"):
        PastOcclusion(width=(3.0, 1.0))
    with pytest.raises(ValueError, match=r"PastOcclusion\.height"):
        PastOcclusion(height=(0.0, 1.0))
    with pytest.raises(ValueError, match=r"PastOcclusion\.fraction"):
        PastOcclusion(fraction=(0.5, 1.0))
    with pytest.raises(ValueError, match=r"PastOcclusion\.max_occluders"):
        PastOcclusion(max_occluders=0)
    with pytest.raises(ValueError, match=r"PastOcclusion\.p"):
        PastOcclusion(p=-0.1)


# ----------------------------------------------------------------------------- geometry


def _points_of(frame: Frame, instance: int) -> npt.NDArray[np.float32]:
    assert frame.instance is not None
    return frame.points[frame.instance == instance]


@pytest.mark.parametrize(
    "transform",
    [
        RandomFlip(p=1.0),
        RandomRotation(max_angle_deg=40.0),
        RandomScaling(0.8, 1.2),
        RandomTranslation(std=(0.5, 0.5, 0.3)),
    ],
    ids=["flip", "rotation", "scaling", "translation"],
)
def test_geometric_transforms_keep_labels_and_boxes_aligned(transform: object) -> None:
    window = _window()
    out = transform(window, np.random.default_rng(9))  # type: ignore[operator]
    assert out.boxes is not None
    for before, after in zip(window.frames, out.frames, strict=True):
        np.testing.assert_array_equal(after.semantic, before.semantic)  # same points, same order
        np.testing.assert_array_equal(after.instance, before.instance)
        assert _inside(_points_of(after, 7), out.boxes.boxes[0]).all()
        # no other point moved into the box (the box is still the car's)
        assert _inside(after.points, out.boxes.boxes[0]).sum() == len(_points_of(after, 7))
    # one change for the whole window: frames that were equal stay equal
    for after in out.frames[1:]:
        np.testing.assert_array_equal(after.points, out.frames[0].points)


def test_flip_by_hand() -> None:
    out = RandomFlip(p=1.0)(_window(), np.random.default_rng(0))
    assert out.boxes is not None
    np.testing.assert_allclose(out.boxes.boxes[0], [10.0, -3.0, -0.9, 4.0, 1.8, 1.5, -0.3])
    np.testing.assert_allclose(out.frames[0].points[:, 1], -_window().frames[0].points[:, 1])


def test_rotation_by_hand_and_origins() -> None:
    # apply() skips the probability draw: its first draw is the angle
    drawn = math.radians(np.random.default_rng(11).uniform(-30.0, 30.0))
    window = replace(_window(), origins=np.array([[0.0, 0, 0], [-1.0, 0, 0], [-2.0, 0, 0]]))
    out = RandomRotation(max_angle_deg=30.0).apply(window, np.random.default_rng(11))
    assert abs(drawn) > 0.01
    assert out.boxes is not None and out.origins is not None
    c, s = math.cos(drawn), math.sin(drawn)
    np.testing.assert_allclose(out.boxes.boxes[0, :2], [10 * c - 3 * s, 10 * s + 3 * c], atol=1e-9)
    assert out.boxes.boxes[0, 6] == pytest.approx(0.3 + drawn)
    np.testing.assert_allclose(out.origins[2], [-2 * c, -2 * s, 0.0], atol=1e-12)


def test_translation_by_hand_and_origins() -> None:
    # apply() skips the probability draw: its first draws are the three normals
    shift = np.random.default_rng(5).normal(0.0, 1.0, 3) * [0.0, 0.2, 0.15]
    assert abs(shift[1]) > 0.01 and abs(shift[2]) > 0.01 and shift[0] == 0.0
    window = replace(_window(), origins=np.array([[0.0, 0, 0], [-1.0, 0, 0], [-2.0, 0, 0]]))
    out = RandomTranslation(std=(0.0, 0.2, 0.15)).apply(window, np.random.default_rng(5))
    assert out.boxes is not None and out.origins is not None
    np.testing.assert_allclose(out.boxes.boxes[0, :3], [10.0, 3.0 + shift[1], -0.9 + shift[2]])
    np.testing.assert_array_equal(out.boxes.boxes[0, 3:], window.boxes.boxes[0, 3:])  # type: ignore[union-attr]
    np.testing.assert_allclose(out.origins, window.origins + shift, atol=1e-12)  # type: ignore[operator]
    for before, after in zip(window.frames, out.frames, strict=True):
        np.testing.assert_allclose(after.points[:, :3], before.points[:, :3] + shift, atol=1e-6)
        np.testing.assert_array_equal(after.points[:, 3], before.points[:, 3])  # remission kept
    # no shift at std 0: the window as it was
    same = RandomTranslation(std=(0.0, 0.0, 0.0)).apply(window, np.random.default_rng(5))
    np.testing.assert_array_equal(same.frames[0].points, window.frames[0].points)
    for bad in [(0.1, 0.1), (0.0, -0.1, 0.1), (0.0, 0.0, float("nan")), "0.1", (0, 0, "x"), 0.1]:
        with pytest.raises(ValueError, match=r"RandomTranslation\.std"):
            RandomTranslation(std=bad)
    with pytest.raises(ValueError, match=r"RandomTranslation\.p"):
        RandomTranslation(p=2.0)


def test_translation_in_z_changes_the_height_channel_alone(synthetic_sequence: object) -> None:
    """The sensor origins move with the points: every ray, so the visibility channels, remission
    and density stay exactly as they were, and each occupied cell's height rises by dz."""
    from bevmtl.data.bev import BEVEncoder
    from bevmtl.data.semantickitti import SemanticKITTISequence, load_window

    seq = SemanticKITTISequence(synthetic_sequence.path)  # type: ignore[attr-defined]
    window = Compose([])(load_window(seq, 2, 3), np.random.default_rng(0))
    grid = BEVGrid(x_range=(-25.6, 25.6), y_range=(-25.6, 25.6), resolution=0.4)
    channels = ["max_height", "max_intensity", "log_density", "free_space", "vacated"]
    encoder = BEVEncoder(grid=grid, channels=channels)
    dz = float(np.random.default_rng(3).normal(0.0, 1.0, 3)[2] * 0.05)
    moved = RandomTranslation(std=(0.0, 0.0, 0.05)).apply(window, np.random.default_rng(3))
    before, after = encoder.encode_window(window).bev, encoder.encode_window(moved).bev
    for i in range(1, len(channels)):
        np.testing.assert_array_equal(after[:, i], before[:, i], err_msg=channels[i])
    occupied = before[:, 2] > 0
    assert occupied.sum() > 50 and (before[:, 3:] > 0).any()  # something to see, some free space
    z_lo, z_hi = grid.z_range
    np.testing.assert_allclose(
        (after[:, 0] - before[:, 0])[occupied], dz / (z_hi - z_lo), atol=1e-5
    )


def test_dropout_drops_labels_with_points() -> None:
    window = _window()
    out = RandomPointDropout(max_rate=0.5, p=1.0)(window, np.random.default_rng(12))
    for before, after in zip(window.frames, out.frames, strict=True):
        assert len(after.points) < len(before.points)
        assert before.semantic is not None and after.semantic is not None
        pairs = zip(before.points.tolist(), before.semantic.tolist(), strict=True)
        lookup = {tuple(p): lab for p, lab in pairs}
        kept = zip(after.points.tolist(), after.semantic.tolist(), strict=True)
        assert all(lookup[tuple(p)] == lab for p, lab in kept)


def test_same_seed_same_output() -> None:
    pipeline = Compose(
        [_cutpaste(max_objects=2), RandomFlip(), RandomRotation(), RandomScaling(),
         RandomPointDropout(p=1.0)]
    )  # fmt: skip
    a = pipeline(_window(), np.random.default_rng(13))
    b = pipeline(_window(), np.random.default_rng(13))
    c = pipeline(_window(), np.random.default_rng(14))
    for fa, fb in zip(a.frames, b.frames, strict=True):
        np.testing.assert_array_equal(fa.points, fb.points)
        np.testing.assert_array_equal(fa.semantic, fb.semantic)
    assert a.boxes is not None and b.boxes is not None
    np.testing.assert_array_equal(a.boxes.boxes, b.boxes.boxes)
    assert not np.array_equal(a.frames[0].points[:100], c.frames[0].points[:100])


def test_compose_compensates_first(synthetic_sequence: object) -> None:
    from bevmtl.data.semantickitti import SemanticKITTISequence, load_window

    seq = SemanticKITTISequence(synthetic_sequence.path)  # type: ignore[attr-defined]
    window = load_window(seq, 2, 3)
    out = Compose([])(window, np.random.default_rng(0))
    ref = compensate_window(window)
    for a, b in zip(out.frames, ref.frames, strict=True):
        np.testing.assert_array_equal(a.points, b.points)
    assert out.origins is not None
    np.testing.assert_allclose(out.poses, np.tile(np.eye(4), (3, 1, 1)))
    # the sensor of scan k sits at the translation of inv(T_t) . T_k in frame t
    rel = np.linalg.inv(window.poses[0]) @ window.poses[2]
    np.testing.assert_allclose(out.origins[2], rel[:3, 3], atol=1e-9)


def test_invalid_parameters_name_the_field() -> None:
    with pytest.raises(ValueError, match=r"RandomFlip\.p"):
        RandomFlip(p=1.5)
    with pytest.raises(ValueError, match=r"CutPasteMotion\.speed"):
        CutPasteMotion(speed=(2.0, 1.0))
    with pytest.raises(ValueError, match="RandomScaling"):
        RandomScaling(low=0.0)


# ----------------------------------------------------------------------------- configs


def _augment_names() -> list[str]:
    import bevmtl.conf

    return sorted(p.stem for p in (Path(bevmtl.conf.__file__).parent / "augment").glob("*.yaml"))


@pytest.mark.parametrize("name", _augment_names())
def test_every_augment_config_composes_and_runs(name: str) -> None:
    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="bevmtl.conf", version_base="1.3"):
        cfg = compose("train", overrides=[f"augment={name}", "data.root=unused"])
    if name == "none":
        assert cfg.data.augment is None
        return
    pipeline = build(cfg.data.augment)
    assert isinstance(pipeline, Compose) and pipeline.transforms
    out = pipeline(_window(), np.random.default_rng(0))
    assert len(out.frames) == 3
    if "cutpaste" in name:
        assert moving_points(out.frames[0]) > 0
    if name == "frozen":  # p < 1 in the preset: it runs, and freezes a window when drawn
        frozen = pipeline.transforms[0]
        assert isinstance(frozen, FrozenWindow)
        assert (
            moving_points(frozen.apply(_moving_window(), np.random.default_rng(0)).frames[0]) == 0
        )


# ----------------------------------------------------------------------------- data module


@pytest.fixture(scope="module")
def quiet_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two short sequences with a quiet stretch (nothing moves) and parked cars."""
    from bevmtl.data.synth import SynthConfig, generate_dataset

    root = tmp_path_factory.mktemp("quiet")
    cfg = SynthConfig(
        num_sequences=1, num_frames=10, num_azimuth=800, quiet_stretches=1, quiet_length=6, seed=5
    )
    generate_dataset(root, cfg)
    return root


def _quiet_datamodule(root: Path, augment: Compose | None, **kwargs: object) -> BEVDataModule:
    args: dict[str, object] = {"min_moving_points": 20, **kwargs}
    return BEVDataModule(
        str(root),
        splits={"train": ["00"], "val": ["00"]},
        test_split="val",
        grid=BEVGrid(x_range=(0, 25.6), y_range=(-12.8, 12.8), resolution=0.2),
        augment=augment,
        **args,  # type: ignore[arg-type]
    )


def test_frame_filter_after_augmentation(quiet_root: Path) -> None:
    pipeline = Compose([CutPasteMotion(min_points=10, x_range=(0, 25.6), y_range=(-12.8, 12.8))])
    plain = _quiet_datamodule(quiet_root, None)
    plain.setup("fit")
    assert plain.train_windows is not None
    kept_plain, total = plain.train_windows
    assert total == 10 and kept_plain < total  # the quiet stretch fails the filter

    after = _quiet_datamodule(quiet_root, pipeline)
    after.setup("fit")
    assert after.train_windows is not None and after.train_windows[0] > kept_plain
    # the class frequencies are those of the augmented windows the filter kept
    ds = after.datasets["train"]
    cells = np.zeros(2)
    for k in ds.items:
        window = pipeline(ds.index[k], np.random.default_rng([pipeline.seed, k]))
        motion = after.encoder.encode_window(window).motion
        assert motion is not None
        cells += [(motion == 0).sum(), (motion == 1).sum()]
    assert after.class_frequencies() == pytest.approx(list(cells / cells.sum()), rel=1e-9)
    assert after.class_frequencies() != pytest.approx(plain.class_frequencies(), rel=1e-3)
    # a kept quiet window comes out of the loader with moving cells
    quiet = [i for i, k in enumerate(ds.items) if k not in plain.datasets["train"].items]
    assert quiet
    assert (ds[quiet[0]]["motion"] == 1).any()

    before = _quiet_datamodule(quiet_root, pipeline, filter_after_augment=False)
    before.setup("fit")
    assert before.train_windows == plain.train_windows
    # the cached filter gives the same answer
    again = _quiet_datamodule(quiet_root, pipeline)
    again.setup("fit")
    assert again.train_windows == after.train_windows
    # validation is never augmented by default
    assert after.datasets["val"].augment is None


def test_dataset_stream_is_reproducible(quiet_root: Path) -> None:
    import torch

    def first_samples() -> list[np.ndarray]:
        dm = _quiet_datamodule(quiet_root, Compose([RandomRotation(30.0)], seed=3))
        dm.setup("fit")
        torch.manual_seed(0)
        ds = dm.datasets["train"]
        return [ds[i]["bev"].numpy() for i in range(2)]

    a, b = first_samples(), first_samples()
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


def test_plan_draws_first_and_run_follows_it() -> None:
    pipeline = Compose([FrozenWindow(p=0.5), RandomFlip(p=0.5), RandomRotation(10.0, p=0.5)])
    plans = {pipeline.plan(np.random.default_rng(s)) for s in range(40)}
    assert len(plans) == 8  # each transform drawn on its own
    # the plan is drawn first: the flags are the stream's first three uniforms
    rng = np.random.default_rng(21)
    u = np.random.default_rng(21).random(3)
    assert pipeline.plan(rng) == tuple(bool(x < 0.5) for x in u)
    # an all-False plan is the compensated window itself; a wrong-sized plan is refused
    none = pipeline.run(_moving_window(), rng, (False, False, False))
    ref = compensate_window(_moving_window())
    for fa, fb in zip(none.frames, ref.frames, strict=True):
        np.testing.assert_array_equal(fa.points, fb.points)
    with pytest.raises(ValueError, match="plan of 2 flags for 3"):
        pipeline.run(_moving_window(), rng, (True, False))


def test_draws_that_apply_nothing_use_the_cached_sample(quiet_root: Path, tmp_path: Path) -> None:
    """With no frame filter, a window whose draw applies no transform is the unaugmented
    sample: it is read from (and written to) the cache; a frozen draw is made afresh."""
    frozen = Compose([FrozenWindow(p=0.5)], seed=4)
    plain = _quiet_datamodule(quiet_root, None, min_moving_points=0, cache=True)
    aug = _quiet_datamodule(
        quiet_root, frozen, min_moving_points=0, cache=True, cache_dir=str(tmp_path / "c")
    )
    plain.setup("fit")
    aug.setup("fit")
    ds, ref = aug.datasets["train"], plain.datasets["train"]
    drawn = [any(frozen.plan(ds.generator(0, i))) for i in range(len(ds))]
    assert any(drawn) and not all(drawn)
    for i, applied in enumerate(drawn):
        sample = ds[i]
        cached = ds._cache_path(ds.items[i])
        assert cached is not None and cached.exists() is not applied
        if applied:  # the frozen window: every cell static
            assert not (sample["motion"] == 1).any()
            continue
        # what the augmentation would have made of the window, rasterised: the same sample
        window = frozen.run(ds.index[ds.items[i]], np.random.default_rng(0), (False,))
        enc = aug.encoder.encode_window(window, aug.label_map)
        np.testing.assert_array_equal(sample["bev"].numpy(), enc.bev)
        np.testing.assert_array_equal(sample["point_cells"].numpy(), enc.cells)
        np.testing.assert_array_equal(sample["motion"].numpy(), enc.motion)
        np.testing.assert_array_equal(sample["point_motion"].numpy(), enc.point_motion)
        np.testing.assert_array_equal(sample["bev"].numpy(), ref[i]["bev"].numpy())
    # where a frame filter could redraw, every draw is made afresh and nothing is cached
    both = Compose([RandomFlip(p=0.5)], seed=4)
    filtered = _quiet_datamodule(quiet_root, both, cache=True, cache_dir=str(tmp_path / "f"))
    filtered.setup("fit")
    fds = filtered.datasets["train"]
    plans = [both.plan(fds.generator(0, i)) for i in range(len(fds))]
    assert (False,) in plans
    for i in range(len(fds)):
        fds[i]
    assert not (tmp_path / "f").exists() or not any((tmp_path / "f").rglob("*.npz"))


def test_frozen_windows_under_the_frame_filter_are_refused(quiet_root: Path) -> None:
    from bevmtl.errors import ConfigError

    frozen = Compose([FrozenWindow(p=0.2)])
    with pytest.raises(ConfigError, match=r"FrozenWindow.*data\.min_moving_points=20"):
        _quiet_datamodule(quiet_root, frozen)
    # filtering the raw labels first, or no filter, is fine
    _quiet_datamodule(quiet_root, frozen, filter_after_augment=False)
    _quiet_datamodule(quiet_root, frozen, min_moving_points=0)


def test_viz_renders_before_and_after(quiet_root: Path, tmp_path: Path) -> None:
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import open_dict

    from bevmtl.cli.viz import render

    GlobalHydra.instance().clear()
    with initialize_config_module(config_module="bevmtl.conf", version_base="1.3"):
        cfg = compose(
            "viz",
            overrides=[
                f"data.root={quiet_root}",
                "data.splits={train:['00'],val:['00'],test:['00']}",
                "augment=cutpaste",
                "augmented=true",
                "windows=[6]",
            ],
            return_hydra_config=True,
        )
    HydraConfig.instance().set_config(cfg)
    with open_dict(cfg):
        cfg.out_dir = str(tmp_path)
    written = render(cfg)
    names = sorted(p.name for p in written)
    assert "augment_00_000006.png" in names
    assert (tmp_path / "augment_00_000006.png").stat().st_size > 10_000
    with open_dict(cfg):
        cfg.data.augment = None
    with pytest.raises(ValueError, match="augmented=true needs an augmentation"):
        render(cfg)


def test_draws_depend_on_seed_epoch_and_position_only(quiet_root: Path) -> None:
    """A sample's augmentation is a function of (seed, epoch, position): the same with 0 or 2
    workers and any global torch seed, different across positions and epochs."""
    import torch
    from torch.utils.data import DataLoader

    from bevmtl.data.datamodule import collate_windows
    from bevmtl.data.sampling import EpochSampler

    def batches(workers: int, torch_seed: int, epoch: int) -> list[np.ndarray]:
        dm = _quiet_datamodule(quiet_root, Compose([RandomRotation(30.0)], seed=3))
        dm.setup("fit")
        ds = dm.datasets["train"]
        ds.items = [ds.items[0]] * 4  # one window at four positions
        torch.manual_seed(torch_seed)
        sampler = EpochSampler(len(ds), seed=7, shuffle=False)
        sampler.set_epoch(epoch)
        loader = DataLoader(
            ds, batch_size=1, sampler=sampler, num_workers=workers, collate_fn=collate_windows
        )
        return [b["bev"][0].numpy() for b in loader]

    a = batches(2, 0, epoch=0)
    for x, y in zip(a, batches(0, 123, epoch=0), strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], a[1])  # two positions of one window draw differently
    later = batches(2, 0, epoch=1)
    assert not any(np.array_equal(x, y) for x, y in zip(a, later, strict=True))
