"""Pictures of a model's tasks, reached only through the Task contract (``tasks/base.py``).

``decode_sample`` runs the model on one window and decodes every task (``Task.decode``, then
``one_sample`` and ``Task.refine`` with the window's points); ``draw_tasks`` asks every task for
its ``Drawing`` of the window (``Task.draw``: panels and boxes); ``combine`` joins them for one
figure (panel titles prefixed with the task name when the model has several tasks).
``outline_boxes`` draws boxes into a raster image (TensorBoard images and GIFs, where there are
no matplotlib axes to plot on). ``bevmtl-viz`` and ``BEVImageLogger`` draw with these, so a
plugin task appears in both without a change here.

Panels are what the tasks return: ``(H, W, 3) uint8`` images on the grid, drawn with
``bevmtl.viz`` (forward up, as ``bevmtl.viz.mask_rgb`` and ``frames_rgb`` make them).
"""

from __future__ import annotations

from collections.abc import Mapping
from itertools import pairwise
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import torch
from torch import Tensor

from bevmtl.viz import box_corners

if TYPE_CHECKING:
    from bevmtl.geometry import BEVGrid
    from bevmtl.models.multitask import MultiTaskModel
    from bevmtl.tasks.base import Drawing

__all__ = ["BOX_COLOURS", "combine", "decode_sample", "draw_tasks", "outline_boxes"]

#: RGB of box outlines by box-set name (as ``bevmtl.viz.render_panels`` colours them); other
#: names are cyan.
BOX_COLOURS: dict[str, tuple[int, int, int]] = {
    "ground truth": (255, 255, 255),
    "predicted": (255, 255, 0),
    "static": (255, 255, 255),
    "moving": (255, 165, 0),
}
OTHER_BOX_COLOUR: tuple[int, int, int] = (0, 255, 255)

Boxes = dict[str, npt.NDArray[np.float64]]


def decode_sample(model: MultiTaskModel, sample: Mapping[str, Any]) -> dict[str, dict[str, Tensor]]:
    """Every task's decoded prediction of one window, on the CPU.

    Args:
        model: the multi-task model (in the mode the caller chose; eval for pictures).
        sample: a window with ``bev (T, C, H, W)``.

    Returns:
        ``{task: one_sample(task.decode(raw), 0)}``, refined (``Task.refine``) by the sample's
        ``point_cells`` and ``point_z`` where it has them.
    """
    from bevmtl.tasks.base import one_sample

    with torch.inference_mode():
        raw = model({"bev": sample["bev"][None].to(model.device)})
        out = {}
        for name, task in model.named_tasks():
            one = {k: v.cpu() for k, v in one_sample(task.decode(raw[name]), 0).items()}
            if sample.get("point_cells") is not None:
                one = task.refine(one, sample["point_cells"], sample.get("point_z"))
            out[name] = one
        return out


def draw_tasks(
    model: MultiTaskModel,
    sample: Mapping[str, Any],
    decoded: Mapping[str, Mapping[str, Tensor]] | None = None,
) -> list[tuple[str, Drawing]]:
    """``(task name, Task.draw(decoded[task], sample))`` for every task of ``model``, in its
    order (``decoded`` None: each task draws the sample's labels alone)."""
    return [
        (name, task.draw(None if decoded is None else decoded[name], sample))
        for name, task in model.named_tasks()
    ]


def combine(
    drawings: list[tuple[str, Drawing]],
) -> tuple[list[tuple[str, npt.NDArray[np.uint8]]], Boxes]:
    """The panels of every drawing (titles ``"<task>: <title>"`` when there are several
    tasks) and their boxes in one dict (a box-set name that two tasks use for different boxes
    is prefixed with the task name for the second)."""
    several = len(drawings) > 1
    panels: list[tuple[str, npt.NDArray[np.uint8]]] = []
    boxes: Boxes = {}
    for name, drawing in drawings:
        panels += [(f"{name}: {title}" if several else title, img) for title, img in drawing.panels]
        for kind, arr in drawing.boxes.items():
            if kind in boxes and not np.array_equal(boxes[kind], arr):
                kind = f"{name} {kind}"
            boxes[kind] = arr
    return panels, boxes


def outline_boxes(
    image: npt.NDArray[np.uint8],
    boxes: Mapping[str, npt.NDArray[np.float64]],
    grid: BEVGrid,
) -> npt.NDArray[np.uint8]:
    """A copy of ``image`` with ``boxes`` outlined one cell wide.

    Args:
        image: ``(H, W, 3) uint8`` forward-up picture of ``grid`` (``bevmtl.viz``: image row 0
            at ``x_max``, column 0 at ``y_max``).
        boxes: name -> ``(K, 7)`` x, y, z, l, w, h, yaw (LiDAR frame, metres, radians);
            coloured by ``BOX_COLOURS``.
        grid: the BEV grid of the image.

    Returns:
        The outlined copy (``image`` itself when it is not of the grid's shape or there is no
        box).
    """
    h, w = grid.shape
    if image.shape[:2] != (h, w) or not any(len(b) for b in boxes.values()):
        return image
    out = image.copy()
    x_max, y_max, res = grid.x_range[1], grid.y_range[1], grid.resolution
    for kind, arr in boxes.items():
        if not len(arr):
            continue
        colour = BOX_COLOURS.get(kind, OTHER_BOX_COLOUR)
        for corners in box_corners(np.asarray(arr, dtype=np.float64)):
            loop = np.vstack([corners, corners[:1]])
            for (x0, y0), (x1, y1) in pairwise(loop):
                steps = max(2, int(np.ceil(2 * np.hypot(x1 - x0, y1 - y0) / res)) + 1)
                xs, ys = np.linspace(x0, x1, steps), np.linspace(y0, y1, steps)
                rows = np.floor((x_max - xs) / res).astype(np.int64)
                cols = np.floor((y_max - ys) / res).astype(np.int64)
                inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
                out[rows[inside], cols[inside]] = colour
    return out
