"""Losses: frequency weights, weighted cross-entropy, Lovász-softmax (hand-computed numbers)."""

from __future__ import annotations

import itertools
import math

import pytest
import torch

from bevmtl.losses import (
    LovaszSoftmax,
    WeightedCrossEntropy,
    class_weights_from_frequencies,
    lovasz_softmax,
)

IGN = 255


def logits_from_moving_prob(p: list[float]) -> torch.Tensor:
    """``(1, 2, 1, N)`` logits whose softmax gives moving probability ``p`` per pixel."""
    q = torch.tensor(p, dtype=torch.float64)
    return torch.stack([torch.zeros_like(q), torch.log(q / (1 - q))]).reshape(1, 2, 1, -1)


# --- class weights -----------------------------------------------------------------------------


def test_log_weights_from_frequencies():
    w = class_weights_from_frequencies([0.98, 0.02], "log")
    assert w.dtype == torch.float32
    assert w.tolist() == pytest.approx([1 / math.log(2.00), 1 / math.log(1.04)], rel=1e-6)


def test_inverse_weights_from_frequencies_lmnet():
    w = class_weights_from_frequencies([0.98, 0.02], "inverse")
    assert w.tolist() == pytest.approx([1 / 0.981, 1 / 0.021], rel=1e-6)
    # LMNet's point-level contents: ~1.021 static, ~296.4 moving.
    lm = class_weights_from_frequencies([0.97844, 0.002373], "inverse", eps=0.001)
    assert lm.tolist() == pytest.approx([1.0210, 296.47], rel=1e-3)


def test_explicit_eps_is_used():
    w = class_weights_from_frequencies(torch.tensor([0.5, 0.5]), "log", eps=1.5)
    assert w.tolist() == pytest.approx([1 / math.log(2.0)] * 2, rel=1e-6)


@pytest.mark.parametrize("eps", [0.5, 0.98])  # ln(0.52) < 0, ln(1.00) = 0
def test_log_weights_reject_eps_not_above_one_minus_f(eps):
    with pytest.raises(ValueError, match="eps > 1 - f_c"):
        class_weights_from_frequencies([0.98, 0.02], "log", eps=eps)


@pytest.mark.parametrize(
    ("freqs", "weighting"),
    [([0.5, 1.5], "log"), ([[0.5, 0.5]], "log"), ([0.5, 0.5], "sqrt"), ([], "inverse")],
)
def test_bad_frequencies_or_rule_raise(freqs, weighting):
    with pytest.raises(ValueError):
        class_weights_from_frequencies(freqs, weighting)


# --- weighted cross-entropy --------------------------------------------------------------------


def test_weighted_ce_matches_hand_computation_with_ignored_pixel():
    # 1x2x1x3: pixel 0 is static (logits 2 vs 0), pixel 1 moving (0 vs 1), pixel 2 ignored.
    logits = torch.tensor([[[[2.0, 0.0, 5.0]], [[0.0, 1.0, -3.0]]]])
    target = torch.tensor([[[0, 1, IGN]]])
    loss = WeightedCrossEntropy(class_weights=[1.0, 3.0])(logits, target)
    nll0 = math.log1p(math.exp(-2.0))  # -log softmax(2, 0)[0]
    nll1 = math.log1p(math.exp(-1.0))  # -log softmax(0, 1)[1]
    assert loss.item() == pytest.approx((1.0 * nll0 + 3.0 * nll1) / (1.0 + 3.0), rel=1e-6)


def test_weighted_ce_accepts_uint8_targets_and_default_weights_are_uniform():
    logits = torch.tensor([[[[2.0, 0.0]], [[0.0, 1.0]]]])
    loss = WeightedCrossEntropy()(logits, torch.tensor([[[0, 1]]], dtype=torch.uint8))
    expected = (math.log1p(math.exp(-2.0)) + math.log1p(math.exp(-1.0))) / 2
    assert loss.item() == pytest.approx(expected, rel=1e-6)


def test_weighted_ce_all_ignored_is_zero_with_finite_gradient():
    logits = torch.randn(2, 2, 3, 5, requires_grad=True)
    loss = WeightedCrossEntropy(class_weights=[1.0, 10.0])(logits, torch.full((2, 3, 5), IGN))
    assert loss.item() == 0.0
    loss.backward()
    assert logits.grad is not None and torch.isfinite(logits.grad).all()
    assert (logits.grad == 0).all()


def test_weighted_ce_frequencies_set_weights_buffer():
    ce = WeightedCrossEntropy(weighting="log")
    assert ce.weight.tolist() == [1.0, 1.0]
    ce.set_class_frequencies([0.98, 0.02])
    assert ce.weight.tolist() == pytest.approx([1 / math.log(2.00), 1 / math.log(1.04)], rel=1e-6)
    assert "weight" in ce.state_dict()
    ce_inv = WeightedCrossEntropy(weighting="inverse", eps=0.01)
    ce_inv.set_class_frequencies([0.9, 0.1])
    assert ce_inv.weight.tolist() == pytest.approx([1 / 0.91, 1 / 0.11], rel=1e-6)


def test_weighted_ce_explicit_weights_override_frequencies():
    ce = WeightedCrossEntropy(class_weights=[1.0, 5.0])
    ce.set_class_frequencies([0.98, 0.02])
    assert ce.weight.tolist() == [1.0, 5.0]


def test_weighted_ce_rejects_mismatched_shapes_and_classes():
    ce = WeightedCrossEntropy()
    with pytest.raises(ValueError, match="target"):
        ce(torch.zeros(1, 2, 3, 4), torch.zeros(1, 4, 3, dtype=torch.long))
    with pytest.raises(ValueError, match="classes"):
        ce(torch.zeros(1, 3, 3, 4), torch.zeros(1, 3, 4, dtype=torch.long))
    with pytest.raises(ValueError, match="frequencies"):
        ce.set_class_frequencies([0.5, 0.3, 0.2])


# --- Lovász-softmax ----------------------------------------------------------------------------


def test_lovasz_perfect_prediction_is_zero():
    target = torch.tensor([[[0, 1, 1], [0, IGN, 0]]])
    logits = torch.stack([(target == 0).float(), (target == 1).float()], dim=1) * 30.0
    assert LovaszSoftmax()(logits, target).item() == pytest.approx(0.0, abs=1e-6)


def test_lovasz_hand_computed_small_case():
    # Moving probabilities 0.8 / 0.3 / 0.6 for labels 1 / 0 / 1; a 4th pixel is ignored.
    # Class 1: errors 0.2, 0.3, 0.4 -> sorted 0.4 (fg), 0.3 (bg), 0.2 (fg), |fg| = 2;
    #   Jaccard loss of the first i mistakes: 1/2, 2/3, 3/3 -> gradient 1/2, 1/6, 1/3.
    # Class 0: errors 0.2, 0.3, 0.4 -> sorted 0.4 (bg), 0.3 (fg), 0.2 (bg), |fg| = 1;
    #   Jaccard loss: 1/2, 2/2, 3/3 -> gradient 1/2, 1/2, 0.
    logits = logits_from_moving_prob([0.8, 0.3, 0.6, 0.5])
    target = torch.tensor([[[1, 0, 1, IGN]]])
    loss_1 = 0.4 * 0.5 + 0.3 / 6 + 0.2 / 3
    loss_0 = 0.4 * 0.5 + 0.3 * 0.5 + 0.2 * 0.0
    assert LovaszSoftmax()(logits, target).item() == pytest.approx((loss_0 + loss_1) / 2, rel=1e-5)
    only_moving = LovaszSoftmax(classes=[1])(logits, target).item()
    assert only_moving == pytest.approx(loss_1, rel=1e-5)


def test_lovasz_on_hard_predictions_is_one_minus_iou():
    # Labels 1 1 0 0, prediction 1 0 1 0: IoU_1 = 1/3, IoU_0 = 1/3 -> loss 2/3.
    target = torch.tensor([[[1, 1, 0, 0]]])
    pred = torch.tensor([1, 0, 1, 0])
    probs = torch.stack([1 - pred, pred]).float().reshape(1, 2, 1, 4)
    assert lovasz_softmax(probs, target).item() == pytest.approx(2 / 3, rel=1e-6)


def test_lovasz_present_vs_all_classes():
    # Only static labelled; prediction half right: "present" averages class 0 only.
    target = torch.tensor([[[0, 0]]])
    probs = torch.tensor([[[[1.0, 0.0]], [[0.0, 1.0]]]])
    assert lovasz_softmax(probs, target, classes="present").item() == pytest.approx(0.5)
    # Class 1 (absent): its one false positive makes the Jaccard loss 1.
    assert lovasz_softmax(probs, target, classes="all").item() == pytest.approx(0.75)


def test_lovasz_decreases_as_predictions_improve():
    target = torch.tensor([[[1, 0, 1, 0, 0, 1]]])
    sign = (2 * target - 1).float()  # +1 for moving, -1 for static
    losses = []
    for scale in (-2.0, -0.5, 0.0, 0.5, 2.0, 6.0):
        logits = torch.stack([-sign * scale / 2, sign * scale / 2], dim=1)
        losses.append(LovaszSoftmax()(logits, target).item())
    assert all(a > b for a, b in itertools.pairwise(losses))


def test_lovasz_all_ignored_is_zero_and_gradients_flow():
    logits = torch.randn(1, 2, 4, 6, requires_grad=True)
    loss = LovaszSoftmax()(logits, torch.full((1, 4, 6), IGN))
    assert loss.item() == 0.0
    loss.backward()
    assert logits.grad is not None and torch.isfinite(logits.grad).all()

    logits2 = torch.randn(2, 2, 4, 6, requires_grad=True)
    target = torch.randint(0, 2, (2, 4, 6))
    LovaszSoftmax()(logits2, target).backward()
    assert logits2.grad is not None and logits2.grad.abs().sum() > 0


def test_lovasz_rejects_unknown_class_selection():
    with pytest.raises(ValueError):
        LovaszSoftmax(classes="some")
