"""Mamba2 (Dao & Gu 2024) in plain tensor ops: exact, exportable to ONNX, no kernels, no loop over time.

Parameter names and shapes are those of ``mamba_ssm.modules.mamba2.Mamba2`` (in_proj, conv1d, dt_bias, A_log, D,
norm.weight, out_proj) with ngroups = 1, so weights trained with the CUDA kernels load unchanged.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def segsum(a: torch.Tensor) -> torch.Tensor:
    """Segment sums S[..., t, s] = sum_{r = s + 1}^{t} a[..., r] for t >= s, -inf above the diagonal.

    a: [..., L] -> [..., L, L]. Built from a masked cumulative sum rather than the difference of two cumulative
    sums, so no large terms cancel: exp(S) stays accurate over any length.
    """
    length = a.shape[-1]
    x = a.unsqueeze(-1).expand(*a.shape, length)  # [..., L(r), L(s)]
    strict = torch.ones(length, length, dtype=torch.bool, device=a.device).tril(-1)  # r > s
    x = x.masked_fill(~strict, 0.0)
    s = torch.cumsum(x, dim=-2)  # [..., L(t), L(s)]
    causal = torch.ones(length, length, dtype=torch.bool, device=a.device).tril(0)  # t >= s
    return s.masked_fill(~causal, -math.inf)


def ssd_scan(x: torch.Tensor, dt: torch.Tensor, A: torch.Tensor, B: torch.Tensor, C: torch.Tensor) -> torch.Tensor:
    """The selective scan in its state-space-dual closed form (Mamba2 paper, Eq. 16 / the SSD "masked attention").

    The recurrence h_t = exp(dt_t A) h_{t-1} + dt_t B_t x_t^T, y_t = C_t^T h_t (h_0 = 0) unrolls to
    y_t = sum_{s <= t} (C_t . B_s) exp(sum_{r = s+1}^{t} dt_r A) dt_s x_s, i.e. y = (L o C B^T) (dt x) with the
    1-semiseparable decay mask L. One chunk covers the whole sequence (MCA's sequences are a few hundred tokens),
    which is exactly the chunked kernel's result with chunk_size >= L.

    x: [N, L, H, P], dt: [N, L, H] (after softplus), A: [H] (negative), B, C: [N, L, S] (ngroups = 1) -> [N, L, H, P].
    """
    decay = torch.exp(segsum((dt * A).transpose(1, 2)))  # [N, H, L, L]
    scores = torch.matmul(C, B.transpose(1, 2))  # [N, L, L]: C_t . B_s
    weights = scores.unsqueeze(1) * decay  # [N, H, L, L]
    xdt = (x * dt.unsqueeze(-1)).transpose(1, 2)  # [N, H, L, P]
    return torch.matmul(weights, xdt).transpose(1, 2)  # [N, L, H, P]


def ssd_recurrence(x: torch.Tensor, dt: torch.Tensor, A: torch.Tensor, B: torch.Tensor, C: torch.Tensor) -> torch.Tensor:
    """Reference: the same scan step by step (slow; for tests). Shapes as ``ssd_scan``."""
    n, length, heads, p = x.shape
    h = x.new_zeros(n, heads, p, B.shape[-1])  # [N, H, P, S]
    ys = []
    for t in range(length):
        da = torch.exp(dt[:, t] * A)  # [N, H]
        h = da[..., None, None] * h + (dt[:, t, :, None] * x[:, t])[..., None] * B[:, t, None, None, :]
        ys.append(torch.einsum("nhps,ns->nhp", h, C[:, t]))
    return torch.stack(ys, 1)  # [N, L, H, P]


class RMSNormGated(nn.Module):
    """mamba_ssm's gated RMSNorm with norm_before_gate = False: rmsnorm(y * silu(z)) * weight."""

    def __init__(self, dim: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, y: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        y = y * F.silu(z)
        return y * torch.rsqrt(y.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight


class Mamba2(nn.Module):
    """The Mamba2 mixer: [N, L, d_model] -> [N, L, d_model]."""

    def __init__(
        self,
        d_model: int,
        d_state: int = 128,
        d_conv: int = 4,
        expand: int = 8,
        headdim: int | None = None,
        A_init_range: tuple[float, float] = (1.0, 16.0),
        dt_min: float = 0.001,
        dt_max: float = 0.1,
        dt_init_floor: float = 1e-4,
    ) -> None:
        super().__init__()
        self.d_inner = expand * d_model
        self.headdim = headdim or d_model
        self.nheads = self.d_inner // self.headdim
        self.d_state = d_state
        conv_dim = self.d_inner + 2 * d_state
        self.in_proj = nn.Linear(d_model, 2 * self.d_inner + 2 * d_state + self.nheads, bias=False)
        self.conv1d = nn.Conv1d(conv_dim, conv_dim, d_conv, groups=conv_dim, padding=d_conv - 1)
        # mamba_ssm's initialisation: dt log-uniform in [dt_min, dt_max] through an inverse softplus, A in A_init_range.
        dt = torch.exp(torch.rand(self.nheads) * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min))
        dt = dt.clamp(min=dt_init_floor)
        self.dt_bias = nn.Parameter(dt + torch.log(-torch.expm1(-dt)))
        self.A_log = nn.Parameter(torch.log(torch.empty(self.nheads).uniform_(*A_init_range)))
        self.D = nn.Parameter(torch.ones(self.nheads))
        self.norm = RMSNormGated(self.d_inner)
        self.out_proj = nn.Linear(self.d_inner, d_model, bias=False)

    def forward(self, u: torch.Tensor, scan=ssd_scan) -> torch.Tensor:
        n, length, _ = u.shape
        z, xbc, dt = torch.split(
            self.in_proj(u), [self.d_inner, self.d_inner + 2 * self.d_state, self.nheads], dim=-1
        )  # [N, L, Di], [N, L, Di + 2S], [N, L, H]
        xbc = F.silu(self.conv1d(xbc.transpose(1, 2))[..., :length].transpose(1, 2))  # causal depthwise conv
        x, B, C = torch.split(xbc, [self.d_inner, self.d_state, self.d_state], dim=-1)  # [N, L, Di], [N, L, S] x2
        dt = F.softplus(dt + self.dt_bias)  # [N, L, H]
        A = -torch.exp(self.A_log)  # [H]
        x = x.reshape(n, length, self.nheads, self.headdim)  # [N, L, H, P]
        y = scan(x, dt, A, B, C) + x * self.D[:, None]  # [N, L, H, P]
        y = self.norm(y.reshape(n, length, self.d_inner), z)  # [N, L, Di]
        return self.out_proj(y)  # [N, L, d_model]
