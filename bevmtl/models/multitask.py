"""The multi-task model: an optional shared backbone and a ``ModuleDict`` of tasks.

``forward(batch)`` returns ``{task_name: raw outputs}`` for every task, the same in training and
evaluation (DESIGN.md §4). Tasks that take the backbone's features receive them; the LiMoSeg
motion task alone needs no backbone (its per-frame encoders are its own), so ``backbone`` may be
``None``.

Test-time mirroring (``set_test_time_augmentation("mirror", grid)``, off by default and never
in training mode): ``forward`` runs the windows and their mirror images across the grid's centre
line (BEV columns reversed, y -> -y in the LiDAR frame) as one batch of ``2B`` and returns each
task's ``Task.merge_mirrored`` of the two views, in the raw-output format its ``decode`` reads.
It costs twice the network's time, and it is part of an exported graph.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import TYPE_CHECKING, Any, cast

import torch
from torch import nn

if TYPE_CHECKING:
    from bevmtl.geometry import BEVGrid
    from bevmtl.tasks.base import Task

__all__ = ["TEST_TIME_AUGMENTATIONS", "MultiTaskModel"]

#: ``MultiTaskModel.set_test_time_augmentation`` modes: ``none``, or ``mirror`` (average the
#: window with its mirror image across the grid's centre line).
TEST_TIME_AUGMENTATIONS: tuple[str, ...] = ("none", "mirror")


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
        #: ``TEST_TIME_AUGMENTATIONS`` mode of ``forward`` outside training (an inference
        #: setting, not part of the ``state_dict``).
        self.test_time_augmentation = "none"

    @property
    def device(self) -> torch.device:
        """Where the parameters are (the CPU for a model without any)."""
        param = next(self.parameters(), None)
        return param.device if param is not None else torch.device("cpu")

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

    def set_test_time_augmentation(self, mode: str, grid: BEVGrid | None = None) -> None:
        """Select ``forward``'s test-time augmentation (see the module docstring).

        ``mirror`` needs the model's ``grid`` to check that it is symmetric about the sensor's
        x axis (``y_range == [-a, a]``), so that the mirror image of a window is a window the
        sensor could have seen, and every task to state a mirror rule (``Task.merge_mirrored``).
        ``ValueError`` (one line) otherwise, or for an unknown mode.
        """
        if mode not in TEST_TIME_AUGMENTATIONS:
            raise ValueError(
                f"test-time augmentation {mode!r}: expected one of {list(TEST_TIME_AUGMENTATIONS)}"
            )
        if mode == "mirror":
            if grid is None:
                raise ValueError("test-time augmentation 'mirror' needs the model's grid")
            low, high = grid.y_range
            if abs(low + high) > 1e-9:
                raise ValueError(
                    f"test-time augmentation 'mirror' needs a grid symmetric about y = 0, got "
                    f"y_range [{low}, {high}]: its mirror image is not a view the sensor has"
                )
            lacking = [
                f"{n} ({type(t).__name__})" for n, t in self.named_tasks() if not t.mirrors()
            ]
            if lacking:
                raise ValueError(
                    f"test-time augmentation 'mirror': task(s) {', '.join(lacking)} state no "
                    "mirror rule (Task.merge_mirrored)"
                )
        self.test_time_augmentation = mode

    def data_requests(self) -> list[Any]:
        """Every task's ``DataRequest`` (``Task.data_request``), for ``BEVDataModule.request``."""
        return [task.data_request() for _, task in self.named_tasks()]

    def forward(self, batch: Mapping[str, Any]) -> dict[str, dict[str, torch.Tensor]]:
        """``batch["bev"]``: ``(B, T, C, H, W)``. Returns each task's raw output dict."""
        bev = batch["bev"]
        if bev.ndim != 5:
            raise ValueError(f"batch['bev'] must be (B, T, C, H, W), got {tuple(bev.shape)}")
        if self.training or self.test_time_augmentation == "none":
            return self._raw(bev, batch)
        # "mirror": both views in one batch. Tasks see only the windows of the doubled batch
        # (other per-sample entries are not mirrored), and their maps' columns are reversed
        # back before the task merges the views.
        n = bev.shape[0]
        both = torch.cat([bev, bev.flip(-1)], dim=0)
        raw = self._raw(both, {"bev": both})
        out: dict[str, dict[str, torch.Tensor]] = {}
        for name, task in self.named_tasks():
            plain = {k: v[:n] for k, v in raw[name].items()}
            mirrored = {k: v[n:].flip(-1) for k, v in raw[name].items()}
            out[name] = task.merge_mirrored(plain, mirrored)
        return out

    def _raw(
        self, bev: torch.Tensor, batch: Mapping[str, Any]
    ) -> dict[str, dict[str, torch.Tensor]]:
        """Every task's raw outputs of ``bev (B, T, C, H, W)``, one network pass."""
        features = self.backbone(bev[:, 0]) if self.backbone is not None else None
        return {name: task(features, batch) for name, task in self.named_tasks()}
