"""Fuzzing the readers and the BEV encoder with hypothesis (fixed seed, no deadline).

Property: a reader fed random bytes or text either returns what its docstring promises or raises
one of the project's own errors (``BEVMTLError`` subclasses: one line naming the file); the
encoder fed random point clouds (NaN/inf, huge values, duplicates, everything outside the grid)
never raises and never puts NaN/inf or a value outside [0, 1] into a BEV channel.

The default run draws ``DEFAULT_EXAMPLES`` examples per target (680 in all, a few seconds);
``BEVMTL_FUZZ_EXAMPLES=N`` draws N per target instead, e.g. ``BEVMTL_FUZZ_EXAMPLES=20000`` for a
long run. The draws are derandomized: a run is reproducible, and a failure replays.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from bevmtl.data.bev import CHANNELS, SEMANTIC_GROUPS, BEVEncoder
from bevmtl.data.boxes import Boxes, read_boxes
from bevmtl.data.kitti_object import read_object_calib, read_object_labels
from bevmtl.data.labels import MotionLabelMap
from bevmtl.data.semantickitti import (
    RIGID_TOLERANCE,
    Frame,
    Window,
    read_calib,
    read_calib_tr,
    read_label,
    read_poses,
    read_scan,
)
from bevmtl.errors import BEVMTLError
from bevmtl.export.manifest import encoder_from_manifest, io_from_manifest, read_manifest
from bevmtl.geometry import BEVGrid

#: Examples per target in the default run: 9 readers x 60 + 100 scans + 40 windows = 680.
DEFAULT_EXAMPLES = {"reader": 60, "encoder": 100, "window": 40}
FUZZ_ENV = "BEVMTL_FUZZ_EXAMPLES"

R = TypeVar("R")


def _settings(kind: str) -> settings:
    n = int(os.environ.get(FUZZ_ENV, "0") or 0) or DEFAULT_EXAMPLES[kind]
    return settings(
        max_examples=n,
        deadline=None,
        derandomize=True,
        database=None,
        suppress_health_check=[
            HealthCheck.function_scoped_fixture,  # one tmp_path, overwritten by every example
            HealthCheck.too_slow,
            HealthCheck.data_too_large,
            HealthCheck.filter_too_much,
        ],
    )


def _project_errors_only(fn: Callable[..., R], *args: Any) -> R | None:
    """``fn(*args)``, or None where it raised a project error (one line, naming the file)."""
    try:
        return fn(*args)
    except BEVMTLError as err:
        assert "\n" not in str(err), str(err)
        return None


# ----------------------------------------------------------------------------- text strategies

_TOKENS = st.sampled_from(
    [
        "0",
        "1",
        "-1",
        "1.0",
        "1e-3",
        "nan",
        "inf",
        "-inf",
        "1e400",
        "-1e308",
        "1e308",
        "0x10",
        "1_0",
        "abc",
        "Tr:",
        "P0:",
        "R0_rect:",
        "Tr_velo_to_cam:",
        ":",
        "#",
        "Car",
        "DontCare",
        "car",
        "pedestrian",
        "65536",
        "-5",
        "１",
        "\x00",
    ]
)
_NUMBER = st.floats(allow_nan=True, allow_infinity=True).map(repr)
_LINE = st.lists(st.one_of(_TOKENS, _NUMBER), max_size=18).map(" ".join)


def _rigid_line(yaw: float, t: tuple[float, float, float]) -> str:
    c, s = math.cos(yaw), math.sin(yaw)
    m = [[c, -s, 0.0, t[0]], [s, c, 0.0, t[1]], [0.0, 0.0, 1.0, t[2]]]
    return " ".join(f"{v:.9e}" for row in m for v in row)


_RIGID = st.builds(
    _rigid_line,
    st.floats(-10, 10),
    st.tuples(*[st.floats(-1e6, 1e6)] * 3),
)
_TEXT = st.one_of(
    st.text(max_size=300),
    st.lists(st.one_of(_LINE, _RIGID, _RIGID.map(lambda s: "Tr: " + s)), max_size=8).map("\n".join),
)
_BYTES = st.one_of(st.binary(max_size=300), _TEXT.map(lambda s: s.encode("utf-8")))


def _write(path: Path, data: bytes | str) -> Path:
    path.write_bytes(data if isinstance(data, bytes) else data.encode("utf-8", "surrogatepass"))
    return path


def _assert_rigid(m: npt.NDArray[np.float64]) -> None:
    rot = m[..., :3, :3]
    assert np.abs(np.swapaxes(rot, -1, -2) @ rot - np.eye(3)).max() <= RIGID_TOLERANCE
    assert np.abs(np.linalg.det(rot) - 1).max() <= RIGID_TOLERANCE


# ============================================================================ readers


_FLOATS32 = hnp.arrays(
    np.float32,
    st.tuples(st.integers(0, 12), st.just(4)),
    elements=st.floats(width=32, allow_nan=True, allow_infinity=True),
)


@_settings("reader")
@given(data=st.one_of(st.binary(max_size=200), _FLOATS32.map(lambda a: a.tobytes())))
def test_fuzz_read_scan(tmp_path: Path, data: bytes) -> None:
    scan = _project_errors_only(read_scan, _write(tmp_path / "000000.bin", data))
    if scan is not None:
        assert scan.dtype == np.float32 and scan.shape == (len(data) // 16, 4) and len(scan)


@_settings("reader")
@given(data=st.binary(max_size=200), num_points=st.one_of(st.none(), st.integers(0, 60)))
def test_fuzz_read_label(tmp_path: Path, data: bytes, num_points: int | None) -> None:
    out = _project_errors_only(read_label, _write(tmp_path / "000000.label", data), num_points)
    if out is not None:
        sem, inst = out
        assert sem.dtype == inst.dtype == np.uint16 and len(sem) == len(inst) == len(data) // 4
        assert num_points is None or len(sem) == num_points


@_settings("reader")
@given(data=_BYTES)
def test_fuzz_read_poses(tmp_path: Path, data: bytes) -> None:
    poses = _project_errors_only(read_poses, _write(tmp_path / "poses.txt", data))
    if poses is not None:
        assert poses.ndim == 3 and poses.shape[1:] == (4, 4) and len(poses) >= 1
        assert np.isfinite(poses).all()
        _assert_rigid(poses)


@_settings("reader")
@given(data=_BYTES)
def test_fuzz_read_calib(tmp_path: Path, data: bytes) -> None:
    path = _write(tmp_path / "calib.txt", data)
    calib = _project_errors_only(read_calib, path)
    if calib is not None:
        assert all(m.shape == (3, 4) and np.isfinite(m).all() for m in calib.values())
    tr = _project_errors_only(read_calib_tr, path)
    if tr is not None:
        assert tr.shape == (4, 4) and tr[3].tolist() == [0, 0, 0, 1]
        _assert_rigid(tr)


_BOX_LINE = st.lists(
    st.one_of(_TOKENS, _NUMBER, st.integers(-2, 70000).map(str)), min_size=9, max_size=12
).map(" ".join)


@_settings("reader")
@given(data=st.one_of(_BYTES, st.lists(_BOX_LINE, max_size=6).map("\n".join)))
def test_fuzz_read_boxes(tmp_path: Path, data: bytes | str) -> None:
    boxes = _project_errors_only(read_boxes, _write(tmp_path / "000000.txt", data))
    if boxes is not None:
        assert isinstance(boxes, Boxes)
        m = len(boxes)
        assert boxes.boxes.shape == (m, 7) and np.isfinite(boxes.boxes).all()
        assert (boxes.boxes[:, 3:6] > 0).all()
        assert len(boxes.instance) == len(boxes.moving) == len(boxes.num_points) == m


_OBJECT_LINE = st.lists(st.one_of(_TOKENS, _NUMBER), min_size=14, max_size=17).map(" ".join)


@_settings("reader")
@given(data=st.one_of(_BYTES, st.lists(_OBJECT_LINE, max_size=5).map("\n".join)))
def test_fuzz_read_object_labels(tmp_path: Path, data: bytes | str) -> None:
    objects = _project_errors_only(read_object_labels, _write(tmp_path / "000000.txt", data))
    if objects is not None:
        for o in objects:
            values = [o.truncated, o.alpha, *o.bbox, *o.dimensions, *o.location, o.rotation_y]
            assert all(math.isfinite(v) for v in values) and isinstance(o.occluded, int)


def _calib_text(r0: str, tr: str, extra: list[str]) -> str:
    return "\n".join(
        [f"P2: {' '.join(['1'] * 12)}", f"R0_rect: {r0}", f"Tr_velo_to_cam: {tr}", *extra]
    )


_R0 = st.one_of(st.just("1 0 0 0 1 0 0 0 1"), _LINE)
_CALIB = st.builds(_calib_text, _R0, st.one_of(_RIGID, _LINE), st.lists(_LINE, max_size=3))


@_settings("reader")
@given(data=st.one_of(_BYTES, _CALIB))
def test_fuzz_read_object_calib(tmp_path: Path, data: bytes | str) -> None:
    calib = _project_errors_only(read_object_calib, _write(tmp_path / "000000.txt", data))
    if calib is not None:
        assert calib["R0_rect"].shape == (3, 3) and calib["Tr_velo_to_cam"].shape == (3, 4)
        _assert_rigid(calib["R0_rect"])
        _assert_rigid(calib["Tr_velo_to_cam"])


_JSON = st.recursive(
    st.none() | st.booleans() | st.floats(allow_nan=False) | st.integers() | st.text(max_size=8),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=12,
)
_GRID = st.fixed_dictionaries(
    {
        "x_range": st.one_of(st.just([0.0, 6.4]), _JSON),
        "y_range": st.one_of(st.just([-3.2, 3.2]), _JSON),
        "z_range": st.one_of(st.just([-2.0, 1.0]), _JSON),
        "resolution": st.one_of(st.just(0.2), _JSON),
    }
)
_CHANNEL = st.one_of(
    st.fixed_dictionaries({"name": st.sampled_from(CHANNELS)}),
    st.fixed_dictionaries({"name": st.just("log_density"), "density_norm": _JSON}),
    _JSON,
)
_MANIFEST = st.fixed_dictionaries(
    {
        "format_version": st.one_of(st.just(1), _JSON),
        "grid": st.one_of(_GRID, _JSON),
        "channels": st.one_of(st.lists(_CHANNEL, max_size=4), _JSON),
        "label_rule": st.one_of(st.sampled_from(["any", "majority"]), _JSON),
        "num_frames": _JSON,
        "inputs": st.one_of(
            st.lists(st.fixed_dictionaries({"name": _JSON, "shape": _JSON, "dtype": _JSON})), _JSON
        ),
        "outputs": _JSON,
        "variants": _JSON,
    }
)


@_settings("reader")
@given(
    data=st.one_of(
        st.binary(max_size=200),
        _MANIFEST.map(lambda m: json.dumps(m).encode()),
        st.integers(1, 3000).map(lambda depth: ("[" * depth + "]" * depth).encode()),
    )
)
def test_fuzz_read_manifest(tmp_path: Path, data: bytes) -> None:
    manifest = _project_errors_only(read_manifest, _write(tmp_path / "manifest.json", data))
    if manifest is not None:
        assert isinstance(manifest, dict) and manifest["format_version"] == 1
        encoder = _project_errors_only(encoder_from_manifest, manifest)
        assert encoder is None or isinstance(encoder, BEVEncoder)
        _project_errors_only(io_from_manifest, manifest)


_YAML = st.one_of(
    _TEXT,
    st.dictionaries(
        st.sampled_from(["learning_map", "learning_map_inv", "learning_ignore"]),
        st.one_of(_JSON, st.dictionaries(st.integers(-5, 70000), st.integers(-5, 300), max_size=5)),
        max_size=3,
    ).map(json.dumps),  # JSON is YAML
)


@_settings("reader")
@given(data=_YAML)
def test_fuzz_learning_map(tmp_path: Path, data: str) -> None:
    lm = _project_errors_only(MotionLabelMap.from_yaml, _write(tmp_path / "map.yaml", data))
    if lm is not None:
        assert lm.table.shape == (1 << 16,) and set(np.unique(lm.table)) <= {0, 1, 255}
        assert lm.to_raw(np.array([True, False])).dtype == np.uint32


# ============================================================================ BEV encoder

GRID = BEVGrid(x_range=(0.0, 6.4), y_range=(-3.2, 3.2), z_range=(-2.0, 1.0), resolution=0.2)
_SPECIAL = [
    np.nan,
    np.inf,
    -np.inf,
    0.0,
    -0.0,
    6.4,
    -3.2,
    3.2,
    -2.0,
    1.0,
    np.nextafter(6.4, 0),
    1e38,
    -1e38,
    3.4e38,
    1e308,
    5e-324,
]
_COORD = st.one_of(
    st.floats(-4.0, 8.0),
    st.sampled_from(_SPECIAL),
    st.floats(allow_nan=True, allow_infinity=True),
)


@st.composite
def _clouds(draw: st.DrawFn) -> npt.NDArray[np.floating]:
    """``(N, 4)`` x, y, z [m], remission: random, duplicated rows, or all outside the grid."""
    dtype = draw(st.sampled_from([np.float32, np.float64]))
    n = draw(st.integers(0, 40))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # float64 -> float32 overflow to inf: wanted
        pts = np.array(draw(st.lists(st.tuples(*[_COORD] * 4), min_size=n, max_size=n)), dtype)
    pts = pts.reshape(n, 4)
    mode = draw(st.sampled_from(["plain", "duplicates", "outside"]))
    if mode == "duplicates" and n:
        pts = np.repeat(pts[: max(1, n // 4)], draw(st.integers(2, 6)), axis=0)
    elif mode == "outside" and n:
        pts[:, 0] = draw(st.sampled_from([-1.0, 6.4, 100.0, 1e30]))
    return pts


@st.composite
def _transforms(draw: st.DrawFn) -> npt.NDArray[np.float64] | None:
    if draw(st.booleans()):
        return None
    yaw = draw(st.floats(-math.pi, math.pi))
    c, s = math.cos(yaw), math.sin(yaw)
    tf = np.eye(4)
    tf[:2, :2] = [[c, -s], [s, c]]
    tf[:3, 3] = draw(
        st.tuples(*[st.one_of(st.floats(-10, 10), st.sampled_from([1e30, -1e300]))] * 3)
    )
    return tf


_ENCODERS = st.builds(
    lambda chans, rule: BEVEncoder(grid=GRID, channels=chans, label_rule=rule),
    st.lists(st.sampled_from(CHANNELS), min_size=1, max_size=len(CHANNELS), unique=True),
    st.sampled_from(["any", "majority"]),
)


def _check_bev(bev: npt.NDArray[np.float32]) -> None:
    assert bev.dtype == np.float32
    assert np.isfinite(bev).all(), "NaN/inf in a BEV channel"
    assert bev.min(initial=0.0) >= 0.0 and bev.max(initial=0.0) <= 1.0, "channel out of [0, 1]"


@_settings("encoder")
@given(encoder=_ENCODERS, pts=_clouds(), transform=_transforms(), data=st.data())
def test_fuzz_encode_scan(
    encoder: BEVEncoder,
    pts: npt.NDArray[np.floating],
    transform: npt.NDArray[np.float64] | None,
    data: st.DataObject,
) -> None:
    n = len(pts)
    sem = np.asarray(data.draw(st.lists(st.integers(0, 65535), min_size=n, max_size=n)), np.uint16)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow / invalid-value warnings either
        out = encoder.encode(pts, transform=transform, semantic=sem)
        index = encoder.cell_index(pts)
    _check_bev(out.bev)
    finite = np.isfinite(pts).all(axis=1)
    assert out.dropped == int((~finite).sum()) and out.num_points == n
    cells = out.cells
    assert cells.shape == (n,) and ((cells >= -1) & (cells < GRID.num_cells)).all()
    assert (cells[~finite] == -1).all()
    assert (np.diff(out.sel) > 0).all()
    if transform is None:  # the same cells as cell_index, where the remission is finite too
        np.testing.assert_array_equal(cells, np.where(finite, index, -1))
    occupied = np.zeros(GRID.num_cells, bool)
    occupied[cells[cells >= 0]] = True
    flat = out.bev.reshape(encoder.num_channels, -1)
    for k, name in enumerate(encoder.channels):
        if name in ("log_density", "occupancy"):  # exactly the cells with a kept point
            np.testing.assert_array_equal(flat[k] > 0, occupied)
        else:  # empty cells are 0
            assert not flat[k][~occupied].any(), name
        if name in SEMANTIC_GROUPS:
            assert set(np.unique(flat[k])) <= {0.0, 1.0}


@st.composite
def _windows(draw: st.DrawFn) -> Window:
    t = draw(st.integers(1, 3))
    frames, poses = [], []
    for _ in range(t):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # float64 -> float32 overflow to inf: wanted
            pts = draw(_clouds()).astype(np.float32)
        sem = np.asarray(
            draw(
                st.lists(
                    st.sampled_from([0, 1, 9, 40, 252, 254, 65535]),
                    min_size=len(pts),
                    max_size=len(pts),
                )
            ),
            np.uint16,
        )
        frames.append(Frame(pts, sem, sem))
        tf = draw(_transforms())
        poses.append(np.eye(4) if tf is None else tf)
    padded = tuple(draw(st.lists(st.booleans(), min_size=t, max_size=t)))
    if draw(st.booleans()) and t > 1:  # a padded frame is the object it repeats
        frames[-1], poses[-1] = frames[-2], poses[-2]
    return Window("fuzz", tuple(range(t)), tuple(frames), np.stack(poses), padded)


@_settings("window")
@given(encoder=_ENCODERS, window=_windows(), compensate=st.booleans())
def test_fuzz_encode_window(encoder: BEVEncoder, window: Window, compensate: bool) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = encoder.encode_window(window, compensate=compensate)
    _check_bev(out.bev)
    assert out.bev.shape == (window.num_frames, encoder.num_channels, *GRID.shape)
    current = window.frames[0].points
    assert out.cells.shape == (len(current),)
    assert out.dropped == int((~np.isfinite(current).all(axis=1)).sum())
    assert out.motion is not None and out.point_motion is not None
    assert set(np.unique(out.motion)) <= {0, 1, 255}
    assert (out.motion.ravel()[np.setdiff1d(np.arange(GRID.num_cells), out.cells)] == 255).all()
