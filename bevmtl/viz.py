"""BEV pictures: frame stacks and motion masks as RGB images, forward pointing up.

Grids are stored with rows along x (forward) and columns along y (left) (``bevmtl.geometry``);
only here are they turned to image orientation: image up = forward (+x), image left = +y, so the
picture looks like a map seen from above with the car driving up the page.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import numpy.typing as npt

from bevmtl.data.labels import IGNORE, MOVING, STATIC
from bevmtl.fileio import atomic_path

__all__ = ["MASK_COLOURS", "frames_rgb", "mask_rgb", "save_png", "to_image", "upscale"]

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
