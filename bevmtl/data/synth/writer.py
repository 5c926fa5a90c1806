"""Writing sequences in the SemanticKITTI layout: ``generate_sequence``, ``generate_dataset``."""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from bevmtl.data.boxes import write_boxes
from bevmtl.data.semantickitti import (
    KITTI_TR_SEQ00,
    velo_to_cam_poses,
    write_calib,
    write_label,
    write_poses,
    write_scan,
)
from bevmtl.data.synth.config import F64, SynthConfig, SynthSequenceInfo
from bevmtl.data.synth.render import _build_scene, _Scan, _Scene
from bevmtl.fileio import atomic_dir, atomic_write_text

log = logging.getLogger(__name__)

#: Rectified projection matrices P0..P3 (3x4) of KITTI odometry sequence 00 (``calib.txt``).
KITTI_P_SEQ00: dict[str, F64] = {
    "P0": np.array(
        [[718.856, 0.0, 607.1928, 0.0], [0.0, 718.856, 185.2157, 0.0], [0.0, 0.0, 1.0, 0.0]]
    ),
    "P1": np.array(
        [[718.856, 0.0, 607.1928, -386.1448], [0.0, 718.856, 185.2157, 0.0], [0.0, 0.0, 1.0, 0.0]]
    ),
    "P2": np.array(
        [
            [718.856, 0.0, 607.1928, 45.38225],
            [0.0, 718.856, 185.2157, -0.1130887],
            [0.0, 0.0, 1.0, 0.003779761],
        ]
    ),
    "P3": np.array(
        [
            [718.856, 0.0, 607.1928, -337.2877],
            [0.0, 718.856, 185.2157, 2.369057],
            [0.0, 0.0, 1.0, 0.004915215],
        ]
    ),
}


def _sequence_frames(scene: _Scene) -> Iterator[tuple[int, _Scan]]:
    for i in range(scene.cfg.num_frames):
        yield i, scene.render(i, np.random.default_rng([scene.seed, 1, i]))


def generate_sequence(
    out_dir: str | os.PathLike[str], cfg: SynthConfig, seed: int, overwrite: bool = False
) -> SynthSequenceInfo:
    """Generate and write one sequence folder (SemanticKITTI layout plus ``boxes/``).

    The folder is built under a temporary name and renamed when complete (``atomic_dir``).

    Args:
        out_dir: the sequence folder, e.g. ``root/sequences/00``.
        cfg: the config (``num_sequences`` and ``seed`` are not used here).
        seed: non-negative seed; the same seed and config give byte-identical files.
        overwrite: replace an existing folder (otherwise ``FileExistsError``).

    Returns:
        A ``SynthSequenceInfo`` with the LiDAR poses ``(F, 4, 4)`` relative to scan 0 and counts.
    """
    cfg.validate()
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    start = time.perf_counter()
    scene = _build_scene(cfg, int(seed))
    world0_inv = np.linalg.inv(scene.ego.matrix(0))
    true_poses = np.stack([world0_inv @ scene.ego.matrix(i) for i in range(cfg.num_frames)])
    poses = _noisy_poses(true_poses, cfg, np.random.default_rng([int(seed), 2]))
    num_points = np.zeros(cfg.num_frames, dtype=np.int64)
    num_moving = np.zeros(cfg.num_frames, dtype=np.int64)
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        for sub in ("velodyne", "labels", "boxes"):
            (tmp / sub).mkdir()
        for i, scan in _sequence_frames(scene):
            name = f"{i:06d}"
            write_scan(tmp / "velodyne" / f"{name}.bin", scan.points)
            write_label(tmp / "labels" / f"{name}.label", scan.semantic, scan.instance)
            write_boxes(tmp / "boxes" / f"{name}.txt", scan.boxes)
            num_points[i] = len(scan.points)
            num_moving[i] = int(np.count_nonzero(scan.semantic >= 251))
        write_poses(tmp / "poses.txt", velo_to_cam_poses(poses, KITTI_TR_SEQ00))
        write_calib(tmp / "calib.txt", {**KITTI_P_SEQ00, "Tr": KITTI_TR_SEQ00[:3]})
    return SynthSequenceInfo(
        path=Path(out_dir),
        seed=int(seed),
        poses=poses,
        true_poses=true_poses,
        num_points=num_points,
        num_moving_points=num_moving,
        quiet_windows=list(scene.quiet),
        num_objects=len(scene.agents),
        seconds=time.perf_counter() - start,
    )


def _small_rotation(w: F64) -> F64:
    """Rotation matrices ``(F, 3, 3)`` of rotation vectors ``w (F, 3)`` (radians; Rodrigues)."""
    angle = np.linalg.norm(w, axis=1)
    axis = w / np.maximum(angle, 1e-300)[:, None]
    k = np.zeros((len(w), 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    k -= k.transpose(0, 2, 1)
    s, c = np.sin(angle)[:, None, None], np.cos(angle)[:, None, None]
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)


def _noisy_poses(poses: F64, cfg: SynthConfig, rng: np.random.Generator) -> F64:
    """The poses ``(F, 4, 4)`` (LiDAR -> frame of scan 0, metres) as a SLAM system would write
    them: each composed with a small error transform ``E_i`` (``T_i . E_i``, in the LiDAR frame of
    scan i) of gaussian translation ``pose_noise_xyz`` per axis and rotation
    ``pose_noise_rot_deg`` about each axis; scan 0 keeps the identity."""
    if cfg.pose_noise_xyz == 0 and cfg.pose_noise_rot_deg == 0:
        return poses.copy()
    n = len(poses)
    err = np.tile(np.eye(4), (n, 1, 1))
    err[:, :3, 3] = cfg.pose_noise_xyz * rng.standard_normal((n, 3))
    err[:, :3, :3] = _small_rotation(
        np.radians(cfg.pose_noise_rot_deg) * rng.standard_normal((n, 3))
    )
    err[0] = np.eye(4)
    return poses @ err


def sequence_seed(base_seed: int, index: int) -> int:
    """Seed of sequence ``index`` of a dataset generated with ``base_seed`` (a 32-bit int)."""
    return int(np.random.SeedSequence([base_seed, index]).generate_state(1)[0])


#: The file beside ``sequences/`` that records the ``SynthConfig`` a dataset was generated with.
CONFIG_FILE = "synth_config.json"


def _config_text(cfg: SynthConfig) -> str:
    return json.dumps(cfg.to_dict(), indent=2, sort_keys=True) + "\n"


def recorded_config_differences(
    root: str | os.PathLike[str], cfg: SynthConfig
) -> list[tuple[str, Any, Any]] | None:
    """The fields in which ``root``'s recorded config (``CONFIG_FILE``) differs from ``cfg``:
    ``(field, recorded, wanted)`` sorted by field (``None`` for a field one side lacks); ``None``
    where nothing is recorded (not generated data). Raises ``OSError`` or ``ValueError`` for an
    unreadable record."""
    path = Path(root) / CONFIG_FILE
    if not path.is_file():
        return None
    found = json.loads(path.read_text(encoding="utf-8"))
    if not isinstance(found, dict):
        raise ValueError(f"{path}: not a JSON object")
    wanted = json.loads(_config_text(cfg))  # as the file has them (tuples as lists)
    keys = sorted({*found, *wanted})
    return [(k, found.get(k), wanted.get(k)) for k in keys if found.get(k) != wanted.get(k)]


def generate_dataset(
    root: str | os.PathLike[str],
    cfg: SynthConfig,
    overwrite: bool = False,
    progress: Callable[[SynthSequenceInfo], None] | None = None,
) -> list[SynthSequenceInfo]:
    """Write ``cfg.num_sequences`` sequences ``root/sequences/00, 01, ...`` and
    ``root/CONFIG_FILE`` (the config used).

    Each sequence is written atomically (see ``generate_sequence``); ``progress`` is called after
    each one.
    """
    cfg.validate()
    root = Path(root)
    infos = []
    for k in range(cfg.num_sequences):
        info = generate_sequence(
            root / "sequences" / f"{k:02d}", cfg, sequence_seed(cfg.seed, k), overwrite
        )
        infos.append(info)
        if progress is not None:
            progress(info)
    atomic_write_text(root / CONFIG_FILE, _config_text(cfg))
    written = {info.path.name for info in infos}
    stale = sorted(p.name for p in (root / "sequences").iterdir() if p.name not in written)
    if stale:  # left alone: they may be someone's data, but they do not match this config
        log.warning("%s: sequences %s were not written by this run", root / "sequences", stale)
    return infos
