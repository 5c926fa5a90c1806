"""What a task may ask of the data: boxes of some classes, and extra per-sample fields.

Tasks state their needs (``bevmtl.tasks.base.Task.data_request``) instead of the data configs
reading task configs: the training system collects every task's ``DataRequest`` and hands them
to the data module (``BEVDataModule.request``) before it builds its datasets.

A ``SampleFields`` is the hook a task (or a plugin) uses for labels the framework does not know:
a small picklable object that the data-loader workers call on every (augmented) window, after
rasterisation, to compute arrays such as a per-cell class map. Samples carry the arrays under
their keys; collation stacks them to ``(B, ...)`` with ``has_<key> (B,) bool``.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt
import torch

__all__ = ["DataRequest", "SampleFields", "merge_requests", "stack_fields"]


@runtime_checkable
class SampleFields(Protocol):
    """Extra per-sample arrays, computed from a window in the data workers.

    Attributes:
        keys: the sample keys it produces (unique across the tasks of a model).
        fill: key -> value for samples without it in a batch (e.g. 255 = ignore).

    ``__call__(window, cells, grid)`` gets the (augmented) ``bevmtl.data.semantickitti.Window``
    (frames in their own LiDAR frames, metres), ``cells (N,) int64`` the flat cell ``row * W +
    col`` of each point of frame t (``-1`` outside the grid) and the ``BEVGrid``. It returns
    ``{key: array}`` (one shape for every sample, e.g. ``(H, W)``) or ``None`` when the window
    has no such labels. ``fingerprint()`` names everything that shapes the arrays (sample cache
    key).
    """

    keys: tuple[str, ...]
    fill: Mapping[str, int]

    def __call__(
        self, window: Any, cells: npt.NDArray[np.int64], grid: Any
    ) -> dict[str, np.ndarray] | None: ...

    def fingerprint(self) -> str: ...


@dataclass(frozen=True)
class DataRequest:
    """What a task asks of the data module.

    Attributes:
        box_classes: detection classes whose boxes the samples must carry (``boxes``,
            ``box_labels``, ``box_mask``, ``has_boxes``), or empty.
        fields: extra per-sample arrays (``SampleFields``).
    """

    box_classes: tuple[str, ...] = ()
    fields: tuple[SampleFields, ...] = field(default_factory=tuple)


def merge_requests(requests: Iterable[DataRequest]) -> DataRequest:
    """One request holding every box class (in first-asked order) and every field; two fields
    with the same key are an error."""
    classes: list[str] = []
    fields: list[SampleFields] = []
    keys: set[str] = set()
    for r in requests:
        classes += [c for c in r.box_classes if c not in classes]
        for f in r.fields:
            clash = keys & set(f.keys)
            if clash:
                raise ValueError(f"two tasks ask for the sample field(s) {sorted(clash)}")
            keys |= set(f.keys)
            fields.append(f)
    return DataRequest(tuple(classes), tuple(fields))


def stack_fields(
    samples: Sequence[Mapping[str, Any]], spec: SampleFields
) -> dict[str, torch.Tensor]:
    """Collate one ``SampleFields``' keys: ``key (B, ...)`` and ``has_<key> (B,) bool``; absent
    from the batch when no sample has it."""
    out: dict[str, torch.Tensor] = {}
    for key in spec.keys:
        present = [key in s for s in samples]
        if not any(present):
            continue
        first = next(torch.as_tensor(s[key]) for s in samples if key in s)
        fill = torch.full(first.shape, spec.fill.get(key, 0), dtype=first.dtype)
        out[key] = torch.stack([torch.as_tensor(s[key]) if key in s else fill for s in samples])
        out[f"has_{key}"] = torch.tensor(present)
    return out
