"""The analysis scripts' own geometry (``scripts/``): numbers against hand-computed cases."""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from bevmtl.geometry import BEVGrid

ROOT = Path(__file__).resolve().parents[1]


def _load_script(name: str) -> ModuleType:
    """``scripts/NAME.py`` as a module; each imports ``free_space_gate`` beside it, whose
    scipy (connected components, maximum filter) is not a bevmtl dependency."""
    pytest.importorskip("scipy")
    path = ROOT / "scripts" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    with pytest.MonkeyPatch.context() as mp:
        mp.syspath_prepend(str(path.parent))
        mp.setitem(sys.modules, name, module)  # its dataclasses look their module up
        spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def temporal_gate() -> ModuleType:
    return _load_script("temporal_gate")


@pytest.fixture(scope="module")
def free_space_gate() -> ModuleType:
    return _load_script("free_space_gate")


def test_tally_pools_as_the_composite_score(free_space_gate: ModuleType) -> None:
    """Five points of a scored window on a 2 x 2 grid, then a window of a sequence the IoU is
    not over: its false positives count per scan, nothing else of it does."""
    fsg = free_space_gate
    target = fsg.Targets(
        truth=np.array([1, 1, 0, 0, 0], dtype=bool),  # two moving points ...
        labelled=np.array([1, 1, 1, 1, 0], dtype=bool),  # ... the last one ignored
        cells=np.array([0, 1, 2, -1, 3]),  # the fourth outside the grid
    )
    moving = np.array([[True, False], [True, True]])  # flat cells 0, 2, 3
    pred = target.predicted(moving)
    assert pred.tolist() == [True, False, True, False, True]  # outside: static
    tally = fsg.Tally()
    tally.add(pred, target, pooled=True)  # TP point 0, FN point 1, FP point 2; 4 ignored
    assert (tally.tp, tally.fp, tally.fn, tally.fp_all, tally.windows) == (1, 1, 1, 1, 1)
    twin = fsg.Targets(np.zeros(3, dtype=bool), np.ones(3, dtype=bool), np.array([0, 2, 1]))
    tally.add(twin.predicted(moving), twin, pooled=False)  # FP on cells 0 and 2 only
    assert (tally.tp, tally.fp, tally.fn, tally.fp_all, tally.windows) == (1, 1, 1, 3, 2)
    assert tally.iou == pytest.approx(1 / 3) and tally.recall == pytest.approx(0.5)
    assert tally.fp_per_scan == pytest.approx(1.5)
    assert tally.cells() == " 0.333 | 0.500 | 1.5 |"
    assert fsg.Tally().cells() == " 0.000 | 0.000 | 0.0 |"  # nothing counted: no division


def test_targets_back_project_through_the_task(free_space_gate: ModuleType) -> None:
    """With a task, points take its ``point_outputs``: its ground rule keeps the road under a
    moving cell static (0.10 m above the lowest point within 3 x 3 cells, clearance 0.15), and
    cells take its ``refine``."""
    import torch

    from bevmtl.tasks import MotionSegTask

    task = MotionSegTask(torch.nn.Identity(), ground_clearance=0.15, ground_window=3)
    cells = np.array([4, 4, 0, -1])
    heights = np.array([-1.7, -1.0, -1.8, 0.0], dtype=np.float32)
    truth = np.array([False, True, False, False])
    target = free_space_gate.Targets(truth, np.ones(4, dtype=bool), cells, heights, task)
    moving = np.zeros((3, 3), dtype=bool)
    moving[1, 1] = True
    assert target.predicted(moving).tolist() == [False, True, False, False]
    cellwise = free_space_gate.Targets(truth, np.ones(4, dtype=bool), cells, heights)
    assert cellwise.predicted(moving).tolist() == [True, True, False, False]
    # scored per cell, the task's refine: the road's cell 0 holds no point above its floor
    moving[0, 0] = True
    bev = free_space_gate.Targets(
        np.zeros(9, dtype=bool), np.ones(9, dtype=bool), None, heights, task, cells
    )
    assert bev.predicted(moving).nonzero()[0].tolist() == [4]
    alone = free_space_gate.Targets(np.zeros(9, dtype=bool), np.ones(9, dtype=bool), None)
    assert alone.predicted(moving).nonzero()[0].tolist() == [0, 4]


def test_targets_of_points_and_of_cells(free_space_gate: ModuleType) -> None:
    from bevmtl.data.bev import EncodedWindow
    from bevmtl.data.labels import MotionLabelMap
    from bevmtl.data.semantickitti import Frame, Window

    fsg = free_space_gate
    label_map = MotionLabelMap.default()
    pts = np.zeros((3, 4), dtype=np.float32)
    semantic = np.array([254, 40, 0], dtype=np.uint16)  # moving person, road, unlabelled
    window = Window("00", (0,), (Frame(pts, semantic, None),), np.eye(4)[None], (False,))
    bev_motion = np.array([[1, 0], [255, 1]], dtype=np.uint8)
    enc = EncodedWindow(
        np.zeros((1, 1, 2, 2), np.float32), bev_motion, np.array([3, 0, -1]), None, (False,)
    )
    points = fsg.Targets.of(window, enc, label_map, "00 window 0", points=True)
    assert points.truth.tolist() == [True, False, False]
    assert points.labelled.tolist() == [True, True, False]
    assert points.predicted(np.array([[False, False], [False, True]])).tolist() == [
        True,
        False,
        False,
    ]
    cells = fsg.Targets.of(window, enc, label_map, "00 window 0", points=False)
    assert cells.truth.tolist() == [True, False, False, True] and cells.cells is None
    assert cells.labelled.tolist() == [True, True, False, True]
    first = fsg.Targets.of(window, enc, label_map, "00 window 0", False, ignore_moving=True)
    assert first.labelled.tolist() == [False, True, False, False]  # moving cells ignored
    assert bev_motion[0, 0] == 1  # the encoded labels are left as they are
    unlabelled = Window("00", (0,), (Frame(pts, None, None),), np.eye(4)[None], (False,))
    with pytest.raises(SystemExit, match="00 window 0: no labels"):
        fsg.Targets.of(unlabelled, enc, label_map, "00 window 0", points=True)


def _pose(yaw: float = 0.0, x: float = 0.0, y: float = 0.0) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    pose = np.eye(4)
    pose[:2, :2] = [[c, -s], [s, c]]
    pose[:2, 3] = [x, y]
    return pose


def test_carry_forward_moves_a_static_cell_by_the_ego_motion(temporal_gate: ModuleType) -> None:
    """The car drove 1 m forward: a static thing 6.1 m ahead at scan t-1 is 5.1 m ahead at t."""
    grid = BEVGrid(x_range=(0.0, 12.8), y_range=(-6.4, 6.4), resolution=0.2)
    prev = np.zeros(grid.shape, dtype=np.float32)
    prev[30, 32] = 0.9  # x in [6.0, 6.2), y in [0, 0.2)
    out = temporal_gate.carry_forward(prev, _pose(), _pose(x=1.0), grid)
    assert np.argwhere(out > 0).tolist() == [[25, 32]] and out[25, 32] == pytest.approx(0.9)
    # what the car has left behind falls off the grid: cells that map outside get 0
    prev[:] = 1.0
    out = temporal_gate.carry_forward(prev, _pose(), _pose(x=1.0), grid)
    assert out[-5:].sum() == 0 and (out[:-5] == 1).all()


def test_carry_forward_turns_with_the_sensor(temporal_gate: ModuleType) -> None:
    """The sensor turned 90 degrees left in place: what was 2 m to its left (y = +2) at t-1 is
    now 2 m ahead (x = +2)."""
    grid = BEVGrid(x_range=(-3.2, 3.2), y_range=(-3.2, 3.2), resolution=0.2)
    prev = np.zeros(grid.shape, dtype=np.float32)
    prev[16, 26] = 1.0  # centre x = 0.1, y = 2.1
    out = temporal_gate.carry_forward(prev, _pose(), _pose(yaw=math.pi / 2), grid)
    # frame t (x, y) = frame t-1 (y, -x): the cell centre (2.1, -0.1) lands on (0.1, 2.1)
    assert np.argwhere(out > 0).tolist() == [[26, 15]]


@pytest.fixture(scope="module")
def input_shift() -> ModuleType:
    return _load_script("input_shift")


def test_input_shift_changes_every_scan_and_nothing_else(input_shift: ModuleType) -> None:
    from bevmtl.data.semantickitti import Frame, Window

    pts = np.array([[1.0, 2.0, -1.7, 0.2], [3.0, -1.0, 0.5, 0.9]], dtype=np.float32)
    semantic = np.array([40, 254], dtype=np.uint16)
    frames = tuple(Frame(pts + k, semantic, None) for k in (0.0, 1.0))
    poses = np.stack([np.eye(4), np.eye(4)])
    poses[1, 0, 3] = -1.0
    window = Window("00", (1, 0), frames, poses, (False, False))
    out = input_shift.changed(window, 0.1, 1.25)
    for before, after in zip(window.frames, out.frames, strict=True):
        np.testing.assert_allclose(after.points[:, :2], before.points[:, :2])
        np.testing.assert_allclose(after.points[:, 2], before.points[:, 2] + 0.1, atol=1e-6)
        np.testing.assert_allclose(
            after.points[:, 3], np.minimum(before.points[:, 3] * 1.25, 1.0), atol=1e-6
        )
        assert after.semantic is before.semantic
    np.testing.assert_allclose(out.frames[0].points[:, 3], [0.25, 1.0])  # 0.9 x 1.25 clipped
    np.testing.assert_array_equal(out.poses, window.poses)
    assert window.frames[0].points[0, 2] == np.float32(-1.7)  # the input is left as it is
    # a padded slot (sequence start) stays the same object as the scan it repeats
    padded = Window("00", (0, 0), (frames[0], frames[0]), poses, (False, True))
    out = input_shift.changed(padded, 0.1, 1.0)
    assert out.frames[1] is out.frames[0] and out.frames[0] is not frames[0]
