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
import tempfile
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
    # the data module provides what the tasks ask for (boxes of their classes, extra fields)
    datamodule.request(model.data_requests())
    # Built as a partial: Hydra would otherwise try to instantiate the (plain) run config too.
    module = build(cfg.module, _partial_=True)(model=model, run_config=to_plain(cfg))
    return datamodule, module


def _resume_path(cfg: DictConfig, module: Any, scratch: Path | None) -> str | None:
    """The checkpoint to resume from (``ckpt_path``), checked before Lightning sees it.

    A URL is refused unless ``ckpt_allow_url=true``; then it is downloaded into ``scratch`` and
    treated as a local file: read with ``weights_only=True``, and its weights must fit the
    configured model (one line naming the first tensor that does not). Lightning's own
    ``last``/``best``/``hpc`` pass.
    """
    from bevmtl.checkpoint import CheckpointError, check_state_dict, is_url, read_checkpoint

    path = cfg.get("ckpt_path")
    if path is None:
        return None
    path = str(path)
    if path in ("last", "best", "hpc", "registry"):
        return path
    where = f"ckpt_path={path}"
    if is_url(path):
        if not cfg.get("ckpt_allow_url", False):
            raise CheckpointError(
                f"{where}: resuming from a URL needs ckpt_allow_url=true (it is downloaded and "
                "read with weights_only=True)"
            )
        from torch.hub import download_url_to_file

        assert scratch is not None, "a URL is downloaded into a scratch folder"
        local = scratch / "resume.ckpt"
        try:
            download_url_to_file(path, str(local), progress=False)
        except Exception as err:  # urllib raises several types
            raise CheckpointError(f"{where}: download failed ({err})") from err
        ckpt = read_checkpoint(local)
        path = str(local)
    else:
        ckpt = read_checkpoint(path)
    check_state_dict(module.model, ckpt["state_dict"], where, prefix="model.")
    for key in ("optimizer_states", "loops"):
        if key not in ckpt:
            raise CheckpointError(f"{where}: no {key!r} in it: not a training checkpoint to resume")
    return path


def train(cfg: DictConfig) -> dict[str, Any]:
    """Fit (and test the best checkpoint when ``test_after_fit``); returns the logged metrics."""
    import pytorch_lightning as pl

    pl.seed_everything(cfg.seed, workers=True)
    datamodule, module = build_system(cfg)
    if cfg.get("ckpt_path") is not None and "://" in str(cfg.ckpt_path):
        with tempfile.TemporaryDirectory(prefix="bevmtl-resume-") as scratch:  # the download
            return _fit(cfg, datamodule, module, _resume_path(cfg, module, Path(scratch)))
    return _fit(cfg, datamodule, module, _resume_path(cfg, module, None))


def _fit(cfg: DictConfig, datamodule: Any, module: Any, resume: str | None) -> dict[str, Any]:
    import pytorch_lightning as pl

    from bevmtl.training import AtomicCheckpointIO

    loggers = _instantiate_all(cfg.get("logger"))
    callbacks = _instantiate_all(cfg.get("callbacks"))
    if not loggers:  # nothing to report learning rates to
        callbacks = [c for c in callbacks if not isinstance(c, pl.callbacks.LearningRateMonitor)]
    if OmegaConf.select(cfg, "trainer.enable_progress_bar") is False:
        # Lightning refuses a progress-bar callback when the bar is switched off
        callbacks = [c for c in callbacks if not isinstance(c, pl.callbacks.ProgressBar)]
    plugins = [AtomicCheckpointIO()] if OmegaConf.select(cfg, "trainer.plugins") is None else None
    trainer = build(cfg.trainer, callbacks=callbacks, logger=loggers or False, plugins=plugins)
    start = time.perf_counter()
    trainer.fit(module, datamodule=datamodule, ckpt_path=resume, weights_only=True)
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
