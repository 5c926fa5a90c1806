"""Several datasets in one training: the KITTI object layout as windows, and a mixing data module.

``KITTIObjectDataModule`` serves the KITTI 3D object-detection layout (``training/velodyne``,
``label_2``, ``calib``) through the same ``WindowDataset`` as SemanticKITTI: each frame is a
window of one scan repeated T times (the past frames marked padded, so the motion head sees no
motion), with boxes and no motion labels. ``MixedDataModule`` draws training samples from several
data modules by configured ratios and validates on all of them; every task scores only the
samples that carry its labels (DESIGN.md §3).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytorch_lightning as pl
import torch
from torch.utils.data import ConcatDataset, DataLoader

from bevmtl.data.datamodule import BEVDataModule, WindowCollate
from bevmtl.data.requests import DataRequest, SampleFields, merge_requests
from bevmtl.data.sampling import EpochConcatDataset, EpochSampler
from bevmtl.data.semantickitti import DataError, Frame, Window

__all__ = ["KITTIObjectDataModule", "KITTIObjectIndex", "MixedDataModule"]

log = logging.getLogger(__name__)

_NAME = "kitti_object"


class _Frames:
    """What ``WindowDataset`` reads of a "sequence": the frame numbers."""

    def __init__(self, frame_ids: Sequence[int]) -> None:
        self.frame_ids = list(frame_ids)


class KITTIObjectIndex:
    """KITTI object frames as windows of one scan repeated ``num_frames`` times.

    Args:
        dataset: a ``bevmtl.data.kitti_object.KITTIObjectDataset``.
        positions: which of its frames (positions ``0..len-1``) belong to this split.
        num_frames: T.
    """

    def __init__(self, dataset: Any, positions: Sequence[int], num_frames: int) -> None:
        self.dataset = dataset
        self.positions = list(positions)
        self.num_frames = num_frames
        self.items = [(_NAME, k) for k in range(len(self.positions))]
        self.sequences = {_NAME: _Frames([int(dataset.frame_id(p)) for p in self.positions])}

    def __len__(self) -> int:
        return len(self.positions)

    def __getitem__(self, k: int) -> Window:
        p = self.positions[k]
        points, boxes = self.dataset.sample(p)  # boxes with their points counted
        frame = Frame(points, None, None)
        t = self.num_frames
        return Window(
            sequence=_NAME,
            frame_ids=(int(self.dataset.frame_id(p)),) * t,
            frames=(frame,) * t,
            poses=np.tile(np.eye(4), (t, 1, 1)),
            padded=(False,) + (True,) * (t - 1),
            boxes=boxes,
        )


class KITTIObjectDataModule(BEVDataModule):
    """The KITTI 3D object-detection layout as a data module (boxes, no motion labels).

    Args:
        root: the folder holding ``training/`` (and ``testing/``).
        val_fraction: share of the training frames held out for validation (every k-th frame,
            deterministic), unless ``split_files`` names the frame lists.
        split_files: optional ``{"train": path, "val": path}`` of frame-number lists (one per
            line, e.g. the usual ``ImageSets/train.txt`` / ``val.txt``).
        Everything else as ``BEVDataModule`` (grid, channels, num_frames, box_classes, ...).
    """

    def __init__(
        self,
        root: str,
        val_fraction: float = 0.1,
        split_files: Mapping[str, str] | None = None,
        **kwargs: Any,
    ) -> None:
        kwargs.setdefault("min_moving_points", 0)
        kwargs.setdefault("box_source", "files")
        if kwargs["min_moving_points"]:
            raise ValueError(
                "KITTIObjectDataModule has no motion labels: min_moving_points must be 0"
            )
        splits = {"train": ["training"], "val": ["training"], "test": ["training"]}
        super().__init__(root, splits=splits, test_split="val", **kwargs)
        if not 0.0 < val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
        self.val_fraction = val_fraction
        self.split_files = dict(split_files or {})
        self._dataset_cache: Any = None

    def prepare_data(self) -> None:
        """Nothing to generate; checks that the layout is there."""
        if not (self.root / "training" / "velodyne").is_dir():
            raise DataError(f"data.root={self.root}: no training/velodyne (KITTI object layout)")

    def _objects(self) -> Any:
        if self._dataset_cache is None:
            from bevmtl.data.kitti_object import KITTIObjectDataset

            self._dataset_cache = KITTIObjectDataset(self.root, split="training")
        return self._dataset_cache

    def _positions(self, split: str) -> list[int]:
        ds = self._objects()
        ids = [int(ds.frame_id(p)) for p in range(len(ds))]
        if split in self.split_files:
            path = Path(self.split_files[split])
            try:
                wanted = {int(x) for x in path.read_text().split()}
            except (OSError, ValueError) as err:
                raise DataError(f"{path}: not a list of frame numbers ({err})") from err
            return [p for p, i in enumerate(ids) if i in wanted]
        step = max(2, round(1.0 / self.val_fraction))
        held = [p for p in range(len(ids)) if p % step == step - 1]
        return held if split in ("val", "test") else sorted(set(range(len(ids))) - set(held))

    def _index(self, split: str) -> Any:
        name = {self.train_split: "train", self.val_split: "val"}.get(split, split)
        return KITTIObjectIndex(self._objects(), self._positions(name), self.num_frames)

    def _labels_fingerprint(self, index: Any) -> str:
        return f"kitti_object_{len(index)}"

    def class_frequencies(self) -> list[float]:
        """No motion labels: ``[0, 0]`` (a mixing module skips such sources)."""
        return [0.0, 0.0]


class MixedDataModule(pl.LightningDataModule):
    """Training samples drawn from several data modules by ratio; validation on all of them.

    Args:
        sources: name -> data module (``BEVDataModule`` or ``KITTIObjectDataModule``).
        grid, channels, num_frames: what every source must use (the configs interpolate them
            into the sources; the tasks read them from here).
        ratios: name -> share of the training samples drawn from that source (normalised;
            default equal). Sampling is with replacement, ``epoch_size`` samples per epoch
            (default: the sum of the sources' training windows).
        batch_size, num_workers, pin_memory: DataLoader settings (the sources' own are unused).
        seed: seed of the sampler's generator.
        augment, min_moving_points, cache: when set, given to every source that can use them
            (a source without motion labels keeps ``min_moving_points=0``; a source with its
            own augmentation keeps it), so presets that set ``data.augment`` or
            ``data.min_moving_points`` work with mixed data too.
    """

    def __init__(
        self,
        sources: Mapping[str, BEVDataModule],
        grid: Any = None,
        channels: Sequence[str] | None = None,
        num_frames: int | None = None,
        ratios: Mapping[str, float] | None = None,
        epoch_size: int | None = None,
        batch_size: int = 4,
        num_workers: int = 0,
        pin_memory: bool = False,
        seed: int = 0,
        augment: Any = None,
        min_moving_points: int | None = None,
        cache: bool | None = None,
    ) -> None:
        super().__init__()
        if not sources:
            raise ValueError("data.sources is empty")
        self.sources = dict(sources)
        for dm in self.sources.values():
            if augment is not None and dm.augment is None:
                dm.augment = augment
            if min_moving_points is not None and not isinstance(dm, KITTIObjectDataModule):
                dm.min_moving_points = min_moving_points
            if cache is not None:
                dm.cache = cache
        ratios = dict(ratios or {name: 1.0 for name in self.sources})
        unknown = sorted(set(ratios) - set(self.sources))
        if unknown:
            raise ValueError(f"data.ratios names unknown sources {unknown}: {list(self.sources)}")
        if any(r < 0 for r in ratios.values()) or sum(ratios.values()) <= 0:
            raise ValueError(f"data.ratios must be >= 0 and not all 0, got {ratios}")
        total = sum(ratios.values())
        self.ratios = {name: ratios.get(name, 0.0) / total for name in self.sources}
        first = next(iter(self.sources.values()))
        want = {
            "grid": (grid or first.grid).to_dict(),
            "channels": list(channels or first.encoder.channels),
            "num_frames": num_frames or first.num_frames,
        }
        for name, dm in self.sources.items():
            have = {
                "grid": dm.grid.to_dict(),
                "channels": list(dm.encoder.channels),
                "num_frames": dm.num_frames,
            }
            for what, value in have.items():
                if value != want[what]:
                    raise ValueError(
                        f"data.sources.{name}.{what}={value} differs from data.{what}={want[what]}"
                    )
        self.epoch_size = epoch_size
        self.batch_size, self.num_workers, self.pin_memory = batch_size, num_workers, pin_memory
        self.seed = seed
        self.grid, self.encoder, self.num_frames = first.grid, first.encoder, first.num_frames
        self.label_map = first.label_map
        self.fields: tuple[SampleFields, ...] = ()

    @property
    def num_channels(self) -> int:
        return self.encoder.num_channels

    def prepare_data(self) -> None:
        for dm in self.sources.values():
            dm.prepare_data()

    def request(self, requests: Iterable[DataRequest]) -> None:
        """Pass the tasks' requests to every source (``BEVDataModule.request``)."""
        requests = list(requests)
        for dm in self.sources.values():
            dm.request(requests)
        self.fields = merge_requests(requests).fields

    def setup(self, stage: str | None = None) -> None:
        for dm in self.sources.values():
            dm.setup(stage)

    def dataset(self, split: str) -> ConcatDataset[dict[str, Any]]:
        """Every window of ``split`` of every source, in source order."""
        return ConcatDataset([dm.dataset(split) for dm in self.sources.values()])

    def class_frequencies(self) -> list[float]:
        """``[f_static, f_moving]``: the ratio-weighted mean over sources with motion labels."""
        acc, weight = np.zeros(2), 0.0
        for name, dm in self.sources.items():
            f = np.asarray(dm.class_frequencies(), dtype=np.float64)
            if f.sum() > 0 and self.ratios[name] > 0:
                acc += self.ratios[name] * f
                weight += self.ratios[name]
        if weight == 0:
            return [0.0, 0.0]
        return list(acc / weight)

    def _loader(self, datasets: list[Any], sampler: Any = None) -> DataLoader[dict[str, Any]]:
        return DataLoader(
            EpochConcatDataset(datasets),
            batch_size=self.batch_size,
            sampler=sampler,
            shuffle=False,
            num_workers=self.num_workers,
            pin_memory=self.pin_memory,
            collate_fn=WindowCollate(self.fields),
            persistent_workers=self.num_workers > 0,
        )

    def train_dataloader(self) -> DataLoader[dict[str, Any]]:
        datasets, weights = [], []
        for name, dm in self.sources.items():
            ds = dm.datasets["train"]
            if len(ds) and self.ratios[name] > 0:
                datasets.append(ds)
                weights.append(torch.full((len(ds),), self.ratios[name] / len(ds)))
        if not datasets:
            raise DataError("data.sources: no training windows in any source with a ratio > 0")
        w = torch.cat(weights).double()
        n = self.epoch_size or len(w)
        # drawn from (seed, epoch) alone, so that a resumed run draws what it would have drawn
        sampler = EpochSampler(len(w), self.seed, weights=w, num_samples=n)
        log.info("mixing %s over %d samples per epoch", self.ratios, n)
        return self._loader(datasets, sampler)

    def val_dataloader(self) -> DataLoader[dict[str, Any]]:
        return self._loader([dm.datasets["val"] for dm in self.sources.values()])

    def test_dataloader(self) -> DataLoader[dict[str, Any]]:
        return self._loader([dm.datasets["test"] for dm in self.sources.values()])
