"""Networks: blocks, BEVDetNet backbone, residual layer, MotionSegHead, model statistics.

Every model is tested the timm way on inputs with H != W: right output shape, finite values, and
every parameter receives a non-zero gradient.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
import torch
from torch import Tensor, nn

from bevmtl.geometry import BEVGrid
from bevmtl.heads import MotionSegHead
from bevmtl.models.backbone import BEVDetNetBackbone
from bevmtl.models.blocks import ConvBNReLU, DownBlock, UpBlock
from bevmtl.models.profile import count_macs, count_parameters, fp32_size_mb, latency_ms
from bevmtl.models.residual import ResidualLayer

H, W = 64, 96  # smallest H != W divisible by the total stride 32 with more than 1 cell at it
SMALL_BACKBONE = {"widths": (8, 16, 32, 32, 48), "stem_channels": 8}


@pytest.fixture(autouse=True)
def _seed_and_one_thread() -> Iterator[None]:
    # One intra-op thread: on a shared, busy machine OpenMP's spinning barriers can make
    # tiny multi-threaded forwards 100x slower; these tests check values, not speed.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield
    torch.set_num_threads(threads)


def assert_all_parameters_get_gradients(outputs: list[Tensor], *modules: nn.Module) -> None:
    """Backprop a random projection of ``outputs``; every parameter needs a non-zero gradient."""
    loss = sum((out * torch.randn_like(out)).sum() for out in outputs)
    assert isinstance(loss, Tensor)
    loss.backward()
    for module in modules:
        for name, param in module.named_parameters():
            assert param.grad is not None, f"{name} got no gradient"
            assert torch.isfinite(param.grad).all(), f"{name} has a non-finite gradient"
            assert param.grad.abs().sum() > 0, f"{name} got a zero gradient"


# ---------------------------------------------------------------------------------------- blocks


def test_conv_bn_relu_keeps_shape_and_is_non_negative():
    out = ConvBNReLU(3, 8, 5)(torch.randn(2, 3, 10, 14))
    assert out.shape == (2, 8, 10, 14)
    assert (out >= 0).all()


def test_down_block_halves_the_grid():
    block = DownBlock(3, 8)
    out = block(torch.randn(2, 3, 32, 64))
    assert out.shape == (2, 8, 16, 32)
    assert torch.isfinite(out).all()
    kernels = [m.kernel_size for m in block.modules() if isinstance(m, nn.Conv2d)]
    assert kernels == [(5, 5), (3, 3)]
    assert_all_parameters_get_gradients([out], block)


@pytest.mark.parametrize("skip_channels", [0, 4])
def test_up_block_doubles_the_grid(skip_channels):
    block = UpBlock(16, skip_channels, 8)
    skip = torch.randn(2, skip_channels, 32, 64) if skip_channels else None
    out = block(torch.randn(2, 16, 16, 32), skip)
    assert out.shape == (2, 8, 32, 64)
    assert torch.isfinite(out).all()
    assert block.up.kernel_size == block.up.stride == (2, 2)
    assert block.up.output_padding == (0, 0)  # TensorRT / DLA friendly
    assert_all_parameters_get_gradients([out], block)


def test_up_block_rejects_a_missing_or_unexpected_skip():
    with pytest.raises(ValueError, match="skip"):
        UpBlock(16, 4, 8)(torch.randn(1, 16, 4, 6))
    with pytest.raises(ValueError, match="skip"):
        UpBlock(16, 0, 8)(torch.randn(1, 16, 4, 6), torch.randn(1, 4, 8, 12))


# -------------------------------------------------------------------------------------- backbone


def test_backbone_feature_maps_match_out_channels_and_strides():
    backbone = BEVDetNetBackbone(in_channels=3, **SMALL_BACKBONE)
    feats = backbone(torch.rand(2, 3, H, W))
    assert list(feats) == ["stem", "enc1", "enc2", "enc3", "enc4", "enc5", "out"]
    assert set(backbone.out_channels) == set(backbone.strides) == set(feats)
    assert [backbone.strides[f"enc{i}"] for i in range(1, 6)] == [2, 4, 8, 16, 32]
    for key, feat in feats.items():
        stride = backbone.strides[key]
        assert feat.shape == (2, backbone.out_channels[key], H // stride, W // stride), key
        assert torch.isfinite(feat).all(), key
    assert_all_parameters_get_gradients([feats["out"]], backbone)


def test_backbone_default_widths():
    backbone = BEVDetNetBackbone()
    assert backbone.out_channels == {
        "stem": 16,
        "enc1": 32,
        "enc2": 64,
        "enc3": 128,
        "enc4": 128,
        "enc5": 256,
        "out": 16,
    }


def test_backbone_names_the_shape_when_not_divisible_by_32():
    backbone = BEVDetNetBackbone(**SMALL_BACKBONE)
    with pytest.raises(ValueError, match=r"\(1, 3, 48, 96\).*stride 32"):
        backbone(torch.rand(1, 3, 48, 96))


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"widths": (8, 16, 32, 64)}, "widths"),
        ({"decoder_widths": (8, 8, 8, 8, 0)}, "decoder_widths"),
        ({"in_channels": 0}, "in_channels"),
    ],
)
def test_backbone_argument_errors(kwargs, name):
    with pytest.raises(ValueError, match=name):
        BEVDetNetBackbone(**kwargs)


# -------------------------------------------------------------------------------- residual layer


def _scene(num_frames: int = 3) -> tuple[Tensor, Tensor, list[Tensor]]:
    """Frames (1, T, 2, 32, 64): a static wall at the same cells in every frame and a car
    that moves 8 cells per frame. Returns (frames, wall mask, car mask per frame)."""
    frames = torch.zeros(1, num_frames, 2, 32, 64)
    wall = torch.zeros(32, 64, dtype=torch.bool)
    wall[2:4, :] = True
    cars = []
    for k in range(num_frames):
        car = torch.zeros(32, 64, dtype=torch.bool)
        car[10:14, 40 - 8 * k : 44 - 8 * k] = True  # frame k = t-k: the car was further back
        cars.append(car)
        frames[0, k, :, wall] = torch.tensor([0.6, 0.3])[:, None]
        frames[0, k, :, car] = torch.tensor([0.8, 0.5])[:, None]
    return frames, wall, cars


def test_residual_mul_lights_static_structure_and_darkens_moving_objects():
    frames, wall, cars = _scene()
    res = ResidualLayer("mul")(frames)
    assert res.shape == (1, 2, 2, 32, 64)
    assert res.min() >= 0 and res.max() <= 1
    torch.testing.assert_close(res[..., wall], torch.ones_like(res[..., wall]), atol=1e-4, rtol=0)
    for k in (1, 2):
        assert (res[0, k - 1][:, cars[0]] == 0).all()  # the car's cells at t
        assert (res[0, k - 1][:, cars[k]] == 0).all()  # and where it was at t-k


def test_residual_sub_makes_moving_cells_large_and_static_overlap_zero():
    frames, wall, cars = _scene()
    res = ResidualLayer("sub")(frames)
    assert res.min() >= 0 and res.max() <= 1
    assert (res[..., wall] == 0).all()
    for k in (1, 2):
        torch.testing.assert_close(
            res[0, k - 1][:, cars[0] | cars[k]], torch.ones(2, 32), atol=1e-4, rtol=0
        )


def test_residual_of_a_single_frame_is_empty_and_zero_maps_stay_zero():
    layer = ResidualLayer()
    assert layer(torch.rand(2, 1, 3, H, W)).shape == (2, 0, 3, H, W)
    assert (layer(torch.zeros(1, 3, 3, 32, 32)) == 0).all()
    with pytest.raises(ValueError, match="mode"):
        ResidualLayer("div")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"\(B, T, C, H, W\)"):
        layer(torch.rand(1, 3, 32, 32))


# ------------------------------------------------------------------------------------------ head

HEAD_VARIANTS = {
    "default": {},
    "shared_encoders": {"shared_encoders": True},
    "residual_sub": {"residual": "sub"},
    "residual_none": {"residual": None},
    "single_encoder": {"single_encoder": True},
    "no_joint_features": {"joint_features": False},
    "two_frames": {"num_frames": 2},
    "one_frame": {"num_frames": 1},
    "shared_no_residual": {"shared_encoders": True, "residual": None},
    "strided_stem": {"stem": "strided"},
    "shuffle_output": {"upsample": "shuffle"},
    "fast": {"stem": "strided", "upsample": "shuffle", "kernel_size": 3},
    "fast_single_encoder": {"stem": "strided", "upsample": "shuffle", "single_encoder": True},
    "antialias": {"antialias": True},
    "antialias_strided_stem": {"antialias": True, "stem": "strided"},
}


@pytest.mark.parametrize("kwargs", HEAD_VARIANTS.values(), ids=HEAD_VARIANTS.keys())
def test_motion_head_variants(kwargs):
    head = MotionSegHead(**kwargs)
    frames = torch.rand(2, head.num_frames, 3, H, W)
    out = head(frames)
    assert set(out) == {"logits"}
    assert out["logits"].shape == (2, 2, H, W)
    assert torch.isfinite(out["logits"]).all()
    assert_all_parameters_get_gradients([out["logits"]], head)


@pytest.mark.parametrize("shared", [False, True], ids=["individual", "shared"])
@pytest.mark.parametrize("widths", [(8, 16, 32), (8, 24, 40)], ids=["matching", "adapted"])
def test_motion_head_with_backbone_current_features(shared, widths):
    backbone = BEVDetNetBackbone(widths=(*widths, 32, 48), stem_channels=8)
    current_channels = tuple(backbone.out_channels[f"enc{i}"] for i in (1, 2, 3))
    head = MotionSegHead(
        encoder_widths=(8, 16, 32), current_channels=current_channels, shared_encoders=shared
    )
    # The head's own current-frame encoder is not created.
    assert len(head.encoders) == (1 if shared else 2)
    frames = torch.rand(2, 3, 3, 32, 64)
    feats = backbone(frames[:, 0])
    logits = head(frames, current_features=feats)["logits"]
    assert logits.shape == (2, 2, 32, 64)
    assert torch.isfinite(logits).all()
    assert_all_parameters_get_gradients([logits, feats["out"]], head, backbone)


def test_motion_head_single_frame_from_backbone_only():
    backbone = BEVDetNetBackbone(**SMALL_BACKBONE)
    head = MotionSegHead(num_frames=1, current_channels=(8, 16, 32), shared_encoders=True)
    assert len(head.encoders) == 0
    frames = torch.rand(1, 1, 3, 32, 64)
    assert head(frames, backbone(frames[:, 0]))["logits"].shape == (1, 2, 32, 64)


def test_motion_head_one_logit_and_prior():
    head = MotionSegHead(num_classes=1, prior_prob=0.05)
    assert head(torch.rand(1, 3, 3, 32, 64))["logits"].shape == (1, 1, 32, 64)
    assert torch.sigmoid(head.classifier.bias[0]).item() == pytest.approx(0.05)
    two = MotionSegHead()
    assert torch.softmax(two.classifier.bias, 0)[1].item() == pytest.approx(0.02)
    with torch.no_grad():  # small final weights: the prior dominates at the start
        prob = torch.softmax(two.eval()(torch.rand(1, 3, 3, 32, 64))["logits"], 1)[:, 1]
    assert prob.mean().item() == pytest.approx(0.02, abs=0.01)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"num_frames": 0}, "num_frames"),
        ({"in_channels": 0}, "in_channels"),
        ({"encoder_widths": (8, 16)}, "encoder_widths"),
        ({"joint_widths": (8, 16, 32)}, "joint_widths"),
        ({"decoder_widths": (8, 8, 8, 8)}, "decoder_widths"),
        ({"current_channels": (8, 16)}, "current_channels"),
        ({"residual": "div"}, "residual"),
        ({"num_classes": 3}, "num_classes"),
        ({"prior_prob": 1.0}, "prior_prob"),
        ({"single_encoder": True, "current_channels": (8, 16, 32)}, "current_channels"),
        ({"single_encoder": True, "shared_encoders": True}, "shared_encoders"),
        ({"stem": "s2d"}, "stem"),
        ({"upsample": "bilinear"}, "upsample"),
        ({"kernel_size": 7}, "kernel_size"),
        ({"antialias": "yes"}, "antialias"),
    ],
)
def test_motion_head_argument_errors(kwargs, name):
    with pytest.raises(ValueError, match=name):
        MotionSegHead(**kwargs)


def test_motion_head_forward_errors():
    head = MotionSegHead()
    with pytest.raises(ValueError, match=r"T=3.*\(1, 2, 3, 32, 64\)"):
        head(torch.rand(1, 2, 3, 32, 64))
    with pytest.raises(ValueError, match=r"\(1, 3, 3, 48, 64\).*stride 32"):
        head(torch.rand(1, 3, 3, 48, 64))
    with pytest.raises(ValueError, match="current_features"):
        head(torch.rand(1, 3, 3, 32, 64), {"enc1": torch.rand(1, 8, 16, 32)})
    with_backbone = MotionSegHead(current_channels=(8, 16, 32))
    with pytest.raises(ValueError, match="current_features"):
        with_backbone(torch.rand(1, 3, 3, 32, 64))
    with pytest.raises(ValueError, match="enc3"):
        with_backbone(torch.rand(1, 3, 3, 32, 64), {"enc1": torch.rand(1, 8, 16, 32)})


def test_default_motion_head_meets_the_papers_budget():
    """LiMoSeg: 35 MB in FP32; <= 6 GMAC per forward at the default 480 x 320 grid, T = 3."""
    with torch.device("meta"):  # no memory, no compute
        head = MotionSegHead(num_frames=3)
        frames = torch.empty(1, 3, 3, *BEVGrid().shape)
    assert count_macs(head, frames) <= 6e9
    assert fp32_size_mb(head) <= 35.0


def test_blur_pool_of_an_impulse_by_hand():
    """A max at stride 1, then the binomial blur at stride 2: an impulse keeps its mass and comes
    out spread over the cells it touches; moved by one cell it comes out as the mirror image
    spread, where the plain 2x2 max-pool jumps from one output cell to the next."""
    from bevmtl.models.blocks import BlurPool2d

    pool = BlurPool2d(1)
    at_11, at_22 = torch.zeros(1, 1, 4, 4), torch.zeros(1, 1, 4, 4)
    at_11[0, 0, 1, 1] = at_22[0, 0, 2, 2] = 1.0
    torch.testing.assert_close(pool(at_11)[0, 0], torch.tensor([[9.0, 3.0], [3.0, 1.0]]) / 16)
    torch.testing.assert_close(pool(at_22)[0, 0], torch.tensor([[1.0, 3.0], [3.0, 9.0]]) / 16)
    plain = torch.nn.MaxPool2d(2)
    assert plain(at_11)[0, 0].tolist() == [[1.0, 0.0], [0.0, 0.0]]
    assert plain(at_22)[0, 0].tolist() == [[0.0, 0.0], [0.0, 1.0]]
    # a constant map stays constant inside; the zero padding (empty cells) fades the border:
    # a corner keeps the kernel's 3 x 3 - 1 row - 1 column, 9 / 16
    flat = BlurPool2d(3)(torch.ones(2, 3, 8, 6))
    assert flat.shape == (2, 3, 4, 3)
    torch.testing.assert_close(flat[..., 1:-1, 1:-1], torch.ones(2, 3, 2, 1))
    assert flat[0, 0, 0, 0].item() == pytest.approx(9 / 16)


def test_antialias_adds_no_weights_so_checkpoints_carry_over():
    plain, smooth = MotionSegHead(), MotionSegHead(antialias=True)
    assert list(smooth.state_dict()) == list(plain.state_dict())
    smooth.load_state_dict(plain.state_dict())  # strict: nothing missing, nothing extra
    block = DownBlock(3, 8, antialias=True)
    assert block(torch.rand(1, 3, 16, 12)).shape == (1, 8, 8, 6)


def test_strided_down_block_macs_and_shape_by_hand():
    """Both convolutions at stride 2: 5x5 (C_in -> C_out) and 3x3 (C_out -> C_out) on H/2 x W/2
    cells, a quarter of a DownBlock's MACs."""
    from bevmtl.models.blocks import StridedDownBlock

    x = torch.rand(1, 3, 32, 64)
    block, plain = StridedDownBlock(3, 8), DownBlock(3, 8)
    assert block(x).shape == plain(x).shape == (1, 8, 16, 32)
    cells = 16 * 32
    assert count_macs(block, x) == cells * (8 * 3 * 25 + 8 * 8 * 9)
    assert count_macs(plain, x) == 4 * cells * (8 * 3 * 25 + 8 * 8 * 9)


def test_fast_head_has_no_full_resolution_convolution_and_its_macs():
    """stem=strided + upsample=shuffle: every convolution's output is at stride >= 2; the
    shuffle puts the 2x2 cells of each stride-2 position back in PixelShuffle's order."""
    head = MotionSegHead(stem="strided", upsample="shuffle", kernel_size=3).eval()
    full = []
    hooks = [
        m.register_forward_hook(lambda m, i, o: full.append(m) if o.shape[-1] == W else None)
        for m in head.modules()
        if isinstance(m, nn.Conv2d | nn.ConvTranspose2d)
    ]
    with torch.no_grad():
        logits = head(torch.rand(1, 3, 3, H, W))["logits"]
    for h in hooks:
        h.remove()
    assert logits.shape == (1, 2, H, W) and full == []
    assert head.classifier.out_channels == 8 and len(head.decoder) == 4
    # the prior holds for every one of the 4 cells a position predicts
    prob = torch.softmax(head.classifier.bias.view(2, 4), 0)[1]
    assert torch.allclose(prob, torch.full((4,), 0.02))
    with torch.device("meta"):
        paper, fast = (
            MotionSegHead(),
            MotionSegHead(stem="strided", upsample="shuffle", kernel_size=3),
        )
        frames = torch.empty(1, 3, 3, *BEVGrid().shape)
    assert count_macs(paper, frames) == 4_642_406_400
    assert count_macs(fast, frames) < 0.56 * count_macs(paper, frames)


# ------------------------------------------------------------------------------------ statistics


def test_count_macs_of_single_layers():
    conv = nn.Conv2d(3, 8, 3, padding=1)
    assert count_macs(conv, torch.rand(1, 3, 10, 12)) == 10 * 12 * 8 * 3 * 9
    grouped = nn.Conv2d(8, 16, 3, padding=1, groups=4)
    assert count_macs(grouped, torch.rand(2, 8, 10, 12)) == 2 * 10 * 12 * 16 * 2 * 9
    # Transposed: each of the 4*5*7 input elements scatters into 6 channels x 2x2 outputs.
    up = nn.ConvTranspose2d(4, 6, 2, stride=2)
    assert count_macs(up, torch.rand(1, 4, 5, 7)) == 4 * 5 * 7 * 6 * 4
    assert count_macs(nn.Linear(10, 5), torch.rand(2, 10)) == 2 * 5 * 10
    # A layer called twice counts twice; BN/ReLU/pool count nothing.
    block = nn.Sequential(conv, nn.BatchNorm2d(8), nn.ReLU(), nn.MaxPool2d(2))
    assert count_macs(block, (torch.rand(1, 3, 10, 12),)) == 10 * 12 * 8 * 3 * 9
    assert block.training  # mode restored


def test_parameter_count_and_size():
    conv = nn.Conv2d(3, 8, 3)
    assert count_parameters(conv) == 8 * 3 * 9 + 8
    assert fp32_size_mb(conv) == pytest.approx(4 * 224 / 1e6)
    bn = nn.BatchNorm2d(8)  # weight, bias + running mean, var (num_batches_tracked is int)
    assert fp32_size_mb(bn) == pytest.approx(4 * 32 / 1e6)
    conv.bias.requires_grad_(False)  # type: ignore[union-attr]
    assert count_parameters(conv, trainable_only=True) == 8 * 3 * 9


@pytest.mark.parametrize("channels_last", [False, True])
def test_latency_ms_restores_threads_and_mode(channels_last):
    threads = torch.get_num_threads()
    block = DownBlock(3, 4)
    median, p90 = latency_ms(
        block, torch.rand(1, 3, 32, 64), threads=1, repeat=3, warmup=1, channels_last=channels_last
    )
    assert 0 < median <= p90
    assert torch.get_num_threads() == threads
    assert block.training
