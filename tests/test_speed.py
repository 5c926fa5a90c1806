"""``bevmtl.export.speed`` and ``bevmtl-bench model`` / ``gpu``: MACs per profiled kernel by
hand, the profile's MACs summing to the model's, every variant timed, clear errors.

No test asserts a time: speed is measured by the bench commands, not by tests.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from conftest import TINY_TRAIN
from torch import nn

pytestmark = pytest.mark.usefixtures("one_torch_thread")

T, C, H, W = 3, 3, 32, 64


def _tiny_model(**head: Any) -> Any:
    from bevmtl.heads import MotionSegHead
    from bevmtl.models.multitask import MultiTaskModel
    from bevmtl.tasks import MotionSegTask

    net = MotionSegHead(encoder_widths=(8, 8, 16), joint_widths=(8, 16, 16, 16), **head)
    return MultiTaskModel({"motion": MotionSegTask(net)}).eval()


def test_graph_macs_of_a_conv_and_a_transposed_conv_by_hand(tmp_path: Path) -> None:
    from bevmtl.export.speed import _graph_macs

    class Net(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.conv = nn.Conv2d(3, 8, 3, padding=1, stride=2)
            self.up = nn.ConvTranspose2d(8, 4, 2, stride=2)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.up(self.conv(x))

    path = tmp_path / "net.onnx"
    torch.onnx.export(Net().eval(), (torch.rand(1, 3, 16, 20),), str(path), dynamo=False)
    macs = _graph_macs(path)
    # conv: 8 x 10 output cells x 8 outputs x 3 inputs x 3 x 3; up: 8 x 10 inputs x 8 x 4 x 2 x 2
    assert set(macs.values()) == {8 * 10 * 8 * 3 * 9, 8 * 10 * 8 * 4 * 4}
    assert macs["/conv"] == 8 * 10 * 8 * 3 * 9 and macs["/up"] == 8 * 10 * 8 * 4 * 4


def test_short_names_keep_the_module() -> None:
    from bevmtl.export.speed import _short

    name = "/model/motion/_head/encoders.1/blocks.0/blocks.0.0/blocks.0.0.2/Relu_output_0"
    assert _short(name) == "motion/encoders.1/blocks.0.0"
    assert _short("/model/motion/_head/classifier/Conv") == "motion/classifier"
    assert _short("motion_logits_nchwc") == "motion_logits_nchwc"


@pytest.mark.parametrize("head", [{}, {"stem": "strided", "upsample": "shuffle"}])
def test_layer_profile_macs_sum_to_the_models(tmp_path: Path, head: dict[str, Any]) -> None:
    """FP32 (fused Conv+ReLU, NCHWc) and INT8 (QLinearConv, NHWC): each profiled convolution
    finds its MACs, and together they are the model's ``count_macs``."""
    from bevmtl.export.graph import DeployableGraph
    from bevmtl.export.speed import format_layers, layer_profile, onnx_files
    from bevmtl.models.profile import count_macs

    model = _tiny_model(**head)
    window = torch.rand(1, T, C, H, W)
    expected = count_macs(model, ({"bev": window},))
    cal = [np.random.default_rng(k).random((T, C, H, W), dtype=np.float32) for k in range(2)]
    files = onnx_files(DeployableGraph(model, (T, C, H, W)), tmp_path, cal)
    assert sorted(files) == ["fp32", "int8", "int8_cpu"]
    for kind in ("fp32", "int8_cpu"):
        rows = layer_profile(files[kind], window.numpy(), threads=1, runs=2)
        convs = [r for r in rows if r.macs]
        assert sum(r.macs for r in convs) == expected, kind
        assert all(r.ms > 0 and math.isfinite(r.gmacs) for r in convs)
        assert [r.ms for r in rows] == sorted((r.ms for r in rows), reverse=True)
        text = format_layers(rows, 3, sgemm=40.0)
        assert "| by time |" in text and "| slowest per MAC |" in text


def test_variant_timings_rows(tmp_path: Path) -> None:
    from bevmtl.export.speed import format_variants, variant_timings

    model = _tiny_model()
    cal = [np.random.default_rng(0).random((T, C, H, W), dtype=np.float32)]
    rows = variant_timings(model, (T, C, H, W), 10**6, 40.0, cal, 1, 2, tmp_path)
    names = [r.name for r in rows]
    assert names == [
        "pytorch fp32 NCHW",
        "pytorch fp32 channels-last",
        "pytorch bf16 autocast, channels-last",
        "onnxruntime fp32",
        "onnxruntime int8",
        "onnxruntime int8_cpu",
    ]
    assert all(r.median_ms > 0 and r.ratio == pytest.approx(r.gmacs / 40.0) for r in rows)
    assert (tmp_path / "model_int8_cpu.onnx").is_file()  # kept for layer_profile
    # the model the caller passed keeps its layout (channels-last ran on a copy)
    weight = next(p for p in model.parameters() if p.ndim == 4)
    assert weight.is_contiguous()
    assert "| onnxruntime int8_cpu |" in format_variants(rows, 10**6, 40.0)


def test_sgemm_reference_restores_threads() -> None:
    from bevmtl.export.speed import sgemm_gmacs

    before = torch.get_num_threads()
    assert sgemm_gmacs(n=128, repeat=2, threads=1) > 0
    assert torch.get_num_threads() == before


def test_device_timings_on_cpu_skip_what_needs_cuda() -> None:
    from bevmtl.export.speed import device_timings

    rows = device_timings(_tiny_model(), (T, C, H, W), 10**6, device="cpu", repeat=2)
    assert [r.name for r in rows] == ["pytorch fp32 (cpu)", "pytorch fp16 (cpu)", "tensorrt"]
    assert rows[0].median_ms > 0 and rows[1].note == "CUDA only"
    assert rows[2].note.startswith("skipped: ")


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error without a GPU")
def test_bench_gpu_without_cuda_is_a_one_line_error(capsys: Any) -> None:
    from bevmtl.cli.bench import main

    with pytest.raises(SystemExit) as exc:
        main(["gpu", "--repeat", "1", "--no-engines", *TINY_TRAIN[1:2]])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("bevmtl-bench: error: ") and "no CUDA GPU" in err[-1]


@pytest.mark.slow
def test_bench_model_speed_table_and_profile(tiny_root: Path, capsys: Any) -> None:
    from bevmtl.cli.bench import main

    args = ["model", "--train-steps", "0", "--repeat", "1", "--calibration-windows", "2"]
    assert main([*args, "--top", "3", f"data.root={tiny_root}", *TINY_TRAIN[:6]]) == 0
    out = capsys.readouterr().out
    assert "one-thread SGEMM" in out
    for name in ("pytorch fp32 NCHW", "onnxruntime fp32", "onnxruntime int8_cpu"):
        assert f"| {name} |" in out
    assert "per-layer profile, onnxruntime int8_cpu:" in out and "| slowest per MAC |" in out


def test_fast_head_exports_within_the_parity_gate(tmp_path: Path) -> None:
    """stem=strided, upsample=shuffle, kernel_size=3: the ONNX graph (stride-2 convolutions,
    DepthToSpace for the pixel shuffle) computes what PyTorch does, to the export's 1e-4."""
    from bevmtl.export.graph import DeployableGraph
    from bevmtl.export.speed import graph_feeds, onnx_files, ort_session

    model = _tiny_model(stem="strided", upsample="shuffle", kernel_size=3)
    with torch.no_grad():  # non-trivial batch-norm statistics and weights
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    files = onnx_files(DeployableGraph(model, (T, C, H, W)), tmp_path, None)
    session = ort_session(files["fp32"], 1)
    for seed in range(3):
        window = torch.rand(1, T, C, H, W, generator=torch.Generator().manual_seed(seed))
        with torch.no_grad():
            ref = model({"bev": window})["motion"]["logits"].numpy()
        (got,) = session.run(None, graph_feeds(session, window.numpy()))
        assert got.shape == ref.shape == (1, 2, H, W)
        assert float(np.abs(got - ref).max()) <= 1e-4
