"""``bevmtl-eval``: score a checkpoint on a split, write official predictions, print a table.

    bevmtl-eval ckpt_path=outputs/train/<run>/checkpoints/last.ckpt
    bevmtl-eval ckpt_path=... data=semantickitti data.root=/data/semantickitti split=val

The model is rebuilt from the config stored in the checkpoint (``hparams["config"]``; the
checkpoint loads with ``torch.load(weights_only=True)`` and only allow-listed targets are built,
``bevmtl.checkpoint``). Predictions go to
``<predictions_dir>/sequences/NN/predictions/NNNNNN.label`` (9 static / 251 moving per point,
points outside the grid static), the layout semantic-kitti-api's ``evaluate_mos.py`` reads.
The metrics table is printed and saved as ``metrics.json`` and ``metrics.md``; ``plots/`` gets the
moving IoU per sequence and per frame, the confusion matrix and ``per_frame.csv``
(``bevmtl.report``).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import hydra
import torch
from omegaconf import DictConfig

from bevmtl.checkpoint import check_data, load_model, names, require_model_type
from bevmtl.cli.common import cli_errors
from bevmtl.config import build, register_resolvers
from bevmtl.errors import ConfigError
from bevmtl.fileio import atomic_write_text
from bevmtl.report import FrameStatsAccumulator, write_report

log = logging.getLogger("bevmtl.eval")

__all__ = ["evaluate", "main"]


def evaluate(cfg: DictConfig, keep: dict[str, Any] | None = None) -> dict[str, float]:
    """Run the evaluation described by ``cfg`` (see ``conf/eval.yaml``); returns the metrics.

    ``keep``, if given, receives the ``datamodule`` and ``module`` used (for callers that go on
    to draw or export).
    """
    import pytorch_lightning as pl

    from bevmtl.models.multitask import MultiTaskModel
    from bevmtl.training import BEVMTLModule

    datamodule = build(cfg.data)
    where = f"ckpt_path={cfg.ckpt_path}"
    model, ckpt_cfg = load_model(cfg.ckpt_path, trusted=names(cfg.get("trusted_targets")))
    require_model_type(model, MultiTaskModel, where)
    assert isinstance(model, MultiTaskModel)
    check_data(ckpt_cfg, datamodule, where)
    detection = (ckpt_cfg.get("tasks") or {}).get("detection")
    if detection and getattr(datamodule, "box_spec", False) is None:
        # the eval config has no tasks: take the detection classes from the checkpoint
        from bevmtl.data.datamodule import BoxSpec

        datamodule.box_spec = BoxSpec(
            tuple(detection["classes"]), datamodule.box_source, datamodule.min_box_points
        )
    module = BEVMTLModule(model, optimizer=torch.optim.SGD, run_config=ckpt_cfg)
    split = cfg.split
    if split not in datamodule.splits:
        raise ConfigError(f"split={split!r} is not one of data.splits {sorted(datamodule.splits)}")
    datamodule.test_split = split
    datamodule.batch_size = int(cfg.batch_size)
    trainer = pl.Trainer(
        accelerator=cfg.trainer.accelerator,
        devices=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
    )
    results = trainer.test(module, datamodule=datamodule, verbose=False)
    metrics = {k.replace("test/", f"{split}/", 1): float(v) for k, v in results[0].items()}
    root = Path(cfg.predictions_dir) if cfg.write_predictions else None
    n, stats = _write_predictions(module, datamodule, root)
    if root is not None:
        log.info("wrote %d prediction files under %s", n, root)
    out = Path(cfg.paths.output_dir)
    if len(stats):
        for path in write_report(stats, out / "plots"):
            log.info("wrote %s", path)
    else:
        log.info("split %s has no labelled motion frames: no plots written", split)
    table = _table(metrics)
    atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=2))
    atomic_write_text(out / "metrics.md", table + "\n")
    print(table)
    if keep is not None:
        keep.update(datamodule=datamodule, module=module)
    return metrics


def _write_predictions(
    module: Any, datamodule: Any, root: Path | None
) -> tuple[int, FrameStatsAccumulator]:
    """Run the model over the test split: per-frame BEV statistics of every labelled window,
    and, when ``root`` is given, one official ``.label`` file per window.

    Returns ``(number of .label files written, statistics)``.
    """
    from bevmtl.data.semantickitti import write_predictions
    from bevmtl.tasks.motion import points_from_cells

    stats = FrameStatsAccumulator()
    task = dict(module.model.tasks).get("motion")
    if task is None:
        return 0, stats
    module.eval()
    n = 0
    with torch.inference_mode():
        for batch in datamodule.test_dataloader():
            moving = task.decode(module.model(batch)["motion"])["moving"]
            labels = batch.get("motion")
            has = batch.get("has_motion")
            for b, meta in enumerate(batch["meta"]):
                if labels is not None and (has is None or bool(has[b])):
                    stats.add(meta["sequence"], meta["frame"], moving[b], labels[b])
                if root is None:
                    continue
                flags = points_from_cells(moving[b], batch["point_cells"][b])
                path = (
                    root
                    / "sequences"
                    / meta["sequence"]
                    / "predictions"
                    / f"{meta['frame']:06d}.label"
                )
                write_predictions(path, flags.cpu().numpy())
                n += 1
    return n, stats


def _table(metrics: dict[str, float]) -> str:
    rows = ["| metric | value |", "|---|---|"]
    rows += [f"| {k} | {v:.4f} |" for k, v in sorted(metrics.items())]
    return "\n".join(rows)


@hydra.main(version_base="1.3", config_path="pkg://bevmtl.conf", config_name="eval")
def main(cfg: DictConfig) -> None:
    with cli_errors("bevmtl-eval"):
        evaluate(cfg)


register_resolvers()

if __name__ == "__main__":
    main()
