"""Task heads: plain, stateless torch ``nn.Module``s (no Lightning, Hydra or torchmetrics)."""

from .motion_seg import MotionSegHead

__all__ = ["MotionSegHead"]
