"""``bevmtl.callbacks.WeightEMA``: the moving average of the weights, by hand and in a real run.

The hand-computed cases use a one-weight module whose loss is the weight itself, trained by SGD
with learning rate 1: every optimizer step lowers the weight by exactly 1, so the average after
any step follows from ``average <- decay * average + (1 - decay) * weight`` on paper.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
import torch

pl = pytest.importorskip("pytorch_lightning")
from bevmtl.callbacks import WeightEMA  # noqa: E402

if not hasattr(pl.callbacks, "WeightAveraging"):  # pragma: no cover
    pytest.skip("WeightEMA needs pytorch-lightning >= 2.6", allow_module_level=True)


class _OneWeight(pl.LightningModule):
    """``w`` starts at 10; the loss is ``w``, so SGD at lr 1 subtracts 1 per step."""

    def __init__(self) -> None:
        super().__init__()
        self.w = torch.nn.Parameter(torch.tensor([10.0]))
        self.seen: list[float] = []  # the weight each (non-sanity) validation epoch sees

    def training_step(self, batch: Any, batch_idx: int) -> torch.Tensor:
        return self.w.sum()

    def validation_step(self, batch: Any, batch_idx: int) -> None:
        if not self.trainer.sanity_checking:
            self.seen.append(float(self.w.detach()))

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.SGD(self.parameters(), lr=1.0)


def _loader(n: int) -> torch.utils.data.DataLoader:
    return torch.utils.data.DataLoader(torch.zeros(n, 1), batch_size=1)


def _fit(
    out: Path, epochs: int, ema: WeightEMA, ckpt: Path | None = None
) -> tuple[_OneWeight, list[Path]]:
    """Fit two steps an epoch, saving a checkpoint after every epoch into ``out``."""
    module = _OneWeight()
    saver = pl.callbacks.ModelCheckpoint(
        dirpath=out, filename="e{epoch}", auto_insert_metric_name=False, save_top_k=-1
    )
    trainer = pl.Trainer(
        max_epochs=epochs,
        callbacks=[ema, saver],
        logger=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        accelerator="cpu",
    )
    trainer.fit(module, _loader(2), _loader(1), ckpt_path=ckpt)
    return module, sorted(out.glob("e*.ckpt"))


def _w(state: dict[str, torch.Tensor]) -> float:
    return float(state["w"])


def test_average_by_hand_from_the_start_epoch_on(tmp_path: Path) -> None:
    # Epoch 0: w 10 -> 9 -> 8, no update (start_epoch 1): validation and the checkpoint see 8.
    # Epoch 1: w -> 7 (the first update copies: 7), w -> 6 (0.5 * 7 + 0.5 * 6 = 6.5).
    module, ckpts = _fit(tmp_path, 2, WeightEMA(decay=0.5, start_epoch=1))
    assert module.seen == [8.0, 6.5]
    assert float(module.w.detach()) == 6.5  # the end of fit keeps the average
    first = torch.load(ckpts[0], weights_only=True)
    assert _w(first["state_dict"]) == 8.0 and "current_model_state" not in first
    second = torch.load(ckpts[1], weights_only=True)
    assert _w(second["state_dict"]) == 6.5  # what bevmtl's tools read
    assert _w(second["current_model_state"]) == 6.0  # the trained weight, for resuming
    assert int(second["averaging_state"]["n_averaged"]) == 2


def test_every_n_steps_and_start_epoch_zero(tmp_path: Path) -> None:
    # start_epoch 0, every 2nd step (0-based step indices 0 and 2): w 9 (copy: 9), 8, 7
    # (0.5 * 9 + 0.5 * 7 = 8), 6: validation sees 9 after epoch 0 and 8 after epoch 1.
    module, _ = _fit(tmp_path, 2, WeightEMA(decay=0.5, start_epoch=0, update_every_n_steps=2))
    assert module.seen == [9.0, 8.0]
    assert float(module.w.detach()) == 8.0


def test_a_fit_that_ends_before_the_start_epoch_keeps_its_weights(tmp_path: Path) -> None:
    module, ckpts = _fit(tmp_path, 1, WeightEMA(decay=0.5, start_epoch=3))
    assert module.seen == [8.0] and float(module.w.detach()) == 8.0
    assert _w(torch.load(ckpts[0], weights_only=True)["state_dict"]) == 8.0


def test_equals_lightnings_ema_started_at_the_same_step(tmp_path: Path) -> None:
    # Lightning's EMAWeightAveraging counts its start in optimizer steps (0-based step index 2
    # is the first step of epoch 1 at two steps an epoch); the averages must agree, while its
    # first validation sees the never-updated copy of the initial weight (10) instead of 8.
    ours, _ = _fit(tmp_path / "ours", 3, WeightEMA(decay=0.75, start_epoch=1))
    lightning = pl.callbacks.EMAWeightAveraging(decay=0.75, update_starting_at_step=2)
    theirs, _ = _fit(tmp_path / "theirs", 3, lightning)
    assert ours.seen[1:] == pytest.approx(theirs.seen[1:], abs=1e-6)
    assert float(ours.w.detach()) == pytest.approx(float(theirs.w.detach()), abs=1e-6)
    assert ours.seen[0] == 8.0 and theirs.seen[0] == 10.0


def test_resuming_goes_on_exactly(tmp_path: Path) -> None:
    # Epoch 2 after the hand case: w -> 5 (0.5 * 6.5 + 0.5 * 5 = 5.75), w -> 4 (4.875).
    whole, _ = _fit(tmp_path / "whole", 3, WeightEMA(decay=0.5, start_epoch=1))
    _, ckpts = _fit(tmp_path / "part", 2, WeightEMA(decay=0.5, start_epoch=1))
    resumed, _ = _fit(tmp_path / "resumed", 3, WeightEMA(decay=0.5, start_epoch=1), ckpts[1])
    assert whole.seen == [8.0, 6.5, 4.875]
    assert resumed.seen == [4.875]
    assert float(resumed.w.detach()) == float(whole.w.detach()) == 4.875


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"decay": 1.0}, "decay must lie in"),
        ({"decay": 0.0}, "decay must lie in"),
        ({"start_epoch": -1}, "start_epoch must be >= 0"),
        ({"update_every_n_steps": 0}, "update_every_n_steps"),
    ],
)
def test_refusals(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        WeightEMA(**kwargs)


def test_a_run_with_callbacks_ema_validates_and_saves_the_average(
    tiny_root: Path, tmp_path: Path, train_cfg: Any, evaluate_tiny: Any
) -> None:
    from bevmtl.checkpoint import load_model
    from bevmtl.cli.train import train

    out = tmp_path / "run"
    metrics = train(
        train_cfg(
            tiny_root,
            out,
            "test_after_fit=false",
            "trainer.limit_train_batches=null",
            "trainer.limit_val_batches=null",
            "trainer.max_epochs=3",
            "callbacks=[default,ema]",
            "callbacks.weight_ema.decay=0.5",
        )
    )
    ckpt = out / "checkpoints" / "last.ckpt"
    raw = torch.load(ckpt, map_location="cpu", weights_only=True)
    assert int(raw["averaging_state"]["n_averaged"]) == 2 * 3  # epochs 1 and 2, 3 steps each
    trained, average = raw["current_model_state"], raw["state_dict"]
    assert trained.keys() == average.keys()
    assert any(not torch.equal(trained[k], average[k]) for k in average)
    # load_model builds the average
    model, _ = load_model(ckpt)
    key = next(k for k in average if average[k].is_floating_point())
    assert torch.equal(model.state_dict()[key.removeprefix("model.")], average[key])
    # the last validation ran with the average that was saved: bevmtl-eval reproduces it
    scores = evaluate_tiny(tiny_root, ckpt, tmp_path / "eval")
    assert scores["val/motion/loss"] == pytest.approx(metrics["val/motion/loss"], rel=1e-5)
