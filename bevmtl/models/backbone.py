"""BEVDetNet backbone: a U-Net of DownBlocks and UpBlocks over one BEV frame.

``forward(x: (B, C, H, W)) -> dict`` of named feature maps, ``H`` and ``W`` in BEV cells and
divisible by 32:

    stem  (B, stem_channels, H, W)          stride 1   3x3 conv-BN-ReLU
    enc1  (B, widths[0], H/2, W/2)          stride 2   DownBlock
    ...
    enc5  (B, widths[4], H/32, W/32)        stride 32  DownBlock
    out   (B, decoder_widths[4], H, W)      stride 1   5 UpBlocks, skips enc4..enc1, stem

Heads are built from ``out_channels`` (and ``strides``), never from retyped numbers.
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor, nn

from bevmtl.models.blocks import ConvBNReLU, DownBlock, UpBlock, check_divisible, check_widths

NUM_STAGES = 5
TOTAL_STRIDE = 2**NUM_STAGES


class BEVDetNetBackbone(nn.Module):
    """Shared BEV feature extractor (total stride 32, output at stride 1).

    Args:
        in_channels: BEV channels ``C`` per frame (default 3: height, intensity, density).
        widths: channels of ``enc1..enc5`` (strides 2..32).
        decoder_widths: channels of the 5 UpBlocks (strides 16, 8, 4, 2, 1); default
            ``(widths[3], widths[2], widths[1], widths[0], stem_channels)``. The last is ``out``.
        stem_channels: channels of the stride-1 stem.
    """

    def __init__(
        self,
        in_channels: int = 3,
        widths: Sequence[int] = (32, 64, 128, 128, 256),
        decoder_widths: Sequence[int] | None = None,
        stem_channels: int = 16,
    ) -> None:
        super().__init__()
        if not isinstance(in_channels, int) or in_channels < 1:
            raise ValueError(f"in_channels must be a positive int, got {in_channels!r}")
        if not isinstance(stem_channels, int) or stem_channels < 1:
            raise ValueError(f"stem_channels must be a positive int, got {stem_channels!r}")
        enc = check_widths("widths", widths, NUM_STAGES)
        if decoder_widths is None:
            decoder_widths = (*enc[-2::-1], stem_channels)
        dec = check_widths("decoder_widths", decoder_widths, NUM_STAGES)

        self.stem = ConvBNReLU(in_channels, stem_channels, 3)
        self.encoder = nn.ModuleList(
            DownBlock(cin, cout) for cin, cout in zip((stem_channels, *enc[:-1]), enc, strict=True)
        )
        # Skips, deepest first: enc4, enc3, enc2, enc1, stem.
        skips = (*enc[-2::-1], stem_channels)
        self.decoder = nn.ModuleList(
            UpBlock(cin, skip, cout)
            for cin, skip, cout in zip((enc[-1], *dec[:-1]), skips, dec, strict=True)
        )
        names = ["stem", *(f"enc{i + 1}" for i in range(NUM_STAGES)), "out"]
        self.out_channels: dict[str, int] = dict(
            zip(names, (stem_channels, *enc, dec[-1]), strict=True)
        )
        self.strides: dict[str, int] = dict(
            zip(names, (1, *(2 ** (i + 1) for i in range(NUM_STAGES)), 1), strict=True)
        )

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        """``x: (B, C, H, W)`` BEV frame -> feature maps keyed as ``out_channels``."""
        if x.ndim != 4:
            raise ValueError(f"expected a (B, C, H, W) BEV tensor, got shape {tuple(x.shape)}")
        check_divisible(x.shape, TOTAL_STRIDE, "BEVDetNetBackbone input")
        feats = {"stem": self.stem(x)}
        y = feats["stem"]
        for i, block in enumerate(self.encoder):
            y = feats[f"enc{i + 1}"] = block(y)
        skips = [feats[f"enc{i}"] for i in range(NUM_STAGES - 1, 0, -1)] + [feats["stem"]]
        for block, skip in zip(self.decoder, skips, strict=True):
            y = block(y, skip)
        feats["out"] = y
        return feats
