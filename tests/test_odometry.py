"""LiDAR odometry (KISS-ICP) as a pose source, on the real KITTI 00 scans in ``../shared/data``:
its steps against SemanticKITTI's poses, the poses file it writes, the camera/LiDAR conversion,
pose-less streaming, and ``bevmtl-odometry``."""

from __future__ import annotations

import re
import shutil
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from bevmtl.data.odometry import (
    DEFAULT_POSES_NAME,
    INSTALL_HINT,
    LidarOdometry,
    OdometryError,
    OdometryRun,
    compare_pose_sources,
    odometry_poses,
    step_differences,
    write_odometry_poses,
)
from bevmtl.data.semantickitti import (
    KITTI_TR_SEQ00,
    DataError,
    SemanticKITTISequence,
    cam_to_velo_poses,
    read_poses,
)

pytest.importorskip("kiss_icp")
pytestmark = [pytest.mark.realdata, pytest.mark.usefixtures("one_torch_thread")]

#: Per-step bounds of KISS-ICP (1 m voxels, 100 m range, no deskew) against SemanticKITTI's
#: poses on scans 0-5. Measured: 2.5 / 3.3 / 2.7 / 1.3 / 1.2 cm and 0.093 / 0.082 / 0.063 /
#: 0.048 / 0.003 deg (the first step is the worst: KISS-ICP starts from a zero-velocity guess).
MAX_STEP_CM = 5.0
MAX_STEP_DEG = 0.2


@pytest.fixture(scope="module")
def kitti00(shared_data: Path) -> Path:
    return shared_data / "kitti-odometry-seq00" / "sequences" / "00"


@pytest.fixture(scope="module")
def kiss_run(kitti00: Path) -> OdometryRun:
    """KISS-ICP with the default settings over scans 0-5 (about 0.3 s on one core)."""
    return odometry_poses(kitti00)


@pytest.fixture
def seq_copy(kitti00: Path, tmp_path: Path) -> Path:
    """A writable sequence folder: the real scans (linked) and ``calib.txt``, no poses."""
    seq = tmp_path / "sequences" / "00"
    seq.mkdir(parents=True)
    (seq / "velodyne").symlink_to((kitti00 / "velodyne").resolve(), target_is_directory=True)
    shutil.copy(kitti00 / "calib.txt", seq / "calib.txt")
    return seq


def _pose(yaw: float, t: tuple[float, float, float]) -> npt.NDArray[np.float64]:
    c, s = np.cos(yaw), np.sin(yaw)
    pose = np.eye(4)
    pose[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    pose[:3, 3] = t
    return pose


# ============================================================================ poses


def test_kiss_icp_steps_match_semantickitti_poses(kitti00: Path, kiss_run: OdometryRun) -> None:
    ref = SemanticKITTISequence(kitti00, poses_file="poses_semantickitti.txt").poses
    official = SemanticKITTISequence(kitti00, poses_file="poses.txt").poses
    assert kiss_run.frame_ids == tuple(range(6))
    np.testing.assert_array_equal(kiss_run.poses_lidar[0], np.eye(4))
    dt, dr = step_differences(kiss_run.poses_lidar, ref)
    print("KISS-ICP vs SemanticKITTI per step [cm]", np.round(100 * dt, 2), "[deg]", dr.round(3))
    assert dt.shape == dr.shape == (5,)
    assert np.all(100 * dt <= MAX_STEP_CM)
    assert np.all(dr <= MAX_STEP_DEG)
    # the official ground truth is 15-19 cm off per step at the start of sequence 00
    dt_official, _ = step_differences(official, ref)
    assert np.all(dt < dt_official - 0.08)
    assert kiss_run.seconds.shape == (6,) and kiss_run.ms_per_scan > 0


def test_step_differences_by_hand() -> None:
    ref = np.stack([_pose(0.0, (0, 0, 0)), _pose(0.0, (1, 0, 0)), _pose(0.0, (2, 0, 0))])
    est = np.stack([_pose(0.0, (0, 0, 0)), _pose(0.0, (1.03, 0, 0)), _pose(0.01, (2.03, 0.04, 0))])
    dt, dr = step_differences(est, ref)
    np.testing.assert_allclose(dt, [0.03, 0.04], atol=1e-12)
    np.testing.assert_allclose(dr, [0.0, np.degrees(0.01)], atol=1e-9)
    # the same motion in another fixed frame: no difference
    moved = _pose(0.3, (5, -2, 1)) @ est
    np.testing.assert_allclose(np.concatenate(step_differences(moved, est)), 0.0, atol=1e-9)


def test_written_poses_round_trip_through_the_readers(
    kiss_run: OdometryRun, seq_copy: Path
) -> None:
    path = write_odometry_poses(seq_copy / DEFAULT_POSES_NAME, kiss_run)
    cam = read_poses(path)
    assert cam.shape == (6, 4, 4)
    np.testing.assert_allclose(cam, kiss_run.poses_cam, rtol=0, atol=1e-11)
    back = SemanticKITTISequence(seq_copy, poses_file=DEFAULT_POSES_NAME).poses
    np.testing.assert_allclose(back, kiss_run.poses_lidar, rtol=0, atol=1e-11)
    with pytest.raises(OdometryError, match="exists"):
        write_odometry_poses(path, kiss_run)
    write_odometry_poses(path, kiss_run, overwrite=True)
    names = sorted(p.name for p in seq_copy.iterdir())  # no temporary file left
    assert names == sorted([DEFAULT_POSES_NAME, "calib.txt", "velodyne"])


def _run(
    poses_lidar: npt.NDArray[np.float64], tr: npt.NDArray[np.float64], ids: Any
) -> OdometryRun:
    return OdometryRun(Path("seq"), tuple(ids), poses_lidar, tr, np.zeros(len(ids)))


def test_camera_lidar_conversion_is_exact() -> None:
    lidar = np.stack([np.eye(4), _pose(0.0, (1, 0, 0)), np.eye(4)])
    lidar[2, :3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]  # exactly 90 deg left
    lidar[2, :3, 3] = [2, 1, 0]
    # identity Tr: camera poses are the LiDAR poses, bit for bit
    np.testing.assert_array_equal(_run(lidar, np.eye(4), range(3)).poses_cam, lidar)
    # the axes' swap of KITTI (camera x right = -y, y down = -z, z forward = x), no offset
    tr = np.eye(4)
    tr[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]
    cam = _run(lidar, tr, range(3)).poses_cam
    np.testing.assert_array_equal(cam[0], np.eye(4))
    expect1 = np.eye(4)
    expect1[:3, 3] = [0, 0, 1]  # 1 m forward = camera z
    np.testing.assert_array_equal(cam[1], expect1)
    expect2 = np.eye(4)
    expect2[:3, :3] = [[0, 0, -1], [0, 1, 0], [1, 0, 0]]  # a left turn: about camera -y
    expect2[:3, 3] = [-1, 0, 2]  # 2 m forward, 1 m left = camera z 2, x -1
    np.testing.assert_array_equal(cam[2], expect2)
    # the real Tr: back to the LiDAR poses, and the first pose stays the identity
    cam = _run(lidar, KITTI_TR_SEQ00, range(3)).poses_cam
    np.testing.assert_allclose(cam_to_velo_poses(cam, KITTI_TR_SEQ00), lidar, rtol=0, atol=1e-14)
    np.testing.assert_allclose(cam[0], np.eye(4), rtol=0, atol=1e-15)


def test_poses_file_has_a_line_per_file_number() -> None:
    lidar = np.stack([_pose(0.0, (k, 0, 0)) for k in range(3)])
    lines = _run(lidar, np.eye(4), (2, 3, 5)).file_poses()
    assert lines.shape == (6, 4, 4)
    np.testing.assert_array_equal(lines[[0, 1, 2, 3, 4, 5]], lidar[[0, 0, 0, 1, 1, 2]])


def test_odometry_checks_settings_and_scans() -> None:
    with pytest.raises(OdometryError, match="voxel_size"):
        LidarOdometry(voxel_size=0)
    with pytest.raises(OdometryError, match="min_range"):
        LidarOdometry(max_range=10, min_range=20)
    odo = LidarOdometry()
    with pytest.raises(OdometryError, match=r"\(N, >=3\)"):
        odo.step(np.zeros((5, 2)))
    with pytest.raises(OdometryError, match="no finite"):
        odo.step(np.full((5, 3), np.nan))
    assert odo.num_scans == 0 and odo.pose is None
    with pytest.raises(OdometryError, match="timestamps"):
        LidarOdometry(deskew=True).step(np.ones((5, 3)))


# ============================================================================ comparison


def test_compare_pose_sources(kitti00: Path, kiss_run: OdometryRun, tmp_path: Path) -> None:
    kiss = write_odometry_poses(tmp_path / "kiss.txt", kiss_run)
    names = ["poses_semantickitti.txt", "poses.txt", str(kiss), "none"]
    reports = {r.name: r for r in compare_pose_sources(kitti00, names)}
    ref, official, mine, none = (reports[n] for n in names)
    assert ref.path == kitti00 / "poses_semantickitti.txt" and none.path is None
    np.testing.assert_allclose(ref.step_translation_cm, 0.0, atol=1e-9)
    assert np.all(mine.step_translation_cm <= MAX_STEP_CM)
    assert np.all(none.step_translation_cm > 60)  # the car drives ~0.7 m a scan
    for gap, n in ((1, 5), (2, 4)):
        assert all(len(r.iou[gap]) == n for r in reports.values())
        # measured (t-1, t-2): SemanticKITTI 0.550 0.523, KISS-ICP 0.537 0.514, official
        # 0.410 0.295, none 0.225 0.152
        assert np.all(mine.iou[gap] > official.iou[gap] + 0.08)
        assert np.all(mine.iou[gap] > none.iou[gap] + 0.25)
        assert abs(mine.iou[gap].mean() - ref.iou[gap].mean()) < 0.03


# ============================================================================ streaming


class _Recorder:
    """Wraps a backend; keeps a copy of every window it was run on."""

    def __init__(self, backend: Any) -> None:
        self.backend = backend
        self.io = backend.io
        self.windows: list[npt.NDArray[np.float32]] = []

    def run(self, frames: npt.NDArray[np.float32]) -> dict[str, npt.NDArray[np.float32]]:
        self.windows.append(frames.copy())
        return dict(self.backend.run(frames))


def test_pose_less_stream_equals_stream_given_kiss_icp_poses(
    kitti00: Path, kiss_run: OdometryRun, occupancy_segmenter: Callable[..., Any]
) -> None:
    seq = SemanticKITTISequence(kitti00)
    results = {}
    for mode in ("odometry", "given"):
        seg = occupancy_segmenter()
        seg.backend = _Recorder(seg.backend)
        out = []
        for i in range(4):  # 4 scans: 3 with a full window
            pose = kiss_run.poses_lidar[i] if mode == "given" else None
            out.append(seg.step(seq.scan(i), pose))
        results[mode] = (out, seg.backend.windows)
        if mode == "odometry":
            assert isinstance(seg.odometry, LidarOdometry) and seg.odometry.num_scans == 4
    (odo, odo_windows), (given, given_windows) = results["odometry"], results["given"]
    for a, b, wa, wb in zip(odo, given, odo_windows, given_windows, strict=True):
        np.testing.assert_array_equal(a.pose, b.pose)  # KISS-ICP runs the same, bit for bit
        np.testing.assert_array_equal(wa, wb)  # so do the compensated windows
        np.testing.assert_array_equal(a.decoded["motion"]["moving"], b.decoded["motion"]["moving"])
        np.testing.assert_array_equal(a.points["motion"]["moving"], b.points["motion"]["moving"])
        assert "odometry" in a.timings_ms and "odometry" not in b.timings_ms


def test_stream_refuses_to_mix_posed_and_pose_less_steps(
    kitti00: Path, occupancy_segmenter: Callable[..., Any]
) -> None:
    seq = SemanticKITTISequence(kitti00)
    scan = seq.scan(0)
    seg = occupancy_segmenter()
    seg.step(scan, np.eye(4))
    with pytest.raises(DataError, match=r"without a pose.*reset"):
        seg.step(scan)
    assert seg.history == 1
    seg.reset()
    seg.step(scan)
    # a scan the window would reject never reaches the odometry's map
    with pytest.raises(DataError, match="no finite point"):
        seg.step(np.full((10, 4), np.nan, dtype=np.float32))
    assert seg.odometry.num_scans == 1 and seg.history == 1
    with pytest.raises(DataError, match=r"with a pose.*odometry"):
        seg.step(scan, np.eye(4))
    seg.odometry = None
    seg.reset()
    with pytest.raises(DataError, match="odometry=None"):
        seg.step(scan)


# ============================================================================ missing kiss_icp


def test_missing_kiss_icp_gives_the_install_hint(
    monkeypatch: pytest.MonkeyPatch,
    occupancy_segmenter: Callable[..., Any],
    seq_copy: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from bevmtl.cli.odometry import main

    monkeypatch.setitem(sys.modules, "kiss_icp", None)  # import kiss_icp raises ImportError
    with pytest.raises(OdometryError, match="not installed.*" + re.escape(INSTALL_HINT)):
        LidarOdometry()
    with pytest.raises(OdometryError, match="bevmtl\\[odometry\\]"):
        occupancy_segmenter().step(np.ones((10, 4), dtype=np.float32))
    with pytest.raises(SystemExit) as exit_info:
        main([str(seq_copy)])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("bevmtl-odometry: error:") and INSTALL_HINT in err
    assert len(err.splitlines()) == 1
    assert not (seq_copy / DEFAULT_POSES_NAME).exists()
    from bevmtl.cli.infer import main as infer_main

    argv = ["--ckpt", str(seq_copy / "no.ckpt"), "--sequence", str(seq_copy)]
    with pytest.raises(SystemExit) as exit_info:  # the hint comes before the model is loaded
        infer_main([*argv, "--poses", "odometry"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("bevmtl-infer: error:") and INSTALL_HINT in err


# ============================================================================ CLI


def test_cli_writes_poses_and_refuses_to_overwrite(
    seq_copy: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from bevmtl.cli.odometry import main

    assert main([str(seq_copy), "--limit", "3"]) == 0
    out = capsys.readouterr().out
    assert "3 scans registered with KISS-ICP" in out and "ms per scan" in out
    path = seq_copy / DEFAULT_POSES_NAME
    assert read_poses(path).shape == (3, 4, 4)
    before = path.read_bytes()
    with pytest.raises(SystemExit) as exit_info:
        main([str(seq_copy), "--limit", "2"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and str(path) in err and "--overwrite" in err
    assert path.read_bytes() == before
    other = seq_copy.parent / "elsewhere" / "kiss.txt"
    assert main([str(seq_copy), "--limit", "2", "--out", str(other)]) == 0
    assert main([str(seq_copy), "--limit", "2", "--overwrite"]) == 0
    assert read_poses(path).shape == read_poses(other).shape == (2, 4, 4)
    assert not [p for p in seq_copy.iterdir() if p.name.startswith(".")]  # no temporary left


@pytest.mark.parametrize("what", ["no folder", "no calib"])
def test_cli_bad_folder_is_a_one_line_error(
    what: str, seq_copy: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from bevmtl.cli.odometry import main

    if what == "no folder":
        folder, named = tmp_path / "nope", tmp_path / "nope"
    else:
        (seq_copy / "calib.txt").unlink()
        folder, named = seq_copy, seq_copy / "calib.txt"
    with pytest.raises(SystemExit) as exit_info:
        main([str(folder)])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("bevmtl-odometry: error:")
    assert str(named) in err


def test_cli_compare_prints_a_row_per_source(
    kitti00: Path, kiss_run: OdometryRun, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from bevmtl.cli.odometry import main

    kiss = write_odometry_poses(tmp_path / "kiss.txt", kiss_run)
    names = ["poses_semantickitti.txt", "poses.txt", str(kiss), "none"]
    assert main([str(kitti00), "--compare", *names]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert "reference poses_semantickitti.txt" in lines[0]
    assert "IoU t-1->t" in lines[1] and "IoU t-2->t" in lines[1]
    assert [line.split()[0] for line in lines[2:]] == names
    assert lines[2].split()[1:6] == ["0.00", "/", "0.00", "0.000", "/"]
    assert not (kitti00 / DEFAULT_POSES_NAME).exists()


@pytest.mark.slow
def test_infer_cli_runs_without_poses(
    seq_copy: Path, tiny_ckpt: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from bevmtl.cli.infer import main

    (seq_copy / "calib.txt").unlink()  # neither poses nor calibration are needed
    out = tmp_path / "preds"
    argv = ["--ckpt", str(tiny_ckpt), "--sequence", str(seq_copy), "--poses", "odometry"]
    assert main([*argv, "--limit", "3", "--out", str(out)]) == 0
    assert "odometry" in capsys.readouterr().out
    labels = sorted((out / "sequences" / "00" / "predictions").glob("*.label"))
    assert [p.stem for p in labels] == ["000000", "000001", "000002"]
