"""The one place where raw SemanticKITTI ids become motion classes, and back.

Per-point motion classes (and BEV cell labels) use the house codes of DESIGN.md §2:
``STATIC = 0``, ``MOVING = 1``, ``IGNORE = 255``. The default mapping is the official MOS one:
raw 0 (unlabeled) and 1 (outlier) are ignored, 251..259 are moving, every other id is static.
Predictions go back to the official tools as raw 9 (static) / 251 (moving).

A learning-map YAML in the official semantic-kitti-api format (``learning_map``,
``learning_map_inv``, ``learning_ignore``; e.g. ``semantic-kitti-mos.yaml``) replaces the default
with ``MotionLabelMap.from_yaml(path)``; a file that cannot be read or is not such a map raises
``ConfigError`` (a project error, ``ValueError``) naming the file.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import yaml

from bevmtl.errors import ConfigError

__all__ = [
    "IGNORE",
    "MOVING",
    "RAW_MOVING",
    "RAW_STATIC",
    "SEMANTIC",
    "STATIC",
    "STATIC_OF_MOVING",
    "MotionLabelMap",
    "as_static",
]

STATIC = 0
MOVING = 1
IGNORE = 255
RAW_STATIC = 9
RAW_MOVING = 251

#: Official SemanticKITTI raw ids used by bevmtl (a subset of semantic-kitti.yaml).
SEMANTIC: dict[str, int] = {
    "unlabeled": 0,
    "outlier": 1,
    "car": 10,
    "bicycle": 11,
    "bus": 13,
    "motorcycle": 15,
    "truck": 18,
    "other-vehicle": 20,
    "person": 30,
    "bicyclist": 31,
    "motorcyclist": 32,
    "on-rails": 16,
    "road": 40,
    "parking": 44,
    "sidewalk": 48,
    "other-ground": 49,
    "building": 50,
    "fence": 51,
    "other-structure": 52,
    "vegetation": 70,
    "trunk": 71,
    "terrain": 72,
    "lane-marking": 60,
    "pole": 80,
    "traffic-sign": 81,
    "moving-car": 252,
    "moving-bicyclist": 253,
    "moving-person": 254,
    "moving-motorcyclist": 255,
    "moving-on-rails": 256,
    "moving-bus": 257,
    "moving-truck": 258,
    "moving-other-vehicle": 259,
}


#: Raw moving id -> the raw id of the same class standing still (251, moving of unknown class,
#: becomes 9, static of unknown class).
STATIC_OF_MOVING: dict[int, int] = {
    RAW_MOVING: RAW_STATIC,
    252: SEMANTIC["car"],
    253: SEMANTIC["bicyclist"],
    254: SEMANTIC["person"],
    255: SEMANTIC["motorcyclist"],
    256: SEMANTIC["on-rails"],
    257: SEMANTIC["bus"],
    258: SEMANTIC["truck"],
    259: SEMANTIC["other-vehicle"],
}


_STATIC_TABLE = np.arange(1 << 16, dtype=np.uint16)
_STATIC_TABLE[list(STATIC_OF_MOVING)] = list(STATIC_OF_MOVING.values())


def as_static(semantic: npt.NDArray[np.uint16]) -> npt.NDArray[np.uint16]:
    """Raw ids ``(N,) uint16`` with every moving id (251..259) replaced by the static id of its
    class (``STATIC_OF_MOVING``), other ids kept: the labels of the same points had their
    objects stood still."""
    return _STATIC_TABLE[semantic]


def _default_table() -> npt.NDArray[np.uint8]:
    table = np.full(1 << 16, STATIC, dtype=np.uint8)
    table[[0, 1]] = IGNORE
    table[251:260] = MOVING
    return table


@dataclass(frozen=True)
class MotionLabelMap:
    """Raw 16-bit semantic id -> motion class lookup, and motion class -> raw id for writing.

    Attributes:
        table: ``(65536,) uint8`` motion class (0 static / 1 moving / 255 ignore) per raw id.
        raw_static / raw_moving: raw ids written for predicted static / moving points.
    """

    table: npt.NDArray[np.uint8]
    raw_static: int = RAW_STATIC
    raw_moving: int = RAW_MOVING

    @classmethod
    def default(cls) -> MotionLabelMap:
        return cls(_default_table())

    @classmethod
    def from_yaml(cls, path: str | os.PathLike[str]) -> MotionLabelMap:
        """Read an official learning-map YAML (e.g. semantic-kitti-api ``semantic-kitti-mos.yaml``).

        The moving class is the learning class whose ``learning_map_inv`` value is above 250 (as
        ``evaluate_mos.py`` decides); ignored classes are those with ``learning_ignore: true``.
        """
        p = Path(path)
        try:
            doc = yaml.safe_load(p.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, RecursionError, yaml.YAMLError) as err:
            reason = " ".join(str(err).split()) or type(err).__name__
            raise ConfigError(f"{p}: cannot read learning map: {reason}") from err
        return cls.from_mapping(doc, source=str(p))

    @classmethod
    def from_mapping(cls, doc: Mapping[str, Any], source: str = "<mapping>") -> MotionLabelMap:
        for key in ("learning_map", "learning_map_inv"):
            if not isinstance(doc, Mapping) or not isinstance(doc.get(key), Mapping):
                raise ConfigError(f"{source}: learning map has no '{key}' mapping")
        try:
            lmap = {int(k): int(v) for k, v in doc["learning_map"].items()}
            inv = {int(k): int(v) for k, v in doc["learning_map_inv"].items()}
            ignore = {int(k) for k, v in (doc.get("learning_ignore") or {}).items() if v}
        except (AttributeError, TypeError, ValueError, OverflowError) as err:
            raise ConfigError(f"{source}: learning map ids must be integers ({err})") from err
        moving_cls = {c for c, raw in inv.items() if raw > 250}
        if len(moving_cls) != 1:
            raise ConfigError(
                f"{source}: learning_map_inv must have exactly one class with a raw id > 250 "
                f"(the moving class), found {sorted(moving_cls)}"
            )
        static_cls = {c for c in inv if c not in moving_cls and c not in ignore}
        if len(static_cls) != 1:
            raise ConfigError(
                f"{source}: expected one static (non-moving, non-ignored) learning class, "
                f"found {sorted(static_cls)}"
            )
        (mov,), (sta,) = moving_cls, static_cls
        for cls_id in (sta, mov):
            if not 0 <= inv[cls_id] < (1 << 16):
                raise ConfigError(
                    f"{source}: learning_map_inv[{cls_id}] = {inv[cls_id]} is not a 16-bit "
                    "semantic id (it is written into prediction files)"
                )
        table = np.full(1 << 16, IGNORE, dtype=np.uint8)
        for raw, cls_id in lmap.items():
            if not 0 <= raw < (1 << 16):
                raise ConfigError(f"{source}: learning_map key {raw} is not a 16-bit semantic id")
            if cls_id == mov:
                table[raw] = MOVING
            elif cls_id == sta:
                table[raw] = STATIC
        return cls(table, raw_static=inv[sta], raw_moving=inv[mov])

    def motion(self, semantic: npt.ArrayLike) -> npt.NDArray[np.uint8]:
        """``(N,) uint8`` motion class (0/1/255) of raw semantic ids ``(N,)`` (uint16 or wider)."""
        sem = np.asarray(semantic)
        if sem.dtype != np.uint16:  # uint16 ids index the table directly; wider ones are masked
            sem = (sem.astype(np.uint32) & 0xFFFF).astype(np.uint16)
        return self.table[sem]

    def to_raw(self, moving: npt.ArrayLike) -> npt.NDArray[np.uint32]:
        """Raw label words ``(N,) uint32`` (instance 0) from per-point moving flags ``(N,)``."""
        flags = np.asarray(moving).astype(bool)
        return np.where(flags, np.uint32(self.raw_moving), np.uint32(self.raw_static)).astype(
            np.uint32
        )
