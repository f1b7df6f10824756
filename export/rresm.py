"""RRESM: the model file only wires the stages together (feature -> cost volume -> aggregation -> regression -> HFDO
-> photometric refinement -> edge snap)."""
from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from .aggregation import CostAggregation
from .config import RRESMConfig
from .cost_volume import build_gwc_volume
from .edge_snap import EdgeSnap
from .feature import FeatureNet
from .hfdo import HFDO
from .mca import MambaOptions
from .photometric import PhotometricRefinement
from .regression import HEAD_CONFIDENCE_DEFINITION, DisparityHead
from .upsample import ConvexUpsample


def confidence_definition(config: RRESMConfig) -> str:
    """What the exported graph's second output is (its metadata confidence_definition)."""
    if config.refine_radius <= 0:
        return HEAD_CONFIDENCE_DEFINITION
    w = config.refine_window
    return (HEAD_CONFIDENCE_DEFINITION + "; times the photometric agreement sigmoid((1 - r) / 0.1), where r is the "
            f"refinement's softmax-weighted {w}x{w} zero-mean grey SAD at the refined disparity over the window's "
            "mean |zero-mean grey| + 3/255: near 0 where the views disagree (half-occlusions, gross errors)")


class Predictions(NamedTuple):
    """The three supervised stages (paper Sec. 3.5): d_f (pred0), d_cg (pred1), d_dr (refined); [N, 1, H, W] px."""

    pred0: torch.Tensor
    pred1: torch.Tensor
    refined: torch.Tensor


class RRESM(nn.Module):
    """left, right: [N, 3, H, W] RGB in [0, 1], H and W multiples of ``config.pad_multiple``.

    Training mode returns all three stages; eval mode returns only the refined disparity [N, 1, H, W], so the
    pred0 head (a training-only branch) never reaches the exported graph; ``forward_with_confidence`` (eval mode)
    adds the confidence map the exported graph carries as its second output.
    """

    def __init__(self, config: RRESMConfig) -> None:
        super().__init__()
        self.config = config
        mamba = MambaOptions(config.mamba_d_state, config.mamba_d_conv, config.mamba_expand)
        self.feature = FeatureNet(config.feature_channels, config.decoder_width)
        self.aggregation = CostAggregation(config.groups, config.cost_channels, config.use_mca, mamba)
        if config.upsample not in ("bilinear", "convex"):
            raise ValueError(f"unknown upsample {config.upsample!r}")
        head = dict(mode=config.regression, window=config.regression_window, sharpness=config.regression_sharpness)
        self.head0 = DisparityHead(config.cost_channels, config.max_disparity, **head)
        # The learned upsampling serves the head that reaches the graph; pred0 (training only) stays bilinear.
        upsample = (ConvexUpsample(self.feature.context_channels, config.upsample_channels)
                    if config.upsample == "convex" else None)
        self.head1 = DisparityHead(config.cost_channels, config.max_disparity, upsample=upsample, **head)
        self.hfdo = HFDO(self.feature.context_channels, config.hfdo_channels, config.omega) if config.use_hfdo else None
        self.refine = (PhotometricRefinement(config.refine_radius, config.refine_window, config.refine_temperature,
                                             shift=config.refine_shift)
                       if config.refine_radius > 0 else None)
        self.snap = (EdgeSnap(config.snap_radius, config.snap_step, config.snap_sigma)
                     if config.snap_radius > 0 else None)
        if config.freeze_encoder:
            self.feature.encoder.requires_grad_(False)

    def forward(self, left: torch.Tensor, right: torch.Tensor) -> Predictions | torch.Tensor:
        size = left.shape[-2:]
        context, cost0, cost1 = self._costs(left, right)
        centred1, offset1 = self.head1.centred(cost1, size, context)  # pred1 - its mean, the mean (DisparityHead.centred)
        refined = self._refined(left, right, centred1, offset1, context)
        if not self.training:
            return refined
        return Predictions(self.head0(cost0, size), centred1 + offset1, refined)

    def forward_with_confidence(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Eval mode's disparity [N, 1, H, W] (the same numbers as ``forward``) and the confidence [N, 1, H, W] in
        [0, 1]: what the exported graph returns. The confidence is the pred1 head's own softmax mass
        (DisparityHead.confidence) times the photometric refinement's agreement, which catches what the softmax
        is sure of and the pixels contradict (half-occlusions, gross errors)."""
        if self.training:
            raise RuntimeError("forward_with_confidence is for eval mode (model.eval())")
        size = left.shape[-2:]
        context, _, cost1 = self._costs(left, right)
        centred1, offset1, confidence = self.head1.centred_with_confidence(cost1, size, context)
        disparity = self._hfdo(centred1, offset1, context)
        if self.refine is not None:
            disparity, agreement = self.refine.refine_with_agreement(left, right, disparity)
            confidence = confidence * agreement
        return self._snapped(disparity, left), confidence

    def _costs(self, left: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(left context [N, 96, H/4, W/4], cost0, cost1 [N, c, D, H/4, W/4])."""
        n = left.shape[0]
        # Both views through the feature net as one batch: one pass, the same weights.
        features, context = self.feature(torch.cat([left, right], 0))  # [2N, C, H/4, W/4], [2N, 96, H/4, W/4]
        volume = build_gwc_volume(features[:n], features[n:], self.config.max_disparity // 4, self.config.groups)
        cost0, cost1 = self.aggregation(volume)  # [N, c, D, H/4, W/4] each
        return context[:n], cost0, cost1

    def _refined(self, left: torch.Tensor, right: torch.Tensor, centred1: torch.Tensor, offset1: torch.Tensor,
                 context: torch.Tensor) -> torch.Tensor:
        """HFDO on pred1, then (eval mode only) the photometric refinement and the edge snap: [N, 1, H, W] px."""
        refined = self._hfdo(centred1, offset1, context)
        if self.training:
            return refined
        if self.refine is not None:
            refined = self.refine(left, right, refined)
        return self._snapped(refined, left)

    def _snapped(self, disparity: torch.Tensor, left: torch.Tensor) -> torch.Tensor:
        return disparity if self.snap is None else self.snap(disparity, left)

    def _hfdo(self, centred1: torch.Tensor, offset1: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        return self.hfdo(centred1, context, offset1) if self.hfdo is not None else centred1 + offset1

    def train(self, mode: bool = True) -> "RRESM":
        super().train(mode)
        if self.config.freeze_encoder:
            self.feature.encoder.eval()  # a frozen encoder keeps its BatchNorm statistics too
        return self

    def parameter_groups(self, lr: float) -> list[dict]:
        """Adam groups: the encoder at ``encoder_lr_scale`` x lr (the release), the rest at lr."""
        encoder = [p for p in self.feature.encoder.parameters() if p.requires_grad]
        ids = {id(p) for p in self.feature.encoder.parameters()}
        rest = [p for p in self.parameters() if id(p) not in ids and p.requires_grad]
        groups = [{"params": rest, "lr": lr}]
        if encoder:
            groups.append({"params": encoder, "lr": lr * self.config.encoder_lr_scale})
        return groups
