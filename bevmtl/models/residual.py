"""LiMoSeg residual computation layer (paper §3.3.1).

Between the current frame ``F_0`` and each motion-compensated past frame ``F_k``:

    mul:  R_k = F_0 * F_k        static structure overlaps across frames and lights up,
                                 a moving object sits at different cells and goes dark (0)
    sub:  R_k = |F_0 - F_k|      the ablation: moving cells are large, static overlap is 0

then each ``R_k`` is normalised to [0, 1] per sample, frame and channel by dividing by its
maximum over the grid plus ``eps`` (an all-zero residual stays 0). No parameters; the same
function can run in the data path or inside the exported graph.
"""

from __future__ import annotations

from typing import Literal

from torch import Tensor, nn

ResidualMode = Literal["mul", "sub"]
RESIDUAL_MODES: tuple[str, ...] = ("mul", "sub")


class ResidualLayer(nn.Module):
    """``forward(frames: (B, T, C, H, W)) -> (B, T-1, C, H, W)`` residuals, in [0, 1].

    Frames are ordered ``[t, t-1, ...]`` (current first); ``T == 1`` gives ``(B, 0, C, H, W)``.

    Args:
        mode: ``"mul"`` (channel-wise product, the paper's default) or ``"sub"`` (absolute
            difference).
        eps: added to the per-map maximum before dividing (no division by zero).
    """

    def __init__(self, mode: ResidualMode = "mul", eps: float = 1e-6) -> None:
        super().__init__()
        if mode not in RESIDUAL_MODES:
            raise ValueError(f"residual mode must be one of {RESIDUAL_MODES}, got {mode!r}")
        if not eps > 0:
            raise ValueError(f"eps must be > 0, got {eps!r}")
        self.mode = mode
        self.eps = float(eps)

    def forward(self, frames: Tensor) -> Tensor:
        if frames.ndim != 5:
            raise ValueError(
                f"expected a (B, T, C, H, W) frame stack, got shape {tuple(frames.shape)}"
            )
        current, past = frames[:, :1], frames[:, 1:]
        res = current * past if self.mode == "mul" else (current - past).abs()
        peak = res.amax(dim=(-2, -1), keepdim=True)
        return res / (peak + self.eps)

    def extra_repr(self) -> str:
        return f"mode={self.mode!r}, eps={self.eps}"
