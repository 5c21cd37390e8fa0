"""Named op configurations of the issues' tables (sizes per device)."""

from dataclasses import dataclass, replace


@dataclass(frozen=True)
class OpConfig:
    name: str
    B: int
    Cin: int
    Cout: int
    groups: int
    has_offset: bool
    mode: str
    GD: int
    GH: int
    GW: int
    H: int
    W: int

    @property
    def Cg(self):
        return self.Cout * (self.Cin // self.groups + int(self.has_offset))

    def label(self):
        return (f"{self.name}: B={self.B} Cin={self.Cin} Cout={self.Cout} groups={self.groups} "
                f"offset={int(self.has_offset)} {self.mode} grid={self.GD}x{self.GH}x{self.GW} "
                f"{self.H}x{self.W}")


LLT = OpConfig("llt", 2, 64, 64, 16, False, "llt", 3, 16, 16, 128, 128)
LLT_CAMERA = OpConfig("llt-camera", 8, 64, 64, 16, False, "llt", 3, 60, 80, 480, 640)
HDRNET = OpConfig("hdrnet", 1, 3, 3, 1, True, "hdrnet", 8, 16, 16, 512, 512)

# The RGB affine case of bilateral grids in 3D Gaussian splatting (one 12-coefficient grid,
# 8 depth bins x 16 x 16, a grey guide): the work that fused-bilagrid's uniform slice does.
RGB = OpConfig("rgb", 1, 3, 3, 1, True, "hdrnet", 8, 16, 16, 600, 600)

CPU_CONFIGS = {"llt": LLT, "hdrnet": HDRNET, "llt-camera": replace(LLT_CAMERA, B=1)}
CUDA_CONFIGS = {
    "llt": replace(LLT, B=8),
    "llt-camera": LLT_CAMERA,
    "hdrnet": replace(HDRNET, B=4, H=2048, W=2048),
    "rgb-600x600": replace(RGB, name="rgb-600x600"),
    "rgb-1080x1440": replace(RGB, name="rgb-1080x1440", H=1080, W=1440),
    "rgb-3000x4000": replace(RGB, name="rgb-3000x4000", H=3000, W=4000),
}


def is_rgb_affine(cfg):
    """One grid of 3x4 affine matrices on three channels: what fused-bilagrid computes."""
    return (cfg.Cin, cfg.Cout, cfg.groups, cfg.has_offset, cfg.mode) == (3, 3, 1, True, "hdrnet")


def configs_for(device_type):
    return CUDA_CONFIGS if device_type == "cuda" else CPU_CONFIGS
