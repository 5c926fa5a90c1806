"""BEVSemSegHead: shapes, finite values, every parameter gets a gradient, on H != W."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from bev_semseg.head import BEVSemSegHead

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_shapes_finite_and_gradients_with_h_not_w() -> None:
    torch.manual_seed(0)
    head = BEVSemSegHead(in_channels=6, num_classes=5, hidden_channels=4)
    x = torch.randn(2, 6, 12, 7, requires_grad=True)
    out = head(x)
    assert set(out) == {"logits"}
    assert out["logits"].shape == (2, 5, 12, 7)
    assert torch.isfinite(out["logits"]).all()
    (out["logits"] * torch.randn_like(out["logits"])).sum().backward()
    for name, p in head.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name
    assert x.grad is not None and x.grad.abs().sum() > 0


def test_starts_without_a_class_preference() -> None:
    head = BEVSemSegHead(in_channels=3, num_classes=4).eval()
    logits = head(torch.randn(1, 3, 9, 5))["logits"]
    # weights ~ N(0, 0.01), zero bias: softmax close to uniform
    assert torch.allclose(logits.softmax(1), torch.full_like(logits, 0.25), atol=0.05)


def test_is_stateless_in_eval() -> None:
    head = BEVSemSegHead(in_channels=3, num_classes=2).eval()
    x = torch.randn(1, 3, 8, 6)
    before = {k: v.clone() for k, v in head.state_dict().items()}
    a, b = head(x)["logits"], head(x)["logits"]
    assert torch.equal(a, b)
    assert all(torch.equal(before[k], v) for k, v in head.state_dict().items())


@pytest.mark.parametrize(
    "kwargs",
    [
        {"in_channels": 0, "num_classes": 3},
        {"in_channels": 3, "num_classes": 0},
        {"in_channels": 3, "num_classes": 3, "hidden_channels": 0},
    ],
)
def test_rejects_empty_widths(kwargs: dict[str, int]) -> None:
    with pytest.raises(ValueError, match="must be >= 1"):
        BEVSemSegHead(**kwargs)


def test_rejects_wrong_input_channels() -> None:
    with pytest.raises(ValueError, match=r"expects features \(B, 4, H, W\)"):
        BEVSemSegHead(4, 3)(torch.zeros(1, 5, 8, 8))


def test_importable_without_lightning_hydra_torchmetrics() -> None:
    code = (
        "import sys, bev_semseg.head; "
        "bad = [m for m in ('pytorch_lightning', 'lightning', 'hydra', 'torchmetrics', "
        "'omegaconf') if m in sys.modules]; "
        "assert not bad, bad"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
