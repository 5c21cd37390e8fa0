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

CPU_CONFIGS = {"llt": LLT, "hdrnet": HDRNET, "llt-camera": replace(LLT_CAMERA, B=1)}
CUDA_CONFIGS = {
    "llt": replace(LLT, B=8),
    "llt-camera": LLT_CAMERA,
    "hdrnet": replace(HDRNET, B=4, H=2048, W=2048),
}


def configs_for(device_type):
    return CUDA_CONFIGS if device_type == "cuda" else CPU_CONFIGS
