"""Motion compensation: hand-computed transforms, invariants, float64 pose algebra."""

from __future__ import annotations

import numpy as np
import pytest

from bevmtl.data.motion import compensate, compensate_window, relative_transform
from bevmtl.data.semantickitti import Frame, Window


def pose(yaw: float = 0.0, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    m = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:3, 3] = t
    return m


def test_pure_translation():
    pts = np.array([[1.0, 2.0, 3.0, 0.5]], dtype=np.float32)
    # scan k was taken 1 m further forward than scan t: its points are 1 m further ahead in t
    out = compensate(pts, pose(t=(1.0, 0, 0)), pose())
    np.testing.assert_allclose(out, [[2.0, 2.0, 3.0, 0.5]], atol=1e-6)


def test_rotation_hand_computed():
    # Scan k sits at the world origin, unrotated; scan t at the same place turned 90 deg left.
    # A point 1 m ahead of scan k is then on scan t's right, i.e. its -y axis.
    pts = np.array([[1.0, 0.0, 0.0, 0.1]], dtype=np.float32)
    out = compensate(pts, pose(), pose(yaw=np.pi / 2))
    np.testing.assert_allclose(out[0, :3], [0.0, -1.0, 0.0], atol=1e-6)
    assert out[0, 3] == pytest.approx(0.1)


def test_matches_homogeneous_formula_and_round_trips():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-50, 50, size=(1000, 4)).astype(np.float32)
    tk, tt = pose(0.3, (5.0, -2.0, 0.1)), pose(-0.2, (1.0, 3.0, 0.0))
    out = compensate(pts, tk, tt)
    hom = np.c_[pts[:, :3].astype(np.float64), np.ones(len(pts))]
    ref = (np.linalg.inv(tt) @ tk @ hom.T).T[:, :3]
    np.testing.assert_allclose(out[:, :3], ref, atol=2e-5)
    np.testing.assert_array_equal(out[:, 3], pts[:, 3])
    back = compensate(out, tt, tk)
    np.testing.assert_allclose(back, pts, atol=5e-5)


def test_input_not_modified_and_float32_out():
    pts = np.ones((10, 4), dtype=np.float32)
    copy = pts.copy()
    out = compensate(pts, pose(t=(1, 1, 1)), pose())
    np.testing.assert_array_equal(pts, copy)
    assert out.dtype == np.float32 and out.shape == (10, 4)


def test_pose_algebra_is_float64_far_from_the_origin():
    # 100 km from the world origin a float32 pose loses centimetres; float64 keeps micrometres.
    pts = np.zeros((1, 4), dtype=np.float32)
    out = compensate(pts, pose(t=(100000.37, 0, 0)), pose(t=(100000.0, 0, 0)))
    assert out[0, 0] == pytest.approx(0.37, abs=1e-5)


def test_relative_transform_is_rigid_inverse():
    tk, tt = pose(0.5, (3, 4, 5)), pose(-1.0, (-1, 2, 0))
    rel = relative_transform(tk, tt)
    np.testing.assert_allclose(rel, np.linalg.inv(tt) @ tk, atol=1e-12)
    np.testing.assert_allclose(relative_transform(tt, tk) @ rel, np.eye(4), atol=1e-12)


@pytest.mark.parametrize("bad", [np.eye(3), np.full((4, 4), np.nan)])
def test_bad_poses(bad):
    with pytest.raises(ValueError, match="pose_k"):
        compensate(np.zeros((1, 4), np.float32), bad, np.eye(4))


def _window() -> Window:
    rng = np.random.default_rng(2)
    frames = [Frame(rng.uniform(-20, 20, (50, 4)).astype(np.float32), None, None) for _ in range(2)]
    # t=1 of a sequence with T=3: frames [1, 0, 0], the last one a padded repeat (same object)
    return Window(
        sequence="00",
        frame_ids=(1, 0, 0),
        frames=(frames[1], frames[0], frames[0]),
        poses=np.stack([pose(0.1, (1.0, 0, 0)), pose(), pose()]),
        padded=(False, False, True),
    )


def test_compensate_window():
    win = _window()
    out = compensate_window(win)
    assert out.frames[0] is win.frames[0]  # the current scan is untouched
    np.testing.assert_allclose(
        out.frames[1].points, compensate(win.frames[1].points, win.poses[1], win.poses[0])
    )
    assert out.frames[2] is out.frames[1]  # the padded repeat is compensated once and shared
    np.testing.assert_array_equal(out.poses, np.tile(np.eye(4), (3, 1, 1)))
    assert out.padded == win.padded
    again = compensate_window(out)
    for a, b in zip(again.frames, out.frames, strict=True):
        assert a is b  # compensating twice is a no-op
