"""The multi-task model: an optional shared backbone and a ``ModuleDict`` of tasks.

``forward(batch)`` returns ``{task_name: raw outputs}`` for every task, the same in training and
evaluation (DESIGN.md §4). Tasks that take the backbone's features receive them; the LiMoSeg
motion task alone needs no backbone (its per-frame encoders are its own), so ``backbone`` may be
``None``.

Test-time augmentation (``set_test_time_augmentation(mode, grid)``, off by default and never in
training mode) runs each window in several views as one batch and returns, per task, its merge of
them, in the raw-output format its ``decode`` reads:

* ``mirror``: the window and its mirror image across the grid's centre line (BEV columns
  reversed, y -> -y in the LiDAR frame), merged by ``Task.merge_mirrored``; twice the network's
  time.
* ``shift``: the window and the window moved by one cell along both grid axes (content of cell
  ``(r, c)`` at ``(r + 1, c + 1)``; the first row and column empty), merged by
  ``Task.merge_shifted``. A strided encoder sees the shifted window at the other phase of each
  of its stride-2 steps, so the two views are two different samplings of the same scene; twice
  the network's time.
* ``mirror_shift``: both, four views (plain, mirrored, shifted, shifted then mirrored); four
  times the network's time.

An exported graph holds its views (``bevmtl-export tta=``).
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import TYPE_CHECKING, Any, cast

import torch
from torch import nn

if TYPE_CHECKING:
    from bevmtl.geometry import BEVGrid
    from bevmtl.tasks.base import Task

__all__ = ["TEST_TIME_AUGMENTATIONS", "MultiTaskModel", "shift_cells", "unshift_cells"]

#: ``MultiTaskModel.set_test_time_augmentation`` modes (see the module docstring).
TEST_TIME_AUGMENTATIONS: tuple[str, ...] = ("none", "mirror", "shift", "mirror_shift")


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

        A mode with ``mirror`` needs the model's ``grid`` to check that it is symmetric about
        the sensor's x axis (``y_range == [-a, a]``), so that the mirror image of a window is a
        window the sensor could have seen, and every task to state a mirror rule
        (``Task.merge_mirrored``); one with ``shift``, every task to state a shift rule
        (``Task.merge_shifted``). ``ValueError`` (one line) otherwise, or for an unknown mode.
        """
        if mode not in TEST_TIME_AUGMENTATIONS:
            raise ValueError(
                f"test-time augmentation {mode!r}: expected one of {list(TEST_TIME_AUGMENTATIONS)}"
            )
        if "mirror" in mode:
            if grid is None:
                raise ValueError(f"test-time augmentation {mode!r} needs the model's grid")
            low, high = grid.y_range
            if abs(low + high) > 1e-9:
                raise ValueError(
                    f"test-time augmentation {mode!r} needs a grid symmetric about y = 0, got "
                    f"y_range [{low}, {high}]: its mirror image is not a view the sensor has"
                )
        rules = (("mirror", "merge_mirrored", "mirrors"), ("shift", "merge_shifted", "shifts"))
        for part, method, states in rules:
            if part not in mode:
                continue
            lacking = [
                f"{n} ({type(t).__name__})"
                for n, t in self.named_tasks()
                if not getattr(t, states)()
            ]
            if lacking:
                raise ValueError(
                    f"test-time augmentation {mode!r}: task(s) {', '.join(lacking)} state no "
                    f"{part} rule (Task.{method})"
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
        mode = self.test_time_augmentation
        if self.training or mode == "none":
            return self._raw(bev, batch)
        # Every view in one batch: [plain (, shifted)] then, with the mirror, the mirror image
        # of each. Tasks see only the windows of the enlarged batch (other per-sample entries
        # are not augmented); each view's maps are put back onto the plain window's cells
        # before the task merges the views, the mirror first.
        n = bev.shape[0]
        views = torch.cat([bev, shift_cells(bev)], dim=0) if "shift" in mode else bev
        if "mirror" in mode:
            views = torch.cat([views, views.flip(-1)], dim=0)
        raw = self._raw(views, {"bev": views})
        out: dict[str, dict[str, torch.Tensor]] = {}
        for name, task in self.named_tasks():
            maps = raw[name]
            if "mirror" in mode:
                m = 2 * n if "shift" in mode else n  # the unmirrored views
                plain = {k: v[:m] for k, v in maps.items()}
                mirrored = {k: v[m:].flip(-1) for k, v in maps.items()}
                maps = task.merge_mirrored(plain, mirrored)
            if "shift" in mode:
                _on_input_cells(maps, bev.shape[-2:], name)
                plain = {k: v[:n] for k, v in maps.items()}
                shifted = {
                    k: unshift_cells(v[n:], plain[k], f"{name}/{k}") for k, v in maps.items()
                }
                maps = task.merge_shifted(plain, shifted)
            out[name] = maps
        return out

    def _raw(
        self, bev: torch.Tensor, batch: Mapping[str, Any]
    ) -> dict[str, dict[str, torch.Tensor]]:
        """Every task's raw outputs of ``bev (B, T, C, H, W)``, one network pass."""
        features = self.backbone(bev[:, 0]) if self.backbone is not None else None
        return {name: task(features, batch) for name, task in self.named_tasks()}


def _on_input_cells(maps: Mapping[str, torch.Tensor], cells: Any, task: str) -> None:
    """``ValueError`` unless every raw map of ``task`` is on the input's ``cells`` ``(H, W)``:
    a one-cell shift of the input is a whole-cell shift of a map only at stride 1."""
    for key, value in maps.items():
        if tuple(value.shape[-2:]) != tuple(cells):
            raise ValueError(
                f"test-time shift: {task}/{key} is {tuple(value.shape[-2:])} cells, not the "
                f"input's {tuple(cells)}: a one-cell shift of the input moves it by a fraction "
                "of a cell"
            )


def shift_cells(bev: torch.Tensor) -> torch.Tensor:
    """``bev (..., H, W)`` moved by one cell along both grid axes: cell ``(r, c)`` of the result
    holds cell ``(r - 1, c - 1)`` of ``bev`` (in the LiDAR frame, the scene moved by one cell in
    +x and +y); row 0 and column 0 are empty (zero, as the rasteriser leaves a cell without
    points), and ``bev``'s last row and column drop out. Slices and zeros joined, not a pad:
    an exported graph keeps every dimension static (ONNX's Pad takes its widths as a tensor)."""
    down = torch.cat([torch.zeros_like(bev[..., :1, :]), bev[..., :-1, :]], dim=-2)
    return torch.cat([torch.zeros_like(down[..., :1]), down[..., :-1]], dim=-1)


def unshift_cells(shifted: torch.Tensor, plain: torch.Tensor, what: str = "") -> torch.Tensor:
    """A map ``(B, ., H, W)`` computed from ``shift_cells`` of the windows, put back onto their
    cells: cell ``(r, c)`` takes ``shifted``'s ``(r + 1, c + 1)``. The last row and column,
    which the shifted view did not see, take ``plain``'s values (the plain view's map of the
    same windows), so that merging the two there repeats the plain view. Both must be on the
    input's cells (stride 1); ``ValueError`` naming ``what`` (``task/key``) where their shapes
    differ."""
    if shifted.shape != plain.shape or shifted.ndim < 2:
        raise ValueError(
            f"test-time shift: {what}: the shifted view's map {tuple(shifted.shape)} differs "
            f"from the plain view's {tuple(plain.shape)}"
        )
    top = torch.cat([shifted[..., 1:, 1:], plain[..., :-1, -1:]], dim=-1)
    return torch.cat([top, plain[..., -1:, :]], dim=-2)
