"""Named model configurations, as data. ``CONFIGS[name]`` builds the same network every time."""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace


@dataclass(frozen=True)
class RRESMConfig:
    name: str
    # Feature extraction (paper Sec. 3.1)
    encoder: str = "mobilenetv4_conv_medium"
    freeze_encoder: bool = False  # paper: frozen; release: trained at encoder_lr_scale x lr
    encoder_lr_scale: float = 0.3
    feature_channels: int = 320  # C of the matching features (out_proj)
    decoder_width: float = 1.0  # scales the decoder's conv widths; 1.0 is the release's decoder
    # Cost volume (Sec. 3.2)
    groups: int = 32  # paper 16, release 32
    max_disparity: int = 192
    # 3D U-Net with MCA (Sec. 3.3)
    cost_channels: int = 32  # base width c of the hourglass: c -> 2c -> 4c
    use_mca: bool = True
    mamba_expand: int = 8
    mamba_d_state: int = 128
    mamba_d_conv: int = 4
    # Disparity regression
    regression: str = "full"  # "full": release (upsample cost to D x H x W); "quarter": softmax at 1/4, then upsample
    regression_window: int = 0  # 0: expectation over all planes; r: over the most probable 2r+1 planes (quarter only)
    regression_sharpness: float = 20.0  # how hard that window is chosen (regression.mode_window_expectation)
    upsample: str = "bilinear"  # 1/4 -> full of the pred1 head (quarter only): "bilinear" or "convex" (upsample.py)
    upsample_channels: int = 32  # the convex upsampler's hidden width
    # HFDO (Sec. 3.4)
    use_hfdo: bool = True
    hfdo_channels: int = 32
    omega: float = 0.3
    # Photometric refinement (beyond the paper, export/photometric.py): fixed, eval mode only; radius 0 turns it off
    refine_radius: int = 4
    refine_window: int = 11
    refine_temperature: float = 0.2  # softmax temperature, a fraction of each pixel's cost spread
    refine_shift: int = 1  # shiftable windows: the least cost over window centres within refine_shift // 2 px
    # Edge snap after it (export/edge_snap.py): fixed, eval mode only; radius 0 turns it off
    snap_radius: int = 0
    snap_step: int = 6  # spacing of the neighbour grid, px
    snap_sigma: float = 0.1  # RGB distance (in [0, 1]) at which a neighbour's weight is exp(-1/2) of the pixel's
    # Graph contract
    pad_multiple: int = 32

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "RRESMConfig":
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})

    def with_(self, **changes) -> "RRESMConfig":
        return replace(self, **changes)


CONFIGS: dict[str, RRESMConfig] = {
    # The paper's model as the authors released it (about 11 M parameters).
    "rresm": RRESMConfig(name="rresm"),
    # Sized for CPU training and inference on two cores: same encoder (timm keys, so pretrained weights still load),
    # narrower matching features, 8 groups, a c = 16 hourglass, regression at 1/4 resolution within the most probable
    # +-8 px, upsampled by learned convex weights; the refinement with 15x15 shiftable windows, then the edge
    # snap to the colour-weighted mode of a 5x5 grid of neighbours 6 px apart.
    "rresm_small": RRESMConfig(
        name="rresm_small",
        feature_channels=96,
        decoder_width=0.5,
        groups=8,
        cost_channels=16,
        regression="quarter",
        regression_window=2,
        upsample="convex",
        hfdo_channels=16,
        refine_window=15,
        refine_temperature=0.1,
        refine_shift=5,
        snap_radius=12,
    ),
}


def get_config(name: str) -> RRESMConfig:
    try:
        return CONFIGS[name]
    except KeyError:
        raise KeyError(f"unknown config {name!r}; known: {', '.join(CONFIGS)}") from None
