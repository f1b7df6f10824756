"""Training loss (paper Sec. 3.5, Eqs. 11-12): smooth-L1 on the three stages, each on its own output."""
from __future__ import annotations

import torch
import torch.nn.functional as F

from .rresm import Predictions

STAGE_WEIGHTS = (1 / 3, 1 / 3, 1 / 3)  # w1, w2, w3 of Eq. 12


def stage_losses(pred: Predictions, gt: torch.Tensor, max_disp: int) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Eq. 12 over pixels with 0 < gt < max_disp. pred: three [N, 1, H, W]; gt: [N, H, W] (0 = unknown).

    Every stage is supervised on its own output: the release added the HFDO residual to pred1 in place, which
    put its stage-2 loss on the refined map instead (a bug, not reproduced).
    """
    mask = (gt > 0) & (gt < max_disp)  # [N, H, W]
    if not bool(mask.any()):
        zero = sum(p.sum() for p in pred) * 0.0  # keeps the graph (and DDP's gradient hooks) alive
        return zero, [zero.detach()] * 3
    parts = [F.smooth_l1_loss(p.squeeze(1).float()[mask], gt[mask], beta=1.0) for p in pred]
    total = sum(w * l for w, l in zip(STAGE_WEIGHTS, parts))
    return total, [p.detach() for p in parts]
