"""Oriented boxes fitted to SemanticKITTI instances: min-area rectangle and instance grouping."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
import pytest

from bevmtl.data.boxes import BOX_CLASSES
from bevmtl.data.boxfit import (
    INSTANCE_CLASSES,
    convex_hull,
    fit_instance_boxes,
    min_area_rectangle,
)
from bevmtl.data.labels import SEMANTIC


def rectangle_points(
    cx: float, cy: float, length: float, width: float, yaw: float, n: int = 15
) -> npt.NDArray[np.float64]:
    """``(n*n, 2)`` grid points filling a rectangle, corners included."""
    u, v = np.meshgrid(
        np.linspace(-length / 2, length / 2, n), np.linspace(-width / 2, width / 2, n)
    )
    local = np.column_stack([u.ravel(), v.ravel()])
    c, s = math.cos(yaw), math.sin(yaw)
    return local @ np.array([[c, s], [-s, c]]) + [cx, cy]


def angle_diff_mod_pi(a: float, b: float) -> float:
    """Smallest difference between two headings defined modulo pi."""
    d = (a - b) % math.pi
    return min(d, math.pi - d)


@pytest.mark.parametrize("yaw", [0.0, 0.3, -1.2, 1.5, math.pi / 2, 2.8])
def test_rotated_rectangle_is_recovered(yaw: float) -> None:
    pts = rectangle_points(12.5, -3.25, 4.2, 1.8, yaw)
    cx, cy, length, width, fit_yaw = min_area_rectangle(pts)
    assert (cx, cy) == pytest.approx((12.5, -3.25), abs=1e-6)
    assert (length, width) == pytest.approx((4.2, 1.8), abs=1e-6)
    assert angle_diff_mod_pi(fit_yaw, yaw) < 1e-3
    assert -math.pi / 2 <= fit_yaw < math.pi / 2


def test_rectangle_from_interior_noise_and_width_along_x() -> None:
    # Length along y: the long side decides the yaw, so yaw = +-pi/2 -> wrapped to -pi/2.
    rng = np.random.default_rng(1)
    pts = np.concatenate([rectangle_points(0, 0, 1.0, 3.0, 0.0), rng.uniform(-0.4, 0.4, (50, 2))])
    cx, cy, length, width, yaw = min_area_rectangle(pts)
    assert (cx, cy) == pytest.approx((0.0, 0.0), abs=1e-9)
    assert (length, width) == pytest.approx((3.0, 1.0), abs=1e-9)
    assert yaw == pytest.approx(-math.pi / 2)


def test_square() -> None:
    pts = rectangle_points(1.0, 2.0, 2.0, 2.0, 0.4)
    cx, cy, length, width, yaw = min_area_rectangle(pts)
    assert (cx, cy, length, width) == pytest.approx((1.0, 2.0, 2.0, 2.0), abs=1e-6)
    # A square's sides are equivalent: the yaw is either side's direction.
    assert min(angle_diff_mod_pi(yaw, 0.4), angle_diff_mod_pi(yaw, 0.4 + math.pi / 2)) < 1e-6


def test_collinear_points_give_min_width() -> None:
    t = np.linspace(0.0, 2.0, 7)
    pts = np.column_stack([1.0 + t * math.cos(0.5), t * math.sin(0.5)])
    cx, cy, length, width, yaw = min_area_rectangle(pts, min_size=0.1)
    assert (cx, cy) == pytest.approx((1.0 + math.cos(0.5), math.sin(0.5)))
    assert (length, width, yaw) == pytest.approx((2.0, 0.1, 0.5))


def test_one_point_and_repeated_points() -> None:
    assert min_area_rectangle([[3.0, 4.0]], min_size=0.2) == (3.0, 4.0, 0.2, 0.2, 0.0)
    out = min_area_rectangle(np.tile([[3.0, 4.0]], (5, 1)))
    assert out == (3.0, 4.0, 0.1, 0.1, 0.0)
    assert all(math.isfinite(v) for v in out)


def test_convex_hull_is_counter_clockwise_without_collinear_vertices() -> None:
    pts = rectangle_points(0, 0, 2.0, 1.0, 0.0, n=5)  # edge midpoints are collinear
    hull = convex_hull(pts)
    assert len(hull) == 4
    x, y = hull[:, 0], hull[:, 1]
    signed_area = 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
    assert signed_area == pytest.approx(2.0)


def test_instance_classes_cover_box_classes_and_raw_ids() -> None:
    assert set(BOX_CLASSES) <= set(INSTANCE_CLASSES)
    assert INSTANCE_CLASSES["car"] == (SEMANTIC["car"], SEMANTIC["moving-car"])
    assert SEMANTIC["bus"] in INSTANCE_CLASSES["other-vehicle"]
    assert SEMANTIC["moving-bicyclist"] in INSTANCE_CLASSES["cyclist"]
    ids = [i for v in INSTANCE_CLASSES.values() for i in v]
    assert len(ids) == len(set(ids))


def _instance(
    xy: npt.NDArray[np.float64], z: tuple[float, float], sem: list[int] | int, inst: int
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.uint16], npt.NDArray[np.uint16]]:
    n = len(xy)
    zs = np.linspace(z[0], z[1], n)
    pts = np.column_stack([xy, zs, np.zeros(n)])
    sems = np.resize(np.asarray(sem, dtype=np.uint16), n)
    return pts, sems, np.full(n, inst, dtype=np.uint16)


def test_fit_instance_boxes_several_instances() -> None:
    car = _instance(rectangle_points(10, 2, 4.0, 1.8, 0.3), (-1.6, -0.1), SEMANTIC["car"], 7)
    person = _instance(
        rectangle_points(5, -1, 0.6, 0.5, -0.2, n=4), (-1.7, 0.1), SEMANTIC["moving-person"], 3
    )
    # Moving majority: 3 of 4 points moving-car, 1 car.
    truck = _instance(
        rectangle_points(20, 0, 8.0, 2.5, 0.0, n=6),
        (-1.5, 2.0),
        [SEMANTIC["moving-truck"]] * 3 + [SEMANTIC["truck"]],
        12,
    )
    few = _instance(rectangle_points(30, 5, 1, 1, 0, n=2), (0, 1), SEMANTIC["car"], 20)  # 4 pts
    road = _instance(rectangle_points(0, 0, 50, 10, 0), (-2, -2), SEMANTIC["road"], 0)
    stuff_with_id = _instance(rectangle_points(3, 3, 1, 1, 0), (0, 1), SEMANTIC["building"], 5)
    parts = [car, person, truck, few, road, stuff_with_id]
    rng = np.random.default_rng(0)
    order = rng.permutation(sum(len(p[0]) for p in parts))  # points in any order
    pts = np.concatenate([p[0] for p in parts])[order]
    sem = np.concatenate([p[1] for p in parts])[order]
    inst = np.concatenate([p[2] for p in parts])[order]

    boxes = fit_instance_boxes(pts, sem, inst, min_points=5)
    assert boxes.instance.tolist() == [3, 7, 12]
    assert boxes.names.tolist() == ["pedestrian", "car", "truck"]
    assert boxes.moving.tolist() == [True, False, True]
    assert boxes.num_points.tolist() == [16, 225, 36]
    assert boxes.boxes.shape == (3, 7) and boxes.boxes.dtype == np.float64
    x, y, z, length, width, height, yaw = boxes.boxes[1]
    assert (x, y, z, length, width, height) == pytest.approx(
        (10, 2, -0.85, 4.0, 1.8, 1.5), abs=1e-6
    )
    assert angle_diff_mod_pi(yaw, 0.3) < 1e-6
    assert boxes.boxes[2, 2] == pytest.approx(0.25) and boxes.boxes[2, 5] == pytest.approx(3.5)
    assert boxes.boxes[0, 3:5] == pytest.approx((0.6, 0.5), abs=1e-6)

    # min_points=4 keeps the 4-point car.
    assert fit_instance_boxes(pts, sem, inst, min_points=4).instance.tolist() == [3, 7, 12, 20]


def test_mixed_instance_uses_majority_group() -> None:
    xy = rectangle_points(0, 0, 2.0, 1.0, 0.0, n=4)  # 16 points
    pts, sem, inst = _instance(xy, (0, 1), SEMANTIC["car"], 9)
    sem[:3] = SEMANTIC["person"]  # label noise: 3 person points in a car instance
    boxes = fit_instance_boxes(pts, sem, inst)
    assert boxes.names.tolist() == ["car"]
    assert boxes.num_points.tolist() == [13]


def test_flat_instance_height_and_no_instances() -> None:
    pts, sem, inst = _instance(rectangle_points(0, 0, 2, 1, 0, n=3), (0.5, 0.5), 10, 1)
    boxes = fit_instance_boxes(pts, sem, inst, min_size=0.05)
    assert boxes.boxes[0, 5] == pytest.approx(0.05) and boxes.boxes[0, 2] == pytest.approx(0.5)
    empty = fit_instance_boxes(pts, sem, np.zeros_like(inst))
    assert len(empty) == 0 and empty.boxes.shape == (0, 7)


def test_custom_classes_and_bad_input() -> None:
    pts, sem, inst = _instance(rectangle_points(0, 0, 2, 1, 0, n=3), (0, 1), 10, 1)
    assert fit_instance_boxes(pts, sem, inst, classes={"vehicle": (10, 18)}).names.tolist() == [
        "vehicle"
    ]
    with pytest.raises(ValueError, match="already in another class"):
        fit_instance_boxes(pts, sem, inst, classes={"a": (10,), "b": (10,)})
    with pytest.raises(ValueError, match="points"):
        fit_instance_boxes(pts[:, :2], sem, inst)
    with pytest.raises(ValueError, match="semantic"):
        fit_instance_boxes(pts, sem[:-1], inst)
