"""LiMoSeg motion-segmentation head: per-frame encoders, stage-wise fusion, joint encoder-decoder.

Shapes: B batch, T frames ordered [t, t-1, ...], C BEV channels, H x W cells (divisible by 32),
e_s = ``encoder_widths[s-1]``, j_i = ``joint_widths[i-1]``.

    frames (B, T, C, H, W) -> ResidualLayer -> R (B, T-1, C, H, W), in [0, 1]
    per-frame encoders, 3 DownBlocks: input F_0 (current) or [F_k, R_k] (past frame k)
        stage s = 1, 2, 3: (B, e_s, H/2^s, W/2^s) per frame
    fusion of stage s: 1x1 conv-BN-ReLU(cat(F_0..F_{T-1}, F_0*F_1 .. F_0*F_{T-1})) -> (B, e_s, ...)
    joint encoder, 4 DownBlocks: x1 = fused1 (stride 2) -> j_1 (stride 4); x2 = [j_1, fused2]
        -> j_2 (8); x3 = [j_2, fused3] -> j_3 (16); x4 = j_3 -> j_4 (32)
    decoder, 5 UpBlocks with skips x4, x3, x2, x1 (strides 16, 8, 4, 2; none at stride 1),
        3x3 conv-BN-ReLU, 1x1 conv -> {"logits": (B, num_classes, H, W)}

Opt-in CPU-speed variants (each changes the function; the defaults are the paper's layers):
``stem="strided"`` makes every per-frame encoder's first block a ``StridedDownBlock`` (both its
convolutions at stride 2), ``upsample="shuffle"`` ends the decoder at stride 2 (4 UpBlocks, the
3x3 block at stride 2, a 1x1 conv to ``4 * num_classes`` channels and a 2x2 pixel shuffle), and
``kernel_size=3`` shrinks every DownBlock's 5x5 convolution. With the first two the head has no
convolution at full resolution.

``single_encoder=True`` stacks the frames and residuals as channels into one encoder (no
fusion). With ``current_channels`` the current frame's stage features come from a shared
backbone (``current_features["enc1".."enc3"]``) and the head has no current-frame encoder.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import torch
from torch import Tensor, nn

from bevmtl.models.blocks import (
    ConvBNReLU,
    DownBlock,
    StridedDownBlock,
    UpBlock,
    check_divisible,
    check_widths,
)
from bevmtl.models.residual import RESIDUAL_MODES, ResidualLayer

TOTAL_STRIDE = 32
STEMS: tuple[str, ...] = ("pool", "strided")
UPSAMPLES: tuple[str, ...] = ("conv", "shuffle")


class _FrameEncoder(nn.Module):
    """3 DownBlocks; ``(B, C_in, H, W) -> [(B, e_s, H/2^s, W/2^s) for s = 1, 2, 3]``.

    ``stem="strided"``: the first is a ``StridedDownBlock``; ``kernel_size``: the DownBlocks'
    first convolution.
    """

    def __init__(
        self,
        in_channels: int,
        widths: Sequence[int],
        stem: str = "pool",
        kernel_size: int = 5,
        antialias: bool = False,
    ) -> None:
        super().__init__()
        cins = (in_channels, *widths[:-1])
        self.blocks = nn.ModuleList(
            StridedDownBlock(a, b, kernel_size)
            if s == 0 and stem == "strided"
            else DownBlock(a, b, kernel_size, antialias)
            for s, (a, b) in enumerate(zip(cins, widths, strict=True))
        )

    def forward(self, x: Tensor) -> list[Tensor]:
        stages = []
        for block in self.blocks:
            x = block(x)
            stages.append(x)
        return stages


class _StageFusion(nn.Module):
    """Concat of T frames' features plus the products F_0*F_k, reduced by a 1x1 conv."""

    def __init__(self, channels: int, num_frames: int, joint_features: bool) -> None:
        super().__init__()
        self.joint_features = joint_features
        parts = num_frames + (num_frames - 1 if joint_features else 0)
        self.reduce = ConvBNReLU(parts * channels, channels, 1)

    def forward(self, feats: list[Tensor]) -> Tensor:
        products = [feats[0] * f for f in feats[1:]] if self.joint_features else []
        return self.reduce(torch.cat([*feats, *products], dim=1))


class MotionSegHead(nn.Module):
    """Moving/static logits per BEV cell from a stack of motion-compensated frames.

    The default widths fit the paper's budget with margin: 1.22 M parameters, 4.9 MB in FP32
    and 4.64 GMAC per forward at 480 x 320 with T = 3 (LiMoSeg: 35 MB; budget 6 GMAC). Most
    MACs sit in the full- and half-resolution convolutions, so widen the deep stages first.

    Args:
        in_channels: BEV channels ``C`` per frame.
        num_frames: ``T`` >= 1, the current frame plus ``T - 1`` past frames.
        encoder_widths: channels of the 3 per-frame encoder stages (strides 2, 4, 8).
        joint_widths: channels of the 4 joint-encoder DownBlocks (strides 4, 8, 16, 32).
        num_classes: 2 (static, moving) or 1 (a moving logit).
        shared_encoders: one encoder (shared weights) for all frames instead of one per frame;
            the current frame's residual channels are then its residual with itself.
        residual: ``"mul"``, ``"sub"`` or ``None`` (no residual channels).
        single_encoder: frames and residuals stacked as channels into one encoder.
        joint_features: add the products ``F_0*F_k`` to the fusion (False: concat only).
        current_channels: channels of the backbone's ``enc1..enc3`` when they replace the head's
            current-frame encoder (a 1x1 conv-BN-ReLU adapts widths that differ).
        decoder_widths: channels of the 5 UpBlocks (strides 16, 8, 4, 2, 1); the last is also
            the width of the full-resolution conv block. Default ``(j_3, j_2, j_1, e_1, e_1)``.
            With ``upsample="shuffle"`` the last is the width of the stride-2 conv block.
        prior_prob: initial probability of the moving class (bias prior of the last conv).
        stem: ``"pool"`` (paper: 5x5 and 3x3 convs at full resolution, then max-pool) or
            ``"strided"`` (both at stride 2) for the per-frame encoders' first block.
        upsample: ``"conv"`` (paper: an UpBlock to full resolution and a 3x3 block there) or
            ``"shuffle"`` (decode to stride 2, predict 2x2 cells per position, pixel shuffle).
        kernel_size: the DownBlocks' first convolution, 5 (paper) or 3.
        antialias: every DownBlock pools with ``BlurPool2d`` (a max at stride 1, then a blur at
            stride 2) instead of the paper's 2x2 max-pool, so that a scene moved by one cell
            is seen more nearly the same (the encoders' stride phase; ``tta=shift`` measures
            how much a model depends on it). No weights change; a step takes about a third longer
            on one CPU core.
    """

    def __init__(
        self,
        in_channels: int = 3,
        num_frames: int = 3,
        encoder_widths: Sequence[int] = (8, 16, 32),
        joint_widths: Sequence[int] = (24, 48, 96, 128),
        num_classes: int = 2,
        shared_encoders: bool = False,
        residual: Literal["mul", "sub"] | None = "mul",
        single_encoder: bool = False,
        joint_features: bool = True,
        current_channels: Sequence[int] | None = None,
        decoder_widths: Sequence[int] | None = None,
        prior_prob: float = 0.02,
        stem: Literal["pool", "strided"] = "pool",
        upsample: Literal["conv", "shuffle"] = "conv",
        kernel_size: int = 5,
        antialias: bool = False,
    ) -> None:
        super().__init__()
        for name, value in (("in_channels", in_channels), ("num_frames", num_frames)):
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an int >= 1, got {value!r}")
        if num_classes not in (1, 2):
            raise ValueError(f"num_classes must be 1 or 2, got {num_classes!r}")
        if residual is not None and residual not in RESIDUAL_MODES:
            raise ValueError(f"residual must be one of {RESIDUAL_MODES} or None, got {residual!r}")
        if not 0.0 < prior_prob < 1.0:
            raise ValueError(f"prior_prob must be in (0, 1), got {prior_prob!r}")
        if stem not in STEMS:
            raise ValueError(f"stem must be one of {STEMS}, got {stem!r}")
        if upsample not in UPSAMPLES:
            raise ValueError(f"upsample must be one of {UPSAMPLES}, got {upsample!r}")
        if kernel_size not in (3, 5):
            raise ValueError(f"kernel_size must be 3 or 5, got {kernel_size!r}")
        if not isinstance(antialias, bool):
            raise ValueError(f"antialias must be true or false, got {antialias!r}")
        enc = check_widths("encoder_widths", encoder_widths, 3)
        jnt = check_widths("joint_widths", joint_widths, 4)
        if decoder_widths is None:
            decoder_widths = (*jnt[2::-1], enc[0], enc[0])
        dec = check_widths("decoder_widths", decoder_widths, 5)
        cur = (
            None
            if current_channels is None
            else check_widths("current_channels", current_channels, 3)
        )
        if single_encoder and (cur is not None or shared_encoders):
            raise ValueError("single_encoder=True excludes current_channels and shared_encoders")
        self.num_frames, self.in_channels, self.current_channels = num_frames, in_channels, cur
        self.shared_encoders, self.single_encoder = shared_encoders, single_encoder

        self.residual = None if residual is None else ResidualLayer(residual)
        res_ch = self._res_channels = in_channels if residual is not None and num_frames > 1 else 0
        own_frames = num_frames - (cur is not None)  # frames the head encodes itself
        if single_encoder:
            self.encoders = nn.ModuleList(
                [
                    _FrameEncoder(
                        num_frames * in_channels + (num_frames - 1) * res_ch,
                        enc,
                        stem,
                        kernel_size,
                        antialias,
                    )
                ]
            )
        elif shared_encoders:
            self.encoders = nn.ModuleList(
                [_FrameEncoder(in_channels + res_ch, enc, stem, kernel_size, antialias)][
                    :own_frames
                ]
            )
        else:  # one per frame; frame 0 only without a backbone, past frames see [F_k, R_k]
            cins = ([] if cur else [in_channels]) + [in_channels + res_ch] * (num_frames - 1)
            self.encoders = nn.ModuleList(
                _FrameEncoder(c, enc, stem, kernel_size, antialias) for c in cins
            )
        self.adapters = nn.ModuleList(
            nn.Identity() if c == e else ConvBNReLU(c, e, 1)
            for c, e in zip(cur or (), enc, strict=False)
        )
        self.fusions = nn.ModuleList(
            [] if single_encoder else (_StageFusion(e, num_frames, joint_features) for e in enc)
        )
        self.joint = nn.ModuleList(
            DownBlock(a, b, kernel_size, antialias)
            for a, b in zip((enc[0], jnt[0] + enc[1], jnt[1] + enc[2], jnt[2]), jnt, strict=True)
        )
        skips = (jnt[2], jnt[1] + enc[2], jnt[0] + enc[1], enc[0], 0)
        ups = zip((jnt[3], *dec[:-1]), skips, dec, strict=True)
        if upsample == "shuffle":  # no UpBlock to stride 1: refine at stride 2 from dec[3]
            ups = zip((jnt[3], *dec[:3]), skips[:4], dec[:4], strict=True)
        self.decoder = nn.ModuleList(UpBlock(a, s, b) for a, s, b in ups)
        refine_in = dec[3] if upsample == "shuffle" else dec[4]
        self.refine = ConvBNReLU(refine_in, dec[-1], 3)
        # "shuffle": 4 logits per class, one per cell of each 2x2 block (PixelShuffle's order)
        cells = 4 if upsample == "shuffle" else 1
        self.classifier = nn.Conv2d(dec[-1], num_classes * cells, 1)
        self.shuffle = nn.PixelShuffle(2) if upsample == "shuffle" else nn.Identity()
        # Small weights and a bias prior: p(moving) ~ prior_prob at the start (focal-loss style).
        nn.init.normal_(self.classifier.weight, std=0.01)
        prior = torch.zeros(num_classes)  # 2 classes: softmax gives p(moving) = prior_prob
        prior[-1] = math.log(prior_prob / (1.0 - prior_prob))
        self.classifier.bias = nn.Parameter(prior.repeat_interleave(cells))

    def forward(
        self, frames: Tensor, current_features: dict[str, Tensor] | None = None
    ) -> dict[str, Tensor]:
        """``frames: (B, T, C, H, W)`` -> ``{"logits": (B, num_classes, H, W)}``."""
        self._check(frames, current_features)
        res = self.residual(frames) if self.residual is not None else None
        if self.single_encoder:
            stacked = (
                frames.flatten(1, 2)
                if res is None
                else torch.cat([frames.flatten(1, 2), res.flatten(1, 2)], 1)
            )
            fused = self.encoders[0](stacked)
        else:
            per_frame = self._encode_frames(frames, res, current_features)
            fused = [fuse([f[s] for f in per_frame]) for s, fuse in enumerate(self.fusions)]
        return {"logits": self._joint_decode(fused)}

    def _encode_frames(
        self, frames: Tensor, res: Tensor | None, current: dict[str, Tensor] | None
    ) -> list[list[Tensor]]:
        """Per frame (current first), its 3 stage features."""
        inputs = [
            frames[:, k] if res is None or k == 0 else torch.cat([frames[:, k], res[:, k - 1]], 1)
            for k in range(frames.shape[1])
        ]
        if self.shared_encoders and self.residual is not None and self._res_channels:
            # Same input width for every frame: the current frame's residual with itself.
            own = self.residual(frames[:, :1].expand(-1, 2, -1, -1, -1))[:, 0]
            inputs[0] = torch.cat([inputs[0], own], 1)
        inputs = inputs[1:] if current is not None else inputs
        if self.shared_encoders and inputs:  # one pass over all frames along the batch
            stages = self.encoders[0](torch.cat(inputs, 0))
            per_frame = [
                list(f) for f in zip(*(s.chunk(len(inputs), 0) for s in stages), strict=True)
            ]
        else:
            per_frame = [enc(x) for enc, x in zip(self.encoders, inputs, strict=True)]
        if current is not None:
            per_frame.insert(0, [a(current[f"enc{s + 1}"]) for s, a in enumerate(self.adapters)])
        return per_frame

    def _joint_decode(self, fused: list[Tensor]) -> Tensor:
        x1 = fused[0]
        x2 = torch.cat([self.joint[0](x1), fused[1]], 1)
        x3 = torch.cat([self.joint[1](x2), fused[2]], 1)
        x4 = self.joint[2](x3)
        y = self.joint[3](x4)
        skips = (x4, x3, x2, x1, None)[: len(self.decoder)]  # 4 UpBlocks with "shuffle"
        for up, skip in zip(self.decoder, skips, strict=True):
            y = up(y, skip)
        return self.shuffle(self.classifier(self.refine(y)))

    def _check(self, frames: Tensor, current: dict[str, Tensor] | None) -> None:
        if frames.ndim != 5 or frames.shape[1:3] != (self.num_frames, self.in_channels):
            raise ValueError(
                f"frames must be (B, T={self.num_frames}, C={self.in_channels}, H, W), "
                f"got shape {tuple(frames.shape)}"
            )
        check_divisible(frames.shape, TOTAL_STRIDE, "MotionSegHead frames")
        if (current is None) != (self.current_channels is None):
            raise ValueError(
                "current_features must be given exactly when the head was built with "
                f"current_channels (current_channels={self.current_channels})"
            )
        missing = [k for k in ("enc1", "enc2", "enc3") if current is not None and k not in current]
        if missing:
            raise ValueError(f"current_features lacks {missing} (has {sorted(current or {})})")
