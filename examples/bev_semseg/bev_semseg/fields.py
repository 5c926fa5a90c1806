"""Per-cell semantic labels of frame t, computed in the data workers (a bevmtl ``SampleFields``).

Raw SemanticKITTI ids (``(N,) uint16``, the low 16 bits of a ``.label`` word) go through a
*learning map* (class name -> raw ids) to class indices ``0..K-1``; ids the map does not list
are ignored (``ignore_index``, 255), and so are unlabeled (0) and outlier (1) points. Moving
objects (252..259) belong to their static class (a moving car is a vehicle): this task has no
notion of motion. Each BEV cell then takes the **majority class** of the labelled points of
frame t that fall in it (ties go to the lower class index); a cell without a labelled point is
255. Ignored points do not vote: a cell with 5 pole points and 1 road point is road.

Shapes: N points of frame t, H x W cells of the grid (rows along x, columns along y), K classes.
This module imports numpy only (it runs in data-loader workers).
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = [
    "DEFAULT_CLASSES",
    "DEFAULT_LEARNING_MAP",
    "FIELD_KEY",
    "IGNORE_INDEX",
    "SemanticCells",
    "learning_table",
    "resolve_learning_map",
]

#: Sample / batch key of the cell labels (collated with ``has_bev_semseg``).
FIELD_KEY = "bev_semseg"
#: Label of cells (and points) without a class.
IGNORE_INDEX = 255

#: Default classes, in logit order.
DEFAULT_CLASSES: tuple[str, ...] = (
    "road",
    "sidewalk",
    "terrain",
    "building",
    "vegetation",
    "vehicle",
    "person",
)

#: Default learning map: class -> raw SemanticKITTI ids (semantic-kitti.yaml). The first id of
#: each class is what predictions are written back as. Not listed (ignored): 0 unlabeled,
#: 1 outlier, 49 other-ground, 80 pole, 81 traffic-sign, 99 other-object, 251 moving.
DEFAULT_LEARNING_MAP: dict[str, tuple[int, ...]] = {
    "road": (40, 44, 60),  # road, parking, lane-marking
    "sidewalk": (48,),
    "terrain": (72,),
    "building": (50, 51, 52),  # building, fence, other-structure
    "vegetation": (70, 71),  # vegetation, trunk
    # car, bicycle, bus, motorcycle, on-rails, truck, other-vehicle and their moving ids
    "vehicle": (10, 11, 13, 15, 16, 18, 20, 252, 256, 257, 258, 259),
    # person, bicyclist, motorcyclist and their moving ids
    "person": (30, 31, 32, 253, 254, 255),
}


def resolve_learning_map(
    classes: Sequence[str],
    learning_map: Mapping[str, Sequence[int]] | None = None,
    ignore_index: int = IGNORE_INDEX,
) -> dict[str, tuple[int, ...]]:
    """The learning map of ``classes``: class -> its raw ids, in class order.

    Args:
        classes: K class names (logit order).
        learning_map: class name -> raw ids; ``None`` is ``DEFAULT_LEARNING_MAP``. Entries of
            names not in ``classes`` are left out (their ids are ignored), so a subset of the
            classes needs no new map.
        ignore_index: the ignore label; K must stay below it.

    Raises:
        ValueError: no class, a repeated class, a class the map does not list or lists without
            an id, an id outside 0..65535, or an id given to two classes.
    """
    names = tuple(str(c) for c in classes)
    if not names:
        raise ValueError("bev_semseg: classes is empty")
    if len(set(names)) != len(names):
        raise ValueError(f"bev_semseg: classes repeat a name: {list(names)}")
    if not 0 < len(names) <= ignore_index or not 0 <= ignore_index <= 255:
        raise ValueError(
            f"bev_semseg: {len(names)} classes and ignore_index {ignore_index}: the labels are "
            "uint8 and the class indices must stay below ignore_index"
        )
    source = DEFAULT_LEARNING_MAP if learning_map is None else learning_map
    missing = [c for c in names if c not in source]
    if missing:
        raise ValueError(
            f"bev_semseg: learning_map has no raw ids for class(es) {missing}; it lists "
            f"{sorted(source)}"
        )
    resolved: dict[str, tuple[int, ...]] = {}
    owner: dict[int, str] = {}
    for name in names:
        ids = tuple(int(i) for i in source[name])
        if not ids:
            raise ValueError(f"bev_semseg: learning_map[{name!r}] lists no raw id")
        for raw in ids:
            if not 0 <= raw <= 0xFFFF:
                raise ValueError(f"bev_semseg: learning_map[{name!r}]: {raw} is not a 16-bit id")
            if raw in owner and owner[raw] != name:
                raise ValueError(
                    f"bev_semseg: raw id {raw} is mapped to both {owner[raw]!r} and {name!r}"
                )
            owner[raw] = name
        resolved[name] = ids
    return resolved


def learning_table(
    classes: Sequence[str], learning_map: Mapping[str, Sequence[int]], ignore_index: int
) -> npt.NDArray[np.uint8]:
    """``(65536,) uint8`` class index of every raw 16-bit id (``ignore_index`` when unmapped)."""
    table = np.full(1 << 16, ignore_index, dtype=np.uint8)
    for k, name in enumerate(classes):
        table[np.asarray(learning_map[name], dtype=np.int64)] = k
    return table


class SemanticCells:
    """``{"bev_semseg": (H, W) uint8}`` class per cell of frame t by majority vote.

    Args:
        classes: K class names (logit order).
        learning_map: class -> raw SemanticKITTI ids (``resolve_learning_map``; None: default).
        ignore_index: label of cells without a labelled point (255).

    ``__call__(window, cells, grid)``: ``window.frames[0].semantic`` ``(N,) uint16`` raw ids of
    frame t (``None``: the window has no labels, returns ``None``), ``cells (N,) int64`` flat cell
    ``row * W + col`` of each point (-1 outside the grid), ``grid`` the ``BEVGrid``. Picklable.
    """

    def __init__(
        self,
        classes: Sequence[str] = DEFAULT_CLASSES,
        learning_map: Mapping[str, Sequence[int]] | None = None,
        ignore_index: int = IGNORE_INDEX,
    ) -> None:
        self.classes = tuple(str(c) for c in classes)
        self.ignore_index = int(ignore_index)
        self.learning_map = resolve_learning_map(self.classes, learning_map, self.ignore_index)
        self.table = learning_table(self.classes, self.learning_map, self.ignore_index)
        self.keys: tuple[str, ...] = (FIELD_KEY,)
        self.fill: dict[str, int] = {FIELD_KEY: self.ignore_index}

    @property
    def num_classes(self) -> int:
        return len(self.classes)

    def point_classes(self, semantic: npt.ArrayLike) -> npt.NDArray[np.uint8]:
        """``(N,) uint8`` class index (or ``ignore_index``) of raw ids ``(N,)`` (uint16, or a
        wider ``.label`` word whose low 16 bits are the id)."""
        sem = np.asarray(semantic)
        if sem.dtype != np.uint16:
            sem = (sem.astype(np.int64) & 0xFFFF).astype(np.uint16)
        return self.table[sem]

    def rasterise(
        self, point_classes: npt.NDArray[np.uint8], cells: npt.NDArray[np.int64], shape: Any
    ) -> npt.NDArray[np.uint8]:
        """``(H, W) uint8`` majority class per cell of ``point_classes (N,)`` at ``cells (N,)``
        (-1 outside the grid); cells without a labelled point are ``ignore_index``."""
        h, w = (int(s) for s in shape)
        k = self.num_classes
        cls = np.asarray(point_classes).astype(np.int64)
        cells = np.asarray(cells, dtype=np.int64)
        if cls.shape != cells.shape or cls.ndim != 1:
            raise ValueError(
                f"bev_semseg: {cls.shape} point labels for {cells.shape} point cells; they must "
                "be (N,) and aligned"
            )
        if cells.size and int(cells.max()) >= h * w:
            raise ValueError(f"bev_semseg: cell index {int(cells.max())} outside a {h}x{w} grid")
        keep = (cells >= 0) & (cls < k)
        votes = np.bincount(cells[keep] * k + cls[keep], minlength=h * w * k).reshape(h * w, k)
        labelled = votes.any(axis=1)
        out = np.where(labelled, votes.argmax(axis=1), self.ignore_index).astype(np.uint8)
        return out.reshape(h, w)

    def __call__(
        self, window: Any, cells: npt.NDArray[np.int64], grid: Any
    ) -> dict[str, np.ndarray] | None:
        semantic = window.frames[0].semantic
        if semantic is None:
            return None
        return {FIELD_KEY: self.rasterise(self.point_classes(semantic), cells, grid.shape)}

    def fingerprint(self) -> str:
        """What shapes the labels: classes, learning map, ignore label and the vote rule."""
        doc = {
            "field": "bev_semseg.SemanticCells/1",
            "classes": list(self.classes),
            "learning_map": {k: list(v) for k, v in self.learning_map.items()},
            "ignore_index": self.ignore_index,
            "vote": "majority, ties to the lower class, ignored points do not vote",
        }
        text = json.dumps(doc, sort_keys=True)
        return f"bev_semseg:{hashlib.sha1(text.encode()).hexdigest()[:16]}"

    def __repr__(self) -> str:
        return f"SemanticCells(classes={list(self.classes)}, ignore_index={self.ignore_index})"
