"""Soft dice loss (Eq. 1) on empty, full and single-pixel masks; dice + BCE."""

import torch

from usseg.losses import dice_bce_loss, get_loss, soft_dice_loss


def logits_for(prob):
    prob = prob.clamp(1e-6, 1 - 1e-6)
    return torch.log(prob / (1 - prob))


def test_perfect_prediction_near_zero_and_wrong_near_one():
    g = torch.zeros(2, 1, 16, 16)
    g[:, :, 4:12, 4:12] = 1
    assert soft_dice_loss(logits_for(g.clone()), g) < 1e-3
    assert soft_dice_loss(logits_for(1 - g), g) > 0.99


def test_empty_mask_penalises_false_positives_with_gradient():
    g = torch.zeros(1, 1, 16, 16)
    quiet = torch.full((1, 1, 16, 16), -12.0)
    assert soft_dice_loss(quiet, g) < 5e-3  # empty vs empty: loss ~0, not 1
    noisy = torch.full((1, 1, 16, 16), -2.0, requires_grad=True)
    loss = soft_dice_loss(noisy, g)
    assert loss > 0.5
    loss.backward()
    assert noisy.grad.abs().sum() > 0 and (noisy.grad >= 0).all()  # pushes the logits down


def test_full_and_single_pixel_masks():
    full = torch.ones(1, 1, 8, 8)
    assert soft_dice_loss(logits_for(full.clone()), full) < 1e-3
    one = torch.zeros(1, 1, 8, 8)
    one[0, 0, 3, 3] = 1
    miss = torch.full((1, 1, 8, 8), -12.0)
    assert soft_dice_loss(miss, one) > 0.4  # (0 + 1) / (1 + 1): smoothing keeps it finite, still large
    assert soft_dice_loss(logits_for(one.clone()), one) < 1e-3


def test_per_image_vs_batch_and_bce():
    g = torch.zeros(2, 1, 8, 8)
    g[0] = 1
    x = torch.zeros(2, 1, 8, 8)
    assert soft_dice_loss(x, g, per_image=True) != soft_dice_loss(x, g, per_image=False)
    assert dice_bce_loss(x, g) > soft_dice_loss(x, g)
    assert get_loss("dice") is soft_dice_loss
