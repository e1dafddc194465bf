"""The paper's loss and the validation figures, against values worked out by hand."""
import pytest
import torch

from riskstar_train.loss import heuristic_loss, validation_counts, validation_figures


def test_loss_is_mse_plus_alpha_times_hinge_on_overestimates():
    y = torch.tensor([[3.0, 5.0, 1.0, 10.0]])
    target = torch.tensor([[4.0, 4.0, 1.0, 10.0]])
    # errors -1, +1, 0, 0: MSE 0.5; hinge with beta 0.5: max(-0.5, 0), 1.5, 0.5, 0.5 -> mean 0.625
    loss, mse, over = heuristic_loss(y, target, alpha=2.0, beta=0.5)
    assert mse.item() == pytest.approx(0.5)
    assert over.item() == pytest.approx(0.625)
    assert loss.item() == pytest.approx(0.5 + 2.0 * 0.625)
    plain, _, _ = heuristic_loss(y, target, alpha=0.0, beta=0.5)
    assert plain.item() == pytest.approx(0.5)


def test_overestimate_penalty_is_one_sided():
    target = torch.zeros(1, 2)
    _, _, under = heuristic_loss(torch.tensor([[-3.0, -1.0]]), target, alpha=1.0, beta=0.0)
    _, _, over = heuristic_loss(torch.tensor([[3.0, 1.0]]), target, alpha=1.0, beta=0.0)
    assert under.item() == 0.0 and over.item() == pytest.approx(2.0)


def test_loss_has_gradient_only_through_the_prediction():
    y = torch.tensor([[2.0, 0.0]], requires_grad=True)
    loss, _, _ = heuristic_loss(y, torch.tensor([[1.0, 1.0]]), alpha=1.0, beta=0.0)
    loss.backward()
    # d/dy of mean((y - t)^2) = (y - t); hinge adds 1/2 where y - t > 0
    assert torch.allclose(y.grad, torch.tensor([[1.0 + 0.5, -1.0]]))


def test_validation_figures_follow_their_definitions():
    cap = 20.0
    target = torch.tensor([[3.0, 3.0, 3.0, 3.0, 20.0, 20.0]])
    # cell 0: 3.4 rounds to 3 (exact); 1: 3.6 -> 4 (overestimated); 2: 2.4 -> 2 (underestimated);
    # 3: 3.5 -> 4 under round-half-even (overestimated); 4: 19.6 marks unreachable; 5: 18 misses it
    y = torch.tensor([[3.4, 3.6, 2.4, 3.5, 19.6, 18.0]])
    counts = validation_counts(y, target, beta=0.0, unreachable_cap=cap)
    f = validation_figures(counts, alpha=1.0)
    assert f["val_overestimated"] == pytest.approx(2 / 4)
    assert f["val_underestimated"] == pytest.approx(1 / 4)
    assert f["val_exact"] == pytest.approx(1 / 4)
    assert f["val_unreachable_missed"] == pytest.approx(1 / 2)
    assert f["val_mae_reachable"] == pytest.approx((0.4 + 0.6 + 0.6 + 0.5) / 4)
    loss, _, _ = heuristic_loss(y, target, alpha=1.0, beta=0.0)
    assert f["val_loss"] == pytest.approx(loss.item(), rel=1e-6)
    # Sums add over batches: two halves give the figures of the whole.
    halves = validation_counts(y[:, :3], target[:, :3], 0.0, cap) + validation_counts(y[:, 3:], target[:, 3:], 0.0, cap)
    assert validation_figures(halves, 1.0) == pytest.approx(f)


def test_reachable_only_loss_ignores_unreachable_cells():
    cap = 20.0
    target = torch.tensor([[3.0, 5.0, 20.0, 20.0]])
    y = torch.tensor([[4.0, 5.0, 7.0, -3.0]])  # errors +1, 0 on reachable cells; wild on unreachable ones
    loss, mse, over = heuristic_loss(y, target, alpha=1.0, beta=0.0, reachable_below=cap - 0.5)
    assert mse.item() == pytest.approx(0.5) and over.item() == pytest.approx(0.5)
    assert loss.item() == pytest.approx(1.0)
    y.requires_grad_(True)
    heuristic_loss(y, target, 1.0, 0.0, cap - 0.5)[0].backward()
    assert y.grad[0, 2].item() == 0.0 and y.grad[0, 3].item() == 0.0
    f = validation_figures(validation_counts(y.detach(), target, 0.0, cap), 1.0, reachable_only=True)
    assert f["val_loss"] == pytest.approx(loss.item()) and f["val_mse"] == pytest.approx(0.5)
