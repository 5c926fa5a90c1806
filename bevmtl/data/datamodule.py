"""Datasets of preprocessed windows, the collate function and the LightningDataModule.

A sample is a plain dict (DESIGN.md §3):

* ``bev``: ``(T, C, H, W) float32`` frames ``[t, t-1, ...]``, past frames compensated into t;
* ``motion``: ``(H, W) int64`` cell labels 0/1/255 (only when the sequence has labels);
* ``point_cells``: ``(N,) int64`` cell of each point of frame t, ``-1`` outside the grid;
* ``point_z``: ``(N,) float32`` z [m] of each point of frame t in its LiDAR frame (after any
  augmentation, as ``point_cells``), for a task's point back-projection;
* ``point_motion``: ``(N,) uint8`` per-point class 0/1/255 (only with labels);
* ``boxes``: ``(M, 7) float32`` objects of frame t (x, y, z, l, w, h, yaw; its LiDAR frame,
  metres, radians) and ``box_labels``: ``(M,) int64`` class index, when boxes are asked for
  (``box_classes``) and the window has a source of them (``BoxSpec``);
* ``meta``: ``{"sequence", "frame", "padded", "num_points", "num_raw_points"}``, plus
  ``"point_kept"``: ``(N_raw,) bool`` torch tensor, which points of the ``.bin`` of frame t the
  sample holds, only when non-finite points were dropped from it (``Frame.kept``);
  ``num_raw_points`` is the ``.bin``'s point count (for an augmented sample, its own count).

The training split keeps only windows whose frame t has at least ``min_moving_points`` moving
points (the paper's frame filter). With augmentations (``bevmtl.data.augment``) the filter
applies after them by default (``filter_after_augment``): every training window is augmented
once with a fixed per-window seed, the windows that then have enough moving points are kept, and
the class frequencies are counted on those augmented windows; during training a kept window whose
fresh draw falls short is redrawn a few times.

The per-frame moving-point counts and the training split's BEV class frequencies are computed
once and cached beside the data (``<root>/.bevmtl_cache/``) under a fingerprint of the files,
the label mapping and the grid, so a later run reuses them.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import zipfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytorch_lightning as pl
import torch
from torch.utils.data import DataLoader, Dataset

from bevmtl.data.augment import Compose, FrozenWindow, moving_points
from bevmtl.data.bev import DEFAULT_CHANNELS, VISIBILITY_CHANNELS, BEVEncoder, LabelRule
from bevmtl.data.boxes import Boxes
from bevmtl.data.labels import IGNORE, MOVING, MotionLabelMap
from bevmtl.data.requests import DataRequest, SampleFields, merge_requests, stack_fields
from bevmtl.data.sampling import EpochSampler, sample_rng, split_key
from bevmtl.data.semantickitti import (
    SPLITS,
    DataError,
    Frame,
    SemanticKITTIIndex,
    SemanticKITTISequence,
    Window,
    read_label,
    window_positions,
)
from bevmtl.data.visibility import free_space_fingerprint
from bevmtl.fileio import atomic_path, atomic_write_text
from bevmtl.geometry import BEVGrid

__all__ = [
    "BEVDataModule",
    "BoxSpec",
    "WindowCollate",
    "WindowDataset",
    "collate_windows",
    "raw_point_cells",
    "raw_point_values",
]

log = logging.getLogger(__name__)

#: An augmentation: ``(window, rng) -> window`` (``bevmtl.data.augment.Compose``).
Transform = Callable[[Window, np.random.Generator], Window]


@dataclass(frozen=True)
class BoxSpec:
    """Which objects become detection labels, and where they come from.

    Args:
        classes: class names in label order; objects of other classes are left out.
        source: ``"files"`` (the sequence's ``boxes/`` files, carried through augmentation),
            ``"instances"`` (boxes fitted to frame t's instance labels,
            ``bevmtl.data.boxfit.fit_instance_boxes``), or ``"auto"``: files where the sequence
            has them, else instances where it has labels.
        min_points: objects with fewer points in frame t are left out (unseen ones).
    """

    classes: tuple[str, ...]
    source: str = "auto"
    min_points: int = 5

    def __post_init__(self) -> None:
        if self.source not in ("auto", "files", "instances"):
            raise ValueError(
                f"data.box_source must be auto, files or instances, got {self.source!r}"
            )
        if not self.classes:
            raise ValueError("data.box_classes is empty")

    def boxes(self, window: Window) -> tuple[np.ndarray, np.ndarray] | None:
        """``(boxes (M, 7) float32, labels (M,) int64)`` of frame t, or None without a source."""
        found: Boxes | None = None
        if self.source in ("auto", "files"):
            found = window.boxes
        frame = window.frames[0]
        if found is None and self.source in ("auto", "instances"):
            if frame.semantic is None or frame.instance is None:
                return None
            from bevmtl.data.boxfit import fit_instance_boxes

            found = fit_instance_boxes(
                frame.points, frame.semantic, frame.instance, min_points=self.min_points
            )
        if found is None:
            return None
        names = [str(n) for n in found.names]
        keep = np.array([n in self.classes for n in names], dtype=bool) & (
            found.num_points >= self.min_points
        )
        labels = np.array([self.classes.index(n) for n, k in zip(names, keep, strict=True) if k])
        return found.boxes[keep].astype(np.float32), labels.astype(np.int64).reshape(-1)


def _fingerprint(*parts: object) -> str:
    h = hashlib.sha256()
    for p in parts:
        h.update(json.dumps(p, sort_keys=True, default=str).encode())
    return h.hexdigest()[:16]


def _file_stamp(path: Path, base: Path) -> tuple[str, int, int]:
    """``(path relative to base, size [bytes], mtime [ns])`` of an input file, or
    ``(path, -1, -1)`` where it does not exist: what a cache entry is keyed on."""
    try:
        st = path.stat()
    except OSError:
        return (path.relative_to(base).as_posix(), -1, -1)
    return (path.relative_to(base).as_posix(), st.st_size, st.st_mtime_ns)


def _window_stamp(seq: SemanticKITTISequence, t: int, num_frames: int) -> str:
    """The identity of every file the window ending at position ``t`` is made of: its T scans
    and their label files, the poses and calibration files and frame t's boxes file."""
    positions, _ = window_positions(t, num_frames)
    paths = [seq.path / seq.poses_file, seq.path / seq.calib_file, seq.boxes_path(t)]
    for pos in dict.fromkeys(positions):
        paths += [seq.scan_path(pos), seq.label_path(pos)]
    return json.dumps([_file_stamp(p, seq.path) for p in paths])


def _sample_stamp(index: Any, k: int) -> str:
    """The input stamp of window ``k`` of ``index``: ``_window_stamp`` for a SemanticKITTI
    sequence; for another layout the files its ``input_files(k)`` names, if it has that method;
    else "" (such a cache entry is keyed on the dataset settings only)."""
    name, t = index.items[k]
    seq = index.sequences[name]
    if isinstance(seq, SemanticKITTISequence):
        return _window_stamp(seq, t, index.num_frames)
    files = getattr(index, "input_files", None)
    if callable(files):
        return json.dumps([_file_stamp(Path(f).resolve(), Path("/")) for f in files(k)])
    return ""


#: Key of the input stamp (``_window_stamp``) inside a cached sample's ``.npz``.
_STAMP_KEY = "input_stamp"


def _read_cached(path: Path, stamp: str) -> dict[str, Any] | None:
    """The arrays of a cached sample, or None where it is missing, unreadable or was made from
    other input files (its stamp differs): the caller recomputes and overwrites it."""
    if not path.is_file():
        return None
    try:
        with np.load(path) as z:
            arrays = {key: z[key] for key in z.files}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
        log.warning("%s: unreadable cached sample, recomputing it (%s)", path, err)
        return None
    if str(arrays.pop(_STAMP_KEY, "")) != stamp:
        log.debug("%s: input files changed since it was cached, recomputing it", path)
        return None
    return arrays


class WindowDataset(Dataset[dict[str, Any]]):
    """Windows of a split as samples (see the module docstring).

    Args:
        index: the windows (``SemanticKITTIIndex``).
        encoder: rasteriser (grid, channels, label rule).
        label_map: raw id -> motion class.
        items: optional subset of ``index.items`` positions (the frame filter's survivors).
        augment: optional transform applied to the window before rasterisation.
        cache_dir: optional folder for preprocessed samples (``.npz``, written atomically) of
            unaugmented windows: used without augmentation, and with it for the draws that
            apply no transform (a ``Compose`` whose ``plan`` is all False, when there is no
            frame filter after augmentation), which equal the unaugmented sample.
        min_moving_points: with ``augment``, a draw whose frame t has fewer moving points is
            redrawn up to ``redraws`` times (the frame filter after augmentation).
        box_spec: detection labels to add to each sample (``BoxSpec``), or None.
        fields: extra per-sample arrays asked for by tasks (``bevmtl.data.requests``).
        ignore_unseen_motion: in a window with no real past scan (a sequence's first: every
            past frame repeats scan t), set the moving labels to ignore (255), BEV cells and
            points alike: no pair of scans in it shows the motion, so a model could only learn
            it from what movers look like. Static labels stay.

    Samples are indexed by position or by the sample keys of ``bevmtl.data.sampling``
    (``epoch * len + position``): each sample's augmentation is drawn from a generator seeded
    with ``(augment.seed, epoch, position)`` alone, so a run, and a run resumed from a
    checkpoint, draws the same whatever the workers, ranks or processes that load it.
    """

    def __init__(
        self,
        index: SemanticKITTIIndex,
        encoder: BEVEncoder,
        label_map: MotionLabelMap,
        items: Sequence[int] | None = None,
        augment: Transform | None = None,
        cache_dir: str | os.PathLike[str] | None = None,
        min_moving_points: int = 0,
        redraws: int = 3,
        box_spec: BoxSpec | None = None,
        fields: Sequence[SampleFields] = (),
        ignore_unseen_motion: bool = False,
    ) -> None:
        self.index = index
        self.ignore_unseen_motion = ignore_unseen_motion
        self.box_spec = box_spec
        self.fields = tuple(fields)
        self.encoder = encoder
        self.label_map = label_map
        self.items = list(range(len(index))) if items is None else list(items)
        self.augment = augment
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self.min_moving_points = min_moving_points
        self.redraws = redraws
        self.short_draws = 0  # kept windows whose every redraw fell short of the filter

    def generator(self, epoch: int, position: int) -> np.random.Generator:
        """The augmentation draws of the sample at ``position`` in epoch ``epoch``."""
        return sample_rng(int(getattr(self.augment, "seed", 0)), epoch, position)

    def _plan(self, rng: np.random.Generator) -> tuple[bool, ...] | None:
        """The transforms the first draw applies (``Compose.plan``); None for another kind of
        augmentation, or where a frame filter may redraw it."""
        if not isinstance(self.augment, Compose) or self.min_moving_points > 0:
            return None
        return self.augment.plan(rng)

    def _augmented(
        self, window: Window, rng: np.random.Generator, plan: Sequence[bool] | None
    ) -> Window:
        assert self.augment is not None
        if plan is not None:
            assert isinstance(self.augment, Compose)
            return self.augment.run(window, rng, plan)  # no frame filter: never redrawn
        out = self.augment(window, rng)
        if self.min_moving_points <= 0:
            return out
        for _ in range(self.redraws):
            if moving_points(out.frames[0], self.label_map) >= self.min_moving_points:
                return out
            out = self.augment(window, rng)
        if moving_points(out.frames[0], self.label_map) < self.min_moving_points:
            self.short_draws += 1
        return out

    def __len__(self) -> int:
        return len(self.items)

    def _cache_path(self, k: int) -> Path | None:
        if self.cache_dir is None:
            return None
        seq, t = self.index.items[k]
        return self.cache_dir / seq / f"{self.index.sequences[seq].frame_ids[t]:06d}.npz"

    def __getitem__(self, key: int) -> dict[str, Any]:
        epoch, i = split_key(key, len(self.items))  # EpochSampler keys; a plain position is epoch 0
        k = self.items[i]
        seq, t = self.index.items[k]
        rng = self.generator(epoch, i) if self.augment is not None else None
        plan = self._plan(rng) if rng is not None else None
        # a draw that applies no transform is the unaugmented sample: read it from the cache
        augmenting = rng is not None and (plan is None or any(plan))
        path = None if augmenting else self._cache_path(k)
        # a cached sample is used only while every file it was made from is unchanged
        stamp = _sample_stamp(self.index, k) if path is not None else ""
        arrays = _read_cached(path, stamp) if path is not None else None
        if arrays is not None and "point_z" not in arrays:
            arrays = None  # cached before samples carried point heights: made again
        if arrays is None:
            window = self.index[k]
            if augmenting:
                assert rng is not None
                window = self._augmented(window, rng, plan)
            enc = self.encoder.encode_window(window, self.label_map)
            assert enc.heights is not None  # BEVEncoder.encode_window always sets them
            arrays = {
                "bev": enc.bev,
                "point_cells": enc.cells,
                "point_z": enc.heights,
                "padded": np.array(enc.padded),
            }
            if enc.motion is not None and enc.point_motion is not None:
                arrays["motion"] = enc.motion
                arrays["point_motion"] = enc.point_motion
            # which points of the .bin frame t holds (None: all); augmented frames have None
            kept = window.frames[0].kept
            if kept is not None:
                arrays["point_kept"] = kept
            found = self.box_spec.boxes(window) if self.box_spec is not None else None
            if found is not None:
                arrays["boxes"], arrays["box_labels"] = found
            for spec in self.fields:
                extra = spec(window, enc.cells, self.encoder.grid)
                if extra is not None:
                    arrays.update({f"{_FIELD}{k}": np.asarray(v) for k, v in extra.items()})
            if path is not None:
                with atomic_path(path, suffix=".npz") as tmp:
                    np.savez(tmp, **{**arrays, _STAMP_KEY: np.array(stamp)})
        num_points = len(arrays["point_cells"])
        sample: dict[str, Any] = {
            "bev": torch.from_numpy(arrays["bev"]),
            "point_cells": torch.from_numpy(arrays["point_cells"]),
            "point_z": torch.from_numpy(arrays["point_z"]),
            "meta": {
                "sequence": seq,
                "frame": int(self.index.sequences[seq].frame_ids[t]),
                "padded": [bool(p) for p in arrays["padded"]],
                "num_points": num_points,
                "num_raw_points": len(arrays["point_kept"])
                if "point_kept" in arrays
                else num_points,
            },
        }
        if "point_kept" in arrays:
            sample["meta"]["point_kept"] = torch.from_numpy(arrays["point_kept"])
        if "motion" in arrays:
            motion, point_motion = arrays["motion"], arrays["point_motion"]
            padded = arrays["padded"]
            if self.ignore_unseen_motion and len(padded) > 1 and bool(np.all(padded[1:])):
                # after the cache: a cached sample keeps the labels as the files have them
                motion, point_motion = (
                    np.where(a == MOVING, IGNORE, a).astype(a.dtype) for a in (motion, point_motion)
                )
            sample["motion"] = torch.from_numpy(motion.astype(np.int64))
            sample["point_motion"] = torch.from_numpy(point_motion)
        if "boxes" in arrays:
            sample["boxes"] = torch.from_numpy(arrays["boxes"].reshape(-1, 7))
            sample["box_labels"] = torch.from_numpy(arrays["box_labels"].reshape(-1))
        for name, value in arrays.items():
            if name.startswith(_FIELD):
                sample[name.removeprefix(_FIELD)] = torch.from_numpy(np.asarray(value))
        return sample


#: prefix of task-requested field arrays in a sample's arrays and cache files
_FIELD = "field__"


def raw_point_cells(cells: torch.Tensor, meta: Mapping[str, Any]) -> torch.Tensor:
    """``(N_raw,) int64`` cell of every point of frame t's ``.bin`` from a sample's
    ``point_cells (N,)`` (its finite points) and ``meta``: points the reader dropped as
    non-finite (``meta["point_kept"]`` False) get -1, like points outside the grid."""
    return raw_point_values(cells, meta, -1)


def raw_point_values(values: torch.Tensor, meta: Mapping[str, Any], fill: float) -> torch.Tensor:
    """``(N_raw, ...)``: a sample's per-point ``values (N, ...)`` (its finite points: point
    cells, point heights) spread over every point of frame t's ``.bin`` by ``meta``; points the
    reader dropped as non-finite (``meta["point_kept"]`` False) get ``fill``."""
    kept = meta.get("point_kept")
    if kept is None:
        return values
    kept = torch.as_tensor(kept, dtype=torch.bool)
    if int(kept.sum()) != len(values):
        raise DataError(
            f"sequence {meta.get('sequence')} scan {meta.get('frame')}: {len(values)} per-point "
            f"values for {int(kept.sum())} kept points"
        )
    full = torch.full(
        (len(kept), *values.shape[1:]), fill, dtype=values.dtype, device=values.device
    )
    full[kept.to(values.device)] = values
    return full


class WindowCollate:
    """``collate_windows`` plus the task-requested fields (``stack_fields``); picklable, so
    it works with data-loader workers."""

    def __init__(self, fields: Sequence[SampleFields] = ()) -> None:
        self.fields = tuple(fields)

    def __call__(self, samples: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
        batch = collate_windows(samples)
        for spec in self.fields:
            batch.update(stack_fields(samples, spec))
        return batch


def collate_windows(samples: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Stack samples into a batch dict; per-point arrays stay lists (their lengths differ):
    ``point_cells``, ``point_z`` (where every sample has them), ``point_motion``.

    Samples without motion labels get an all-ignore (255) label map, and ``has_motion (B,)``
    says which samples carry labels, so mixed batches work. ``motion`` is absent when no sample
    has labels. Likewise objects are padded to ``boxes (B, M, 7)``, ``box_labels (B, M)`` (-1
    pad) and ``box_mask (B, M)``, with ``has_boxes (B,)``; absent when no sample has boxes.
    """
    if not samples:
        raise ValueError("cannot collate an empty list of samples")
    batch: dict[str, Any] = {
        "bev": torch.stack([s["bev"] for s in samples]),
        "point_cells": [s["point_cells"] for s in samples],
        "meta": [s["meta"] for s in samples],
    }
    if all("point_z" in s for s in samples):  # every WindowDataset sample has them
        batch["point_z"] = [s["point_z"] for s in samples]
    has = torch.tensor(["motion" in s for s in samples])
    if has.any():
        shape = samples[int(torch.nonzero(has)[0])]["motion"].shape
        batch["motion"] = torch.stack(
            [s["motion"] if "motion" in s else torch.full(shape, IGNORE) for s in samples]
        )
        batch["point_motion"] = [
            s.get("point_motion", torch.full((len(s["point_cells"]),), IGNORE, dtype=torch.uint8))
            for s in samples
        ]
        batch["has_motion"] = has
    with_boxes = [("boxes" in s) for s in samples]
    if any(with_boxes):
        m = max(len(s["boxes"]) for s in samples if "boxes" in s)
        b = len(samples)
        boxes = torch.zeros((b, m, 7), dtype=torch.float32)
        labels = torch.full((b, m), -1, dtype=torch.int64)
        for i, s in enumerate(samples):
            if "boxes" in s:
                n = len(s["boxes"])
                boxes[i, :n] = s["boxes"]
                labels[i, :n] = s["box_labels"]
        batch["boxes"], batch["box_labels"] = boxes, labels
        batch["box_mask"] = labels >= 0
        batch["has_boxes"] = torch.tensor(with_boxes)
    return batch


class BEVDataModule(pl.LightningDataModule):
    """SemanticKITTI-layout data (a real root or the built-in synthetic default) as batches.

    Args:
        root: dataset root holding ``sequences/NN``. With ``synthetic`` set and the root absent
            (or empty), the synthetic default is generated there first.
        synthetic: keyword arguments of ``bevmtl.data.synth.SynthConfig`` for that generation,
            or ``None`` for real data.
        splits: split name -> sequence names (official ``SPLITS`` by default).
        train_split / val_split / test_split: which split each stage uses.
        num_frames: window length T.
        grid: the BEV grid (``BEVGrid``); ``stride`` the network's total stride to check.
        channels / label_rule: see ``BEVEncoder``.
        learning_map: optional official learning-map YAML replacing the default label mapping.
        min_moving_points: the frame filter on the training split (0 keeps every window).
        poses_file: poses file name inside each sequence.
        batch_size, num_workers, pin_memory: DataLoader settings.
        cache: write and reuse preprocessed samples under ``<root>/.bevmtl_cache``.
        augment: optional window augmentation (``bevmtl.data.augment.Compose``, composed from
            ``conf/augment``), applied to the splits in ``augment_splits``.
        augment_splits: which stages' datasets are augmented: ``train`` (default), ``val``,
            ``test``.
        filter_after_augment: apply the frame filter after augmentation (default), so windows
            that get synthetic motion count; False filters on the raw labels first.
        class_frequencies: explicit ``[f_static, f_moving]`` instead of measuring them.
        cache_dir: where the caches go (default ``<root>/.bevmtl_cache``; set it for read-only
            data).
        box_classes: detection classes to put in the samples (``boxes``, ``box_labels``), or
            None for no detection labels (the detection task config fills it in).
        box_source / min_box_points: see ``BoxSpec``.
        seed: the training order's seed (``EpochSampler``: each epoch's order is a function of
            the seed and the epoch, so a resumed run continues with the order it would have had).
        unseen_motion_splits: the stages (``train``, ``val``, ``test``) whose windows without
            a real past scan get their moving labels ignored (``WindowDataset``'s
            ``ignore_unseen_motion``); default none, so evaluation scores every scan, as
            semantic-kitti-api does.
    """

    def __init__(
        self,
        root: str,
        synthetic: dict[str, Any] | None = None,
        splits: Mapping[str, Iterable[str | int]] | None = None,
        train_split: str = "train",
        val_split: str = "val",
        test_split: str = "val",
        num_frames: int = 3,
        grid: BEVGrid | None = None,
        stride: int = 32,
        channels: Sequence[str] = DEFAULT_CHANNELS,
        label_rule: LabelRule = "any",
        learning_map: str | None = None,
        min_moving_points: int = 20,
        poses_file: str = "poses.txt",
        batch_size: int = 4,
        num_workers: int = 0,
        pin_memory: bool = False,
        cache: bool = False,
        augment: Transform | None = None,
        class_frequencies: Sequence[float] | None = None,
        cache_dir: str | None = None,
        augment_splits: Sequence[str] = ("train",),
        filter_after_augment: bool = True,
        box_classes: Sequence[str] | None = None,
        box_source: str = "auto",
        min_box_points: int = 5,
        seed: int = 0,
        unseen_motion_splits: Sequence[str] = (),
    ) -> None:
        super().__init__()
        self.seed = seed
        self.box_source, self.min_box_points = box_source, min_box_points
        self.box_spec = (
            BoxSpec(tuple(box_classes), box_source, min_box_points) if box_classes else None
        )
        from bevmtl.errors import ConfigError

        for name, value, least in (("batch_size", batch_size, 1), ("num_workers", num_workers, 0)):
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ConfigError(f"data.{name} must be an int >= {least}, got {value!r}")
        if num_frames < 1:
            raise ValueError(f"data.num_frames must be >= 1, got {num_frames}")
        if min_moving_points < 0:
            raise ValueError(f"data.min_moving_points must be >= 0, got {min_moving_points}")
        self.root = Path(root)
        self.synthetic = dict(synthetic) if synthetic is not None else None
        self.splits = {k: [str(n) for n in v] for k, v in (splits or SPLITS).items()}
        for name in (train_split, val_split, test_split):
            if name not in self.splits:
                raise ValueError(f"data split {name!r} is not one of {sorted(self.splits)}")
        self.train_split, self.val_split, self.test_split = train_split, val_split, test_split
        self.num_frames = num_frames
        self.grid = grid or BEVGrid()
        self.grid.check_stride(stride)
        self.encoder = BEVEncoder(grid=self.grid, channels=channels, label_rule=label_rule)
        self.label_map = (
            MotionLabelMap.from_yaml(learning_map) if learning_map else MotionLabelMap.default()
        )
        self.min_moving_points = min_moving_points
        self.poses_file = poses_file
        self.batch_size = batch_size
        self.num_workers = num_workers
        self.pin_memory = pin_memory
        self.cache = cache
        self.augment = augment
        unknown = set(augment_splits) - {"train", "val", "test"}
        if unknown:
            raise ValueError(f"data.augment_splits: {sorted(unknown)} not among train, val, test")
        self.augment_splits = tuple(augment_splits)
        unknown = set(unseen_motion_splits) - {"train", "val", "test"}
        if unknown:
            raise ValueError(
                f"data.unseen_motion_splits: {sorted(unknown)} not among train, val, test"
            )
        self.unseen_motion_splits = tuple(unseen_motion_splits)
        self.filter_after_augment = filter_after_augment
        frozen = isinstance(augment, Compose) and any(
            isinstance(t, FrozenWindow) for t in augment.transforms
        )
        if frozen and self._filters_augmented():
            raise ConfigError(
                "data.augment: FrozenWindow makes windows without moving points, which the frame "
                f"filter after augmentation (data.min_moving_points={min_moving_points}) drops "
                "or redraws; set data.min_moving_points=0, or data.filter_after_augment=false "
                "to filter the raw labels first"
            )
        #: ``(kept, total)`` training windows of the frame filter, once ``setup("fit")`` ran
        self.train_windows: tuple[int, int] | None = None
        self._augmented_frequencies: list[float] | None = None
        self._frequencies = list(class_frequencies) if class_frequencies is not None else None
        self.cache_dir = Path(cache_dir) if cache_dir else self.root / ".bevmtl_cache"
        self.datasets: dict[str, WindowDataset] = {}
        self.fields: tuple[SampleFields, ...] = ()

    def request(self, requests: Iterable[DataRequest]) -> None:
        """Provide what the tasks ask for (``Task.data_request``): boxes of their classes
        (from ``box_source``, at least ``min_box_points`` points) and their sample fields.
        Datasets built earlier are dropped only when that changes what a sample carries (a
        training module's data asked again, by the export callback, keeps them)."""
        merged = merge_requests(requests)
        box_spec = self.box_spec
        if merged.box_classes:
            box_spec = BoxSpec(merged.box_classes, self.box_source, self.min_box_points)
        same = box_spec == self.box_spec and [f.fingerprint() for f in merged.fields] == [
            f.fingerprint() for f in self.fields
        ]
        self.box_spec, self.fields = box_spec, merged.fields
        if not same:
            self.datasets.clear()

    # ------------------------------------------------------------------ preparation

    @property
    def num_channels(self) -> int:
        return self.encoder.num_channels

    def prepare_data(self) -> None:
        """Generate the synthetic default when it is asked for and not there yet (rank 0).

        Where the folder exists it is used as it is (it may be someone's own data); if its
        ``synth_config.json`` records another ``SynthConfig`` than the one asked for (data of an
        older generator, say), a warning names the fields that differ and how to regenerate."""
        if self.synthetic is None:
            return
        from bevmtl.data.synth import SynthConfig, generate_dataset, recorded_config_differences

        cfg = SynthConfig(**self.synthetic)
        if (self.root / "sequences").is_dir():
            try:
                differ = recorded_config_differences(self.root, cfg)
            except (OSError, ValueError) as err:
                log.warning("%s: cannot tell how it was generated (%s)", self.root, err)
                return
            if differ:
                shown = ", ".join(f"{k}: {old} -> {new}" for k, old, new in differ[:6])
                more = f" and {len(differ) - 6} more" if len(differ) > 6 else ""
                log.warning(
                    "%s was generated with another SynthConfig than data.synthetic asks for "
                    "(%s%s); it is used as it is: delete the folder to generate the configured "
                    "default",
                    self.root,
                    shown,
                    more,
                )
            return
        log.info("generating the synthetic default (%s) in %s", cfg, self.root)
        generate_dataset(self.root, cfg)

    def _index(self, split: str) -> SemanticKITTIIndex:
        if not (self.root / "sequences").is_dir():
            raise DataError(
                f"data.root={self.root}: no 'sequences' folder (expected root/sequences/NN/...)"
            )
        return SemanticKITTIIndex(
            self.root,
            split=split,
            num_frames=self.num_frames,
            splits=self.splits,
            poses_file=self.poses_file,
        )

    def _cache_root(self) -> Path:
        return self.cache_dir

    def _labels_fingerprint(self, index: SemanticKITTIIndex) -> str:
        files = []
        for name, seq in index.sequences.items():
            for i in range(len(seq)):
                p = seq.label_path(i)
                st = p.stat() if p.exists() else None
                files.append((name, p.name, st.st_size if st else -1, st.st_mtime_ns if st else -1))
        table = hashlib.sha256(self.label_map.table.tobytes()).hexdigest()
        return _fingerprint(files, table, self.grid.to_dict(), self.encoder.label_rule)

    def _inputs_fingerprint(self, index: SemanticKITTIIndex) -> str:
        """``_labels_fingerprint`` plus the identity (size, mtime) of every scan, boxes file,
        poses and calibration file of ``index``: for caches of what windows hold (points,
        compensation, pasted objects), not only of what their labels count."""
        files = []
        for name, seq in index.sequences.items():
            if not isinstance(seq, SemanticKITTISequence):  # another layout: its own labels key
                continue
            paths = [seq.path / seq.poses_file, seq.path / seq.calib_file]
            for i in range(len(seq)):
                paths += [seq.scan_path(i), seq.boxes_path(i)]
            files.append((name, [_file_stamp(p, seq.path) for p in paths]))
        return _fingerprint(self._labels_fingerprint(index), files)

    def moving_point_counts(self, index: SemanticKITTIIndex) -> list[int]:
        """Moving points of frame t of every window of ``index`` (cached by fingerprint)."""
        fp = self._labels_fingerprint(index)
        path = self._cache_root() / f"moving_points_{fp}.json"
        if path.exists():
            return list(json.loads(path.read_text())["counts"])
        counts = []
        for name, t in index.items:
            seq = index.sequences[name]
            if not seq.has_labels:
                counts.append(0)
                continue
            sem, _ = read_label(seq.label_path(t))
            counts.append(int((self.label_map.motion(sem) == MOVING).sum()))
        atomic_write_text(path, json.dumps({"counts": counts}))
        return counts

    def _augments(self, stage: str) -> Transform | None:
        return self.augment if stage in self.augment_splits else None

    def _filters_augmented(self) -> bool:
        return (
            self.min_moving_points > 0
            and self.filter_after_augment
            and self._augments("train") is not None
        )

    def augmented_filter(self, index: SemanticKITTIIndex) -> tuple[list[int], list[int]]:
        """``(kept windows, [static, moving] cell counts of their frames t)`` after augmentation.

        Each window is augmented once with the seed ``(augment.seed, k)``; cached by a
        fingerprint of the labels, the augmentation and the filter.
        """
        assert self.augment is not None
        describe = getattr(self.augment, "describe", None)
        spec = describe() if callable(describe) else repr(self.augment)
        fp = _fingerprint(
            self._inputs_fingerprint(index), spec, self.min_moving_points, self.num_frames
        )
        path = self._cache_root() / f"augmented_filter_{fp}.json"
        if path.exists():
            data = json.loads(path.read_text())
            return list(data["kept"]), list(data["cells"])
        seed = int(getattr(self.augment, "seed", 0))
        kept, counts = [], np.zeros(2, dtype=np.int64)
        for k in range(len(index)):
            window = self.augment(index[k], np.random.default_rng([seed, k]))
            frame = window.frames[0]
            if frame.semantic is None:
                continue
            if moving_points(frame, self.label_map) < self.min_moving_points:
                continue
            kept.append(k)
            counts += self._cell_counts(frame)
        atomic_write_text(path, json.dumps({"kept": kept, "cells": counts.tolist()}))
        return kept, counts.tolist()

    def _cell_counts(self, frame: Frame) -> npt.NDArray[np.int64]:
        """``[static, moving]`` labelled BEV cells of a labelled ``frame`` (its LiDAR frame)."""
        assert frame.semantic is not None
        cells = self.encoder.cell_index(frame.points)
        labels = self.encoder.encode_labels(cells, self.label_map.motion(frame.semantic))
        return np.bincount(labels[labels != IGNORE].ravel(), minlength=2)[:2]

    def _train_items(self, index: SemanticKITTIIndex) -> list[int]:
        if self.min_moving_points <= 0:
            self.train_windows = (len(index), len(index))
            return list(range(len(index)))
        if self._filters_augmented():
            kept, cells = self.augmented_filter(index)
            total = max(1, sum(cells))
            self._augmented_frequencies = [c / total for c in cells]
            when = "after augmentation"
        else:
            counts = self.moving_point_counts(index)
            kept = [k for k, c in enumerate(counts) if c >= self.min_moving_points]
            when = "before augmentation" if self._augments("train") is not None else ""
        self.train_windows = (len(kept), len(index))
        log.info(
            "frame filter%s: %d of %d training windows have >= %d moving points",
            f" ({when})" if when else "",
            len(kept),
            len(index),
            self.min_moving_points,
        )
        if not kept:
            raise DataError(
                f"data.min_moving_points={self.min_moving_points}: no training window of "
                f"{self.root} passes the frame filter"
            )
        return kept

    def setup(self, stage: str | None = None) -> None:
        if stage in (None, "fit") and "train" not in self.datasets:
            idx = self._index(self.train_split)
            items = self._train_items(idx)
            self.datasets["train"] = self._dataset(
                idx,
                items,
                self._augments("train"),
                self.min_moving_points if self._filters_augmented() else 0,
                stage="train",
            )
        if stage in (None, "fit", "validate") and "val" not in self.datasets:
            self.datasets["val"] = self._dataset(
                self._index(self.val_split), None, self._augments("val"), stage="val"
            )
        if stage in (None, "test", "predict") and "test" not in self.datasets:
            self.datasets["test"] = self._dataset(
                self._index(self.test_split), None, self._augments("test"), stage="test"
            )

    def dataset(self, split: str) -> WindowDataset:
        """Every window of ``split`` (no frame filter, no augmentation), e.g. for pictures or
        an export's evaluation. Labelled as ``bevmtl-eval`` labels the split it scores, which it
        reads as the test stage (``"test" in unseen_motion_splits``), so figures on it match."""
        if split not in self.splits:
            raise ValueError(f"split {split!r} is not one of data.splits {sorted(self.splits)}")
        return self._dataset(self._index(split), stage="test")

    def _dataset(
        self,
        index: SemanticKITTIIndex,
        items: Sequence[int] | None = None,
        augment: Transform | None = None,
        min_moving_points: int = 0,
        stage: str | None = None,
    ) -> WindowDataset:
        cache = None
        if self.cache:
            # the free-space test's constants only where a channel uses them, so that every
            # other cache keeps its name
            compares = any(c in VISIBILITY_CHANNELS for c in self.encoder.channels)
            free = [free_space_fingerprint()] if compares else []
            fp = _fingerprint(
                self.grid.to_dict(),
                list(self.encoder.channels),
                *free,
                self.encoder.label_rule,
                self.num_frames,
                self.poses_file,
                hashlib.sha256(self.label_map.table.tobytes()).hexdigest(),
                repr(self.box_spec),
                [f.fingerprint() for f in self.fields],
            )
            cache = self._cache_root() / f"bev_{fp}"
        return WindowDataset(
            index,
            self.encoder,
            self.label_map,
            items,
            augment,
            cache,
            min_moving_points,
            box_spec=self.box_spec,
            fields=self.fields,
            ignore_unseen_motion=stage in self.unseen_motion_splits,
        )

    # ------------------------------------------------------------------ class frequencies

    def class_frequencies(self) -> list[float]:
        """``[f_static, f_moving]`` of the (filtered) training split's BEV cell labels.

        With the frame filter after augmentation, counted on the augmented windows it kept;
        otherwise on the raw labels of the kept windows, so motion that an augmentation adds
        (cut-and-paste) or removes (frozen windows) does not move them.
        """
        if self._frequencies is not None:
            return self._frequencies
        self.setup("fit")
        if self._augmented_frequencies is not None:
            self._frequencies = self._augmented_frequencies
            log.info("class frequencies (static, moving), augmented: %s", self._frequencies)
            return self._frequencies
        ds = self.datasets["train"]
        fp = _fingerprint(self._inputs_fingerprint(ds.index), ds.items, self.num_frames)
        path = self._cache_root() / f"class_frequencies_{fp}.json"
        if path.exists():
            self._frequencies = list(json.loads(path.read_text())["frequencies"])
            return self._frequencies
        counts = np.zeros(2, dtype=np.int64)
        for k in ds.items:
            seq, t = ds.index.items[k]
            frame = ds.index.sequences[seq].frame(t)
            if frame.semantic is None:
                continue
            counts += self._cell_counts(frame)
        total = max(1, int(counts.sum()))
        self._frequencies = [float(c) / total for c in counts]
        atomic_write_text(
            path, json.dumps({"frequencies": self._frequencies, "cells": counts.tolist()})
        )
        log.info("class frequencies (static, moving): %s", self._frequencies)
        return self._frequencies

    # ------------------------------------------------------------------ loaders

    def _loader(self, name: str, shuffle: bool) -> DataLoader[dict[str, Any]]:
        dataset = self.datasets[name]
        # the training order is a function of (seed, epoch) (bevmtl.data.sampling)
        sampler = EpochSampler(len(dataset), self.seed) if shuffle else None
        return DataLoader(
            dataset,
            batch_size=self.batch_size,
            sampler=sampler,
            shuffle=False,
            num_workers=self.num_workers,
            pin_memory=self.pin_memory,
            collate_fn=WindowCollate(self.fields),
            persistent_workers=self.num_workers > 0,
            drop_last=False,
        )

    def train_dataloader(self) -> DataLoader[dict[str, Any]]:
        return self._loader("train", shuffle=True)

    def val_dataloader(self) -> DataLoader[dict[str, Any]]:
        return self._loader("val", shuffle=False)

    def test_dataloader(self) -> DataLoader[dict[str, Any]]:
        return self._loader("test", shuffle=False)

    def predict_dataloader(self) -> DataLoader[dict[str, Any]]:
        return self._loader("test", shuffle=False)
