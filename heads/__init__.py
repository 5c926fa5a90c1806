"""Task heads: plain, stateless torch ``nn.Module``s (no Lightning, Hydra or torchmetrics)."""

from .keypoint import KeypointHead
from .motion_seg import MotionSegHead

__all__ = ["KeypointHead", "MotionSegHead"]
