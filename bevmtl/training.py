"""The LightningModule: one shared step over a built ``MultiTaskModel``.

It defines no layers (DESIGN.md §4). Per step it asks every task for its targets, skips tasks
whose labels the batch lacks (no loss, no metric), sums ``task_weight * sum(term losses)``, and
logs each term as ``<stage>/<task>/<term>`` and the metrics as ``<stage>/<task>/<metric>``.
Optimizer and scheduler come from config as factories (Hydra ``_partial_: true``).
Only plain Python values go into ``hparams``, so checkpoints load with
``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import os
import socket
import warnings
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import pytorch_lightning as pl
import torch
from lightning_fabric.plugins.io.torch_io import TorchCheckpointIO
from torch import nn

from bevmtl.models.multitask import MultiTaskModel

__all__ = ["AtomicCheckpointIO", "BEVMTLModule", "remove_stale_temporaries"]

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
        """Let every task read the training data's statistics (``Task.prepare_fit``), and make
        the metric collections before Lightning moves the model to its device."""
        for _, task in self.model.named_tasks():
            task.metrics_for("train")
        dm = getattr(self.trainer, "datamodule", None)
        if stage != "fit" or dm is None:
            return
        for _, task in self.model.named_tasks():
            task.prepare_fit(dm)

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
            if stage != "train" or task.metrics_on_train:
                task.update_metrics(stage, out, targets)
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
        """Compute, log and reset every task's metrics of ``stage`` (``Task.summarize``).

        Every rank calls this (``compute`` synchronises the metric states across DDP ranks),
        so each logs the same values: no ``sync_dist`` needed. A task that saw no sample with
        its labels on this rank still takes part (a mixed dataset).
        """
        for name, task in self.model.named_tasks():
            if stage == "train" and not task.metrics_on_train:
                continue
            metrics = task.metrics_for(stage)
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message=".*compute.*before.*update.*")
                values = task.summarize(metrics)
            self.log_dict({f"{stage}/{name}/{k}": v.float() for k, v in values.items()})
            metrics.reset()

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
        """Every task's batched ``decode``; per sample, ``Task.refine`` with the sample's
        points (``point_cells``, ``point_z``) gives what evaluation and streaming output."""
        outputs = self.model(batch)
        return {name: task.decode(outputs[name]) for name, task in self.model.named_tasks()}


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning checkpoint I/O that never leaves a truncated checkpoint or unpickles one.

    ``save_checkpoint`` writes ``.<name>.<host>.<pid>.tmp`` beside the target, fsyncs it and
    renames it onto the target (``os.replace``: atomic on one filesystem), so a process killed
    mid-save leaves the previous checkpoint intact. Temporary files that such a kill left behind
    (this host, a process that no longer runs) are removed by the next save in that folder.
    ``load_checkpoint`` always reads with ``weights_only=True``: a resumed or tested checkpoint
    cannot run code.
    """

    def save_checkpoint(
        self, checkpoint: dict[str, Any], path: Any, storage_options: Any | None = None
    ) -> None:
        if storage_options is not None:
            raise TypeError(
                "AtomicCheckpointIO.save_checkpoint takes no storage_options, got "
                f"{storage_options!r}"
            )
        final = Path(path)
        final.parent.mkdir(parents=True, exist_ok=True)
        remove_stale_temporaries(final.parent)
        tmp = final.with_name(f".{final.name}.{_HOST}.{os.getpid()}.tmp")
        try:
            with open(tmp, "wb") as f:
                torch.save(checkpoint, f)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, final)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise

    def load_checkpoint(
        self, path: Any, map_location: Any | None = None, weights_only: bool | None = None
    ) -> dict[str, Any]:
        return super().load_checkpoint(path, map_location=map_location, weights_only=True)


_HOST = socket.gethostname().replace(".", "_") or "host"


def remove_stale_temporaries(folder: Path) -> list[Path]:
    """Delete ``.*.<host>.<pid>.tmp`` checkpoint temporaries of dead processes of this host."""
    removed = []
    for tmp in folder.glob(f".*.{_HOST}.*.tmp"):
        pid_text = tmp.name.rsplit(".", 2)[-2]
        if not pid_text.isdigit() or int(pid_text) == os.getpid():
            continue
        try:
            os.kill(int(pid_text), 0)
        except ProcessLookupError:
            tmp.unlink(missing_ok=True)
            removed.append(tmp)
        except PermissionError:  # alive, another user's
            continue
    return removed
