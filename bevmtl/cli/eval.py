"""``bevmtl-eval``: score a checkpoint on a split, write official predictions, print a table.

    bevmtl-eval ckpt_path=outputs/train/<run>/checkpoints/last.ckpt
    bevmtl-eval ckpt_path=... data=semantickitti data.root=/data/semantickitti split=val

The model is rebuilt from the config stored in the checkpoint (``hparams["config"]``; the
checkpoint loads with ``torch.load(weights_only=True)`` and only allow-listed targets are built,
``bevmtl.checkpoint``); the grid, channels, T and label rule are the checkpoint's too, so only
``data``/``data.root`` and ``split`` are chosen here. Every task writes its predictions under
``<predictions_dir>/sequences/NN/`` (``Task.write_predictions``; for motion segmentation
``predictions/NNNNNN.label``, 9 static / 251 moving per point of the ``.bin``, the layout
semantic-kitti-api's ``evaluate_mos.py`` reads).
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

from bevmtl.checkpoint import (
    apply_decode_options,
    apply_test_time_augmentation,
    load_with_data,
    names,
)
from bevmtl.cli.common import cli_errors
from bevmtl.config import register_resolvers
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

    from bevmtl.training import BEVMTLModule

    trusted = names(cfg.get("trusted_targets"))
    model, ckpt_cfg, datamodule = load_with_data(cfg.ckpt_path, cfg.data, trusted)
    apply_decode_options(model, cfg.get("decode"), "decode")
    apply_test_time_augmentation(model, cfg.get("tta"), datamodule.grid, "tta")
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
    n, reports = _write_predictions(module, datamodule, root)
    if root is not None:
        log.info("wrote %d prediction files under %s", n, root)
    out = Path(cfg.paths.output_dir)
    for name, stats in reports.items():
        if len(stats):
            folder = out / "plots" if len(reports) == 1 else out / "plots" / name
            for path in write_report(stats, folder):
                log.info("wrote %s", path)
    if not any(len(stats) for stats in reports.values()):
        log.info("split %s has no frames with per-frame statistics: no plots written", split)
    table = _table(metrics)
    atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=2))
    atomic_write_text(out / "metrics.md", table + "\n")
    print(table)
    if keep is not None:
        keep.update(datamodule=datamodule, module=module)
    return metrics


def _write_predictions(
    module: Any, datamodule: Any, root: Path | None
) -> tuple[int, dict[str, FrameStatsAccumulator]]:
    """Run the model over the test split; every task decodes each window (``Task.decode``),
    adds it to the per-frame report where it gives one (``Task.report_masks``) and, when
    ``root`` is given, writes its prediction files (``Task.point_outputs`` on the points of the
    ``.bin``, then ``Task.write_predictions``).

    Per-point outputs cover every point of the file (``raw_point_cells``): points the reader
    dropped as non-finite get the cell index -1, like points outside the grid.

    Returns ``(number of files written, task name -> per-frame statistics)``.
    """
    from bevmtl.data.datamodule import raw_point_cells
    from bevmtl.tasks.base import one_sample

    reports: dict[str, FrameStatsAccumulator] = {}
    tasks = list(module.model.named_tasks())
    module.eval()
    n = 0
    with torch.inference_mode():
        for batch in datamodule.test_dataloader():
            outputs = module.model(batch)
            for name, task in tasks:
                decoded = task.decode(outputs[name])
                for b, meta in enumerate(batch["meta"]):
                    one = one_sample(decoded, b)
                    masks = task.report_masks(one, batch, b)
                    if masks is not None:
                        acc = reports.setdefault(name, FrameStatsAccumulator())
                        acc.add(meta["sequence"], meta["frame"], *masks)
                    if root is None:
                        continue
                    cells = raw_point_cells(batch["point_cells"][b], meta)
                    points = task.point_outputs(one, cells)
                    n += len(task.write_predictions(one, points, meta, root))
    return n, reports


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
