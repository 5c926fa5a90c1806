"""The synthetic sequence generator: format, determinism, geometry, labels, motion, CLI."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bevmtl.cli.synth import main as synth_main
from bevmtl.data.semantickitti import KITTI_TR_SEQ00, SemanticKITTISequence, read_calib, read_poses
from bevmtl.data.synth import (
    Boxes,
    SynthConfig,
    SynthSequenceInfo,
    agents,
    beam_elevations,
    generate_dataset,
    generate_sequence,
    raycast,
    read_boxes,
    render,
    scene,
    sensor,
    write_boxes,
    writer,
)

MOVING_IDS = {252, 253, 254}
THING_IDS = {10, 30, 31, 252, 253, 254}
#: The realism features off: exact geometry (flat ground, solid surfaces, one instant per sweep,
#: exact poses) for the tests of labels, boxes and geometry.
IDEAL: dict[str, Any] = {
    "sweep_motion": False,
    "pose_noise_xyz": 0.0,
    "pose_noise_rot_deg": 0.0,
    "terrain_slope": 0.0,
    "terrain_bumps": 0.0,
    "foliage_free_path": 0.0,
    "facade_openings": False,
    "range_noise": 0.015,
}
SMALL: dict[str, Any] = {
    "num_azimuth": 1024,
    "num_frames": 24,
    "quiet_stretches": 1,
    "quiet_length": 6,
    **IDEAL,
}


@pytest.fixture(scope="module")
def small(
    tmp_path_factory: pytest.TempPathFactory,
) -> tuple[SynthSequenceInfo, SemanticKITTISequence]:
    """One 24-frame sequence at 64 x 1024 rays with a quiet window, read back."""
    out = tmp_path_factory.mktemp("synth") / "sequences" / "00"
    info = generate_sequence(out, SynthConfig(**SMALL), seed=3)
    return info, SemanticKITTISequence(out)


def _boxes(seq: SemanticKITTISequence, i: int) -> Boxes:
    return read_boxes(seq.path / "boxes" / f"{i:06d}.txt")


def _in_box(points: np.ndarray, box: np.ndarray, tol: float) -> np.ndarray:
    """``(N,)`` whether LiDAR points lie in a box ``[x, y, z, l, w, h, yaw]`` grown by ``tol``."""
    x, y, z, length, width, height, yaw = box
    d = points[:, :3].astype(np.float64) - [x, y, z]
    c, s = math.cos(yaw), math.sin(yaw)
    lx, ly = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    return (
        (np.abs(lx) <= length / 2 + tol)
        & (np.abs(ly) <= width / 2 + tol)
        & (np.abs(d[:, 2]) <= height / 2 + tol)
    )


# ----------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("num_frames", 0),
        ("num_moving_cars", -1),
        ("num_sequences", 0),
        ("num_azimuth", 4),
        ("dropout", 1.5),
        ("range_noise", -0.1),
        ("walking_fraction", 2.0),
        ("beam_layout", "vlp16"),
        ("num_frames", 2.5),
        ("max_range", 1.0),
        ("fov_down_deg", 5.0),
    ],
)
def test_bad_config_values_name_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        SynthConfig(**{field: value})


def test_default_config_is_valid_and_plain() -> None:
    cfg = SynthConfig()
    d = cfg.to_dict()
    # JSON/YAML scalars; None where a field defers to another (parked_clearance)
    assert all(isinstance(v, int | float | str | None) for v in d.values())
    assert [k for k, v in d.items() if v is None] == ["parked_clearance"]
    assert SynthConfig(**d) == cfg


def test_beam_layout_like_hdl64e() -> None:
    el = np.degrees(beam_elevations(64, 2.0, -24.9, "hdl64e"))
    assert el.shape == (64,)
    assert el[0] == pytest.approx(2.0) and el[-1] == pytest.approx(-24.9)
    assert np.all(np.diff(el) < 0)
    steps = -np.diff(el)
    np.testing.assert_allclose(steps[:31], 1 / 3, atol=2e-3)  # upper block
    assert steps[31] == pytest.approx(0.5, abs=3e-3)  # gap between the blocks
    np.testing.assert_allclose(steps[32:], 0.518, atol=3e-3)  # lower block
    uni = np.degrees(beam_elevations(64, 2.0, -24.9, "uniform"))
    np.testing.assert_allclose(np.diff(uni), -26.9 / 63)


# ----------------------------------------------------------------------------- boxes files


def test_boxes_round_trip(tmp_path: Path) -> None:
    b = Boxes(
        names=np.array(["car", "pedestrian"]),
        boxes=np.array(
            [[1.5, -2.0, -0.9, 4.2, 1.8, 1.5, 0.3], [10.0, 3.0, -0.8, 0.4, 0.4, 1.7, -3.0]]
        ),
        instance=np.array([3, 17]),
        moving=np.array([True, False]),
        num_points=np.array([120, 0]),
    )
    path = tmp_path / "000000.txt"
    write_boxes(path, b)
    assert path.read_text().startswith("# class_name x y z l w h yaw")
    r = read_boxes(path)
    assert list(r.names) == ["car", "pedestrian"]
    np.testing.assert_allclose(r.boxes, b.boxes, atol=1e-6)
    assert list(r.instance) == [3, 17] and list(r.moving) == [True, False]
    assert list(r.num_points) == [120, 0]
    write_boxes(
        path, Boxes(r.names[:0], r.boxes[:0], r.instance[:0], r.moving[:0], r.num_points[:0])
    )
    assert len(read_boxes(path)) == 0  # header only


@pytest.mark.parametrize(
    "line",
    [
        "car 1 2 3 4 5 6 7 8 1",  # 10 columns
        "car 1 2 3 4 5 6 x 8 1 10",  # not a number
        "car 1 2 3 4 0 6 0.1 8 1 10",  # zero width
        "car 1 2 3 4 5 6 0.1 8 2 10",  # moving not 0/1
        "car 1 2 nan 4 5 6 0.1 8 1 10",
    ],
)
def test_malformed_boxes_name_file_and_line(tmp_path: Path, line: str) -> None:
    path = tmp_path / "bad.txt"
    path.write_text(f"# header\ncar 1 2 3 4 5 6 0.1 8 1 10\n{line}\n")
    with pytest.raises(ValueError, match=r"bad\.txt:3"):
        read_boxes(path)


# ----------------------------------------------------------------------------- files, determinism


def _files(folder: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


def test_same_seed_same_bytes_other_seed_differs(tmp_path: Path) -> None:
    cfg = SynthConfig(num_frames=3, num_azimuth=256)
    a = _files_of(generate_sequence(tmp_path / "a", cfg, seed=5).path)
    b = _files_of(generate_sequence(tmp_path / "b", cfg, seed=5).path)
    c = _files_of(generate_sequence(tmp_path / "c", cfg, seed=6).path)
    assert a.keys() == b.keys() and a == b
    assert a.keys() == c.keys()
    assert a["velodyne/000000.bin"] != c["velodyne/000000.bin"]


def _files_of(path: Path) -> dict[str, bytes]:
    files = _files(path)
    assert {
        "poses.txt",
        "calib.txt",
        "velodyne/000002.bin",
        "labels/000002.label",
        "boxes/000002.txt",
    } <= files.keys()
    return files


def test_read_back_through_semantickitti(
    small: tuple[SynthSequenceInfo, SemanticKITTISequence],
) -> None:
    info, seq = small
    assert len(seq) == info.num_frames == SMALL["num_frames"]
    for i in (0, 7, len(seq) - 1):
        pts = seq.scan(i)
        sem, inst = seq.labels(i)
        assert pts.dtype == np.float32 and pts.shape == (info.num_points[i], 4)
        assert sem.shape == inst.shape == (len(pts),)
        assert np.isfinite(pts).all()
        assert pts[:, 3].min() >= 0.0 and pts[:, 3].max() <= 1.0
        r = np.linalg.norm(pts[:, :3], axis=1)
        assert r.max() <= SynthConfig().max_range + 0.2
    np.testing.assert_allclose(seq.poses, info.poses, rtol=0, atol=1e-9)
    np.testing.assert_allclose(info.poses[0], np.eye(4), atol=1e-12)
    cam = read_poses(seq.path / "poses.txt")
    np.testing.assert_allclose(cam[0], np.eye(4), atol=1e-12)
    calib = read_calib(seq.path / "calib.txt")
    assert sorted(calib) == ["P0", "P1", "P2", "P3", "Tr"]
    np.testing.assert_allclose(calib["Tr"], KITTI_TR_SEQ00[:3], atol=1e-15)
    assert calib["P0"][0, 0] == pytest.approx(718.856)


def test_default_config_points_per_scan(tmp_path: Path) -> None:
    info = generate_sequence(tmp_path / "00", SynthConfig(num_frames=1), seed=0)
    assert 100_000 <= info.num_points[0] <= 125_000


def test_dataset_layout_and_atomic_sequences(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = SynthConfig(num_sequences=2, num_frames=2, num_azimuth=256)
    infos = generate_dataset(tmp_path, cfg)
    assert [i.path.name for i in infos] == ["00", "01"]
    assert sorted(p.name for p in (tmp_path / "sequences").iterdir()) == ["00", "01"]
    assert (tmp_path / "synth_config.json").is_file()
    assert infos[0].seed != infos[1].seed
    with pytest.raises(FileExistsError):
        generate_dataset(tmp_path, cfg)
    generate_dataset(tmp_path, cfg, overwrite=True)

    calls = {"n": 0}

    def failing_write(path: Path, boxes: Boxes) -> None:
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("disk full")
        write_boxes(path, boxes)

    monkeypatch.setattr(writer, "write_boxes", failing_write)
    with pytest.raises(RuntimeError, match="disk full"):
        generate_sequence(tmp_path / "half" / "00", cfg, seed=1)
    assert list((tmp_path / "half").iterdir()) == []  # nothing half-written remains


def test_cli_writes_tiny_dataset(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root = tmp_path / "ds"
    argv = [
        str(root),
        "--sequences",
        "2",
        "--frames",
        "2",
        "--azimuth",
        "256",
        "--set",
        "num_moving_cars=3",
    ]
    assert synth_main(argv) == 0
    assert "wrote 2 sequences" in capsys.readouterr().out
    for name in ("00", "01"):
        seq = SemanticKITTISequence(root / "sequences" / name)
        assert len(seq) == 2 and len(seq.scan(1)) > 0
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:  # exists, no --overwrite: one line, exit 2
        synth_main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("bevmtl-synth: error: ") and err.count("\n") == 1
    assert "sequences 00, 01 already exist" in err and "--overwrite" in err
    assert synth_main([*argv, "--overwrite", "--no-progress"]) == 0


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--frames", "0"], "num_frames"),
        (["--set", "bogus=1"], "bogus"),
        (["--set", "dropout=x"], "dropout"),
    ],
)
def test_cli_bad_values(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], args: list[str], needle: str
) -> None:
    with pytest.raises(SystemExit) as exc:
        synth_main([str(tmp_path / "ds"), *args])
    assert exc.value.code == 2
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()


# ----------------------------------------------------------------------------- labels and boxes


def test_instances_lie_in_their_boxes(
    small: tuple[SynthSequenceInfo, SemanticKITTISequence],
) -> None:
    _, seq = small
    checked = 0
    for i in (0, 5, 12, 23):
        pts = seq.scan(i)
        sem, inst = seq.labels(i)
        boxes = _boxes(seq, i)
        assert set(np.unique(sem[inst > 0]).tolist()) <= THING_IDS
        assert not set(np.unique(sem[inst == 0]).tolist()) & THING_IDS
        listed = dict(zip(boxes.instance.tolist(), range(len(boxes)), strict=True))
        for k in np.unique(inst[inst > 0]):
            j = listed[int(k)]  # every seen instance has a box
            mine = inst == k
            assert boxes.num_points[j] == mine.sum()
            assert _in_box(pts[mine], boxes.boxes[j], tol=0.1).all()
            expected = {"car": (10, 252), "pedestrian": (30, 254), "cyclist": (31, 253)}[
                boxes.names[j]
            ]
            assert set(np.unique(sem[mine]).tolist()) == {expected[int(boxes.moving[j])]}
            checked += 1
        unseen = boxes.num_points == 0
        assert not np.isin(boxes.instance[unseen], inst).any()
    assert checked > 20


def _world_centres(seq: SemanticKITTISequence, i: int) -> dict[int, np.ndarray]:
    b = _boxes(seq, i)
    homo = np.c_[b.boxes[:, :3], np.ones(len(b))]
    world = (seq.poses[i] @ homo.T).T[:, :3]
    return dict(zip(b.instance.tolist(), world, strict=True))


def test_moving_labels_exactly_on_objects_that_move(
    small: tuple[SynthSequenceInfo, SemanticKITTISequence],
) -> None:
    _, seq = small
    seen_moving = seen_static = 0
    for i in range(len(seq)):
        j = i - 1 if i > 0 else 1  # frame 0 compares with frame 1
        now, other = _world_centres(seq, i), _world_centres(seq, j)
        b = _boxes(seq, i)
        sem, inst = seq.labels(i)
        for k, inst_id in enumerate(b.instance.tolist()):
            if inst_id not in other:
                continue
            moved = bool(np.linalg.norm(now[inst_id] - other[inst_id]) > 1e-3)
            assert bool(b.moving[k]) == moved, (i, inst_id)
            if moved:  # objects move by speed x 0.1 s, at least 3 cm
                assert np.linalg.norm(now[inst_id] - other[inst_id]) >= 0.025
            labels = sem[inst == inst_id]
            if len(labels):
                assert np.isin(labels, list(MOVING_IDS)).all() == moved
                assert np.isin(labels, list(MOVING_IDS)).any() == moved
                seen_moving += moved
                seen_static += not moved
        assert not np.isin(sem[inst == 0], list(MOVING_IDS)).any()
    assert seen_moving > 20 and seen_static > 20


def test_quiet_stretch_has_no_moving_points(
    small: tuple[SynthSequenceInfo, SemanticKITTISequence],
) -> None:
    info, seq = small
    assert len(info.quiet_windows) == 1
    first, last = info.quiet_windows[0]
    assert last - first + 1 == SMALL["quiet_length"]
    for i in range(len(seq)):
        sem, _ = seq.labels(i)
        moving = int(np.isin(sem, list(MOVING_IDS)).sum())
        assert moving == info.num_moving_points[i]
        if first <= i <= last:
            assert moving == 0
            assert not _boxes(seq, i).moving.any()
    assert info.num_moving_points.sum() > 0


def test_scene_contents(small: tuple[SynthSequenceInfo, SemanticKITTISequence]) -> None:
    _, seq = small
    ids: set[int] = set()
    names: set[str] = set()
    for i in range(0, len(seq), 4):
        ids |= set(np.unique(seq.labels(i)[0]).tolist())
        names |= set(_boxes(seq, i).names.tolist())
    assert {10, 252, 40, 48, 50, 70, 71, 72, 80} <= ids
    assert ids & {30, 254} and ids & {31, 253}
    assert names == {"car", "pedestrian", "cyclist"}


# ----------------------------------------------------------------------------- geometry


def _grid_index(points: np.ndarray, cfg: SynthConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Beam row, azimuth column and angular error (rad) of each point's ray."""
    p = points[:, :3].astype(np.float64)
    el = np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))
    beams = beam_elevations(cfg.num_beams, cfg.fov_up_deg, cfg.fov_down_deg, cfg.beam_layout)
    row = np.abs(el[:, None] - beams[None, :]).argmin(axis=1)
    step = 2 * np.pi / cfg.num_azimuth
    col = np.floor(((np.pi - np.arctan2(p[:, 1], p[:, 0])) / step) % cfg.num_azimuth).astype(int)
    az_c = np.pi - (col + 0.5) * step
    err = np.maximum(
        np.abs(el - beams[row]),
        np.abs(np.angle(np.exp(1j * (np.arctan2(p[:, 1], p[:, 0]) - az_c)))),
    )
    return row, col, err


def test_one_return_per_ray_on_the_grid(
    small: tuple[SynthSequenceInfo, SemanticKITTISequence],
) -> None:
    _, seq = small
    cfg = SynthConfig(**SMALL)
    pts = seq.scan(4)
    row, col, err = _grid_index(pts, cfg)
    assert err.max() < 1e-5  # points lie on the grid rays (noise is along the ray)
    assert len(np.unique(row * cfg.num_azimuth + col)) == len(pts)


def test_ground_points_form_rings(small: tuple[SynthSequenceInfo, SemanticKITTISequence]) -> None:
    _, seq = small
    cfg = SynthConfig(**SMALL)
    pts = seq.scan(0)
    sem, _ = seq.labels(0)
    road = pts[sem == 40]
    row, _, _ = _grid_index(road, cfg)
    beams = beam_elevations()
    rings = 0
    for b in np.unique(row):
        r = np.hypot(road[row == b, 0], road[row == b, 1]).astype(np.float64)
        if len(r) < 50:
            continue
        expected = cfg.sensor_height / math.tan(-beams[b])
        assert np.median(r) == pytest.approx(expected, rel=0.01)
        assert np.std(r) < 1.5 * cfg.range_noise  # only the range noise spreads a ring
        rings += 1
    assert rings >= 30
    np.testing.assert_allclose(road[:, 2], -cfg.sensor_height, atol=0.06)


def _bev(points: np.ndarray, res: float = 0.4, extent: float = 40.0) -> set[int]:
    idx = np.floor((points[:, :2] + extent) / res).astype(int)
    ok = (idx >= 0).all(axis=1) & (idx < 2 * extent / res).all(axis=1)
    return set((idx[ok, 0] * 10_000 + idx[ok, 1]).tolist())


@pytest.mark.parametrize("t", [10, 20])  # straight on, and in the turn
def test_pose_compensation_aligns_static_buildings(
    small: tuple[SynthSequenceInfo, SemanticKITTISequence], t: int
) -> None:
    _, seq = small
    cur, prev = seq.scan(t), seq.scan(t - 1)
    cur_b, prev_b = cur[seq.labels(t)[0] == 50], prev[seq.labels(t - 1)[0] == 50]
    rel = np.linalg.inv(seq.poses[t]) @ seq.poses[t - 1]  # p_t = inv(T_t) . T_{t-1} . p
    comp = (rel @ np.c_[prev_b[:, :3], np.ones(len(prev_b))].T).T[:, :3]
    assert np.linalg.norm(rel[:3, 3]) > 0.3  # the ego moved
    cells = _bev(cur_b)

    def iou(other: set[int]) -> float:
        return len(cells & other) / len(cells | other)

    iou_comp, iou_raw = iou(_bev(comp)), iou(_bev(prev_b[:, :3]))
    assert iou_comp > 0.6 and iou_comp > iou_raw + 0.25, (iou_comp, iou_raw)
    # nearest-neighbour distance of compensated building points to the current ones
    sample = comp[:: max(1, len(comp) // 400)]
    d = np.sqrt(((sample[:, None, :] - cur_b[None, :, :3]) ** 2).sum(-1)).min(axis=1)
    assert np.median(d) < 0.15


def _mini_grid() -> sensor._RayGrid:
    return sensor._RayGrid(SynthConfig(num_azimuth=720, max_range=100.0))


def _cast(prims: dict[int, raycast._Prims], grid: sensor._RayGrid) -> raycast._Hits:
    n = grid.num_rays
    hits = raycast._Hits(np.full(n, np.inf), np.full(n, -1, dtype=np.int64), np.zeros(n))
    raycast._cast(grid, prims, hits, 0, 100.0)
    return hits


def test_first_hit_occlusion_mini_scene() -> None:
    grid = _mini_grid()
    b = raycast._PrimBuilder()
    b.box((10.0, 0.0, -0.9), (4.0, 2.0, 1.6), 0.0, 10, 0.5)  # car, owner 0
    b.box((25.0, 0.0, 3.0), (4.0, 30.0, 12.0), 0.0, 50, 0.3)  # wall behind it, owner 1
    hits = _cast(b.build(), grid)
    dx, dy, dz = grid.dx, grid.dy, grid.dz
    # independent slab test for the axis-aligned car box x 8..12, y -1..1, z -1.7..-0.1
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.sort(np.stack([8.0 / dx, 12.0 / dx]), axis=0)
        ty = np.sort(np.stack([-1.0 / dy, 1.0 / dy]), axis=0)
        tz = np.sort(np.stack([-1.7 / dz, -0.1 / dz]), axis=0)
    t_near = np.maximum(np.maximum(tx[0], ty[0]), tz[0])
    t_far = np.minimum(np.minimum(tx[1], ty[1]), tz[1])
    through_car = (t_near <= t_far) & (t_near > 0)
    assert through_car.sum() > 100
    assert (hits.owner[through_car] == 0).all()  # nothing of the wall behind the car
    np.testing.assert_allclose(hits.depth[through_car], t_near[through_car], rtol=1e-9)
    wall = hits.owner == 1
    assert wall.sum() > 1000 and not through_car[wall].any()
    # the wall's front face is the plane x = 23
    np.testing.assert_allclose((hits.depth * dx)[wall], 23.0, atol=1e-9)


def test_culling_matches_brute_force_and_surfaces() -> None:
    """Windows (wrap-around at +-180 deg, primitives around the sensor) lose no hit."""
    grid = _mini_grid()
    b = raycast._PrimBuilder()
    b.box((-20.0, 0.0, 0.0), (2.0, 10.0, 4.0), 0.3, 50, 0.3)  # straddles azimuth +-180 deg
    b.box((0.0, 0.0, 1.0), (60.0, 60.0, 0.4), 0.2, 52, 0.3)  # roof over the sensor
    b.box((0.5, 0.0, -2.0), (14.0, 14.0, 0.8), 0.0, 44, 0.3)  # platform under it
    b.box((6.0, 6.0, -1.0), (3.0, 1.0, 1.5), 1.0, 10, 0.3)
    b.cylinder(8.0, -5.0, -1.7, 2.0, 0.15, 80, 0.4)
    b.cylinder(-15.0, 0.2, -1.7, -0.4, 0.3, 30, 0.4)  # top cap below the sensor
    b.cylinder(0.0, 0.0, -1.7, 3.0, 1.5, 80, 0.4)  # sensor inside: rays start inside
    b.ellipsoid((-12.0, -0.3, 0.0), (2.0, 1.0, 3.0), 0.5, 70, 0.4)
    b.ellipsoid((3.0, -9.0, 2.0), (1.5, 2.5, 1.0), -0.7, 70, 0.4)
    prims = b.build()
    hits = _cast(prims, grid)
    brute = np.full(grid.num_rays, np.inf)
    for kind, p in prims.items():
        prim = np.repeat(np.arange(len(p)), grid.num_rays)
        ray = np.tile(np.arange(grid.num_rays), len(p))
        sel, t, _ = raycast._HITTERS[kind](grid, p, prim, ray)
        np.minimum.at(brute, ray[sel], t)
    assert np.isfinite(brute).sum() > 10_000
    np.testing.assert_array_equal(hits.depth, brute)
    # hit points lie on the surface of their primitive
    offsets = {raycast._BOX: 0, raycast._CYL: 4, raycast._ELL: 7}
    pts = (
        np.stack([grid.dx, grid.dy, grid.dz], axis=1)
        * np.where(np.isfinite(hits.depth), hits.depth, 0)[:, None]
    )
    for kind, p in prims.items():
        for j in range(len(p)):
            on = hits.owner == offsets[kind] + j
            q = pts[on] - p.center[j]
            c, s = math.cos(p.yaw[j]), math.sin(p.yaw[j])
            local = np.stack(
                [c * q[:, 0] + s * q[:, 1], -s * q[:, 0] + c * q[:, 1], q[:, 2]], axis=1
            )
            u = local / p.half[j]
            if kind == raycast._BOX:
                np.testing.assert_allclose(np.abs(u).max(axis=1), 1.0, atol=1e-9)
            elif kind == raycast._CYL:
                on_side = np.hypot(u[:, 0], u[:, 1])
                assert ((np.abs(on_side - 1) < 1e-9) | (np.abs(u[:, 2] - 1) < 1e-9)).all()
            else:
                np.testing.assert_allclose((u**2).sum(axis=1), 1.0, atol=1e-9)
    assert (hits.owner == 4 + 2).sum() == 0  # seen from inside: no hit on the big cylinder


# ----------------------------------------------------------------------------- realism features


def test_walkers_and_cyclists_move_at_real_speeds() -> None:
    cfg = SynthConfig(num_frames=40, num_azimuth=256, stop_probability=0.0, quiet_stretches=0)
    scene = render._build_scene(cfg, 11)
    walk_steps, ride_steps, standing = [], [], 0
    for a in scene.agents:
        step = np.linalg.norm(np.diff(a.track, axis=0), axis=1)  # metres per scan
        moved = step[step > 1e-9]
        if a.cls == "pedestrian":
            walk_steps.append(moved)
            standing += len(moved) == 0
        elif a.cls == "cyclist":
            ride_steps.append(moved)
    walk = np.concatenate(walk_steps)
    assert len(walk) > 50 and standing > 0
    assert walk.max() <= 0.18 + 1e-9
    # 8-18 cm per scan at 10 Hz; only a crossing walker's last step to the kerb is shorter
    assert np.mean((walk >= 0.08 - 1e-9) & (walk <= 0.18 + 1e-9)) > 0.95
    ride = np.concatenate(ride_steps)
    assert len(ride) and ride.max() <= 0.6 + 1e-9 and np.median(ride) >= 0.3


def test_written_poses_carry_the_configured_noise(tmp_path: Path) -> None:
    cfg = SynthConfig(num_frames=40, num_azimuth=64, pose_noise_xyz=0.02, pose_noise_rot_deg=0.05)
    info = generate_sequence(tmp_path / "00", cfg, seed=2)
    np.testing.assert_allclose(SemanticKITTISequence(info.path).poses, info.poses, atol=1e-9)
    np.testing.assert_allclose(info.poses[0], np.eye(4), atol=1e-12)
    err = np.linalg.inv(info.true_poses[1:]) @ info.poses[1:]  # E_i = T_true^-1 . T_written
    assert np.std(err[:, :3, 3]) == pytest.approx(0.02, rel=0.3)
    angle = np.degrees(
        np.arccos(np.clip((np.trace(err[:, :3, :3], axis1=1, axis2=2) - 1) / 2, -1, 1))
    )
    # the angle of a 3-axis gaussian rotation vector: Maxwell, mean 1.6 sigma
    assert np.mean(angle) == pytest.approx(1.6 * 0.05, rel=0.3)
    exact = generate_sequence(
        tmp_path / "01", dataclasses.replace(cfg, pose_noise_xyz=0.0, pose_noise_rot_deg=0.0), 2
    )
    np.testing.assert_array_equal(exact.poses, exact.true_poses)
    np.testing.assert_allclose(exact.true_poses, info.true_poses, atol=1e-12)


def _wall_scene(sweep: bool, speed: float) -> render._Scene:
    """An ego driving straight along +x at ``speed`` m/s towards a wall at x = 19.75 m."""
    cfg = SynthConfig(
        num_frames=3, num_azimuth=720, sweep_motion=sweep, range_noise=0.0, dropout=0.0,
        facade_openings=False, weak_return_level=0.0,
    )  # fmt: skip
    rng = np.random.default_rng(0)
    lay = scene._Layout(
        scene._sample_street(rng, 0, 0.0), scene._sample_street(rng, 1, 500.0), 0.12
    )
    n = cfg.num_frames
    ego = agents._EgoPath(
        x=np.arange(n, dtype=np.float64) * (speed * 0.1), y=np.zeros(n), yaw=np.zeros(n),
        street=np.zeros(n, dtype=np.int64), direction=np.ones(n, dtype=np.int64),
        z=np.full(n, cfg.sensor_height),
    )  # fmt: skip
    b = raycast._PrimBuilder()
    b.box((20.0, 0.0, 3.0), (0.5, 60.0, 10.0), 0.0, 50, 0.5)
    empty = raycast._PrimBuilder().build()
    return render._Scene(cfg, 0, lay, ego, b.build(), [], empty, [])


@pytest.mark.parametrize("sweep", [True, False])
def test_sweep_motion_skews_a_static_wall(sweep: bool) -> None:
    speed = 10.0
    scan = _wall_scene(sweep, speed).render(1, np.random.default_rng(0))
    wall = scan.points[scan.semantic == 50].astype(np.float64)
    az = np.arctan2(wall[:, 1], wall[:, 0])
    near = np.abs(az) < math.radians(40)
    slope = np.polyfit(az[near], wall[near, 0], 1)[0]  # metres of x per radian of azimuth
    # azimuth az is seen az / (2 pi) sweeps before the scan's (forward) time: the ego was
    # further back, the wall further away: dx/daz = speed / (2 pi scan_rate)
    expected = speed / (2 * math.pi * 10.0) if sweep else 0.0
    assert slope == pytest.approx(expected, abs=0.02)
    np.testing.assert_allclose(wall[np.abs(az) < 0.05, 0], 19.75 - speed * 0.1, atol=0.03)


def test_foliage_returns_are_partial_and_inside_the_crown() -> None:
    grid = _mini_grid()
    b = raycast._PrimBuilder()
    b.ellipsoid((8.0, 0.0, 0.0), (2.0, 2.0, 2.0), 0.0, 70, 0.4)
    prims = b.build()
    solid = _cast(prims, grid)
    n = grid.num_rays
    leafy = raycast._Hits(np.full(n, np.inf), np.full(n, -1, dtype=np.int64), np.zeros(n))
    surf = raycast._Surfaces(np.random.default_rng(0), 0.8, False, 70, 50)
    raycast._cast(grid, prims, leafy, 0, 100.0, surfaces=surf)
    hit_solid, hit_leafy = np.isfinite(solid.depth), np.isfinite(leafy.depth)
    assert hit_solid.sum() > 500
    assert not (hit_leafy & ~hit_solid).any()
    share = hit_leafy.sum() / hit_solid.sum()
    assert 0.5 < share < 0.97  # some rays pass through the crown
    deeper = leafy.depth[hit_leafy] - solid.depth[hit_leafy]
    assert (deeper >= 0).all() and deeper.max() < 4.0 + 1e-9
    assert 0.3 < np.mean(deeper) < 0.9  # returns spread inside the crown


def test_facade_windows_recess_or_drop_returns() -> None:
    grid = _mini_grid()
    b = raycast._PrimBuilder()
    b.box((14.0, 0.0, 4.0), (8.0, 40.0, 14.0), 0.0, 50, 0.4)
    prims = b.build()
    solid = _cast(prims, grid)
    n = grid.num_rays
    holed = raycast._Hits(np.full(n, np.inf), np.full(n, -1, dtype=np.int64), np.zeros(n))
    surf = raycast._Surfaces(np.random.default_rng(0), 0.0, True, 70, 50)
    raycast._cast(grid, prims, holed, 0, 100.0, surfaces=surf)
    wall = solid.owner == 0
    glass = holed.owner == raycast.NO_RETURN
    recessed = (holed.owner == 0) & (holed.depth > solid.depth + 0.1)
    assert 0.02 < glass[wall].mean() < 0.3 and 0.01 < recessed[wall].mean() < 0.3


@pytest.mark.parametrize(
    ("text", "value"), [("false", False), ("0", False), ("off", False), ("true", True), ("1", True)]
)
def test_cli_set_parses_booleans(text: str, value: bool) -> None:
    from bevmtl.cli.synth import build_parser, config_from_args

    args = build_parser().parse_args(["root", "--set", f"sweep_motion={text}"])
    assert config_from_args(args).sweep_motion is value


def test_cli_set_rejects_a_bad_boolean() -> None:
    from bevmtl.cli.synth import build_parser, config_from_args

    args = build_parser().parse_args(["root", "--set", "sweep_motion=maybe"])
    with pytest.raises(ValueError, match="sweep_motion: expected true or false"):
        config_from_args(args)


# ----------------------------------------------------------------------------- realism round 2


def test_ego_car_hides_the_rays_that_meet_its_body() -> None:
    cfg = SynthConfig(num_azimuth=512)
    grid = sensor._RayGrid(cfg)
    mask = sensor.ego_car_mask(grid, cfg)
    # independent check: sample each ray's points within 6 m against the body and roof boxes
    t = np.linspace(0.01, 6.0, 600)[None, :]
    px, py, pz = grid.dx[:, None] * t, grid.dy[:, None] * t, grid.dz[:, None] * t
    h, front = cfg.sensor_height, cfg.ego_car_front
    body = (
        (px >= front - cfg.ego_car_length) & (px <= front)
        & (np.abs(py) <= cfg.ego_car_width / 2)
        & (pz >= 0.25 - h) & (pz <= cfg.ego_car_height - h)
    )  # fmt: skip
    u = (px - cfg.ego_roof_centre_x) / cfg.ego_roof_half_length
    roof = (u**2 + (py / cfg.ego_roof_half_width) ** 2 <= 1.0) & (pz <= cfg.ego_roof_height - h)
    inside = (body | (roof & (pz >= 0.25 - h))).any(axis=1)
    assert not (inside & ~mask).any()
    assert (mask == inside).mean() > 0.99  # 1 cm steps miss only rays grazing an edge
    rows = mask.reshape(cfg.num_beams, cfg.num_azimuth).mean(axis=1)
    assert rows[:32].max() == 0.0 and rows[-1] == 1.0 and 0.05 < rows[48] < 0.4
    assert not sensor.ego_car_mask(grid, dataclasses.replace(cfg, ego_car=False)).any()
    # rendered: no point from a hidden ray, none inside the body, fewer points within 5 m
    scene = render._build_scene(cfg, 4)  # with its own drawn (jittered) shape
    scan = scene.render(0, np.random.default_rng(0))
    row, col, _ = _grid_index(scan.points, cfg)
    assert not sensor.ego_car_mask(grid, cfg, scene.ego_shape)[row * cfg.num_azimuth + col].any()
    front = scene.ego_shape.front
    p = scan.points.astype(np.float64)
    in_body = (
        (p[:, 0] >= front - cfg.ego_car_length) & (p[:, 0] <= front)
        & (np.abs(p[:, 1]) <= cfg.ego_car_width / 2) & (p[:, 2] <= cfg.ego_car_height - h)
    )  # fmt: skip
    assert not in_body.any()
    off = render._build_scene(dataclasses.replace(cfg, ego_car=False), 4)
    near_off = np.linalg.norm(off.render(0, np.random.default_rng(0)).points[:, :3], axis=1) < 5
    near_on = np.linalg.norm(scan.points[:, :3], axis=1) < 5
    assert near_on.sum() < 0.6 * near_off.sum()


def test_ego_roof_blind_zone_is_round_as_kitti_s() -> None:
    """Nominal roof: the ground shadow's edge is ``half-axis x h / (h - roof)`` in each
    direction (sides 0.65 x 1.73 / 0.28 = 4.02 m, ahead 0.75 x 6.18 = 4.63 m), not a box."""
    cfg = SynthConfig(num_azimuth=720, ego_car=True)
    grid = sensor._RayGrid(cfg)
    mask = sensor.ego_car_mask(grid, cfg)
    h = cfg.sensor_height
    t = np.where(grid.dz < 0, -h / np.where(grid.dz < 0, grid.dz, -1), np.inf)
    flat = np.hypot(grid.dx * t, grid.dy * t)
    az = np.arctan2(grid.dy, grid.dx)
    scale = h / (h - cfg.ego_roof_height)
    for angle, edge in ((math.pi / 2, 0.65 * scale), (-math.pi / 2, 0.65 * scale)):
        ray = (np.abs(az - angle) < 0.01) & np.isfinite(t)
        seen = flat[ray & ~mask]
        assert edge - 0.2 < seen.min() < edge + 0.2  # (the lowest beam alone reaches 3.72 m)
    diagonal = (np.abs(az - math.pi / 4) < 0.01) & np.isfinite(t)
    u, v = 0.75, 0.65  # nominal half-axes ahead (from the sensor) and to the side
    c = 1 / math.sqrt(1 / u**2 + 1 / v**2)  # ellipse radius at 45 deg (centre offset aside)
    assert flat[diagonal & ~mask].min() < 0.95 * math.hypot(u, v) * scale  # a box: 6.2 m
    assert flat[diagonal & ~mask].min() > 0.8 * c * math.sqrt(2) * scale


def test_ego_shape_draw_jitters_and_adds_fixtures_that_hide_rays() -> None:
    cfg = SynthConfig(num_azimuth=512, roof_fixtures=3, ego_shape_jitter=0.1)
    grid = sensor._RayGrid(cfg)
    nominal = sensor.EgoShape.nominal(cfg)
    shapes = [sensor.EgoShape.draw(cfg, np.random.default_rng(s)) for s in range(40)]
    assert sensor.EgoShape.draw(cfg, np.random.default_rng(3)) == shapes[3]  # reproducible
    counts = {len(s.fixtures) for s in shapes}
    assert counts == {0, 1, 2, 3}
    for s in shapes:
        assert abs(s.roof_half_width / nominal.roof_half_width - 1) <= 0.1 + 1e-12
        assert abs(s.front / nominal.front - 1) <= 0.1 + 1e-12
        for lo, hi in s.fixtures:
            centre = np.hypot((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2)
            assert 0.3 - 1e-9 <= centre <= 0.55 + 1e-9
            assert -0.25 - 1e-9 <= hi[2] <= -0.12 + 1e-9  # top below the sensor
    s = next(s for s in shapes if s.fixtures)
    without = sensor.ego_car_mask(grid, cfg, dataclasses.replace(s, fixtures=()))
    with_fixtures = sensor.ego_car_mask(grid, cfg, s)
    assert (with_fixtures >= without).all() and with_fixtures.sum() > without.sum()
    # the extra rays are those that meet a fixture's box (sampled along the ray up to 2 m)
    extra = with_fixtures & ~without
    t = np.linspace(0.005, 2.0, 800)[None, :]
    px, py, pz = (d[extra][:, None] * t for d in (grid.dx, grid.dy, grid.dz))
    inside = np.zeros(px.shape, dtype=bool)
    for lo, hi in s.fixtures:
        inside |= (
            (px >= lo[0]) & (px <= hi[0]) & (py >= lo[1]) & (py <= hi[1])
            & (pz >= lo[2]) & (pz <= hi[2])
        )  # fmt: skip
    assert inside.any(axis=1).mean() > 0.98
    # the scene renders with its own drawn shape, the same for every scan of a sequence
    scene = render._build_scene(dataclasses.replace(cfg, num_frames=2), 11)
    assert scene.ego_shape == sensor.EgoShape.draw(cfg, np.random.default_rng([11, 7]))


@pytest.mark.parametrize(
    ("sem", "low", "high"),
    [(40, 0.22, 0.32), (48, 0.26, 0.36), (72, 0.31, 0.44), (70, 0.28, 0.42), (50, 0.3, 0.5)],
)
def test_remission_means_per_material(sem: int, low: float, high: float) -> None:
    """KITTI seq 08 means: road 0.26, sidewalk 0.30, terrain 0.37, vegetation 0.35, building
    0.42."""
    cfg = SynthConfig(num_azimuth=512, num_frames=2)
    scan = _scan_of(cfg, 7)
    rem = scan.points[scan.semantic == sem, 3]
    assert len(rem) > 200
    assert low < float(rem.mean()) < high


def _scan_of(cfg: SynthConfig, seed: int) -> render._Scan:
    return render._build_scene(cfg, seed).render(1, np.random.default_rng([seed, 1]))


def test_remission_piles_up_like_kitti() -> None:
    scan = _scan_of(SynthConfig(num_azimuth=512, num_frames=2), 7)
    rem = scan.points[:, 3]
    assert np.mean(rem < 0.1) < 0.15 and np.mean((rem >= 0.2) & (rem < 0.4)) > 0.45
    flat = _scan_of(SynthConfig(num_azimuth=512, num_frames=2, remission_incidence=1.0), 7)
    ground = flat.semantic == 40
    assert flat.points[ground, 3].mean() < 0.6 * scan.points[scan.semantic == 40, 3].mean()


def test_street_greenery_and_verge() -> None:
    cfg = SynthConfig(num_azimuth=512, num_frames=2)
    sem = _scan_of(cfg, 9).semantic
    bare = dataclasses.replace(
        cfg, verge_width=0.0, front_gardens=0.0, hedge_share=0.0, verge_shrubs=0.0
    )
    sem_bare = _scan_of(bare, 9).semantic
    assert np.mean(sem == 70) > 2 * np.mean(sem_bare == 70)
    assert np.mean(sem == 72) > np.mean(sem_bare == 72)
    lay = render._build_scene(cfg, 9).layout
    u = lay.main.half_width + 0.5 * cfg.verge_width
    x = np.array([lay.main.junction + 60.0])
    assert lay.ground_class(x, np.array([lay.main.center + u]))[0] == scene._TERRAIN
    assert lay.ground_class(x, np.array([lay.main.center + u + 1.5]))[0] == scene._SIDEWALK


def test_ego_waits_at_a_red_light_then_pulls_away() -> None:
    cfg = SynthConfig(num_frames=30, num_azimuth=64, ego_stop_share=1.0)
    waiting = render._build_scene(cfg, 3)
    step = np.hypot(np.diff(waiting.ego.x), np.diff(waiting.ego.y))
    wait = int(np.argmax(step > 0))
    assert 0.3 * 30 - 1 <= wait <= 30 and np.all(step[:wait] == 0.0)
    if wait < 29:  # pulls away no faster than the 1.5 m/s^2 the ego accelerates at
        assert 0 < step[wait] <= 1.5 * 0.1**2 + 1e-9
        assert np.all(np.diff(step[wait:]) <= 1.5 * 0.1**2 + 1e-9)
    driving = render._build_scene(dataclasses.replace(cfg, ego_stop_share=0.0), 3)
    assert np.all(np.hypot(np.diff(driving.ego.x), np.diff(driving.ego.y)) > 0.2)
    # the same street and kerb (the world along the path is built for the path driven)
    assert driving.layout.main == waiting.layout.main
    assert driving.layout.kerb == waiting.layout.kerb
    assert driving.layout.cross.lane_w == waiting.layout.cross.lane_w


def test_realism_defaults_deterministic() -> None:
    cfg = SynthConfig(num_azimuth=256, num_frames=2)
    a, b = _scan_of(cfg, 3), _scan_of(cfg, 3)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.semantic, b.semantic)
    np.testing.assert_array_equal(a.instance, b.instance)


def test_sector_copies_lose_no_hit() -> None:
    """Casting only the sectors a primitive can reach equals casting every sector."""
    cfg = SynthConfig(num_azimuth=512, num_frames=3, facade_openings=False, foliage_free_path=0.0)
    sc = render._build_scene(cfg, 5)
    poses = np.array([sc.ego.pose_at(1 + float(f)) for f in sc._sector_time])
    idx, mov = sc._active(1)
    world = sc._frame_prims(sc._static_near(1), idx, mov, 1.0, None)
    prims, copies = sc._sector_copies(world, idx, 1, poses)
    n = sc.grid.num_rays
    culled = raycast._Hits(np.full(n, np.inf), np.full(n, -1, dtype=np.int64), np.zeros(n))
    raycast._cast(sc.grid, prims, culled, 0, cfg.max_range, copies)
    every, every_copies = {}, {}
    k = len(poses)
    for kind, p in world.items():
        parts = [
            sc._frame_prims(sc._static_near(1), idx, mov, 1 + float(f), tuple(pose))[kind]
            for f, pose in zip(sc._sector_time, poses, strict=True)
        ]
        every[kind] = raycast._Prims.concat(parts)
        sec = np.repeat(np.arange(k), len(p))
        every_copies[kind] = (len(p), np.tile(np.arange(len(p)), k), sc._sectors[sec],
                              sc._sectors[sec + 1])  # fmt: skip
    full = raycast._Hits(np.full(n, np.inf), np.full(n, -1, dtype=np.int64), np.zeros(n))
    raycast._cast(sc.grid, every, full, 0, cfg.max_range, every_copies)
    np.testing.assert_allclose(culled.depth, full.depth, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(culled.owner, full.owner)


def test_existing_default_made_with_another_config_is_kept_with_a_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    from bevmtl.data.datamodule import BEVDataModule

    asked = {"num_sequences": 1, "num_frames": 2, "num_azimuth": 128}
    generate_dataset(tmp_path, SynthConfig(**asked))
    before = (tmp_path / "sequences" / "00" / "velodyne" / "000000.bin").read_bytes()

    def prepare(synthetic: dict[str, Any]) -> list[str]:
        caplog.clear()
        with caplog.at_level("WARNING", logger="bevmtl.data.datamodule"):
            BEVDataModule(str(tmp_path), synthetic=synthetic).prepare_data()
        return [r.getMessage() for r in caplog.records]

    assert prepare(asked) == []  # the same config: silent
    (warning,) = prepare({**asked, "num_frames": 3, "roof_fixtures": 0})
    assert "num_frames: 2 -> 3" in warning and "roof_fixtures: 3 -> 0" in warning
    assert "delete the folder" in warning
    # kept as it was: never regenerated over
    assert (tmp_path / "sequences" / "00" / "velodyne" / "000000.bin").read_bytes() == before
    assert len(list((tmp_path / "sequences" / "00" / "velodyne").iterdir())) == 2
    (tmp_path / "synth_config.json").unlink()  # someone's own data: nothing to compare with
    assert prepare({**asked, "num_frames": 3}) == []


def test_parked_clearance_lets_parked_cars_stand_beside_the_ego_lane() -> None:
    """``parked_clearance`` is the gap a car that never moves keeps from the ego's keep-out box
    (10 x 2.2 m); moving cars keep ``car_clearance`` (3.5 m) whatever it is."""
    from bevmtl.data.synth.agents import _EGO_KEEP_OUT, _aabb

    def gaps(cfg: SynthConfig) -> list[tuple[bool, float]]:
        """(moving, smallest gap [m] between its footprint and the keep-out box) per car."""
        scene = render._build_scene(cfg, 5)
        out = []
        for agent in scene.agents:
            if agent.cls != "car":
                continue
            frames = range(agent.first, agent.last + 1)
            ego = np.array([scene.ego.pose(i) for i in frames])
            box = _aabb(ego[:, :2], *_EGO_KEEP_OUT, ego[:, 3])
            a = agent.aabb
            sep = np.max(
                [
                    a[:, 0] - box[:, 1],
                    box[:, 0] - a[:, 1],
                    a[:, 2] - box[:, 3],
                    box[:, 2] - a[:, 3],
                ],
                axis=0,
            )
            out.append((bool(agent.moving.any()), float(sep.min())))
        return out

    cfg = SynthConfig(num_frames=8, num_azimuth=1024)
    default = gaps(cfg)
    near = gaps(dataclasses.replace(cfg, parked_clearance=0.5))
    assert min(g for _, g in default) >= 3.5
    assert any(m for m, _ in near) and min(g for m, g in near if m) >= 3.5
    parked = [g for m, g in near if not m]
    assert min(parked) >= 0.5 and sum(g < 3.5 for g in parked) >= 1
    with pytest.raises(ValueError, match="parked_clearance must be null or a number in"):
        SynthConfig(parked_clearance=-1.0)


def test_streets_without_a_bike_lane_bring_the_kerb_nearer() -> None:
    cfg = SynthConfig(num_frames=4, num_azimuth=1024)
    with_lane = render._build_scene(cfg, 5)
    without = render._build_scene(dataclasses.replace(cfg, bike_lane_share=0.0), 5)
    a, b = with_lane.layout.main, without.layout.main
    assert b.bike_w == 0.0

    def kerb_side_right(scene: Any) -> float:
        """Lateral distance [m, LiDAR frame] of the nearest sidewalk or grass return to the
        right of the sensor within 8 m ahead or behind, in the first scan."""
        scan = scene.render(0, np.random.default_rng(0))
        p, sem = scan.points, scan.semantic
        right = np.isin(sem, (48, 72)) & (np.abs(p[:, 0]) < 8.0) & (p[:, 1] < 0)
        return float(np.abs(p[right, 1]).min())

    # the ego drives the right lane's centre: the kerb is lane/2 + bike lane + parking away
    near, far = kerb_side_right(without), kerb_side_right(with_lane)
    assert far == pytest.approx(a.lane_w / 2 + a.bike_w + a.park_w, abs=0.15)
    assert near == pytest.approx(b.lane_w / 2 + b.park_w, abs=0.15)
    assert far - near == pytest.approx(a.bike_w, abs=0.15)
    # the same draws otherwise: lanes, parking and sidewalks as wide as with the bike lane
    assert (a.lane_w, a.park_w, a.walk_w) == (b.lane_w, b.park_w, b.walk_w)
    assert b.half_width == pytest.approx(a.half_width - a.bike_w)
    # a riding cyclist keeps to the traffic lane's edge, clear of the parked cars
    main_street = [
        g
        for g in without.agents
        if g.cls == "cyclist" and g.moving.any() and np.ptp(g.track[:, 0]) > np.ptp(g.track[:, 1])
    ]
    assert main_street
    for g in main_street:
        assert np.all(np.abs(g.track[:, 1] - b.center) <= b.lane_w - 0.5 + 1e-9)
