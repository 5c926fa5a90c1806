"""Model statistics: parameters, FP32 size, multiply-accumulates and CPU latency.

These back ``bevmtl-bench model``. MACs count only convolutions and linear layers (batch norm,
ReLU, pooling, concatenation and the residual products are memory-bound and left out), which is
the convention of the papers' GMAC figures.
"""

from __future__ import annotations

import copy
import statistics
import time
from collections.abc import Sequence
from typing import Any

import torch
from torch import Tensor, nn


def _as_args(example_inputs: Any) -> tuple[Any, ...]:
    return tuple(example_inputs) if isinstance(example_inputs, list | tuple) else (example_inputs,)


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters (all, or only those with ``requires_grad``)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


def fp32_size_mb(module: nn.Module) -> float:
    """Size of the weights stored in FP32, in MB (10^6 bytes).

    Counts parameters and floating-point buffers (batch-norm running statistics); integer
    buffers such as ``num_batches_tracked`` are not part of a deployed engine.
    """
    buffers = sum(b.numel() for b in module.buffers() if b.is_floating_point())
    return 4 * (count_parameters(module) + buffers) / 1e6


def _macs(layer: nn.Module, inputs: tuple[Tensor, ...], output: Tensor) -> int:
    if isinstance(layer, nn.ConvTranspose2d):
        # Each input element scatters into out_channels/groups x kernel area outputs.
        kernel = layer.kernel_size[0] * layer.kernel_size[1]
        return inputs[0].numel() * (layer.out_channels // layer.groups) * kernel
    if isinstance(layer, nn.Conv2d):
        kernel = layer.kernel_size[0] * layer.kernel_size[1]
        return output.numel() * (layer.in_channels // layer.groups) * kernel
    if isinstance(layer, nn.Linear):
        return output.numel() * layer.in_features
    return 0


def count_macs(module: nn.Module, example_inputs: Any) -> int:
    """Multiply-accumulates of one ``module(*example_inputs)`` call (eval mode, no grad).

    ``example_inputs`` is a tensor or a tuple of positional arguments; the count is for its
    batch size. Works on ``meta`` tensors (with the module on ``meta``), so a full-size count
    needs no memory or compute. Layers called several times (shared weights) count every call.

    MACs per layer: ``Conv2d``: output elements x (in_channels / groups) x kernel area;
    ``ConvTranspose2d``: input elements x (out_channels / groups) x kernel area;
    ``Linear``: output elements x in_features.
    """
    total = 0

    def hook(layer: nn.Module, inputs: tuple[Tensor, ...], output: Tensor) -> None:
        nonlocal total
        total += _macs(layer, inputs, output)

    layers = (nn.Conv2d, nn.ConvTranspose2d, nn.Linear)
    handles = [m.register_forward_hook(hook) for m in module.modules() if isinstance(m, layers)]
    was_training = module.training
    try:
        module.eval()
        with torch.no_grad():
            module(*_as_args(example_inputs))
    finally:
        module.train(was_training)
        for handle in handles:
            handle.remove()
    return total


def latency_ms(
    module: nn.Module,
    example_inputs: Any,
    threads: int = 1,
    repeat: int = 20,
    warmup: int = 3,
    channels_last: bool = False,
) -> tuple[float, float]:
    """Median and 90th-percentile wall time (ms) of one forward in eval mode under inference mode.

    ``threads`` sets ``torch.set_num_threads`` for the measurement (restored afterwards).
    ``channels_last`` times a copy of the module (and of 4-D inputs) in NHWC memory format,
    which oneDNN runs markedly faster on CPU for narrow convolutions; ``module`` is untouched.
    """
    if threads < 1 or repeat < 1 or warmup < 0:
        raise ValueError(
            f"need threads >= 1, repeat >= 1, warmup >= 0; got {threads}, {repeat}, {warmup}"
        )
    args = _as_args(example_inputs)
    if channels_last:
        module = copy.deepcopy(module).to(memory_format=torch.channels_last)  # type: ignore[call-overload]
        args = tuple(
            a.contiguous(memory_format=torch.channels_last)
            if isinstance(a, Tensor) and a.ndim == 4
            else a
            for a in args
        )
    old_threads = torch.get_num_threads()
    was_training = module.training
    samples: list[float] = []
    try:
        torch.set_num_threads(threads)
        module.eval()
        with torch.inference_mode():
            for _ in range(warmup):
                module(*args)
            for _ in range(repeat):
                t0 = time.perf_counter()
                module(*args)
                samples.append((time.perf_counter() - t0) * 1e3)
    finally:
        torch.set_num_threads(old_threads)
        module.train(was_training)
    return statistics.median(samples), _percentile(samples, 0.9)


def _percentile(samples: Sequence[float], q: float) -> float:
    ordered = sorted(samples)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]
