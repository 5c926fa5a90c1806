"""``bevmtl-eval``: score a checkpoint on a split, write official predictions, print a table.

    bevmtl-eval ckpt_path=outputs/train/<run>/checkpoints/last.ckpt
    bevmtl-eval ckpt_path=... data=semantickitti data.root=/data/semantickitti split=val
    bevmtl-eval 'ckpt_path=[run0/best.ckpt,run1/best.ckpt,run2/best.ckpt]'   # one ensemble

The model is rebuilt from the config stored in the checkpoint (``hparams["config"]``; the
checkpoint loads with ``torch.load(weights_only=True)`` and only allow-listed targets are built,
``bevmtl.checkpoint``); the grid, channels, T and label rule are the checkpoint's too, so only
``data``/``data.root`` and ``split`` are chosen here. A list of checkpoints is scored as one
ensemble (``bevmtl.models.ensemble``: each task averages the models' outputs; the first
checkpoint's decode options), for models trained on the same grid, channels and frames.
Every task writes its predictions under ``<predictions_dir>/sequences/NN/``
(``Task.write_predictions``; for motion segmentation ``predictions/NNNNNN.label``, 9 static /
251 moving per point of the ``.bin``, the layout semantic-kitti-api's ``evaluate_mos.py``
reads).
The metrics table is printed and saved as ``metrics.json`` and ``metrics.md``; ``plots/`` gets the
moving IoU per sequence and per frame, the confusion matrix and ``per_frame.csv``
(``bevmtl.report``).

An operating-point sweep scores other values of a decode option in the same pass:

    bevmtl-eval ckpt_path=... '+sweep.motion.threshold=[0.5,0.7,0.8,0.9]'

Each value's metrics (``Task.update`` and ``Task.summarize`` with that value, every other option
as it is) go to ``sweep.md`` and ``sweep.json``. The network runs once per batch for options that
act in ``decode``, and once more per other value of those a task lists in
``forward_decode_options``.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import hydra
import torch
from omegaconf import DictConfig

from bevmtl.checkpoint import (
    CheckpointPaths,
    apply_decode_options,
    apply_test_time_augmentation,
    checkpoint_paths,
    load_with_data,
    names,
    task_options,
)
from bevmtl.cli.common import cli_errors, compose_config
from bevmtl.config import register_resolvers
from bevmtl.errors import ConfigError
from bevmtl.fileio import atomic_write_text
from bevmtl.report import FrameStatsAccumulator, write_report

log = logging.getLogger("bevmtl.eval")

__all__ = ["evaluate", "main"]


def eval_config(ckpt: CheckpointPaths, overrides: Sequence[str] = ()) -> DictConfig:
    """``conf/eval.yaml`` composed with ``overrides`` (``compose_config``), ``ckpt_path`` set to
    ``ckpt``: one checkpoint or a list (an ensemble). Set on the composed config rather than
    parsed from an override, so a path may hold any character (a comma, ``=``)."""
    from omegaconf import open_dict

    paths = checkpoint_paths(ckpt)
    cfg = compose_config("eval", list(overrides))
    with open_dict(cfg):
        cfg.ckpt_path = paths[0] if len(paths) == 1 else paths
    return cfg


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
    sweep = SweepPlan.from_config(model, cfg.get("sweep"), "sweep")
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
    n, reports = _write_predictions(module, datamodule, root, sweep)
    if root is not None:
        log.info("wrote %d prediction files under %s", n, root)
    out = Path(cfg.paths.output_dir)
    if sweep.entries:
        rows = sweep.summarize(module.model)
        atomic_write_text(out / "sweep.json", json.dumps(rows, indent=2))
        sweep_table = _sweep_table(rows)
        atomic_write_text(out / "sweep.md", sweep_table + "\n")
        print(sweep_table)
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
    module: Any, datamodule: Any, root: Path | None, sweep: SweepPlan | None = None
) -> tuple[int, dict[str, FrameStatsAccumulator]]:
    """Run the model over the test split; every task decodes each window (``Task.decode``,
    then ``Task.refine`` with the window's points), adds it to the per-frame report where it
    gives one (``Task.report_masks``) and, when ``root`` is given, writes its prediction files
    (``Task.point_outputs`` on the points of the ``.bin``, their cells and heights, then
    ``Task.write_predictions``).

    Per-point outputs cover every point of the file (``raw_point_cells``): points the reader
    dropped as non-finite get the cell index -1, like points outside the grid.

    ``sweep``, if given, accumulates its values' metrics from the same batches.

    Returns ``(number of files written, task name -> per-frame statistics)``.
    """
    from bevmtl.data.datamodule import raw_point_cells, raw_point_values
    from bevmtl.tasks.base import one_sample

    reports: dict[str, FrameStatsAccumulator] = {}
    tasks = list(module.model.named_tasks())
    module.eval()
    n = 0
    with torch.inference_mode():
        for batch in datamodule.test_dataloader():
            outputs = module.model(batch)
            z = batch.get("point_z")
            for name, task in tasks:
                decoded = task.decode(outputs[name])
                for b, meta in enumerate(batch["meta"]):
                    own_z = None if z is None else z[b]
                    one = task.refine(one_sample(decoded, b), batch["point_cells"][b], own_z)
                    masks = task.report_masks(one, batch, b)
                    if masks is not None:
                        acc = reports.setdefault(name, FrameStatsAccumulator())
                        acc.add(meta["sequence"], meta["frame"], *masks)
                    if root is None:
                        continue
                    cells = raw_point_cells(batch["point_cells"][b], meta)
                    heights = None if own_z is None else raw_point_values(own_z, meta, math.nan)
                    points = task.point_outputs(one, cells, heights)
                    n += len(task.write_predictions(one, points, meta, root))
            if sweep is not None:
                sweep.update(module.model, batch, outputs)
    return n, reports


class SweepPlan:
    """Other values of decode options, scored from the same batches as the evaluation.

    ``entries``: ``(task, option, values)``, each value already cast by the task's own
    ``set_decode_options``; ``metrics[(task, option, i)]``: the task's ``metric_set()`` of the
    i-th value.
    """

    def __init__(self, entries: Sequence[tuple[str, str, list[Any]]], model: Any) -> None:
        tasks = dict(model.named_tasks())
        self.entries = list(entries)
        self.metrics = {  # where the model is, as Task.metrics puts its own
            (name, option, i): tasks[name].metric_set().to(model.device)
            for name, option, values in self.entries
            for i in range(len(values))
        }

    @classmethod
    def from_config(cls, model: Any, sweep: Any, where: str) -> SweepPlan:
        """``sweep`` (task -> decode option -> list of values, e.g. ``eval.yaml``'s ``sweep``;
        ``None`` or empty: nothing to sweep). ``ConfigError`` naming ``where``, the task and the
        option for an unknown task or option, a value the option refuses, or no list."""
        sweep = task_options(sweep, where, "[values]")
        tasks = dict(model.named_tasks())
        entries = []
        for name, options in sweep.items():
            if name not in tasks:
                raise ConfigError(
                    f"{where}.{name}: the model has no task {name!r}; it has {sorted(tasks)}"
                )
            task = tasks[name]
            for option, values in options.items():
                if isinstance(values, str) or not isinstance(values, Sequence) or not values:
                    raise ConfigError(
                        f"{where}.{name}.{option}: expected a non-empty list of values, "
                        f"got {values!r}"
                    )
                before = task.decode_options()
                cast = []
                try:
                    for value in values:
                        task.set_decode_options({option: value})
                        cast.append(task.decode_options()[option])
                except ValueError as err:
                    raise ConfigError(f"{where}.{name}.{option}: {err}") from None
                finally:  # the evaluation itself decodes with the task's own value
                    if option in before:
                        task.set_decode_options({option: before[option]})
                entries.append((str(name), str(option), cast))
        return cls(entries, model)

    @torch.inference_mode()
    def update(self, model: Any, batch: Mapping[str, Any], outputs: Mapping[str, Any]) -> None:
        """Add one batch (``outputs``: the model's, in eval mode, at the tasks' own options):
        every value of every entry, set on its task for ``Task.update`` and then put back. The
        network runs again only for a value of one of a task's ``forward_decode_options`` that
        differs from the task's own."""
        tasks = dict(model.named_tasks())
        for name, option, values in self.entries:
            task = tasks[name]
            targets = task.build_targets(batch)
            if targets is None:
                continue
            before = task.decode_options()[option]
            try:  # set through the model: an ensemble's members all take a forward option
                for i, value in enumerate(values):
                    model.set_decode_options({name: {option: value}})
                    out = outputs[name]
                    if option in task.forward_decode_options() and value != before:
                        out = model(batch)[name]
                    task.update(self.metrics[(name, option, i)], out, targets)
            finally:
                model.set_decode_options({name: {option: before}})

    def summarize(self, model: Any) -> list[dict[str, Any]]:
        """``[{"task", "option", "value", "metrics": {name: float}}]`` in the plan's order."""
        tasks = dict(model.named_tasks())
        rows = []
        for name, option, values in self.entries:
            for i, value in enumerate(values):
                figures = tasks[name].summarize(self.metrics[(name, option, i)])
                rows.append(
                    {
                        "task": name,
                        "option": option,
                        "value": value,
                        "metrics": {k: float(v) for k, v in sorted(figures.items())},
                    }
                )
        return rows


def _sweep_table(rows: list[dict[str, Any]]) -> str:
    """One Markdown table per swept (task, option): a row per value, a column per metric."""
    tables = []
    keys = list(dict.fromkeys((r["task"], r["option"]) for r in rows))
    for name, option in keys:
        mine = [r for r in rows if (r["task"], r["option"]) == (name, option)]
        columns = list(mine[0]["metrics"])
        lines = [
            f"| {name}.{option} | " + " | ".join(columns) + " |",
            "|---|" + "---|" * len(columns),
        ]
        lines += [
            f"| {r['value']} | " + " | ".join(f"{r['metrics'][c]:.4f}" for c in columns) + " |"
            for r in mine
        ]
        tables.append("\n".join(lines))
    return "\n\n".join(tables)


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
