"""The paper's loss (MSE plus a penalty on overestimates) and the validation figures."""
from __future__ import annotations

from typing import Dict, Optional

import torch
import torch.nn.functional as F


def heuristic_loss(y: torch.Tensor, target: torch.Tensor, alpha: float, beta: float,
                   reachable_below: Optional[float] = None):
    """MSE(y, y*) + alpha * mean(max(y - y* + beta, 0)); returns (loss, mse, overestimate term).

    beta > 0 starts penalising a cell before it overestimates, pushing outputs just under the target
    (an admissible-leaning table); alpha = 0 gives plain MSE. With `reachable_below`, both means run
    over the cells whose target is below it only: the unreachable cells leave the loss (a model
    trained so is meant for search with resource pruning, which drops exactly the labels of those
    cells; docs/training.md).
    """
    y = y.float()
    target = target.float()
    if reachable_below is None:
        mse = F.mse_loss(y, target)
        over = F.relu(y - target + beta).mean()
    else:
        mask = (target < reachable_below).float()
        cells = mask.sum().clamp_min(1.0)
        mse = ((y - target) ** 2 * mask).sum() / cells
        over = (F.relu(y - target + beta) * mask).sum() / cells
    return mse + alpha * over, mse, over


# Validation sums (per batch, added up over batches and ranks, then turned into figures).
COUNT_KEYS = ("cells", "sq_error", "over_term", "reachable", "abs_error_reachable", "overestimated",
              "underestimated", "exact", "unreachable", "unreachable_missed", "sq_error_reachable",
              "over_term_reachable")


@torch.no_grad()
def validation_counts(y: torch.Tensor, target: torch.Tensor, beta: float, unreachable_cap: float) -> torch.Tensor:
    """Sums over the batch, in COUNT_KEYS order, as one float64 tensor (cheap to all-reduce).

    A cell is reachable when its target is below unreachable_cap - 0.5. On reachable cells the search
    uses the rounded output, so a cell counts as overestimated when round(y) > y* + 0.5 (for integer
    targets: round(y) > y*), underestimated when round(y) < y* - 0.5, exact otherwise. An unreachable
    cell is missed when y < unreachable_cap - 0.5 (the search would not mark it infeasible).
    """
    y = y.double()
    target = target.double()
    reachable = target < unreachable_cap - 0.5
    rounded = torch.round(y)
    over = reachable & (rounded > target + 0.5)
    under = reachable & (rounded < target - 0.5)
    unreachable = ~reachable
    return torch.stack([
        torch.tensor(float(y.numel()), dtype=torch.float64, device=y.device),
        ((y - target) ** 2).sum(),
        F.relu(y - target + beta).sum(),
        reachable.sum().double(),
        ((y - target).abs() * reachable).sum(),
        over.sum().double(),
        under.sum().double(),
        (reachable & ~over & ~under).sum().double(),
        unreachable.sum().double(),
        (unreachable & (y < unreachable_cap - 0.5)).sum().double(),
        ((y - target) ** 2 * reachable).sum(),
        (F.relu(y - target + beta) * reachable).sum(),
    ])


def validation_figures(counts: torch.Tensor, alpha: float, reachable_only: bool = False) -> Dict[str, float]:
    """The figures of validation_counts' sums; val_loss and val_mse over the cells the loss saw
    (the reachable ones alone with reachable_only)."""
    c = dict(zip(COUNT_KEYS, counts.double().cpu().tolist()))
    cells = max(c["cells"], 1.0)
    reachable = max(c["reachable"], 1.0)
    if reachable_only:
        mse = c["sq_error_reachable"] / reachable
        loss = mse + alpha * c["over_term_reachable"] / reachable
    else:
        mse = c["sq_error"] / cells
        loss = mse + alpha * c["over_term"] / cells
    return {
        "val_loss": loss,
        "val_mse": mse,
        "val_mae_reachable": c["abs_error_reachable"] / reachable,
        "val_overestimated": c["overestimated"] / reachable,
        "val_underestimated": c["underestimated"] / reachable,
        "val_exact": c["exact"] / reachable,
        "val_unreachable_missed": c["unreachable_missed"] / max(c["unreachable"], 1.0),
    }
