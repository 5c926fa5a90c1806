"""BEV pictures: frame stacks and motion masks as RGB images, forward pointing up.

Grids are stored with rows along x (forward) and columns along y (left) (``bevmtl.geometry``);
only here are they turned to image orientation: image up = forward (+x), image left = +y, so the
picture looks like a map seen from above with the car driving up the page.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt

from bevmtl.data.labels import IGNORE, MOVING, STATIC
from bevmtl.fileio import atomic_path
from bevmtl.geometry import BEVGrid

__all__ = [
    "ERROR_COLOURS",
    "MASK_COLOURS",
    "box_corners",
    "error_rgb",
    "frames_rgb",
    "mask_rgb",
    "render_panels",
    "residual_gray",
    "save_png",
    "to_image",
    "upscale",
]

#: RGB of cell labels in mask pictures.
MASK_COLOURS: dict[int, tuple[int, int, int]] = {
    STATIC: (90, 90, 90),
    MOVING: (255, 60, 40),
    IGNORE: (0, 0, 0),
}


def to_image(grid_array: npt.NDArray) -> npt.NDArray:
    """Grid ``(H, W, ...)`` (rows x, cols y) -> image ``(H, W, ...)`` with forward up, +y left."""
    return np.ascontiguousarray(grid_array[::-1, ::-1])


def frames_rgb(
    bev: npt.NDArray[np.float32], channel: int = 0, gain: float = 1.5
) -> npt.NDArray[np.uint8]:
    """Superimpose up to 3 frames as colour channels (paper Fig. 1): current red, t-1 green,
    t-2 blue. Static structure shows white-ish, moving objects as separate coloured copies.

    Args:
        bev: ``(T, C, H, W)`` frame stack ``[t, t-1, ...]``, values in [0, 1].
        channel: which BEV channel to show (0 = max height by default).
        gain: brightness factor before clipping.

    Returns:
        ``(H, W, 3) uint8`` image, forward up.
    """
    if bev.ndim != 4:
        raise ValueError(f"bev must be (T, C, H, W), got {bev.shape}")
    t = min(3, bev.shape[0])
    rgb = np.zeros((*bev.shape[2:], 3), dtype=np.float32)
    for k in range(t):
        plane = bev[k, channel]
        # occupied cells get a floor so that low objects stay visible
        rgb[..., k] = np.where(plane > 0, 0.25 + 0.75 * plane, 0.0)
    return to_image(np.clip(rgb * gain, 0, 1) * 255).astype(np.uint8)


def mask_rgb(labels: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
    """``(H, W)`` cell labels (0/1/255) -> ``(H, W, 3) uint8`` picture, forward up."""
    out = np.zeros((*labels.shape, 3), dtype=np.uint8)
    for value, colour in MASK_COLOURS.items():
        out[labels == value] = colour
    return to_image(out)


def upscale(image: npt.NDArray[np.uint8], min_height: int = 480) -> npt.NDArray[np.uint8]:
    """Nearest-neighbour enlargement by an integer factor so the image is >= ``min_height`` rows
    (one grid cell stays one uniform square)."""
    factor = max(1, -(-min_height // image.shape[0]))
    return np.repeat(np.repeat(image, factor, axis=0), factor, axis=1)


def save_png(path: str | os.PathLike[str], image: npt.NDArray[np.uint8]) -> Path:
    """Write an ``(H, W, 3) uint8`` image as PNG (atomically); returns the path."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib import image as mpimg

    p = Path(path)
    with atomic_path(p, suffix=".png") as tmp:
        mpimg.imsave(tmp, image, format="png")
    return p


#: RGB of the error overlay (cells with a label; ignored cells stay black).
ERROR_COLOURS: dict[str, tuple[int, int, int]] = {
    "tp": (40, 200, 60),
    "fp": (235, 50, 40),
    "fn": (60, 120, 255),
    "tn": (90, 90, 90),
}


def error_rgb(
    moving: npt.NDArray[np.bool_], labels: npt.NDArray[np.uint8]
) -> npt.NDArray[np.uint8]:
    """Error overlay ``(H, W, 3) uint8``, forward up: true/false positives and negatives.

    Args:
        moving: ``(H, W)`` predicted moving mask (grid orientation).
        labels: ``(H, W)`` cell labels 0/1/255; 255 cells are drawn black.
    """
    if moving.shape != labels.shape:
        raise ValueError(f"prediction {moving.shape} and labels {labels.shape} differ in shape")
    pred = np.asarray(moving, dtype=bool)
    truth = labels == MOVING
    known = labels != IGNORE
    out = np.zeros((*labels.shape, 3), dtype=np.uint8)
    for name, mask in (
        ("tp", pred & truth),
        ("fp", pred & ~truth & known),
        ("fn", ~pred & truth),
        ("tn", ~pred & ~truth & known),
    ):
        out[mask] = ERROR_COLOURS[name]
    return to_image(out)


def residual_gray(residual: npt.NDArray[np.float32], gain: float = 1.0) -> npt.NDArray[np.uint8]:
    """One residual map (paper Fig. 3) ``(C, H, W)`` in [0, 1] -> ``(H, W, 3) uint8`` grey image,
    forward up: the channel maximum, so static overlap is bright and moving objects dark."""
    if residual.ndim != 3:
        raise ValueError(f"residual must be (C, H, W), got {residual.shape}")
    grey = np.clip(residual.max(axis=0) * gain, 0.0, 1.0)
    return to_image(np.repeat((grey * 255).astype(np.uint8)[..., None], 3, axis=2))


def box_corners(boxes: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """BEV corners ``(M, 4, 2)`` (x, y in metres, LiDAR frame) of boxes ``(M, >=7)``
    ``x, y, z, l, w, h, yaw`` (yaw about z from the x axis)."""
    b = np.asarray(boxes, dtype=np.float64)
    if b.ndim != 2 or b.shape[1] < 7:
        raise ValueError(f"boxes must be (M, >=7) x, y, z, l, w, h, yaw; got {b.shape}")
    half = np.stack([b[:, 3] / 2, b[:, 4] / 2], axis=1)
    signs = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=np.float64)
    local = signs[None] * half[:, None, :]
    c, s = np.cos(b[:, 6])[:, None], np.sin(b[:, 6])[:, None]
    x = b[:, 0:1] + c * local[..., 0] - s * local[..., 1]
    y = b[:, 1:2] + s * local[..., 0] + c * local[..., 1]
    return np.stack([x, y], axis=-1)


def render_panels(
    panels: list[tuple[str, npt.NDArray[np.uint8]]],
    grid: BEVGrid,
    path: str | os.PathLike[str],
    boxes: dict[str, npt.NDArray[np.float64]]
    | Sequence[dict[str, npt.NDArray[np.float64]]]
    | None = None,
    title: str | None = None,
) -> Path:
    """A row of forward-up BEV images with metric axes, written as PNG (atomically).

    Args:
        panels: ``(title, (H, W, 3) uint8 image from this module)`` pairs, all on ``grid``.
        grid: the BEV grid; the axes show x forward (up) and y left (left), metres.
        path: output PNG.
        boxes: optional ``{"ground truth": (M, 7), "predicted": (K, 7)}`` boxes in the LiDAR
            frame, outlined on every panel (ground truth white, predictions yellow); or a list
            of such dicts, one per panel.
        title: optional figure title.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib import pyplot as plt

    (x0, x1), (y0, y1) = grid.x_range, grid.y_range
    fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 4.2), squeeze=False)
    colours = {
        "ground truth": "white",
        "predicted": "yellow",
        "static": "white",
        "moving": "orange",
    }
    per_panel = list(boxes) if isinstance(boxes, Sequence) else [boxes or {}] * len(panels)
    if len(per_panel) != len(panels):
        raise ValueError(f"boxes: {len(per_panel)} box sets for {len(panels)} panels")
    for ax, (name, image), shown in zip(axes[0], panels, per_panel, strict=True):
        # image row 0 is x_max, column 0 is y_max: extent = (left, right, bottom, top)
        ax.imshow(image, extent=(y1, y0, x0, x1), interpolation="nearest")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("y [m] (left +)", fontsize=8)
        ax.set_ylabel("x [m] (forward)", fontsize=8)
        ax.tick_params(labelsize=7)
        for kind, arr in shown.items():
            for corners in box_corners(arr):
                loop = np.vstack([corners, corners[:1]])
                ax.plot(loop[:, 1], loop[:, 0], color=colours.get(kind, "cyan"), lw=0.8)
        ax.set_xlim(y1, y0)
        ax.set_ylim(x0, x1)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    p = Path(path)
    with atomic_path(p, suffix=".png") as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return p
