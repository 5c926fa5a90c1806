"""The multi-task model: an optional shared backbone and a ``ModuleDict`` of tasks.

``forward(batch)`` returns ``{task_name: raw outputs}`` for every task, the same in training and
evaluation (DESIGN.md §4). Tasks that take the backbone's features receive them; the LiMoSeg
motion task alone needs no backbone (its per-frame encoders are its own), so ``backbone`` may be
``None``.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import TYPE_CHECKING, Any, cast

import torch
from torch import nn

if TYPE_CHECKING:
    from bevmtl.tasks.base import Task

__all__ = ["MultiTaskModel"]


class MultiTaskModel(nn.Module):
    """Backbone + tasks.

    Args:
        tasks: task name -> ``bevmtl.tasks.base.Task``; each is bound to the backbone's
            ``out_channels`` here (``Task.bind``: heads built from ``_partial_`` configs).
        backbone: shared feature extractor applied to the current frame ``bev[:, 0]``
            (``(B, C, H, W) -> dict of feature maps``), or ``None``.
    """

    def __init__(self, tasks: Mapping[str, nn.Module], backbone: nn.Module | None = None) -> None:
        super().__init__()
        if not tasks:
            raise ValueError("model.tasks is empty: select at least one task (e.g. task=[motion])")
        if backbone is not None and not isinstance(backbone, nn.Module):
            raise TypeError(
                f"model.backbone must be a module or None, got {type(backbone).__name__} "
                f"{backbone!r}: a backbone config without _target_ (backbone=none combined with "
                "a preset that sets backbone.* keys?)"
            )
        self.backbone = backbone
        channels: dict[str, int] | None = None
        if backbone is not None:
            channels = dict(cast(Mapping[str, int], backbone.out_channels))
        for name, task in tasks.items():
            if not callable(getattr(task, "bind", None)):
                raise TypeError(
                    f"model.tasks.{name}: {type(task).__name__} is not a bevmtl Task "
                    "(bevmtl.tasks.base.Task)"
                )
            cast("Task", task).bind(channels)  # heads get their input widths from the backbone
        self.tasks = nn.ModuleDict(dict(tasks))

    def named_tasks(self) -> Iterator[tuple[str, Task]]:
        """``(name, task)`` pairs, typed by the task contract."""
        for name, task in self.tasks.items():
            yield name, cast("Task", task)

    def set_decode_options(self, options: Mapping[str, Mapping[str, Any]]) -> None:
        """Per task name, decode options to change (``Task.set_decode_options``: thresholds,
        the operating point). ``ValueError`` (one line) for a name that is no task of the model,
        or an option its task does not have."""
        for name, opts in options.items():
            if name not in self.tasks:
                raise ValueError(f"no task {name!r}; the model has {sorted(self.tasks)}")
            cast("Task", self.tasks[name]).set_decode_options(opts)

    def data_requests(self) -> list[Any]:
        """Every task's ``DataRequest`` (``Task.data_request``), for ``BEVDataModule.request``."""
        return [task.data_request() for _, task in self.named_tasks()]

    def forward(self, batch: Mapping[str, Any]) -> dict[str, dict[str, torch.Tensor]]:
        """``batch["bev"]``: ``(B, T, C, H, W)``. Returns each task's raw output dict."""
        bev = batch["bev"]
        if bev.ndim != 5:
            raise ValueError(f"batch['bev'] must be (B, T, C, H, W), got {tuple(bev.shape)}")
        features = self.backbone(bev[:, 0]) if self.backbone is not None else None
        return {name: task(features, batch) for name, task in self.named_tasks()}
