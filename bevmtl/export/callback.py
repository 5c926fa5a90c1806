"""``ExportCallback``: the export hook at the end of fit (``bevmtl-train callbacks=export``)."""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import pytorch_lightning as pl
import torch

from bevmtl.export.pipeline import ExportOptions, ExportResult, export_checkpoint
from bevmtl.export.target import ExportTarget
from bevmtl.fileio import atomic_path

__all__ = ["ExportCallback"]

log = logging.getLogger("bevmtl.export")


class ExportCallback(pl.Callback):
    """Exports the best checkpoint when ``fit`` ends, on rank 0 only.

    The checkpoint is the best one of the ``ModelCheckpoint`` that monitors a metric (else the
    last one saved). Where fit saved none (``fast_dev_run``), the trained weights are written
    to ``<out_dir>/source.ckpt`` first, in the layout ``bevmtl-eval`` reads, and exported from
    there, so the manifest always names and hashes a checkpoint file. The training datamodule
    provides the grid, channels, T and the calibration/evaluation windows.

    Args:
        out_dir: the export folder.
        target: the deployment target (``conf/export/<name>.yaml``).
        options: export settings.
    """

    def __init__(
        self,
        out_dir: str | os.PathLike[str],
        target: ExportTarget | None = None,
        options: ExportOptions | None = None,
    ) -> None:
        self.out_dir = Path(out_dir)
        self.target = target or ExportTarget()
        self.options = options or ExportOptions()
        self.result: ExportResult | None = None

    def _checkpoint(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> Path:
        best = ""
        for cb in trainer.checkpoint_callbacks:
            path = getattr(cb, "best_model_path", "") if getattr(cb, "monitor", None) else ""
            best = best or path
        if not best:
            for cb in trainer.checkpoint_callbacks:
                best = best or getattr(cb, "last_model_path", "") or ""
        if best and Path(best).is_file():
            return Path(best)
        path = self.out_dir / "source.ckpt"
        state = {
            "state_dict": {k: v.detach().cpu() for k, v in pl_module.state_dict().items()},
            "hyper_parameters": dict(pl_module.hparams),
            "global_step": trainer.global_step,
            "epoch": trainer.current_epoch,
        }
        with atomic_path(path, suffix=".ckpt") as tmp:
            torch.save(state, tmp)
        return path

    def on_fit_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if not trainer.is_global_zero:
            return
        datamodule: Any = getattr(trainer, "datamodule", None)
        if datamodule is None or not hasattr(datamodule, "encoder"):
            log.warning("ExportCallback: no bevmtl datamodule attached to the trainer; no export")
            return
        ckpt = self._checkpoint(trainer, pl_module)
        log.info("exporting %s for %s to %s", ckpt, self.target.name, self.out_dir)
        self.result = export_checkpoint(ckpt, datamodule, self.out_dir, self.target, self.options)
        if self.result.table:
            log.info("exported variants:\n%s", self.result.table)
