"""MobileNetV4-conv-medium, written here because timm does not import beside the CPU torch of these machines.

Modules and parameter names follow timm 1.0.x (``timm/models/mobilenetv3.py`` ``_gen_mobilenet_v4`` and
``timm/models/_efficientnet_blocks.py``), so a state dict saved from ``timm.create_model("mobilenetv4_conv_medium")``
loads here with strict key matching (its ``blocks.4`` 1x1 conv to 960 and head are dropped: the encoder stops at
stride 32). Blocks are small modules; the architecture is the block-code table ``MNV4_CONV_MEDIUM``.
"""
from __future__ import annotations

import re

import torch
from torch import nn

# timm's block codes, one block a line (timm/models/mobilenetv3.py _gen_mobilenet_v4, "medium"): er =
# EdgeResidual (FusedIB), uir = UniversalInvertedResidual; a = its start depthwise kernel, k = its middle one
# (0: none), which make it ExtraDW (both), IB (middle only), ConvNeXt (start only) or FFN (neither).
MNV4_CONV_MEDIUM: list[list[str]] = [
    # stage 0, 112x112 in
    [
        "er_r1_k3_s2_e4_c48",  # FusedIB
    ],
    # stage 1, 56x56 in
    [
        "uir_r1_a3_k5_s2_e4_c80",  # ExtraDW
        "uir_r1_a3_k3_s1_e2_c80",  # ExtraDW
    ],
    # stage 2, 28x28 in
    [
        "uir_r1_a3_k5_s2_e6_c160",  # ExtraDW
        "uir_r2_a3_k3_s1_e4_c160",  # ExtraDW
        "uir_r1_a3_k5_s1_e4_c160",  # ExtraDW
        "uir_r1_a3_k3_s1_e4_c160",  # ExtraDW
        "uir_r1_a3_k0_s1_e4_c160",  # ConvNeXt
        "uir_r1_a0_k0_s1_e2_c160",  # FFN
        "uir_r1_a3_k0_s1_e4_c160",  # ConvNeXt
    ],
    # stage 3, 14x14 in
    [
        "uir_r1_a5_k5_s2_e6_c256",  # ExtraDW
        "uir_r1_a5_k5_s1_e4_c256",  # ExtraDW
        "uir_r2_a3_k5_s1_e4_c256",  # ExtraDW
        "uir_r1_a0_k0_s1_e4_c256",  # FFN
        "uir_r1_a3_k0_s1_e4_c256",  # ConvNeXt
        "uir_r1_a3_k5_s1_e2_c256",  # ExtraDW
        "uir_r1_a5_k5_s1_e4_c256",  # ExtraDW
        "uir_r2_a0_k0_s1_e4_c256",  # FFN
        "uir_r1_a5_k0_s1_e2_c256",  # ConvNeXt
    ],
]
STEM_CHANNELS = 32


def make_divisible(v: float, divisor: int = 8, round_limit: float = 0.9) -> int:
    """timm's channel rounding: nearest multiple of ``divisor``, never more than 10 % below ``v``."""
    new_v = max(divisor, int(v + divisor / 2) // divisor * divisor)
    if new_v < round_limit * v:
        new_v += divisor
    return new_v


class ConvNormAct(nn.Module):
    """conv (no bias, 'same' padding) -> BatchNorm -> optional ReLU, keys ``conv`` and ``bn`` as in timm."""

    def __init__(self, cin: int, cout: int, k: int, stride: int = 1, groups: int = 1, act: bool = True) -> None:
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, k, stride, (k - 1) // 2, groups=groups, bias=False)
        self.bn = nn.BatchNorm2d(cout)
        self.act = nn.ReLU(inplace=True) if act else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(self.conv(x)))


class EdgeResidual(nn.Module):
    """FusedIB: KxK expansion conv (carries the stride) -> 1x1 projection."""

    def __init__(self, cin: int, cout: int, k: int, stride: int, exp: float) -> None:
        super().__init__()
        mid = make_divisible(cin * exp)
        self.conv_exp = nn.Conv2d(cin, mid, k, stride, (k - 1) // 2, bias=False)
        self.bn1 = nn.BatchNorm2d(mid)
        self.act1 = nn.ReLU(inplace=True)
        self.conv_pwl = nn.Conv2d(mid, cout, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.has_skip = cin == cout and stride == 1

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.bn2(self.conv_pwl(self.act1(self.bn1(self.conv_exp(x)))))
        return x + y if self.has_skip else y


class UniversalInvertedResidual(nn.Module):
    """UIB: optional depthwise AxA -> 1x1 expansion -> optional depthwise KxK -> 1x1 projection.

    The stride sits on ``dw_mid`` when it exists, else on ``dw_start`` (timm's rule).
    """

    def __init__(self, cin: int, cout: int, a: int, k: int, stride: int, exp: float) -> None:
        super().__init__()
        mid = make_divisible(cin * exp)
        self.dw_start = ConvNormAct(cin, cin, a, stride if not k else 1, groups=cin, act=False) if a else nn.Identity()
        self.pw_exp = ConvNormAct(cin, mid, 1)
        self.dw_mid = ConvNormAct(mid, mid, k, stride, groups=mid) if k else nn.Identity()
        self.pw_proj = ConvNormAct(mid, cout, 1, act=False)
        self.has_skip = cin == cout and stride == 1

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.pw_proj(self.dw_mid(self.pw_exp(self.dw_start(x))))
        return x + y if self.has_skip else y


_CODE = re.compile(r"^(er|uir)_r(\d+)(?:_a(\d+))?_k(\d+)_s(\d+)_e(\d+(?:\.\d+)?)_c(\d+)$")


def build_block(code: str, cin: int, first: bool) -> tuple[nn.Module, int]:
    """One block from a timm block code; ``first`` tells whether it is the repeat that takes the stride."""
    m = _CODE.match(code)
    if not m:
        raise ValueError(f"bad block code {code!r}")
    kind, _, a, k, s, e, c = m.groups()
    stride = int(s) if first else 1
    cout = make_divisible(int(c))
    if kind == "er":
        return EdgeResidual(cin, cout, int(k), stride, float(e)), cout
    return UniversalInvertedResidual(cin, cout, int(a), int(k), stride, float(e)), cout


class MobileNetV4(nn.Module):
    """MobileNetV4 conv encoder. ``features_only=True`` returns the stage outputs at strides 4, 8, 16, 32.

    Input: RGB in [0, 1], [N, 3, H, W]. Outputs (medium): [N, 48, H/4, W/4], [N, 80, H/8, W/8],
    [N, 160, H/16, W/16], [N, 256, H/32, W/32].
    """

    def __init__(self, arch: list[list[str]] = MNV4_CONV_MEDIUM, features_only: bool = True) -> None:
        super().__init__()
        if not features_only:
            raise NotImplementedError("only the feature extractor (features_only=True) is built; RRESM drops the head")
        self.conv_stem = nn.Conv2d(3, STEM_CHANNELS, 3, 2, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(STEM_CHANNELS)
        self.act1 = nn.ReLU(inplace=True)
        cin, stages, self.feature_info = STEM_CHANNELS, [], []
        for stage_codes in arch:
            blocks = []
            for code in stage_codes:
                repeats = int(_CODE.match(code).group(2))
                for r in range(repeats):
                    block, cin = build_block(code, cin, first=r == 0)
                    blocks.append(block)
            stages.append(nn.Sequential(*blocks))
            self.feature_info.append(cin)
        self.blocks = nn.Sequential(*stages)

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.act1(self.bn1(self.conv_stem(x)))  # [N, 32, H/2, W/2]
        features = []
        for stage in self.blocks:
            x = stage(x)
            features.append(x)
        return features
