"""Lightning callbacks of bevmtl."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytorch_lightning as pl
from pytorch_lightning.loggers import TensorBoardLogger

try:  # pytorch-lightning >= 2.6
    from pytorch_lightning.callbacks import WeightAveraging as _Averaging
except ImportError:  # pragma: no cover - older Lightning: WeightEMA refuses to build
    _Averaging = pl.Callback  # type: ignore[misc,assignment]

from bevmtl.pictures import decode_sample, draw_tasks, outline_boxes
from bevmtl.viz import frames_rgb, upscale

__all__ = ["BEVImageLogger", "WeightEMA"]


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


class WeightEMA(_Averaging):
    """An exponential moving average of the weights, from epoch ``start_epoch`` on.

    Lightning's ``WeightAveraging`` keeps the average (parameters and BatchNorm buffers) beside
    the trained weights. After every ``update_every_n_steps``-th optimizer step of epoch
    ``start_epoch`` or later, ``average <- decay * average + (1 - decay) * weights``; the first
    update copies the weights, so the average never holds the initialisation's. Once it holds
    anything:

    * validation runs with the average (so the monitored metric and the best checkpoint are the
      average's, and so are the pictures of a ``BEVImageLogger`` listed before this callback, as
      ``callbacks=[default,ema]`` lists it);
    * every checkpoint's ``state_dict`` is the average, which is what ``bevmtl-eval``, ``-export``,
      ``-infer`` and ``load_model`` read; the trained weights go to ``current_model_state`` and
      the update count to ``averaging_state``, from which a resumed fit goes on exactly;
    * when fitting ends, the module keeps the average (``test_after_fit`` tests it).

    Before the first update (epochs before ``start_epoch``) validation, checkpoints and the end
    of fit use the trained weights as they are. Lightning's ``EMAWeightAveraging`` counts its
    start in optimizer steps, which depend on the data's size; an epoch is what a training
    config knows.

    Args:
        decay: weight the average keeps at each update, in (0, 1); it spans about
            ``1 / (1 - decay)`` updates (0.995: 200).
        start_epoch: the first epoch (0-based) whose steps update the average, >= 0.
        update_every_n_steps: update after every n-th optimizer step, >= 1.
    """

    def __init__(
        self, decay: float = 0.995, start_epoch: int = 1, update_every_n_steps: int = 1
    ) -> None:
        if _Averaging is pl.Callback:
            raise ImportError(
                f"WeightEMA needs pytorch-lightning >= 2.6 (its WeightAveraging); found "
                f"{pl.__version__}"
            )
        if not 0.0 < float(decay) < 1.0:
            raise ValueError(f"WeightEMA: decay must lie in (0, 1), got {decay!r}")
        if int(start_epoch) < 0 or int(update_every_n_steps) < 1:
            raise ValueError(
                "WeightEMA: start_epoch must be >= 0 and update_every_n_steps >= 1, got "
                f"{start_epoch!r} and {update_every_n_steps!r}"
            )
        from torch.optim.swa_utils import get_ema_multi_avg_fn

        super().__init__(multi_avg_fn=get_ema_multi_avg_fn(float(decay)))
        self.decay = float(decay)
        self.start_epoch = int(start_epoch)
        self.update_every_n_steps = int(update_every_n_steps)
        self._epoch = 0
        self._swapped = False

    def should_update(self, step_idx: int | None = None, epoch_idx: int | None = None) -> bool:
        """After optimizer step ``step_idx`` (0-based) of an epoch >= ``start_epoch``."""
        return (
            step_idx is not None
            and self._epoch >= self.start_epoch
            and step_idx % self.update_every_n_steps == 0
        )

    def averaged(self) -> bool:
        """Whether the average holds at least one update."""
        return self._average_model is not None and int(self._average_model.n_averaged) > 0

    def on_train_epoch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._epoch = trainer.current_epoch

    def on_validation_epoch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._swapped = self.averaged()
        if self._swapped:
            self._swap_models(pl_module)

    def on_validation_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if self._swapped:
            self._swap_models(pl_module)
            self._swapped = False

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if self.averaged():
            super().on_train_end(trainer, pl_module)

    def on_save_checkpoint(
        self, trainer: pl.Trainer, pl_module: pl.LightningModule, checkpoint: dict[str, Any]
    ) -> None:
        if self.averaged():
            super().on_save_checkpoint(trainer, pl_module, checkpoint)
