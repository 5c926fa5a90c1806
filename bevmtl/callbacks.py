"""Lightning callbacks of bevmtl."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytorch_lightning as pl
from pytorch_lightning.loggers import TensorBoardLogger

from bevmtl.pictures import decode_sample, draw_tasks, outline_boxes
from bevmtl.viz import frames_rgb, upscale

__all__ = ["BEVImageLogger"]


class BEVImageLogger(pl.Callback):
    """Logs a fixed set of validation windows to TensorBoard at the end of validation epochs.

    One image per task and window, ``val/<task>/bev_<seq>_<frame>`` (paper Fig. 1 style, forward
    up): the frames t, t-1, t-2 as red, green, blue, then the panels the task draws of its
    prediction and labels (``Task.draw``; motion segmentation: ground truth, prediction,
    errors), with the task's boxes (detection: ground truth white, predicted yellow) outlined
    on every tile. A task that draws nothing gets no image. The windows are chosen once, evenly
    spaced over the validation split, so the same windows are compared epoch after epoch. Only
    rank 0 logs; without a TensorBoard logger it does nothing.

    Args:
        num_windows: how many validation windows to show.
        every_n_epochs: log every n-th validation epoch.
    """

    def __init__(self, num_windows: int = 4, every_n_epochs: int = 1) -> None:
        if num_windows < 1 or every_n_epochs < 1:
            raise ValueError("BEVImageLogger: num_windows and every_n_epochs must be >= 1")
        self.num_windows = num_windows
        self.every_n_epochs = every_n_epochs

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
        grid = getattr(datamodule, "grid", None)
        picks = np.unique(np.linspace(0, len(dataset) - 1, self.num_windows).round().astype(int))
        was_training = model.training
        model.eval()
        try:
            for k in picks.tolist():
                sample = dataset[k]
                frames = frames_rgb(sample["bev"].numpy())
                meta = sample["meta"]
                for name, drawing in draw_tasks(model, sample, decode_sample(model, sample)):
                    if not drawing.panels and not drawing.boxes:
                        continue
                    tiles = [frames, *(image for _, image in drawing.panels)]
                    if grid is not None:
                        tiles = [outline_boxes(t, drawing.boxes, grid) for t in tiles]
                    gap = np.full((tiles[0].shape[0], 4, 3), 255, dtype=np.uint8)
                    row = [t for tile in tiles for t in (tile, gap)][:-1]
                    image = upscale(np.concatenate(row, axis=1), min_height=256)
                    tag = f"val/{name}/bev_{meta['sequence']}_{meta['frame']:06d}"
                    for writer in writers:
                        writer.add_image(tag, image, trainer.global_step, dataformats="HWC")
        finally:
            model.train(was_training)
