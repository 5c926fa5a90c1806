"""``bevmtl-viz``: BEV pictures of windows like the paper's Fig. 1 and Fig. 3.

For each window: ``fig1_<seq>_<frame>.png`` (frames t, t-1, t-2 as red, green, blue; the
ground-truth mask; with ``ckpt_path``, the predicted mask and the error overlay: true positives
green, false positives red, false negatives blue) and ``fig3_<seq>_<frame>.png`` (the residual
of frame t with each past frame: static overlap bright, moving objects dark). Forward is up and
the axes are metric; ground-truth boxes are outlined where the data has them (synthetic
``boxes/``). ``animate=true`` adds ``sequence_<seq>.gif``. ``augmented=true`` with an
augmentation (``augment=cutpaste``) adds ``augment_<seq>_<frame>.png``: the window before and
after it (frames, ground truth and boxes), drawn with the seed ``(seed, window)``, the draw the
frame filter uses for that window.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import hydra
import numpy as np
import torch
from omegaconf import DictConfig

from bevmtl.cli.common import cli_errors
from bevmtl.config import build, register_resolvers
from bevmtl.fileio import atomic_path
from bevmtl.models.multitask import MultiTaskModel
from bevmtl.viz import error_rgb, frames_rgb, mask_rgb, render_panels, residual_gray, upscale

log = logging.getLogger("bevmtl.viz")

__all__ = ["main", "render"]


def _model(cfg: DictConfig, datamodule: Any) -> MultiTaskModel | None:
    if not cfg.get("ckpt_path"):
        return None
    from bevmtl.checkpoint import check_data, load_model, names, require_model_type

    where = f"ckpt_path={cfg.ckpt_path}"
    model, config = load_model(cfg.ckpt_path, trusted=names(cfg.get("trusted_targets")))
    require_model_type(model, MultiTaskModel, where)
    check_data(config, datamodule, where)
    assert isinstance(model, MultiTaskModel)
    return model


def _predict(model: MultiTaskModel | None, bev: torch.Tensor) -> np.ndarray | None:
    """``(H, W) bool`` predicted moving mask of one window ``(T, C, H, W)``, or None."""
    if model is None or "motion" not in model.tasks:
        return None
    with torch.inference_mode():
        logits = model({"bev": bev[None]})["motion"]["logits"][0]
    return logits.argmax(0).numpy().astype(bool)


def _predicted_boxes(model: MultiTaskModel | None, bev: torch.Tensor) -> dict[str, np.ndarray]:
    """``{"predicted": (K, 7)}`` boxes of the detection task above its score threshold, or {}."""
    if model is None or "detection" not in model.tasks:
        return {}
    task = model.tasks["detection"]
    with torch.inference_mode():
        out = model({"bev": bev[None]})["detection"]
        found = task.as_lists(task.decode(out))[0]  # type: ignore[operator]
    return {"predicted": found["boxes"].numpy().astype(np.float64)}


def _boxes(dataset: Any, sample: dict[str, Any]) -> dict[str, np.ndarray]:
    """Ground-truth boxes of the window's current scan, where the sequence has ``boxes/``."""
    meta = sample["meta"]
    seq = dataset.index.sequences[meta["sequence"]]
    found = seq.boxes(seq.frame_ids.index(meta["frame"]))
    return {"ground truth": found.boxes} if found is not None else {}


def _panels(sample: dict[str, Any], pred: np.ndarray | None) -> list[tuple[str, np.ndarray]]:
    bev = sample["bev"].numpy()
    panels = [(f"frames t, t-1, t-2 (T={bev.shape[0]})", frames_rgb(bev))]
    truth = sample["motion"].numpy().astype(np.uint8) if "motion" in sample else None
    if truth is not None:
        panels.append(("ground truth", mask_rgb(truth)))
    if pred is not None:
        shown = pred.astype(np.uint8)
        if truth is not None:
            shown[truth == 255] = 255  # nothing to predict where the scan has no point
        panels.append(("prediction", mask_rgb(shown)))
        if truth is not None:
            panels.append(("errors: TP green, FP red, FN blue", error_rgb(pred, truth)))
    return panels


def render(cfg: DictConfig) -> list[Path]:
    """Write the pictures described by ``cfg`` (``conf/viz.yaml``); returns their paths."""
    from bevmtl.models.residual import ResidualLayer

    datamodule = build(cfg.data)
    datamodule.prepare_data()
    dataset = datamodule.dataset(cfg.split)
    model = _model(cfg, datamodule)
    out = Path(cfg.out_dir)
    residual = ResidualLayer(mode=cfg.residual)
    written = []
    for k in cfg.windows:
        if not 0 <= int(k) < len(dataset):
            raise IndexError(f"windows: {k} is outside split {cfg.split!r} (0..{len(dataset) - 1})")
        sample = dataset[int(k)]
        meta = sample["meta"]
        tag = f"{meta['sequence']}_{meta['frame']:06d}"
        pred = _predict(model, sample["bev"])
        boxes = {**_boxes(dataset, sample), **_predicted_boxes(model, sample["bev"])}
        written.append(
            render_panels(
                _panels(sample, pred),
                datamodule.grid,
                out / f"fig1_{tag}.png",
                boxes,
                title=f"sequence {meta['sequence']}, frame {meta['frame']}",
            )
        )
        with torch.no_grad():
            res = residual(sample["bev"][None])[0].numpy()
        panels = [
            (f"residual t, t-{j + 1} ({cfg.residual})", residual_gray(r)) for j, r in enumerate(res)
        ]
        if panels:
            written.append(render_panels(panels, datamodule.grid, out / f"fig3_{tag}.png", boxes))
    if cfg.get("augmented"):
        written.extend(_augmented(cfg, datamodule, dataset, out))
    if cfg.animate:
        written.append(_animate(cfg, dataset, model, out))
    for p in written:
        log.info("wrote %s", p)
    return written


def _augmented(cfg: DictConfig, datamodule: Any, dataset: Any, out: Path) -> list[Path]:
    """``augment_<seq>_<frame>.png`` per window: frames and ground truth before and after."""
    from bevmtl.data.boxes import Boxes

    if datamodule.augment is None:
        raise ValueError(
            "augmented=true needs an augmentation: choose one with augment=<name> "
            "(conf/augment: standard, cutpaste, cutpaste_standard)"
        )

    def boxes(b: Boxes | None) -> dict[str, np.ndarray]:
        if b is None:
            return {}
        return {"static": b.boxes[~b.moving], "moving": b.boxes[b.moving]}

    written = []
    for k in cfg.windows:
        window = dataset.index[dataset.items[int(k)]]
        after = datamodule.augment(window, np.random.default_rng([int(cfg.seed), int(k)]))
        panels, shown = [], []
        for name, w in (("before", window), ("after", after)):
            enc = datamodule.encoder.encode_window(w, datamodule.label_map)
            panels.append((f"{name}: frames t, t-1, t-2", frames_rgb(enc.bev)))
            shown.append(boxes(w.boxes))
            if enc.motion is not None:
                panels.append((f"{name}: ground truth", mask_rgb(enc.motion)))
                shown.append(boxes(w.boxes))
        tag = f"{window.sequence}_{window.frame_ids[0]:06d}"
        title = (
            f"sequence {window.sequence}, frame {window.frame_ids[0]}: before and after "
            "augmentation (boxes: static white, moving orange)"
        )
        written.append(
            render_panels(panels, datamodule.grid, out / f"augment_{tag}.png", shown, title=title)
        )
    return written


def _animate(cfg: DictConfig, dataset: Any, model: MultiTaskModel | None, out: Path) -> Path:
    """An animated GIF of one sequence: frames (and prediction) side by side, forward up."""
    from PIL import Image

    first = dataset.index.items[dataset.items[int(cfg.windows[0])]][0] if cfg.windows else None
    name = str(cfg.sequence) if cfg.get("sequence") is not None else first
    positions = [i for i, k in enumerate(dataset.items) if dataset.index.items[k][0] == name]
    if not positions:
        raise ValueError(f"sequence={name!r} has no windows in split {cfg.split!r}")
    images = []
    for i in positions[: int(cfg.max_animation_frames)]:
        sample = dataset[i]
        tiles = [frames_rgb(sample["bev"].numpy())]
        pred = _predict(model, sample["bev"])
        if pred is not None:
            tiles.append(mask_rgb(pred.astype(np.uint8)))
        elif "motion" in sample:
            tiles.append(mask_rgb(sample["motion"].numpy().astype(np.uint8)))
        images.append(Image.fromarray(np.concatenate([upscale(t) for t in tiles], axis=1)))
    path = out / f"sequence_{name}.gif"
    with atomic_path(path, suffix=".gif") as tmp:
        images[0].save(
            tmp, format="GIF", save_all=True, append_images=images[1:], duration=100, loop=0
        )
    return path


@hydra.main(version_base="1.3", config_path="pkg://bevmtl.conf", config_name="viz")
def main(cfg: DictConfig) -> None:
    with cli_errors("bevmtl-viz"):
        render(cfg)


register_resolvers()

if __name__ == "__main__":
    main()
