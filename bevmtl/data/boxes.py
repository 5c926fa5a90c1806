"""Per-scan object lists ("boxes files", ``boxes/NNNNNN.txt`` beside ``velodyne/``).

The synthetic generator writes one per scan with its ground truth; augmentations carry them along
with the points (``bevmtl.data.augment``). A box is ``x, y, z, l, w, h, yaw``: centre in the
LiDAR frame of its scan (x forward, y left, z up; metres), sizes in metres (``l`` along the
heading), ``yaw`` in radians about z from the x axis.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from bevmtl.errors import BEVMTLError
from bevmtl.fileio import atomic_write_text

__all__ = ["BOX_CLASSES", "Boxes", "read_boxes", "write_boxes"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
Bool = npt.NDArray[np.bool_]

#: Class names written in the boxes files.
BOX_CLASSES: tuple[str, ...] = ("car", "pedestrian", "cyclist")
_BOXES_HEADER = (
    "# class_name x y z l w h yaw instance_id moving num_points "
    "(LiDAR frame of this scan; metres, radians; z = box centre; yaw about z from the x axis)"
)


@dataclass
class Boxes:
    """The objects of one scan (a boxes file), in that scan's LiDAR frame.

    Attributes:
        names: ``(M,)`` class names (``BOX_CLASSES``).
        boxes: ``(M, 7) float64`` x, y, z (box centre), l, w, h (metres), yaw (radians about z
            from the x axis; l is along the heading).
        instance: ``(M,) int64`` instance ids (the high 16 bits of the label files).
        moving: ``(M,) bool``; num_points: ``(M,) int64`` points of the instance in the scan.
    """

    names: npt.NDArray[np.str_]
    boxes: F64
    instance: I64
    moving: Bool
    num_points: I64

    def __len__(self) -> int:
        return len(self.names)


def write_boxes(path: str | os.PathLike[str], boxes: Boxes) -> None:
    """Write ``boxes`` as a text file (header comment, one object per line), atomically.

    Columns: ``class_name x y z l w h yaw instance_id moving(0/1) num_points``; LiDAR frame of the
    scan, metres and radians, z = box centre.
    """
    lines = [_BOXES_HEADER]
    for k in range(len(boxes)):
        x, y, z, length, width, height, yaw = boxes.boxes[k]
        lines.append(
            f"{boxes.names[k]} {x:.6f} {y:.6f} {z:.6f} {length:.6f} {width:.6f} {height:.6f} "
            f"{yaw:.6f} {int(boxes.instance[k])} {int(bool(boxes.moving[k]))} "
            f"{int(boxes.num_points[k])}"
        )
    atomic_write_text(path, "\n".join(lines) + "\n")


def _data_error(message: str) -> BEVMTLError:
    """A ``DataError`` (imported here: ``bevmtl.data.semantickitti`` imports this module)."""
    from bevmtl.data.semantickitti import DataError

    return DataError(message)


def read_boxes(path: str | os.PathLike[str]) -> Boxes:
    """Read a boxes file written by ``write_boxes`` (see there for the columns).

    Raises ``DataError`` (a ``ValueError``) naming the file and line for a malformed line, or
    the file for one that cannot be read as UTF-8 text.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise _data_error(f"{p}: cannot read boxes file: {err}") from err
    names: list[str] = []
    rows: list[list[float]] = []
    ints: list[tuple[int, int, int]] = []
    for no, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        name, values, flags = _parse_box_line(p, no, line)
        names.append(name)
        rows.append(values)
        ints.append(flags)
    arr = np.asarray(ints, dtype=np.int64).reshape(-1, 3)
    return Boxes(
        names=np.asarray(names, dtype=np.str_),
        boxes=np.asarray(rows, dtype=np.float64).reshape(-1, 7),
        instance=arr[:, 0].copy(),
        moving=arr[:, 1].astype(bool),
        num_points=arr[:, 2].copy(),
    )


def _parse_box_line(
    path: Path, no: int, line: str
) -> tuple[str, list[float], tuple[int, int, int]]:
    parts = line.split()
    where = f"{path}:{no}"
    if len(parts) != 11:
        raise _data_error(
            f"{where}: expected 11 columns (class_name x y z l w h yaw instance_id moving "
            f"num_points), got {len(parts)}"
        )
    try:
        values = [float(v) for v in parts[1:8]]
        inst, moving, count = (int(v) for v in parts[8:11])
    except ValueError as err:
        raise _data_error(f"{where}: not a number ({err})") from err
    if not all(math.isfinite(v) for v in values):
        raise _data_error(f"{where}: box values must be finite, got {parts[1:8]}")
    if min(values[3:6]) <= 0:
        raise _data_error(f"{where}: box sizes l, w, h must be positive, got {parts[4:7]}")
    if inst < 0 or inst > 0xFFFF or moving not in (0, 1) or count < 0:
        raise _data_error(
            f"{where}: instance_id must be in 0..65535, moving 0 or 1 and num_points >= 0, "
            f"got {parts[8:11]}"
        )
    return parts[0], values, (inst, moving, count)
