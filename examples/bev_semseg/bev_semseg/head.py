"""BEV semantic segmentation head: per-cell class logits from the backbone's stride-1 features.

Shapes: B batch, C feature channels (the backbone's ``out_channels["out"]``), H x W cells of the
BEV grid (rows along x, columns along y), K classes.

    features (B, C, H, W) -> 3x3 conv-BN-ReLU (hidden) -> 1x1 conv -> {"logits": (B, K, H, W)}

Targets, the loss and decoding (argmax) live in ``bev_semseg.task``. This module imports only
torch.
"""

from __future__ import annotations

from torch import Tensor, nn

__all__ = ["BEVSemSegHead"]


class BEVSemSegHead(nn.Module):
    """Per-cell class logits on a stride-1 BEV feature map; stateless, no loss, no targets.

    Args:
        in_channels: C, channels of the input features.
        num_classes: K, semantic classes (one logit map each).
        hidden_channels: width of the 3x3 conv.

    ``forward(features (B, C, H, W)) -> {"logits": (B, K, H, W)}`` (raw logits; softmax over K
    gives class probabilities).
    """

    def __init__(self, in_channels: int, num_classes: int, hidden_channels: int = 32) -> None:
        super().__init__()
        for name, value in (
            ("in_channels", in_channels),
            ("num_classes", num_classes),
            ("hidden_channels", hidden_channels),
        ):
            if int(value) < 1:
                raise ValueError(f"BEVSemSegHead.{name} must be >= 1, got {value}")
        self.in_channels = int(in_channels)
        self.num_classes = int(num_classes)
        self.hidden_channels = int(hidden_channels)
        conv = nn.Conv2d(self.in_channels, self.hidden_channels, 3, padding=1, bias=False)
        self.block = nn.Sequential(
            conv, nn.BatchNorm2d(self.hidden_channels), nn.ReLU(inplace=True)
        )
        self.classifier = nn.Conv2d(self.hidden_channels, self.num_classes, 1)
        nn.init.kaiming_normal_(conv.weight, mode="fan_out", nonlinearity="relu")
        # Near-equal logits at the start: the loss begins at ln K, no class is favoured.
        nn.init.normal_(self.classifier.weight, std=0.01)
        assert self.classifier.bias is not None
        nn.init.zeros_(self.classifier.bias)

    def forward(self, features: Tensor) -> dict[str, Tensor]:
        """``features (B, C, H, W)`` -> ``{"logits": (B, K, H, W)}``."""
        if features.ndim != 4 or features.shape[1] != self.in_channels:
            raise ValueError(
                f"BEVSemSegHead expects features (B, {self.in_channels}, H, W), got "
                f"{tuple(features.shape)}"
            )
        return {"logits": self.classifier(self.block(features))}
