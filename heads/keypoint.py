"""BEVDetNet keypoint head: per-class object-centre heatmaps and box regression at the centres.

Shapes: B batch, C_in feature channels of the backbone's stride-1 map, H x W cells, K classes,
N_b yaw bins.

    features (B, C_in, H, W) -> one branch per output, each 3x3 conv-BN-ReLU then a 1x1 conv:
        heatmap  (B, K, H, W)    centre logits (sigmoid -> probability), prior-initialised bias
        offset   (B, 2, H, W)    sub-cell offset of the centre along rows (x) and columns (y),
                                 in cells, target in [0, 1)
        z        (B, 1, H, W)    box centre height [m] in the LiDAR frame
        size     (B, 3, H, W)    log of l, w, h [log m]
        yaw_bin  (B, N_b, H, W)  yaw bin logits; bin i covers [-pi + i*2pi/N_b, -pi + (i+1)*2pi/N_b)
        yaw_res  (B, N_b, H, W)  in-bin residual of each bin, in bin widths, target in [-0.5, 0.5)

Targets, losses and decoding to boxes in metres live in ``bevmtl.tasks.detection``.
"""

from __future__ import annotations

import math

from torch import Tensor, nn

from bevmtl.models.blocks import ConvBNReLU

__all__ = ["KeypointHead"]


def _branch(in_channels: int, hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(ConvBNReLU(in_channels, hidden, 3), nn.Conv2d(hidden, out, 1))


class KeypointHead(nn.Module):
    """Centre heatmap + box regression on a stride-1 BEV feature map (see the module docstring).

    Args:
        in_channels: channels of the input features (the backbone's ``out_channels["out"]``).
        num_classes: K, object classes (one heatmap each).
        hidden_channels: width of each branch's 3x3 conv.
        num_yaw_bins: N_b, yaw bins over the full circle.
        prior_prob: initial centre probability of every cell (the heatmap bias).
    """

    def __init__(
        self,
        in_channels: int,
        num_classes: int = 3,
        hidden_channels: int = 64,
        num_yaw_bins: int = 8,
        prior_prob: float = 0.01,
    ) -> None:
        super().__init__()
        for name, value in (
            ("in_channels", in_channels),
            ("num_classes", num_classes),
            ("hidden_channels", hidden_channels),
            ("num_yaw_bins", num_yaw_bins),
        ):
            if value < 1:
                raise ValueError(f"KeypointHead.{name} must be >= 1, got {value}")
        if not 0.0 < prior_prob < 1.0:
            raise ValueError(f"KeypointHead.prior_prob must be in (0, 1), got {prior_prob}")
        self.num_classes, self.num_yaw_bins = num_classes, num_yaw_bins
        outputs = {
            "heatmap": num_classes,
            "offset": 2,
            "z": 1,
            "size": 3,
            "yaw_bin": num_yaw_bins,
            "yaw_res": num_yaw_bins,
        }
        self.branches = nn.ModuleDict(
            {k: _branch(in_channels, hidden_channels, n) for k, n in outputs.items()}
        )
        branch = self.branches["heatmap"]
        assert isinstance(branch, nn.Sequential)
        heat = branch[-1]
        assert isinstance(heat, nn.Conv2d) and heat.bias is not None
        nn.init.constant_(heat.bias, -math.log((1.0 - prior_prob) / prior_prob))
        nn.init.normal_(heat.weight, std=0.001)

    def forward(self, features: Tensor) -> dict[str, Tensor]:
        """``features (B, C_in, H, W)`` -> raw maps (see the module docstring)."""
        if features.ndim != 4:
            raise ValueError(f"features must be (B, C, H, W), got {tuple(features.shape)}")
        return {name: branch(features) for name, branch in self.branches.items()}
