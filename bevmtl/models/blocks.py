"""BEVDetNet building blocks shared by the backbone and the heads.

Shapes are ``(B, C, H, W)`` in BEV cells. A ``DownBlock`` or ``StridedDownBlock`` halves ``H``
and ``W``, an ``UpBlock`` doubles them; all use only ops that TensorRT (and the Xavier/Orin DLA)
run natively: plain and stride-2 convolutions, batch norm, ReLU, 2x2 max-pool and a
kernel=stride=2 transposed convolution without ``output_padding``. The opt-in anti-aliased pool
(``BlurPool2d``) adds a stride-1 max-pool and a fixed depthwise convolution, which TensorRT runs
natively as well.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn


def check_divisible(shape: Sequence[int], stride: int, what: str = "input") -> None:
    """Raise ``ValueError`` unless ``shape[-2:]`` (H, W cells) is divisible by ``stride``.

    Args:
        shape: a tensor shape ending in ``(H, W)``.
        stride: the network's total stride (cells).
        what: the name of the tensor, for the message.
    """
    h, w = int(shape[-2]), int(shape[-1])
    if h % stride or w % stride:
        raise ValueError(
            f"{what} of shape {tuple(shape)} has (H, W)=({h}, {w}), which is not divisible by the "
            f"network stride {stride}; crop or pad the BEV grid to multiples of {stride} cells"
        )


def check_widths(name: str, widths: Sequence[int], length: int) -> tuple[int, ...]:
    """``widths`` as a tuple of ``length`` positive ints, or a ``ValueError`` naming ``name``."""
    values = tuple(widths)
    if len(values) != length or not all(isinstance(v, int) and v > 0 for v in values):
        raise ValueError(f"{name} must be {length} positive ints, got {widths!r}")
    return values


def init_weights(module: nn.Module) -> None:
    """Kaiming-normal (fan-out, ReLU) convolutions, unit/zero batch norm, zero biases."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d | nn.ConvTranspose2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


class ConvBNReLU(nn.Sequential):
    """``kernel_size`` x ``kernel_size`` convolution (same padding, no bias), batch norm, ReLU.

    ``(B, in_channels, H, W) -> (B, out_channels, H / stride, W / stride)``.
    """

    def __init__(
        self, in_channels: int, out_channels: int, kernel_size: int = 3, stride: int = 1
    ) -> None:
        if kernel_size % 2 != 1:
            raise ValueError(f"kernel_size must be odd for same padding, got {kernel_size}")
        if stride not in (1, 2):
            raise ValueError(f"stride must be 1 or 2, got {stride}")
        super().__init__(
            nn.Conv2d(
                in_channels,
                out_channels,
                kernel_size,
                stride=stride,
                padding=kernel_size // 2,
                bias=False,
            ),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(inplace=True),
        )
        init_weights(self)


class BlurPool2d(nn.Module):
    """Max over each 2x2 window at stride 1, then a 3x3 binomial blur at stride 2 (MaxBlurPool,
    Zhang 2019, "Making Convolutional Networks Shift-Invariant Again").

    ``(B, channels, H, W) -> (B, channels, H/2, W/2)``; ``H`` and ``W`` must be even. A 2x2
    max-pool at stride 2 keeps one phase of its input: moved by one cell, a map can come out of it
    different, not just moved by half a cell. Blurring before subsampling low-passes what is
    kept, so the two phases agree more closely. The blur is a fixed depthwise convolution
    (weights ``[1, 2, 1]^T [1, 2, 1] / 16``, zero padding: empty BEV cells are 0), a buffer
    outside the ``state_dict``, so checkpoints carry no extra key.
    """

    kernel: Tensor  # (channels, 1, 3, 3), the buffer

    def __init__(self, channels: int) -> None:
        super().__init__()
        taps = torch.tensor([1.0, 2.0, 1.0])
        kernel = (taps[:, None] * taps[None, :]) / 16.0
        self.register_buffer("kernel", kernel.expand(channels, 1, 3, 3).clone(), persistent=False)

    def forward(self, x: Tensor) -> Tensor:
        peak = nn.functional.max_pool2d(x, 2, stride=1)  # (B, C, H - 1, W - 1)
        # padding 1 on the (H - 1, W - 1) map at stride 2: floor((H - 2) / 2) + 1 = H / 2 rows
        kernel = self.kernel.to(dtype=peak.dtype)
        return nn.functional.conv2d(peak, kernel, stride=2, padding=1, groups=kernel.shape[0])


class DownBlock(nn.Sequential):
    """BEVDetNet downsampling block: 5x5 conv-BN-ReLU, 3x3 conv-BN-ReLU, 2x2 max-pool.

    ``(B, in_channels, H, W) -> (B, out_channels, H/2, W/2)``; ``H`` and ``W`` must be even.
    ``kernel_size`` replaces the first convolution's 5 (3: 0.36x its MACs). ``antialias``
    replaces the max-pool with a ``BlurPool2d`` (the same weights: a pool has none).
    """

    def __init__(
        self, in_channels: int, out_channels: int, kernel_size: int = 5, antialias: bool = False
    ) -> None:
        super().__init__(
            ConvBNReLU(in_channels, out_channels, kernel_size),
            ConvBNReLU(out_channels, out_channels, 3),
            BlurPool2d(out_channels) if antialias else nn.MaxPool2d(2),
        )


class StridedDownBlock(nn.Sequential):
    """A ``DownBlock`` that downsamples first: stride-2 5x5 conv-BN-ReLU, then 3x3 conv-BN-ReLU.

    ``(B, in_channels, H, W) -> (B, out_channels, H/2, W/2)``; ``H`` and ``W`` must be even.
    Both convolutions run at half resolution: a quarter of a ``DownBlock``'s MACs, and no
    narrow full-resolution layer (CPU kernels reach half their throughput on 8-channel maps).
    The stride-2 5x5 kernel still sees every input cell, so one-cell displacements are not
    lost the way a pooling-first stem would lose them. A different function from ``DownBlock``:
    weights do not carry over.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 5) -> None:
        super().__init__(
            ConvBNReLU(in_channels, out_channels, kernel_size, stride=2),
            ConvBNReLU(out_channels, out_channels, 3),
        )


class UpBlock(nn.Module):
    """BEVDetNet upsampling block: 2x2 transposed conv (stride 2), concat skip, 3x3 conv-BN-ReLU.

    ``forward(x: (B, in_channels, H, W), skip: (B, skip_channels, 2H, 2W) | None)
    -> (B, out_channels, 2H, 2W)``. The transposed convolution keeps ``out_channels`` and has no
    bias (the batch norm after the next convolution would cancel it).
    """

    def __init__(self, in_channels: int, skip_channels: int, out_channels: int) -> None:
        super().__init__()
        if skip_channels < 0:
            raise ValueError(f"skip_channels must be >= 0, got {skip_channels}")
        self.skip_channels = skip_channels
        self.up = nn.ConvTranspose2d(in_channels, out_channels, 2, stride=2, bias=False)
        self.conv = ConvBNReLU(out_channels + skip_channels, out_channels, 3)
        init_weights(self)

    def forward(self, x: Tensor, skip: Tensor | None = None) -> Tensor:
        x = self.up(x)
        if self.skip_channels:
            if skip is None:
                raise ValueError(f"UpBlock expects a skip with {self.skip_channels} channels")
            x = torch.cat([x, skip], dim=1)
        elif skip is not None:
            raise ValueError("UpBlock was built with skip_channels=0 but got a skip tensor")
        return self.conv(x)
