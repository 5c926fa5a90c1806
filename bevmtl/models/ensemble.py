"""An ensemble of trained models that runs, decodes and exports as one ``MultiTaskModel``.

``ModelEnsemble(members)`` runs every member on the same windows and returns, per task, the
task's ``Task.merge_views`` of the members' raw outputs (the motion task averages the moving
and static probabilities), in the raw-output format the task's ``decode`` reads. Everything
that takes a ``MultiTaskModel`` takes it: evaluation, streaming inference, pictures, export
(the graph holds every member) and test-time mirroring (each view is the ensemble's).

Why: a network trained on synthetic data is sure of some real clutter, and which clutter
differs from one training seed to another. Averaging the members' probabilities keeps what
they agree on. Its cost is the members' summed time.

Members must share task names and task classes (``merge_views`` is the first member's rule);
what they were trained on (grid, channels, T, label rule) is checked where they are loaded
(``bevmtl.checkpoint.load_model`` with several paths). Decoding, metrics and prediction files
are the first member's tasks'; ``set_decode_options`` sets every member's, since some options
act in a task's forward pass (the motion task's ``static_without_past``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, cast

import torch
from torch import nn

from bevmtl.models.multitask import MultiTaskModel

__all__ = ["ModelEnsemble"]


class ModelEnsemble(MultiTaskModel):
    """Several ``MultiTaskModel`` members as one model (module docstring).

    Args:
        members: at least two models with the same task names, each task of the same class in
            every member, and every task stating a view rule (``Task.merge_views``).

    Raises:
        ValueError: (one line) fewer than two members, a member that is no ``MultiTaskModel``
            (an ensemble of ensembles is refused too: pass the members), tasks that differ, or
            a task without a view rule.
    """

    def __init__(self, members: Sequence[MultiTaskModel]) -> None:
        # MultiTaskModel.__init__ would bind fresh tasks; the members' are bound already.
        nn.Module.__init__(self)
        members = list(members)
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least two models, got {len(members)}")
        for i, member in enumerate(members):
            if not isinstance(member, MultiTaskModel) or isinstance(member, ModelEnsemble):
                raise ValueError(
                    f"ensemble member {i} is a {type(member).__name__}, not a bevmtl MultiTaskModel"
                )
        first = {name: type(task) for name, task in members[0].named_tasks()}
        for i, member in enumerate(members[1:], start=1):
            own = {name: type(task) for name, task in member.named_tasks()}
            if own != first:
                raise ValueError(
                    f"ensemble member {i} has tasks "
                    f"{ {n: t.__name__ for n, t in own.items()} }, member 0 "
                    f"{ {n: t.__name__ for n, t in first.items()} }: members must have the "
                    "same tasks"
                )
        lacking = [f"{n} ({t.__name__})" for n, t in first.items() if not t.ensembles()]
        if lacking:
            raise ValueError(
                f"ensemble: task(s) {', '.join(lacking)} state no rule for merging views "
                "(Task.merge_views)"
            )
        self.members = nn.ModuleList(members)
        self.test_time_augmentation = "none"

    @property
    def tasks(self) -> nn.ModuleDict:  # type: ignore[override]
        """The first member's tasks: they decode, score and write the merged outputs."""
        return cast(MultiTaskModel, self.members[0]).tasks

    @property
    def backbone(self) -> nn.Module | None:  # type: ignore[override]
        """None: each member runs its own backbone (an ensemble has no shared one)."""
        return None

    def __len__(self) -> int:
        return len(self.members)

    def set_decode_options(self, options: Mapping[str, Mapping[str, Any]]) -> None:
        """Every member's (``MultiTaskModel.set_decode_options``)."""
        for member in self.members:
            cast(MultiTaskModel, member).set_decode_options(options)

    def _raw(
        self, bev: torch.Tensor, batch: Mapping[str, Any]
    ) -> dict[str, dict[str, torch.Tensor]]:
        """Per task, ``merge_views`` of every member's raw outputs of ``bev (B, T, C, H, W)``."""
        views = [cast(MultiTaskModel, m)._raw(bev, batch) for m in self.members]
        tasks = self.named_tasks()
        return {name: task.merge_views([v[name] for v in views]) for name, task in tasks}
