"""The LightningModule: one shared step over a built ``MultiTaskModel``.

It defines no layers (DESIGN.md §4). Per step it asks every task for its targets, skips tasks
whose labels the batch lacks (no loss, no metric), sums ``task_weight * sum(term losses)``, and
logs each term as ``<stage>/<task>/<term>`` and the metrics as ``<stage>/<task>/<metric>``.
Optimizer and scheduler come from config as factories (Hydra ``_partial_: true``).
Only plain Python values go into ``hparams``, so checkpoints load with
``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import pytorch_lightning as pl
import torch
from torch import nn

from bevmtl.models.multitask import MultiTaskModel

__all__ = ["BEVMTLModule"]

OptimizerFactory = Callable[[Iterable[nn.Parameter]], torch.optim.Optimizer]
SchedulerFactory = Callable[[torch.optim.Optimizer], Any]


class BEVMTLModule(pl.LightningModule):
    """Training system around a built model.

    Args:
        model: the ``MultiTaskModel``.
        optimizer: ``params -> Optimizer`` factory.
        scheduler: optional ``optimizer -> LR scheduler`` factory, stepped every
            ``scheduler_interval``.
        task_weights: task name -> loss weight (default 1 for each task).
        scheduler_interval: ``"epoch"`` or ``"step"``.
        run_config: the resolved run config as a plain dict, stored in ``hparams`` (and thus in
            every checkpoint) so that evaluation and export can rebuild the model.
    """

    def __init__(
        self,
        model: MultiTaskModel,
        optimizer: OptimizerFactory,
        scheduler: SchedulerFactory | None = None,
        task_weights: Mapping[str, float] | None = None,
        scheduler_interval: str = "epoch",
        run_config: dict[str, Any] | None = None,
    ) -> None:
        super().__init__()
        self.model = model
        self.optimizer_factory = optimizer
        self.scheduler_factory = scheduler
        weights = dict(task_weights or {})
        unknown = set(weights) - set(model.tasks)
        if unknown:
            raise ValueError(
                f"task_weights names unknown tasks {sorted(unknown)}; tasks: {list(model.tasks)}"
            )
        self.task_weights = {name: float(weights.get(name, 1.0)) for name in model.tasks}
        if scheduler_interval not in ("epoch", "step"):
            raise ValueError(
                f"scheduler_interval must be 'epoch' or 'step', got {scheduler_interval!r}"
            )
        self.scheduler_interval = scheduler_interval
        self.save_hyperparameters({"config": run_config or {}, "task_weights": self.task_weights})

    # ------------------------------------------------------------------ set-up

    def setup(self, stage: str) -> None:
        """Hand the training split's class frequencies to tasks that weight their loss."""
        dm = getattr(self.trainer, "datamodule", None)
        if stage != "fit" or dm is None or not hasattr(dm, "class_frequencies"):
            return
        freqs = dm.class_frequencies()
        for _, task in self.model.named_tasks():
            setter = getattr(task, "set_class_frequencies", None)
            if setter is not None:
                setter(freqs)

    def configure_optimizers(self) -> Any:
        opt = self.optimizer_factory(self.model.parameters())
        if self.scheduler_factory is None:
            return opt
        sched = self.scheduler_factory(opt)
        return {
            "optimizer": opt,
            "lr_scheduler": {"scheduler": sched, "interval": self.scheduler_interval},
        }

    # ------------------------------------------------------------------ steps

    def forward(self, batch: Mapping[str, Any]) -> dict[str, dict[str, torch.Tensor]]:
        return self.model(batch)

    def _step(self, batch: dict[str, Any], stage: str) -> torch.Tensor:
        outputs = self.model(batch)
        batch_size = int(batch["bev"].shape[0])
        total = batch["bev"].new_zeros(())
        for name, task in self.model.named_tasks():
            targets = task.build_targets(batch)
            out = outputs[name]
            if targets is None:
                # Keep every parameter in the graph (DDP needs it) without changing the loss.
                total = total + 0.0 * sum(v.sum() for v in out.values())
                continue
            terms = task.loss(out, targets)
            task_loss = sum(terms.values(), batch["bev"].new_zeros(()))
            total = total + self.task_weights[name] * task_loss
            logs = {f"{stage}/{name}/{k}": v.detach() for k, v in terms.items()}
            logs[f"{stage}/{name}/loss"] = task_loss.detach()
            self.log_dict(logs, on_step=stage == "train", on_epoch=True, batch_size=batch_size)
            if stage != "train" or getattr(task, "metrics_on_train", True):
                task.update_metrics(stage, out, targets)
                stage_metrics = task.metrics[stage] if getattr(task, "metrics", None) else {}
                for metric_name, metric in stage_metrics.items():
                    self.log(
                        f"{stage}/{name}/{metric_name}",
                        metric,
                        on_step=False,
                        on_epoch=True,
                        batch_size=batch_size,
                    )
        self.log(
            f"{stage}/loss",
            total.detach(),
            on_step=stage == "train",
            on_epoch=True,
            prog_bar=True,
            batch_size=batch_size,
        )
        return total

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor:
        return self._step(batch, "train")

    def _log_summaries(self, stage: str) -> None:
        """Compute, log and reset the dict-valued epoch metrics of every task (detection AP).

        Every rank calls this (``compute`` synchronises the metric states across DDP ranks),
        so each logs the same values: no ``sync_dist`` needed.
        """
        for name, task in self.model.named_tasks():
            summaries = getattr(task, "summary_metrics", None)
            if summaries is None or stage not in summaries:
                continue
            if stage == "train" and not getattr(task, "metrics_on_train", True):
                continue
            for metric in summaries[stage].values():
                # Computed even where this rank saw no sample of the task (a mixed dataset):
                # compute() is a collective under DDP, so every rank must take part.
                with warnings.catch_warnings():
                    warnings.filterwarnings("ignore", message=".*compute.*before.*update.*")
                    values = metric.compute()
                self.log_dict({f"{stage}/{name}/{k}": v for k, v in values.items()})
                metric.reset()

    def on_train_epoch_end(self) -> None:
        self._log_summaries("train")

    def on_validation_epoch_end(self) -> None:
        self._log_summaries("val")

    def on_test_epoch_end(self) -> None:
        self._log_summaries("test")

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        self._step(batch, "val")

    def test_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        self._step(batch, "test")

    def predict_step(self, batch: dict[str, Any], batch_idx: int) -> dict[str, Any]:
        outputs = self.model(batch)
        return {name: task.decode(outputs[name]) for name, task in self.model.named_tasks()}
