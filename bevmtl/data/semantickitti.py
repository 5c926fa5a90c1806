"""SemanticKITTI / KITTI-odometry files as they are published: readers, writers, index, windows.

On disk (one folder per sequence, ``root/sequences/NN/``):

* ``velodyne/NNNNNN.bin``: float32 ``(N, 4)`` x, y, z (LiDAR frame, metres) and remission.
* ``labels/NNNNNN.label``: one uint32 per point; semantic id = low 16 bits, instance = high 16 bits.
* ``poses.txt``: one line per scan, 12 floats, the row-major 3x4 pose of camera 0 of scan i in
  the camera-0 frame of scan 0 (KITTI convention; camera frame x right, y down, z forward).
* ``calib.txt``: lines ``NAME: 12 floats``; ``Tr`` maps LiDAR to camera-0 coordinates.

LiDAR-frame poses are ``T_velo_i = Tr^-1 . P_i . Tr`` (semantic-kitti-api ``parse_poses``).
Every reader raises ``DataError`` (a ``ValueError``) naming the file and what is wrong. Poses and
``Tr`` must be rigid (a rotation plus a translation): ``check_rigid`` with ``RIGID_TOLERANCE``.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import numpy.typing as npt

from bevmtl.data.boxes import Boxes, read_boxes
from bevmtl.data.labels import MotionLabelMap
from bevmtl.errors import BEVMTLError
from bevmtl.fileio import atomic_path, atomic_write_text

__all__ = [
    "KITTI_TR_SEQ00",
    "RIGID_TOLERANCE",
    "SPLITS",
    "DataError",
    "Frame",
    "SemanticKITTIIndex",
    "SemanticKITTISequence",
    "Window",
    "cam_to_velo_poses",
    "check_rigid",
    "read_calib",
    "read_calib_tr",
    "read_label",
    "read_poses",
    "read_scan",
    "read_text_file",
    "velo_to_cam_poses",
    "write_calib",
    "write_label",
    "write_poses",
    "write_predictions",
    "write_scan",
]

log = logging.getLogger(__name__)

#: Official MOS splits (semantic-kitti-mos.yaml): train 00-07, 09, 10; valid 08; test 11-21.
SPLITS: dict[str, tuple[str, ...]] = {
    "train": ("00", "01", "02", "03", "04", "05", "06", "07", "09", "10"),
    "val": ("08",),
    "test": tuple(f"{i:02d}" for i in range(11, 22)),
}

#: The real KITTI odometry ``Tr`` (LiDAR -> camera 0) of sequences 00-02, as a 4x4 matrix.
KITTI_TR_SEQ00 = np.array(
    [
        [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
        [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
        [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
        [0.0, 0.0, 0.0, 1.0],
    ]
)


#: Tolerance of the rigidity check of poses and ``Tr`` (``check_rigid``): both
#: ``max |R^T R - I|`` and ``|det R - 1|`` of the 3x3 rotation part must stay within it. The
#: shared real files measure at most 1.5e-6 and 1.6e-6 (SemanticKITTI seq 08 ``poses.txt``, 4071
#: lines; KITTI seq 00 ground truth and SuMa poses stay below 1.1e-6, both ``Tr`` below 1e-7):
#: KITTI writes 6-9 significant digits. 1e-3 leaves a margin of over 500x for files written
#: with fewer digits and still rejects a scale, shear or mirror of 0.1 % or more.
RIGID_TOLERANCE = 1e-3


class DataError(BEVMTLError):
    """A data file that does not have the published format; the message names the file."""


def _rigid_failure(matrices: npt.ArrayLike, tol: float) -> tuple[int, float, float] | None:
    """``(index, max |R^T R - I|, det R)`` of the first matrix that is not rigid, or None."""
    m = np.asarray(matrices, dtype=np.float64)
    rot = m[..., :3, :3].reshape(-1, 3, 3)
    with np.errstate(all="ignore"):  # huge finite entries overflow to inf: a failure below
        orth = np.abs(np.einsum("nji,njk->nik", rot, rot) - np.eye(3)).max(axis=(1, 2))
        det = np.linalg.det(rot)
        # written as "not <=" so that NaN (inf - inf) fails too
        bad = ~(orth <= tol) | ~(np.abs(det - 1.0) <= tol)
    if not bad.any():
        return None
    k = int(np.flatnonzero(bad)[0])
    return k, float(orth[k]), float(det[k])


def _rigid_message(what: str, orth: float, det: float, tol: float) -> str:
    return (
        f"{what} is not a rigid transform: its 3x3 part is not a rotation (max |R^T R - I| = "
        f"{orth:.3g}, det = {det:.6g}, tolerance {tol:g}; scaled, sheared or mirrored)"
    )


def check_rigid(
    where: str, matrices: npt.ArrayLike, what: str = "pose", tol: float = RIGID_TOLERANCE
) -> None:
    """Raise ``DataError`` unless every ``(3, >=3)`` or ``(F, 3, >=3)`` matrix is rigid.

    Rigid: the 3x3 rotation part ``R`` has ``R^T R = I`` and ``det R = +1``, both within ``tol``
    (``RIGID_TOLERANCE``), so a scaled, sheared (even one with det 1) or mirrored matrix fails.
    ``where`` names the file (and line) in the message; ``what`` the matrix (``"'Tr'"``).
    """
    failure = _rigid_failure(matrices, tol)
    if failure is not None:
        k, orth, det = failure
        label = f"{what} {k + 1}" if np.ndim(matrices) == 3 else what
        raise DataError(f"{where}: " + _rigid_message(label, orth, det, tol))


# ----------------------------------------------------------------------------- readers


def _check_file(path: Path, what: str) -> None:
    if not path.is_file():
        raise DataError(f"{path}: {what} file not found")


def read_text_file(path: str | os.PathLike[str], what: str) -> str:
    """The UTF-8 text of a ``what`` file (poses, calibration, labels, ...); ``DataError`` naming
    the file when it is missing or not text."""
    p = Path(path)
    _check_file(p, what)
    try:
        return p.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise DataError(f"{p}: not a text file ({err})") from err
    except OSError as err:
        raise DataError(f"{p}: cannot read {what} file ({err})") from err


def read_scan(path: str | os.PathLike[str]) -> npt.NDArray[np.float32]:
    """Read a velodyne ``.bin`` as it is stored: ``(N, 4) float32`` x, y, z [m], remission.

    Non-finite rows are kept; ``SemanticKITTISequence`` drops (and counts) them so that labels
    stay aligned. Raises ``DataError`` for a size that is not a multiple of 16 bytes or 0 points.
    """
    p = Path(path)
    _check_file(p, "scan")
    size = p.stat().st_size
    if size % 16:
        raise DataError(
            f"{p}: size {size} bytes is not a multiple of 16 (4 float32 per point: x, y, z, "
            f"remission); the file is truncated or not a velodyne scan"
        )
    if size == 0:
        raise DataError(f"{p}: empty scan (0 points)")
    try:
        return np.fromfile(p, dtype=np.float32).reshape(-1, 4)
    except OSError as err:
        raise DataError(f"{p}: cannot read scan file ({err})") from err


def read_label(
    path: str | os.PathLike[str], num_points: int | None = None
) -> tuple[npt.NDArray[np.uint16], npt.NDArray[np.uint16]]:
    """Read a ``.label`` file: ``(semantic (N,) uint16, instance (N,) uint16)``.

    Args:
        num_points: if given, the number of points of the matching scan; a different count is an
            error.
    """
    p = Path(path)
    _check_file(p, "label")
    size = p.stat().st_size
    if size % 4:
        raise DataError(f"{p}: size {size} bytes is not a multiple of 4 (one uint32 per point)")
    if num_points is not None and size // 4 != num_points:
        raise DataError(
            f"{p}: holds {size // 4} labels but its scan has {num_points} points "
            f"(label and scan files do not match)"
        )
    try:
        raw = np.fromfile(p, dtype=np.uint32)
    except OSError as err:
        raise DataError(f"{p}: cannot read label file ({err})") from err
    return (raw & 0xFFFF).astype(np.uint16), (raw >> 16).astype(np.uint16)


def _read_matrix_lines(path: Path, what: str) -> list[tuple[int, str, list[float]]]:
    """``(line number, key or '', 12 floats)`` for each non-empty line of a poses/calib file."""
    out: list[tuple[int, str, list[float]]] = []
    text = read_text_file(path, what)
    for no, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line:
            continue
        key, _, rest = line.partition(":") if ":" in line else ("", "", line)
        try:
            values = [float(v) for v in rest.split()]
        except ValueError as err:
            raise DataError(f"{path}:{no}: non-numeric value ({err})") from err
        out.append((no, key.strip(), values))
    return out


def read_poses(path: str | os.PathLike[str]) -> npt.NDArray[np.float64]:
    """Read a KITTI ``poses.txt``: ``(F, 4, 4) float64`` camera-0 poses (metres), as stored.

    Raises ``DataError`` naming the line for a line that does not hold exactly 12 finite
    numbers or whose rotation part is not a rotation (``check_rigid``), or for no lines.
    """
    p = Path(path)
    rows = _read_matrix_lines(p, "poses")
    if not rows:
        raise DataError(f"{p}: no poses in file")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    for i, (no, key, values) in enumerate(rows):
        if key or len(values) != 12:
            raise DataError(
                f"{p}:{no}: expected 12 numbers (a row-major 3x4 pose), got {len(values)}"
                + (f" after a '{key}:' key" if key else "")
            )
        poses[i, :3, :] = np.asarray(values).reshape(3, 4)
    if not np.isfinite(poses).all():
        bad = int(np.argwhere(~np.isfinite(poses).all(axis=(1, 2)))[0, 0])
        raise DataError(f"{p}:{rows[bad][0]}: pose holds NaN or inf")
    failure = _rigid_failure(poses, RIGID_TOLERANCE)
    if failure is not None:
        k, orth, det = failure
        raise DataError(f"{p}:{rows[k][0]}: " + _rigid_message("pose", orth, det, RIGID_TOLERANCE))
    return poses


def _read_calib_lines(p: Path) -> dict[str, tuple[int, npt.NDArray[np.float64]]]:
    """``{name: (1-based line, (3, 4) float64)}`` of a ``calib.txt`` (the last line of a name)."""
    out: dict[str, tuple[int, npt.NDArray[np.float64]]] = {}
    for no, key, values in _read_matrix_lines(p, "calibration"):
        if not key:
            raise DataError(f"{p}:{no}: expected 'NAME: 12 numbers'")
        if len(values) != 12:
            raise DataError(f"{p}:{no}: '{key}' has {len(values)} numbers, expected 12")
        if not np.isfinite(values).all():
            raise DataError(f"{p}:{no}: '{key}' holds NaN or inf")
        out[key] = (no, np.asarray(values, dtype=np.float64).reshape(3, 4))
    return out


def read_calib(path: str | os.PathLike[str]) -> dict[str, npt.NDArray[np.float64]]:
    """Read a KITTI ``calib.txt``: ``{name: (3, 4) float64}`` for every ``NAME: 12 floats`` line."""
    return {k: m for k, (_, m) in _read_calib_lines(Path(path)).items()}


def read_calib_tr(path: str | os.PathLike[str]) -> npt.NDArray[np.float64]:
    """``Tr`` of a ``calib.txt`` as a ``(4, 4) float64`` LiDAR -> camera-0 transform (metres).

    Raises ``DataError`` naming the line where ``Tr`` is not rigid (``check_rigid``).
    """
    p = Path(path)
    calib = _read_calib_lines(p)
    if "Tr" not in calib:
        raise DataError(f"{p}: no 'Tr' (LiDAR to camera) line; found {sorted(calib)}")
    no, m = calib["Tr"]
    check_rigid(f"{p}:{no}", m, "'Tr'")
    tr = np.eye(4)
    tr[:3, :] = m
    return tr


def cam_to_velo_poses(
    poses_cam: npt.NDArray[np.float64], tr: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    """LiDAR-frame poses ``Tr^-1 . P . Tr`` from camera poses ``(F, 4, 4)`` and ``Tr (4, 4)``."""
    return np.linalg.inv(tr) @ poses_cam @ tr


def velo_to_cam_poses(
    poses_velo: npt.NDArray[np.float64], tr: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    """Camera-frame poses ``Tr . T . Tr^-1`` (inverse of ``cam_to_velo_poses``), ``(F, 4, 4)``."""
    return tr @ poses_velo @ np.linalg.inv(tr)


# ----------------------------------------------------------------------------- writers


def write_scan(path: str | os.PathLike[str], points: npt.ArrayLike) -> None:
    """Write ``(N, 4)`` x, y, z [m], remission as a velodyne ``.bin`` (float32), atomically."""
    pts = np.ascontiguousarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 4:
        raise ValueError(f"{path}: points must have shape (N, 4), got {pts.shape}")
    with atomic_path(path) as tmp:
        pts.tofile(tmp)


def write_label(
    path: str | os.PathLike[str], semantic: npt.ArrayLike, instance: npt.ArrayLike | None = None
) -> None:
    """Write a ``.label`` file from ``semantic (N,)`` and ``instance (N,)`` ids, atomically."""
    sem = np.asarray(semantic).astype(np.uint32)
    inst = np.zeros_like(sem) if instance is None else np.asarray(instance).astype(np.uint32)
    if sem.ndim != 1 or sem.shape != inst.shape:
        raise ValueError(f"{path}: semantic {sem.shape} and instance {inst.shape} must be (N,)")
    if sem.size and (sem.max() > 0xFFFF or inst.max() > 0xFFFF):
        raise ValueError(f"{path}: semantic and instance ids must fit in 16 bits")
    with atomic_path(path) as tmp:
        ((inst << 16) | sem).astype(np.uint32).tofile(tmp)


def write_predictions(
    path: str | os.PathLike[str],
    moving: npt.ArrayLike,
    label_map: MotionLabelMap | None = None,
) -> None:
    """Write per-point moving flags ``(N,)`` as an official ``.label`` (9 static / 251 moving).

    The file scores with semantic-kitti-api's ``evaluate_mos.py`` (it reads ``label & 0xFFFF``).
    """
    flags = np.asarray(moving)
    if flags.dtype != np.bool_ and flags.size and not np.isin(flags, (0, 1)).all():
        raise ValueError(
            f"{path}: moving flags must be boolean or 0/1, got values {np.unique(flags)[:5]} "
            f"(convert motion classes with `classes == MOVING` first)"
        )
    lm = label_map or MotionLabelMap.default()
    raw = lm.to_raw(flags)
    with atomic_path(path) as tmp:
        raw.tofile(tmp)


def _format_matrix(m: npt.NDArray[np.float64]) -> str:
    return " ".join(f"{v:.12e}" for v in np.asarray(m, dtype=np.float64)[:3, :4].ravel())


def write_poses(path: str | os.PathLike[str], poses: npt.ArrayLike) -> None:
    """Write ``(F, 4, 4)`` (or ``(F, 3, 4)``) poses as KITTI ``poses.txt`` lines, atomically."""
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] not in {(4, 4), (3, 4)}:
        raise ValueError(f"{path}: poses must have shape (F, 4, 4) or (F, 3, 4), got {arr.shape}")
    atomic_write_text(path, "".join(_format_matrix(m) + "\n" for m in arr))


def write_calib(path: str | os.PathLike[str], matrices: Mapping[str, npt.ArrayLike]) -> None:
    """Write ``{name: (3, 4) or (4, 4)}`` as KITTI ``calib.txt`` lines ``NAME: 12 floats``."""
    lines = []
    for name, m in matrices.items():
        arr = np.asarray(m, dtype=np.float64)
        if arr.shape not in {(4, 4), (3, 4)}:
            raise ValueError(f"{path}: calibration '{name}' must be 3x4 or 4x4, got {arr.shape}")
        lines.append(f"{name}: {_format_matrix(arr)}\n")
    atomic_write_text(path, "".join(lines))


# ----------------------------------------------------------------------------- sequences


@dataclass(frozen=True)
class Frame:
    """One scan with its labels, non-finite points removed.

    Attributes:
        points: ``(N, 4) float32`` x, y, z [m] in this scan's LiDAR frame, remission.
        semantic / instance: ``(N,) uint16`` raw ids, or ``None`` for an unlabelled sequence.
        dropped: number of non-finite points removed from the file.
        kept: ``(N_raw,) bool``, which points of the file ``points`` holds (``points`` is
            ``raw[kept]``), or None when they are the file's points one to one. Set only by
            ``Frame.from_raw``; it is not a constructor field, so a Frame made with
            ``dataclasses.replace`` (every augmentation, compensation) has None: a mask never
            describes points it does not belong to.
    """

    points: npt.NDArray[np.float32]
    semantic: npt.NDArray[np.uint16] | None
    instance: npt.NDArray[np.uint16] | None
    dropped: int = 0
    kept: npt.NDArray[np.bool_] | None = field(default=None, init=False, repr=False, compare=False)

    @classmethod
    def from_raw(
        cls,
        raw: npt.NDArray[np.float32],
        semantic: npt.NDArray[np.uint16] | None = None,
        instance: npt.NDArray[np.uint16] | None = None,
    ) -> Frame:
        """The frame of a scan as read, ``(N_raw, 4)`` x, y, z [m], remission, with its labels
        ``(N_raw,)``: rows with a NaN or inf in any column dropped, counted and kept in ``kept``
        (None when every row is finite)."""
        finite = np.isfinite(raw).all(axis=1)
        dropped = int(len(raw) - np.count_nonzero(finite))
        if not dropped:
            return cls(raw, semantic, instance)
        frame = cls(
            raw[finite],
            None if semantic is None else semantic[finite],
            None if instance is None else instance[finite],
            dropped,
        )
        object.__setattr__(frame, "kept", finite)
        return frame


_SCAN_NAME = re.compile(r"^(\d+)\.bin$")
_T = TypeVar("_T")


def _file_key(path: Path) -> tuple[int, int]:
    """``(size [bytes], mtime [ns])`` of a file, ``(-1, -1)`` where it cannot be stat'ed."""
    try:
        st = path.stat()
    except OSError:
        return (-1, -1)
    return (st.st_size, st.st_mtime_ns)


class SemanticKITTISequence:
    """One sequence folder (``.../sequences/NN``) of the SemanticKITTI layout.

    Args:
        path: the sequence folder.
        poses_file: name of the poses file inside it (e.g. ``poses_icp_derived.txt``).
        calib_file: name of the calibration file inside it.

    ``len(seq)`` is the number of scans; ``scan(i)``, ``labels(i)`` and ``frame(i)`` take the
    position ``i`` in ``0..len-1`` (``frame_ids[i]`` is the file number). Non-finite points are
    dropped from scans (and the matching labels) and counted in ``dropped``.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        poses_file: str = "poses.txt",
        calib_file: str = "calib.txt",
    ) -> None:
        self.path = Path(path)
        self.poses_file = poses_file
        self.calib_file = calib_file
        vel = self.path / "velodyne"
        if not vel.is_dir():
            raise DataError(f"{self.path}: no 'velodyne' folder; not a SemanticKITTI sequence")
        names = sorted(
            (int(m.group(1)), f.name) for f in vel.iterdir() if (m := _SCAN_NAME.match(f.name))
        )
        if not names:
            raise DataError(f"{vel}: no NNNNNN.bin scans")
        self.frame_ids: list[int] = [n for n, _ in names]
        self._names = [Path(name).stem for _, name in names]
        self.dropped: dict[int, int] = {}
        self._loaded: dict[str, tuple[tuple[tuple[int, int], ...], Any]] = {}

    @property
    def name(self) -> str:
        return self.path.name

    def __len__(self) -> int:
        return len(self.frame_ids)

    def __repr__(self) -> str:
        return f"SemanticKITTISequence({str(self.path)!r}, scans={len(self)})"

    def _check(self, i: int) -> int:
        if not -len(self) <= i < len(self):
            raise IndexError(f"{self.path}: scan position {i} out of range 0..{len(self) - 1}")
        return i % len(self)

    def scan_path(self, i: int) -> Path:
        return self.path / "velodyne" / f"{self._names[self._check(i)]}.bin"

    def label_path(self, i: int) -> Path:
        return self.path / "labels" / f"{self._names[self._check(i)]}.label"

    def boxes_path(self, i: int) -> Path:
        return self.path / "boxes" / f"{self._names[self._check(i)]}.txt"

    @property
    def has_labels(self) -> bool:
        return (self.path / "labels").is_dir()

    @property
    def has_boxes(self) -> bool:
        """Whether the sequence has per-scan object lists (``boxes/``, the synthetic default)."""
        return (self.path / "boxes").is_dir()

    def boxes(self, i: int) -> Boxes | None:
        """The objects of scan ``i`` in its LiDAR frame, or None where it has no boxes file."""
        path = self.boxes_path(i)
        return read_boxes(path) if path.is_file() else None

    def frame(self, i: int, labels: bool = True) -> Frame:
        """Scan ``i`` and (if present and asked for) its labels, non-finite points dropped."""
        i = self._check(i)
        raw = read_scan(self.scan_path(i))
        sem = inst = None
        if labels and self.has_labels:
            sem, inst = read_label(self.label_path(i), num_points=len(raw))
        frame = Frame.from_raw(raw, sem, inst)
        if frame.dropped:
            if i not in self.dropped:
                log.warning("%s: dropped %d non-finite points", self.scan_path(i), frame.dropped)
            self.dropped[i] = frame.dropped
            if len(frame.points) == 0:
                raise DataError(f"{self.scan_path(i)}: no finite points")
        return frame

    def scan(self, i: int) -> npt.NDArray[np.float32]:
        """``(N, 4) float32`` x, y, z [m] (this scan's LiDAR frame) and remission of scan ``i``."""
        return self.frame(i, labels=False).points

    def labels(self, i: int) -> tuple[npt.NDArray[np.uint16], npt.NDArray[np.uint16]]:
        """``(semantic, instance)`` uint16 ``(N,)`` of scan ``i``, aligned with ``scan(i)``."""
        if not self.has_labels:
            raise DataError(f"{self.path}: no 'labels' folder")
        f = self.frame(i)
        assert f.semantic is not None and f.instance is not None
        return f.semantic, f.instance

    def _from_files(self, name: str, paths: Sequence[Path], load: Callable[[], _T]) -> _T:
        """``load()``, kept while the ``(size, mtime)`` of ``paths`` stay the same: a poses or
        calibration file rewritten during a run is read again, never served stale."""
        key = tuple(_file_key(p) for p in paths)
        hit = self._loaded.get(name)
        if hit is None or hit[0] != key:
            hit = (key, load())
            self._loaded[name] = hit
        return hit[1]

    @property
    def calib_tr(self) -> npt.NDArray[np.float64]:
        """``(4, 4)`` LiDAR -> camera-0 transform from the sequence's calibration file."""
        path = self.path / self.calib_file
        return self._from_files("calib_tr", [path], lambda: read_calib_tr(path))

    @property
    def poses_cam(self) -> npt.NDArray[np.float64]:
        """``(F, 4, 4) float64`` camera-0 poses as stored, one per scan (extra lines are cut)."""
        path = self.path / self.poses_file
        return self._from_files("poses_cam", [path], lambda: self._read_poses_cam(path))

    def _read_poses_cam(self, path: Path) -> npt.NDArray[np.float64]:
        poses = read_poses(path)
        if len(poses) < len(self):
            raise DataError(f"{path}: {len(poses)} poses for {len(self)} scans (too few lines)")
        # Poses are indexed by file number; scans may start later than 000000 in a crop.
        if self.frame_ids[-1] >= len(poses):
            raise DataError(
                f"{path}: {len(poses)} poses but scan {self.frame_ids[-1]:06d} needs line "
                f"{self.frame_ids[-1] + 1}"
            )
        return poses[self.frame_ids]

    @property
    def poses(self) -> npt.NDArray[np.float64]:
        """``(F, 4, 4) float64`` LiDAR poses ``T_velo = Tr^-1 . P . Tr`` (metres); read once and
        kept while the poses and calibration files are unchanged (size, mtime)."""
        files = [self.path / self.poses_file, self.path / self.calib_file]
        return self._from_files(
            "poses", files, lambda: cam_to_velo_poses(self.poses_cam, self.calib_tr)
        )


@dataclass(frozen=True)
class Window:
    """T scans ending at scan ``t``, ordered ``[t, t-1, ..., t-T+1]`` (current first).

    Points are still in each scan's own LiDAR frame; ``bevmtl.data.motion.compensate_window``
    maps them into frame t.

    Attributes:
        sequence: sequence name (``"08"``); ``frame_ids``: ``(T,)`` file numbers.
        frames: ``T`` ``Frame`` objects.
        poses: ``(T, 4, 4) float64`` LiDAR poses of those scans.
        padded: ``(T,) bool``; True where a missing past scan (sequence start) was replaced by a
            repeat of the earliest available scan.
        boxes: the objects of scan t in the frame its points are in, where the sequence has
            boxes files (``boxes/``); else None.
        origins: ``(T, 3) float64`` position [m] of each scan's sensor in the frame its points
            are in; None means the frame's own origin (set by ``compensate_window``).
    """

    sequence: str
    frame_ids: tuple[int, ...]
    frames: tuple[Frame, ...]
    poses: npt.NDArray[np.float64]
    padded: tuple[bool, ...]
    boxes: Boxes | None = None
    origins: npt.NDArray[np.float64] | None = None

    def sensor_origins(self) -> npt.NDArray[np.float64]:
        """``(T, 3) float64`` sensor position [m] of each scan in the frame its points are in."""
        if self.origins is not None:
            return self.origins
        return np.zeros((self.num_frames, 3))

    @property
    def num_frames(self) -> int:
        return len(self.frames)


def window_positions(t: int, num_frames: int) -> tuple[list[int], list[bool]]:
    """Scan positions ``[t, t-1, ...]`` of a T-window and which were padded (clamped at 0)."""
    pos = [t - k for k in range(num_frames)]
    return [max(p, 0) for p in pos], [p < 0 for p in pos]


def load_window(seq: SemanticKITTISequence, t: int, num_frames: int, labels: bool = True) -> Window:
    """The window of ``num_frames`` scans ending at position ``t`` of ``seq``.

    Windows are built by position: where the file numbering has gaps (a cropped sequence), the
    previous scan is the previous file present. Poses are looked up by file number, so the
    compensation stays right; only the time step between the frames grows.
    """
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    if len(seq) < num_frames:
        raise DataError(
            f"{seq.path}: sequence has {len(seq)} scans, shorter than the window of "
            f"{num_frames} frames"
        )
    t = seq._check(t)
    positions, padded = window_positions(t, num_frames)
    cache: dict[int, Frame] = {}
    frames = []
    for p in positions:
        if p not in cache:
            cache[p] = seq.frame(p, labels=labels)
        frames.append(cache[p])
    return Window(
        sequence=seq.name,
        frame_ids=tuple(seq.frame_ids[p] for p in positions),
        frames=tuple(frames),
        poses=seq.poses[positions],
        padded=tuple(padded),
        boxes=seq.boxes(t) if labels else None,
    )


def _sequence_names(split: str, names: Iterable[str | int] | str) -> tuple[str, ...]:
    """Sequence folder names of a split; numeric ones zero-padded to two digits."""
    if isinstance(names, (str, int)):
        names = [names]  # a single sequence, not a string to iterate character by character
    out = []
    for n in names:
        text = str(n).strip()
        out.append(f"{int(text):02d}" if text.isdigit() else text)
    if not out:
        raise ValueError(f"split {split!r} lists no sequences")
    return tuple(out)


class SemanticKITTIIndex:
    """Every window of a split of a SemanticKITTI root (``root/sequences/NN``).

    Args:
        root: the dataset root (the folder holding ``sequences/``).
        split: ``"train"``, ``"val"`` or ``"test"``, looked up in ``splits``.
        num_frames: window length T (current + T-1 past scans).
        splits: split -> sequence names; defaults to the official ``SPLITS``. Sequences of the
            split that are missing under ``root`` are skipped with a warning; none is an error.
            Numeric names are zero-padded (``8`` -> ``"08"``).
        require_labels: whether every sequence must have labels; default: all splits but
            ``"test"``.
        poses_file / calib_file: passed to each ``SemanticKITTISequence``.

    ``index[k]`` is the k-th window (``Window``); ``index.items[k]`` its ``(sequence, position)``.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        split: str = "train",
        num_frames: int = 3,
        splits: Mapping[str, Iterable[str]] | None = None,
        poses_file: str = "poses.txt",
        calib_file: str = "calib.txt",
        require_labels: bool | None = None,
    ) -> None:
        self.root = Path(root)
        table = {k: _sequence_names(k, v) for k, v in (splits or SPLITS).items()}
        if split not in table:
            raise ValueError(f"unknown split {split!r}; known: {sorted(table)}")
        if num_frames < 1:
            raise ValueError(f"num_frames must be >= 1, got {num_frames}")
        self.split = split
        self.num_frames = num_frames
        seq_dir = self.root / "sequences"
        if not seq_dir.is_dir():
            raise DataError(f"{self.root}: no 'sequences' folder; not a SemanticKITTI root")
        self.sequences: dict[str, SemanticKITTISequence] = {}
        missing = []
        for name in table[split]:
            path = seq_dir / name
            if not path.is_dir():
                missing.append(name)
                continue
            seq = SemanticKITTISequence(path, poses_file=poses_file, calib_file=calib_file)
            if (
                split != "test" if require_labels is None else require_labels
            ) and not seq.has_labels:
                raise DataError(f"{path}: split '{split}' needs labels but there is no 'labels'")
            if len(seq) < num_frames:
                raise DataError(
                    f"{path}: sequence has {len(seq)} scans, shorter than the window of "
                    f"{num_frames} frames"
                )
            self.sequences[name] = seq
        if missing:
            log.warning("%s: split '%s' sequences not found: %s", seq_dir, split, missing)
        if not self.sequences:
            raise DataError(f"{seq_dir}: none of the '{split}' sequences {table[split]} exist")
        self.items: list[tuple[str, int]] = [
            (name, t) for name, seq in self.sequences.items() for t in range(len(seq))
        ]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, k: int) -> Window:
        name, t = self.items[k]
        return load_window(self.sequences[name], t, self.num_frames)

    def sequence_names(self) -> Sequence[str]:
        return list(self.sequences)
