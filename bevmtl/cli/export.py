"""``bevmtl-export``: a checkpoint -> what a Jetson (or a CPU) needs to run it.

    bevmtl-export ckpt_path=outputs/train/<run>/checkpoints/best-epoch011.ckpt
    bevmtl-export ckpt_path=... export=jetson_orin out_dir=outputs/export/orin
    bevmtl-export ckpt_path=... export=cpu options.calibration_windows=128
    bevmtl-export ckpt_path=outputs/main/checkpoints/last.ckpt data=semantickitti data.root=/data

The model is rebuilt from the checkpoint's stored config (allow-listed targets only,
``bevmtl.checkpoint``); the data config is composed as for training, with the grid, channels,
T and label rule taken from the checkpoint (choose only ``data.root`` and the splits).
Writes into ``out_dir``: ``model_fp32.onnx`` (+ ``model_fp16.onnx``, ``model_int8.onnx``,
``model_int8_cpu.onnx`` as the target asks), ``build_engine.sh`` for a Jetson target, TensorRT
``.plan`` files where TensorRT and a CUDA GPU are present, ``evaluation.md``/``.json`` (every
variant on the validation split: IoU, latency, size) and ``manifest.json``; prints the table.
"""

from __future__ import annotations

import logging
from typing import Any

import hydra
from omegaconf import DictConfig

from bevmtl.checkpoint import names
from bevmtl.cli.common import cli_errors
from bevmtl.config import build, register_resolvers

log = logging.getLogger("bevmtl.export")

__all__ = ["main", "run_export"]


def run_export(cfg: DictConfig) -> Any:
    """Run the export described by ``cfg`` (``conf/export.yaml``); returns the ``ExportResult``."""
    from bevmtl.checkpoint import (
        apply_decode_options,
        apply_test_time_augmentation,
        load_with_data,
    )
    from bevmtl.export.pipeline import export_model

    trusted = names(cfg.get("trusted_targets"))
    model, stored, datamodule = load_with_data(cfg.ckpt_path, cfg.data, trusted)
    apply_decode_options(model, cfg.get("decode"), "decode")  # the manifest records them
    apply_test_time_augmentation(model, cfg.get("tta"), datamodule.grid, "tta")
    target = build(cfg.export)
    options = build(cfg.options)
    result = export_model(
        model, datamodule, cfg.out_dir, target, options, cfg.ckpt_path, stored.get("model")
    )
    for name, path in sorted(result.files.items()):
        log.info("wrote %s: %s", name, path)
    if result.table:
        print(result.table)
    return result


@hydra.main(version_base="1.3", config_path="pkg://bevmtl.conf", config_name="export")
def main(cfg: DictConfig) -> None:
    with cli_errors("bevmtl-export"):
        run_export(cfg)


register_resolvers()

if __name__ == "__main__":
    main()
