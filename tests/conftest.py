"""Shared fixtures: the real KITTI files in ../shared/data, and tiny synthetic sequences."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from bevmtl.data.semantickitti import (
    KITTI_TR_SEQ00,
    velo_to_cam_poses,
    write_calib,
    write_label,
    write_poses,
    write_scan,
)

#: ``../shared/data`` beside the repository (absent in a user's clone).
SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SHARED_DATA_MISSING = "../shared/data not present: real-data tests need the shared KITTI fixtures"

#: Raw semantic ids drawn for synthetic points: ignored (0, 1), static (9, 40, 50), moving.
SYNTHETIC_SEMANTIC_IDS = np.array([0, 1, 9, 40, 50, 252, 254], dtype=np.uint16)


def require_shared_data() -> Path:
    """``../shared/data``, or skip the calling test when it is not there."""
    if not SHARED_DATA.is_dir():
        pytest.skip(SHARED_DATA_MISSING)
    return SHARED_DATA


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The shared real-data folder (KITTI seq 00 scans, mmdet3d SemanticKITTI sample)."""
    return require_shared_data()


def lidar_pose(i: int) -> npt.NDArray[np.float64]:
    """Made-up LiDAR pose of scan ``i``: per scan 0.7 m forward, 0.05 m left, 0.01 rad yaw."""
    yaw = 0.01 * i
    c, s = np.cos(yaw), np.sin(yaw)
    pose = np.eye(4)
    pose[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    pose[:3, 3] = [0.7 * i, 0.05 * i, 0.0]
    return pose


@dataclass(frozen=True)
class SyntheticSequence:
    """What ``make_sequence`` wrote, to compare the readers against.

    Attributes:
        path: the sequence folder ``root/sequences/NN``.
        frame_ids: file numbers of the scans.
        points: per scan ``(N, 4) float32`` as written.
        semantic / instance: per scan ``(N,) uint16`` as written (empty lists without labels).
        poses_velo: ``(F, 4, 4)`` LiDAR poses of every line written to poses.txt.
    """

    path: Path
    frame_ids: tuple[int, ...]
    points: list[npt.NDArray[np.float32]]
    semantic: list[npt.NDArray[np.uint16]]
    instance: list[npt.NDArray[np.uint16]]
    poses_velo: npt.NDArray[np.float64]


MakeSequence = Callable[..., SyntheticSequence]


def write_sequence(
    root: Path,
    name: str = "00",
    num_scans: int = 5,
    num_points: int = 100,
    labels: bool = True,
    frame_ids: Sequence[int] | None = None,
    seed: int = 0,
) -> SyntheticSequence:
    """Write a small SemanticKITTI sequence ``root/sequences/<name>`` with the module's writers.

    ``frame_ids`` (default ``0..num_scans-1``) are the scan file numbers; poses.txt gets one line
    per number up to the largest, as in a cropped real sequence.
    """
    rng = np.random.default_rng(seed)
    ids = tuple(range(num_scans)) if frame_ids is None else tuple(frame_ids)
    seq = root / "sequences" / name
    poses_velo = np.stack([lidar_pose(i) for i in range(max(ids) + 1)])
    points, semantic, instance = [], [], []
    for fid in ids:
        pts = np.column_stack(
            [
                rng.uniform(1.0, 40.0, num_points),
                rng.uniform(-15.0, 15.0, num_points),
                rng.uniform(-2.0, 1.0, num_points),
                rng.uniform(0.0, 1.0, num_points),
            ]
        ).astype(np.float32)
        write_scan(seq / "velodyne" / f"{fid:06d}.bin", pts)
        points.append(pts)
        if labels:
            sem = rng.choice(SYNTHETIC_SEMANTIC_IDS, num_points).astype(np.uint16)
            inst = rng.integers(0, 5, num_points).astype(np.uint16)
            write_label(seq / "labels" / f"{fid:06d}.label", sem, inst)
            semantic.append(sem)
            instance.append(inst)
    write_poses(seq / "poses.txt", velo_to_cam_poses(poses_velo, KITTI_TR_SEQ00))
    write_calib(seq / "calib.txt", {"P0": np.eye(4)[:3], "Tr": KITTI_TR_SEQ00})
    return SyntheticSequence(seq, ids, points, semantic, instance, poses_velo)


@pytest.fixture
def make_sequence(tmp_path: Path) -> MakeSequence:
    """Factory ``make_sequence(name="00", num_scans=5, ...)`` writing under ``tmp_path``."""

    def make(**kwargs: object) -> SyntheticSequence:
        kwargs.setdefault("root", tmp_path)
        return write_sequence(**kwargs)  # type: ignore[arg-type]

    return make


@pytest.fixture
def synthetic_sequence(make_sequence: MakeSequence) -> SyntheticSequence:
    """5 labelled scans x 100 points, sequence "00", under ``tmp_path``."""
    return make_sequence()


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny synthetic dataset (2 sequences x 6 sparse scans, no quiet stretch), made once."""
    from bevmtl.data.synth import SynthConfig, generate_dataset

    root = tmp_path_factory.mktemp("synth")
    cfg = SynthConfig(num_sequences=2, num_frames=6, num_azimuth=600, quiet_stretches=0, seed=3)
    generate_dataset(root, cfg)
    return root


@pytest.fixture(scope="module")
def one_torch_thread() -> Iterator[None]:
    """One intra-op thread for a module of tiny-tensor tests: a second thread only waits when
    the machine is busy (``pytestmark = pytest.mark.usefixtures("one_torch_thread")``)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
