"""Lightning callbacks of bevmtl."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytorch_lightning as pl
import torch
from pytorch_lightning.loggers import TensorBoardLogger

from bevmtl.viz import frames_rgb, mask_rgb, upscale

__all__ = ["BEVImageLogger"]


class BEVImageLogger(pl.Callback):
    """Logs a fixed set of validation windows to TensorBoard at the end of validation epochs.

    Each image is ``input | ground truth | prediction`` (paper Fig. 1 style, forward up): the
    frames t, t-1, t-2 as red, green, blue, then the motion masks (moving red, static grey).
    The windows are chosen once, evenly spaced over the validation split, so the same windows
    are compared epoch after epoch. Only rank 0 logs; without a TensorBoard logger it does nothing.

    Args:
        num_windows: how many validation windows to show.
        every_n_epochs: log every n-th validation epoch.
        task: the motion task's name in the model.
    """

    def __init__(self, num_windows: int = 4, every_n_epochs: int = 1, task: str = "motion") -> None:
        if num_windows < 1 or every_n_epochs < 1:
            raise ValueError("BEVImageLogger: num_windows and every_n_epochs must be >= 1")
        self.num_windows = num_windows
        self.every_n_epochs = every_n_epochs
        self.task = task

    def _writers(self, trainer: pl.Trainer) -> list[Any]:
        return [lg.experiment for lg in trainer.loggers if isinstance(lg, TensorBoardLogger)]

    def on_validation_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if trainer.sanity_checking or not trainer.is_global_zero:
            return
        if trainer.current_epoch % self.every_n_epochs:
            return
        writers = self._writers(trainer)
        datamodule = getattr(trainer, "datamodule", None)
        datasets = getattr(datamodule, "datasets", {})
        dataset = datasets.get("val")
        model = getattr(pl_module, "model", None)
        if not writers or dataset is None or len(dataset) == 0 or model is None:
            return
        if self.task not in model.tasks:
            return
        picks = np.unique(np.linspace(0, len(dataset) - 1, self.num_windows).round().astype(int))
        was_training = model.training
        model.eval()
        try:
            for k in picks.tolist():
                sample = dataset[k]
                with torch.no_grad():
                    batch = {"bev": sample["bev"][None].to(pl_module.device)}
                    logits = model(batch)[self.task]["logits"][0]
                pred = logits.argmax(0).cpu().numpy().astype(np.uint8)
                tiles = [frames_rgb(sample["bev"].numpy())]
                if "motion" in sample:
                    truth = sample["motion"].numpy().astype(np.uint8)
                    pred[truth == 255] = 255
                    tiles.append(mask_rgb(truth))
                tiles.append(mask_rgb(pred))
                gap = np.full((tiles[0].shape[0], 4, 3), 255, dtype=np.uint8)
                row = [t for tile in tiles for t in (tile, gap)][:-1]
                image = upscale(np.concatenate(row, axis=1), min_height=256)
                meta = sample["meta"]
                tag = f"val/{self.task}/bev_{meta['sequence']}_{meta['frame']:06d}"
                for writer in writers:
                    writer.add_image(tag, image, trainer.global_step, dataformats="HWC")
        finally:
            model.train(was_training)
