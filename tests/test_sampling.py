"""EpochSampler / sample keys: the training order and augmentation draws of a run are functions
of (seed, epoch, position), so a resumed run is the same run."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bevmtl.data.sampling import EpochConcatDataset, EpochSampler, sample_rng, split_key


def test_order_is_a_function_of_seed_and_epoch() -> None:
    a, b = EpochSampler(10, seed=3), EpochSampler(10, seed=3)
    torch.manual_seed(0)
    first = list(a)
    torch.manual_seed(99)  # the global RNG plays no part
    assert list(b) == first
    assert sorted(k for k in first) == list(range(10))  # epoch 0: keys are positions
    a.set_epoch(1)
    second = list(a)
    assert sorted(second) == list(range(10, 20))  # epoch 1: keys 10 + position
    assert [k - 10 for k in second] != first
    b.set_epoch(1)  # a fresh sampler set to epoch 1 (a resumed run) gives epoch 1's order
    assert list(b) == second
    assert list(EpochSampler(10, seed=4)) != first


def test_ranks_split_the_epoch_and_pad_like_distributed_sampler() -> None:
    parts = [list(EpochSampler(10, seed=1, num_replicas=3, rank=r)) for r in range(3)]
    assert [len(p) for p in parts] == [4, 4, 4]  # ceil(10 / 3), padded by repetition
    whole = list(EpochSampler(10, seed=1))
    assert sorted({k for part in parts for k in part}) == sorted(whole)
    assert parts[0] == whole[0::3][:4]
    assert len(EpochSampler(10, seed=1, num_replicas=3, rank=2)) == 4
    with pytest.raises(ValueError, match="rank 3"):
        EpochSampler(10, num_replicas=3, rank=3)


def test_weighted_draws() -> None:
    weights = torch.tensor([0.0, 1.0, 0.0, 3.0])
    s = EpochSampler(4, seed=0, weights=weights, num_samples=4000)
    drawn = np.array(list(s))
    assert len(drawn) == 4000 and set(np.unique(drawn)) <= {1, 3}
    assert (drawn == 3).mean() == pytest.approx(0.75, abs=0.03)
    assert list(EpochSampler(4, seed=0, weights=weights, num_samples=4000)) == drawn.tolist()
    s.set_epoch(2)
    assert set(np.unique(list(s))) <= {9, 11}  # 2 * 4 + position
    with pytest.raises(ValueError, match="shape"):
        EpochSampler(4, weights=[1.0, 2.0])


def test_split_key_and_sample_rng() -> None:
    assert split_key(0, 5) == (0, 0)
    assert split_key(13, 5) == (2, 3)
    assert split_key(-1, 5) == (0, 4)
    with pytest.raises(IndexError):
        split_key(-6, 5)
    with pytest.raises(IndexError):
        split_key(0, 0)
    x = sample_rng(1, 2, 3).random(4)
    np.testing.assert_array_equal(x, sample_rng(1, 2, 3).random(4))
    assert not np.array_equal(x, sample_rng(1, 3, 2).random(4))


class _Echo:
    def __init__(self, name: str, n: int) -> None:
        self.name, self.n = name, n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, key: int) -> tuple[str, int, int]:
        epoch, i = split_key(key, self.n)
        return self.name, epoch, i


def test_concat_passes_epoch_and_local_position() -> None:
    ds = EpochConcatDataset([_Echo("a", 2), _Echo("b", 3)])
    assert len(ds) == 5
    assert [ds[k] for k in range(5)] == [
        ("a", 0, 0),
        ("a", 0, 1),
        ("b", 0, 0),
        ("b", 0, 1),
        ("b", 0, 2),
    ]
    assert ds[2 * 5 + 3] == ("b", 2, 1)
