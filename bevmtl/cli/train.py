"""``bevmtl-train``: train (and test) a model composed by Hydra from ``bevmtl.conf``.

    bevmtl-train                                        # LiMoSeg on the synthetic default
    bevmtl-train experiment=limoseg data.root=/data/semantickitti
    bevmtl-train loss@tasks.motion.losses=wce_lovasz trainer.max_epochs=5
    bevmtl-train ckpt_path=outputs/train/<run>/checkpoints/last.ckpt   # resume

Returns the ``optimized_metric`` so that Hydra sweepers (Optuna) can optimise it, and writes the
final metrics (with the best checkpoint, its score and the frame filter's window counts) to
``<output_dir>/metrics.json``.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Any

import hydra
from omegaconf import DictConfig, OmegaConf

from bevmtl.cli.common import cli_errors
from bevmtl.config import build, register_resolvers, to_plain
from bevmtl.fileio import atomic_write_text

log = logging.getLogger("bevmtl.train")

__all__ = ["main", "train"]


def _instantiate_all(group: Any) -> list[Any]:
    """Build every ``_target_`` entry of a dict-of-configs group (callbacks, loggers)."""
    if not group:
        return []
    return [build(node) for node in group.values() if node is not None and "_target_" in node]


def build_system(cfg: DictConfig) -> tuple[Any, Any]:
    """``(datamodule, lightning_module)`` from a composed config (no trainer)."""
    datamodule = build(cfg.data)
    model = build(cfg.model)
    # Built as a partial: Hydra would otherwise try to instantiate the (plain) run config too.
    module = build(cfg.module, _partial_=True)(model=model, run_config=to_plain(cfg))
    return datamodule, module


def train(cfg: DictConfig) -> dict[str, Any]:
    """Fit (and test the best checkpoint when ``test_after_fit``); returns the logged metrics."""
    import pytorch_lightning as pl

    pl.seed_everything(cfg.seed, workers=True)
    datamodule, module = build_system(cfg)
    loggers = _instantiate_all(cfg.get("logger"))
    callbacks = _instantiate_all(cfg.get("callbacks"))
    if not loggers:  # nothing to report learning rates to
        callbacks = [c for c in callbacks if not isinstance(c, pl.callbacks.LearningRateMonitor)]
    trainer = build(cfg.trainer, callbacks=callbacks, logger=loggers or False)
    start = time.perf_counter()
    trainer.fit(module, datamodule=datamodule, ckpt_path=cfg.get("ckpt_path"))
    metrics: dict[str, Any] = {k: float(v) for k, v in trainer.callback_metrics.items()}
    metrics["time/fit_s"] = time.perf_counter() - start
    metrics["model/parameters"] = sum(p.numel() for p in module.model.parameters())
    best = getattr(trainer.checkpoint_callback, "best_model_path", "") or None
    if cfg.get("test_after_fit") and not trainer.fast_dev_run:
        trainer.test(module, datamodule=datamodule, ckpt_path=best or "last", weights_only=True)
        metrics.update({k: float(v) for k, v in trainer.callback_metrics.items()})
    if best:
        log.info("best checkpoint: %s", best)
        metrics["best_model_path"] = best
        score = getattr(trainer.checkpoint_callback, "best_model_score", None)
        if score is not None:
            metrics["best_model_score"] = float(score)
    windows = getattr(datamodule, "train_windows", None)
    if windows is not None:
        metrics["data/train_windows"], metrics["data/train_windows_total"] = windows
    out = OmegaConf.select(cfg, "paths.output_dir", throw_on_resolution_failure=False)
    if out and trainer.is_global_zero:
        atomic_write_text(Path(out) / "metrics.json", json.dumps(metrics, indent=2) + "\n")
    return metrics


@hydra.main(version_base="1.3", config_path="pkg://bevmtl.conf", config_name="train")
def main(cfg: DictConfig) -> float | None:
    with cli_errors("bevmtl-train"):
        metrics = train(cfg)
    name = cfg.get("optimized_metric") or ""
    # the best checkpoint's score is the best value of the monitored metric (a sweep optimises
    # that, not the last epoch's)
    monitored = OmegaConf.select(cfg, "callbacks.model_checkpoint.monitor", default=None)
    value = metrics.get("best_model_score") if monitored == name else None
    value = metrics.get(name) if value is None else value
    return float(value) if value is not None else None


register_resolvers()

if __name__ == "__main__":
    main()
