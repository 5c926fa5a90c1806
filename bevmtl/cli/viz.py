"""``bevmtl-viz``: BEV pictures of windows like the paper's Fig. 1 and Fig. 3.

For each window: ``fig1_<seq>_<frame>.png`` (frames t, t-1, t-2 as red, green, blue, then with
``ckpt_path`` every task's panels and boxes, as each task draws them through the Task contract,
``Task.draw``: for motion segmentation the ground-truth and predicted masks and the error
overlay, true positives green, false positives red, false negatives blue; for detection the
predicted boxes; titles prefixed with the task name when the model has several tasks) and
``fig3_<seq>_<frame>.png`` (the residual of frame t with each past frame: static overlap
bright, moving objects dark). Forward is up and the axes are metric; ground-truth boxes are
outlined where the data has them (synthetic ``boxes/``). Without ``ckpt_path`` there are no
tasks to draw: ``fig1`` shows the frames and every 0/1/255 cell label map the samples carry
(``bevmtl.viz.mask_rgb``), with the boxes. ``animate=true`` adds ``sequence_<seq>.gif`` (the
same tiles, boxes outlined). ``augmented=true`` with an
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
from bevmtl.pictures import combine, decode_sample, draw_tasks, outline_boxes
from bevmtl.viz import MASK_COLOURS, frames_rgb, mask_rgb, render_panels, residual_gray, upscale

log = logging.getLogger("bevmtl.viz")

__all__ = ["main", "render"]


def _model_and_data(cfg: DictConfig) -> tuple[MultiTaskModel | None, Any]:
    """The checkpoint's model (or None without ``ckpt_path``) and the data module: with a
    checkpoint, on its grid, channels and T, carrying what its tasks draw."""
    if not cfg.get("ckpt_path"):
        return None, build(cfg.data)
    from bevmtl.checkpoint import load_with_data, names

    model, _, datamodule = load_with_data(
        cfg.ckpt_path, cfg.data, names(cfg.get("trusted_targets"))
    )
    return model, datamodule


def _boxes(dataset: Any, sample: dict[str, Any]) -> dict[str, np.ndarray]:
    """Ground-truth boxes of the window's current scan, where the sequence has ``boxes/``."""
    meta = sample["meta"]
    seq = dataset.index.sequences[meta["sequence"]]
    found = seq.boxes(seq.frame_ids.index(meta["frame"]))
    return {"ground truth": found.boxes} if found is not None else {}


def _label_maps(sample: dict[str, Any], grid: Any) -> list[tuple[str, np.ndarray]]:
    """Panels of the sample's cell label maps: ``(H, W)`` integer arrays on the grid whose
    values ``bevmtl.viz.mask_rgb`` draws (0, 1, 255), titled by their key."""
    panels = []
    for key, value in sample.items():
        if not isinstance(value, torch.Tensor) or tuple(value.shape) != tuple(grid.shape):
            continue
        if value.is_floating_point() or value.dtype == torch.bool:
            continue
        arr = value.numpy()
        if np.isin(arr, list(MASK_COLOURS)).all():
            panels.append((f"labels: {key}", mask_rgb(arr.astype(np.uint8))))
    return panels


def _figure(
    model: MultiTaskModel | None, dataset: Any, sample: dict[str, Any], grid: Any
) -> tuple[list[tuple[str, np.ndarray]], dict[str, np.ndarray]]:
    """Fig. 1 of one window: ``(panels, boxes)``. The frames, then every task's panels with
    its prediction (without a model: the sample's label maps); boxes of every task's drawing
    and the sequence's ground truth."""
    bev = sample["bev"].numpy()
    panels = [(f"frames t, t-1, t-2 (T={bev.shape[0]})", frames_rgb(bev))]
    if model is None:
        return panels + _label_maps(sample, grid), _boxes(dataset, sample)
    task_panels, boxes = combine(draw_tasks(model, sample, decode_sample(model, sample)))
    return panels + task_panels, {**boxes, **_boxes(dataset, sample)}


def render(cfg: DictConfig) -> list[Path]:
    """Write the pictures described by ``cfg`` (``conf/viz.yaml``); returns their paths."""
    from bevmtl.models.residual import ResidualLayer

    model, datamodule = _model_and_data(cfg)
    datamodule.prepare_data()
    dataset = datamodule.dataset(cfg.split)
    out = Path(cfg.out_dir)
    residual = ResidualLayer(mode=cfg.residual)
    written = []
    for k in cfg.windows:
        if not 0 <= int(k) < len(dataset):
            raise IndexError(f"windows: {k} is outside split {cfg.split!r} (0..{len(dataset) - 1})")
        sample = dataset[int(k)]
        meta = sample["meta"]
        tag = f"{meta['sequence']}_{meta['frame']:06d}"
        panels, boxes = _figure(model, dataset, sample, datamodule.grid)
        written.append(
            render_panels(
                panels,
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
        written.append(_animate(cfg, dataset, model, datamodule.grid, out))
    for p in written:
        log.info("wrote %s", p)
    return written


def _augmented(cfg: DictConfig, datamodule: Any, dataset: Any, out: Path) -> list[Path]:
    """``augment_<seq>_<frame>.png`` per window: frames and ground truth before and after."""
    from bevmtl.data.boxes import Boxes

    if datamodule.augment is None:
        raise ValueError(
            "augmented=true needs an augmentation: choose one with augment=<name> "
            "(conf/augment: standard, cutpaste, cutpaste_standard, frozen)"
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


def _animate(
    cfg: DictConfig, dataset: Any, model: MultiTaskModel | None, grid: Any, out: Path
) -> Path:
    """An animated GIF of one sequence: the tiles of ``fig1`` side by side (frames, then every
    task's panels, or the label maps without a model), boxes outlined, forward up."""
    from PIL import Image

    first = dataset.index.items[dataset.items[int(cfg.windows[0])]][0] if cfg.windows else None
    name = str(cfg.sequence) if cfg.get("sequence") is not None else first
    positions = [i for i, k in enumerate(dataset.items) if dataset.index.items[k][0] == name]
    if not positions:
        raise ValueError(f"sequence={name!r} has no windows in split {cfg.split!r}")
    images = []
    for i in positions[: int(cfg.max_animation_frames)]:
        sample = dataset[i]
        panels, boxes = _figure(model, dataset, sample, grid)
        tiles = [outline_boxes(image, boxes, grid) for _, image in panels]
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
