"""Training order and augmentation draws as functions of (seed, epoch, sample), not of a stream.

A resumed run must be the same run. PyTorch's default shuffling draws each epoch's order from the
global RNG, and per-worker augmentation streams continue from wherever the process left off, so
a run restarted from ``last.ckpt`` replays epoch 0's order and draws other augmentations. Here
nothing depends on what ran before:

* :class:`EpochSampler` orders (or draws, with weights) the samples of epoch ``e`` from a
  generator seeded with ``(seed, e)`` alone; Lightning calls its ``set_epoch`` before every
  epoch, a resumed one included. Under DDP it also splits the order across ranks (it is a
  ``DistributedSampler``, so Lightning does not wrap it in another one).
* It yields *sample keys* ``epoch * size + i`` instead of bare positions ``i``. A dataset that
  augments decodes a key with :func:`split_key` and seeds that sample's draws from
  ``(augment seed, epoch, i)`` (:func:`sample_rng`): the same sample of the same epoch gets the
  same augmentation whichever worker, rank or process loads it. A plain position ``i < size``
  (validation, direct indexing) is a key of epoch 0.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset, DistributedSampler

__all__ = ["EpochConcatDataset", "EpochSampler", "sample_rng", "split_key"]


def split_key(key: int, size: int) -> tuple[int, int]:
    """``(epoch, position)`` of a sample key of a dataset of ``size`` samples."""
    if size <= 0:
        raise IndexError("sample key of an empty dataset")
    if key < 0:  # negative positions index from the end, as for a list
        key += size
        if key < 0:
            raise IndexError(f"sample key {key - size} out of range for {size} samples")
    epoch, i = divmod(int(key), size)
    return epoch, i


def sample_rng(seed: int, epoch: int, position: int) -> np.random.Generator:
    """The augmentation generator of one sample of one epoch (independent of workers/ranks)."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, 0x5A3E, int(epoch), int(position)])


def _epoch_generator(seed: int, epoch: int) -> torch.Generator:
    # SeedSequence mixes (seed, epoch) into well-separated states; torch wants one 63-bit int
    state = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(epoch)]).generate_state(2)
    value = (int(state[0]) << 32 | int(state[1])) & ((1 << 63) - 1)
    return torch.Generator().manual_seed(value)


def _world() -> tuple[int, int]:
    dist = torch.distributed
    if dist.is_available() and dist.is_initialized():
        return dist.get_world_size(), dist.get_rank()
    return 1, 0


class EpochSampler(DistributedSampler):
    """Sample keys of a dataset of ``size`` samples, in an order fixed by ``(seed, epoch)``.

    Args:
        size: samples in the dataset (keys are ``epoch * size + position``).
        seed: the run's seed.
        shuffle: a random permutation per epoch; False keeps positions in order.
        weights: optional ``(size,)`` sampling weights: draw ``num_samples`` positions with
            replacement (``torch.multinomial``) instead of permuting.
        num_samples: samples per epoch with ``weights`` (default ``size``).
        num_replicas / rank: DDP world size and this rank (default: from ``torch.distributed``,
            else 1 and 0). Each rank takes every ``num_replicas``-th key of the epoch's order,
            padded by repeating keys so that every rank gets as many (as ``DistributedSampler``).
    """

    def __init__(
        self,
        size: int,
        seed: int = 0,
        shuffle: bool = True,
        weights: Sequence[float] | torch.Tensor | None = None,
        num_samples: int | None = None,
        num_replicas: int | None = None,
        rank: int | None = None,
    ) -> None:
        world, me = _world()
        num_replicas = world if num_replicas is None else num_replicas
        rank = me if rank is None else rank
        if size < 0:
            raise ValueError(f"size must be >= 0, got {size}")
        if not 0 <= rank < num_replicas:
            raise ValueError(f"rank {rank} is not in [0, {num_replicas})")
        # DistributedSampler's own state, set without its constructor (which wants a dataset
        # and an initialised process group); only set_epoch and these fields are inherited.
        self.num_replicas, self.rank, self.epoch = num_replicas, rank, 0
        self.seed, self.shuffle, self.drop_last = int(seed), shuffle, False
        self.size = size
        self.weights = None if weights is None else torch.as_tensor(weights, dtype=torch.double)
        if self.weights is not None and self.weights.shape != (size,):
            raise ValueError(f"weights must have shape ({size},), got {tuple(self.weights.shape)}")
        self.per_epoch = size if num_samples is None or self.weights is None else num_samples
        self.num_samples = -(-self.per_epoch // num_replicas)  # ceil: keys per rank
        self.total_size = self.num_samples * num_replicas

    def order(self, epoch: int) -> list[int]:
        """Positions of epoch ``epoch`` for every rank together (before the split)."""
        if self.size == 0:
            return []
        gen = _epoch_generator(self.seed, epoch)
        if self.weights is not None:
            drawn = torch.multinomial(self.weights, self.per_epoch, replacement=True, generator=gen)
            return [int(i) for i in drawn]
        if self.shuffle:
            return [int(i) for i in torch.randperm(self.size, generator=gen)]
        return list(range(self.size))

    def __iter__(self) -> Iterator[int]:
        positions = self.order(self.epoch)
        if positions and len(positions) < self.total_size:
            repeats = -(-self.total_size // len(positions))
            positions = (positions * repeats)[: self.total_size]
        mine = positions[self.rank : self.total_size : self.num_replicas]
        base = self.epoch * self.size
        return iter([base + i for i in mine])

    def __len__(self) -> int:
        return self.num_samples if self.size else 0


class EpochConcatDataset(Dataset[Any]):
    """The concatenation of datasets that understand sample keys (``WindowDataset``).

    A key ``epoch * len(self) + i`` becomes the key ``epoch * len(part) + j`` of the part that
    holds position ``i`` at its position ``j``, so every part seeds its augmentation from the
    epoch and its own position.
    """

    def __init__(self, datasets: Sequence[Any]) -> None:
        self.datasets = list(datasets)
        self.offsets = np.cumsum([0, *[len(d) for d in self.datasets]])

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def __getitem__(self, key: int) -> Any:
        epoch, i = split_key(key, len(self))
        part = int(np.searchsorted(self.offsets, i, side="right")) - 1
        j = i - int(self.offsets[part])
        return self.datasets[part][epoch * len(self.datasets[part]) + j]
