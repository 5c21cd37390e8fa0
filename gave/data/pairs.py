"""RGB-D pairs from frame lists, as UR&R samples them: frames `spacing` apart in the
original numbering, resized and centre-cropped to a square, RGB in [-1, 1], depth in
metres (nearest-neighbour resize), K moved to the crop and scale, and the relative
pose Rt = inv(P1) @ P0 that maps view-0 points into view 1."""

import os
import warnings

import numpy as np
import torch
from PIL import Image

from .io import DataError, read_color, read_depth

DEFAULT_SPACING = 20
DEFAULT_SIZE = 128


def make_item(rgbs, depths, K, poses, name):
    """The dict every dataset yields: rgb0/rgb1 (3, S, S) in [-1, 1], depth0/depth1
    (1, S, S) metres with 0 for holes, K (3, 3), Rt (3, 4) view 0 -> view 1, name."""
    rel = np.linalg.inv(poses[1]) @ poses[0]
    return {"rgb0": rgbs[0], "depth0": depths[0], "rgb1": rgbs[1], "depth1": depths[1],
            "K": torch.tensor(K, dtype=torch.float32), "Rt": torch.tensor(rel[:3], dtype=torch.float32),
            "name": name}


def resize_crop(rgb, depth, K, size):
    """Scale so that the shorter side is `size`, then crop the centre square. K is in
    the continuous pixel convention of gave.geometry (pixel x spans [x, x+1)), so a
    scale multiplies it and a crop shifts its centre."""
    H, W = depth.shape
    s = size / min(H, W)
    nw, nh = max(size, round(W * s)), max(size, round(H * s))
    x0, y0 = (nw - size) // 2, (nh - size) // 2
    rgb = np.asarray(Image.fromarray(rgb).resize((nw, nh), Image.BILINEAR, reducing_gap=None))
    depth = np.asarray(Image.fromarray(depth, mode="F").resize((nw, nh), Image.NEAREST))
    K = K.copy()
    K[0] *= nw / W
    K[1] *= nh / H
    K[0, 2] -= x0
    K[1, 2] -= y0
    crop = (slice(y0, y0 + size), slice(x0, x0 + size))
    return rgb[crop], depth[crop], K


def load_frame(frame, size):
    """(rgb (3, S, S) in [-1, 1], depth (1, S, S) metres, K (3, 3)) of one Frame; with size
    None at the depth's own resolution (H, W), uncropped."""
    rgb = read_color(frame.color)
    depth = read_depth(frame.depth, frame.depth_scale)
    if rgb.shape[:2] != depth.shape:
        if not frame.resize_color_to_depth:
            raise DataError(f"{frame.color} is {rgb.shape[1]}x{rgb.shape[0]} but its depth {frame.depth} "
                            f"is {depth.shape[1]}x{depth.shape[0]}: colour and depth must have the same size")
        ratio = (rgb.shape[1] / rgb.shape[0]) / (depth.shape[1] / depth.shape[0])
        if abs(ratio - 1) > 0.01:
            raise DataError(f"{frame.color} and {frame.depth} have different aspect ratios")
        K = frame.K.copy()
        K[0] *= depth.shape[1] / rgb.shape[1]
        K[1] *= depth.shape[0] / rgb.shape[0]
        rgb = np.asarray(Image.fromarray(rgb).resize(depth.shape[::-1], Image.BILINEAR))
    else:
        K = frame.K
    if size is not None:
        rgb, depth, K = resize_crop(rgb, depth, K, size)
    rgb = torch.tensor(rgb, dtype=torch.float32).permute(2, 0, 1) / 127.5 - 1
    return rgb, torch.tensor(depth, dtype=torch.float32)[None], K


def pair_indices(frames, spacing):
    """(i, j) with frames[j].number == frames[i].number + spacing."""
    at = {f.number: k for k, f in enumerate(frames)}
    return [(k, at[f.number + spacing]) for k, f in enumerate(frames) if f.number + spacing in at]


# A frame needs depth at this share of its pixels (after resize and crop) to register:
# without it the alignment has no points (all-zero depth made the SVD see only NaN).
MIN_VALID_DEPTH = 0.01


def enough_depth(depth):
    return bool((depth > 0).float().mean() >= MIN_VALID_DEPTH)


class FramePairs(torch.utils.data.Dataset):
    """Pairs of every sequence (a list of Frame lists) at `spacing` frames. A pair whose
    frames lack valid depth (MIN_VALID_DEPTH) is a DataError naming its frames when it is
    loaded; with skip_invalid, such pairs are found up front (every frame's depth is read
    once), left out and counted (self.skipped). With full_resolution, each item also holds
    the pair at the frames' own resolution under "full" (rgb0, depth0, rgb1, depth1, K), for
    the baselines that can use it."""

    def __init__(self, sequences, spacing=DEFAULT_SPACING, size=DEFAULT_SIZE, source="dataset",
                 skip_invalid=False, full_resolution=False):
        if spacing < 1:
            raise ValueError(f"FramePairs: spacing must be >= 1, got {spacing}")
        self.size, self.full_resolution = size, full_resolution
        self.pairs = [(seq[i], seq[j]) for seq in sequences for i, j in pair_indices(seq, spacing)]
        if not self.pairs:
            n = sum(len(s) for s in sequences)
            raise DataError(f"{source}: no frame pairs {spacing} frames apart among {n} frames")
        self.skipped = 0
        if skip_invalid:
            ok = {}
            for pair in self.pairs:
                for f in pair:
                    if f.depth not in ok:
                        ok[f.depth] = enough_depth(load_frame(f, size)[1])
            kept = [p for p in self.pairs if ok[p[0].depth] and ok[p[1].depth]]
            self.skipped = len(self.pairs) - len(kept)
            if self.skipped:
                warnings.warn(f"{source}: skipped {self.skipped} of {len(self.pairs)} pairs whose frames have depth "
                              f"at fewer than {MIN_VALID_DEPTH:.0%} of their pixels")
            if not kept:
                raise DataError(f"{source}: none of its {len(self.pairs)} pairs has enough valid depth")
            self.pairs = kept

    def __len__(self):
        return len(self.pairs)

    def __getitem__(self, i):
        f0, f1 = self.pairs[i]
        (rgb0, d0, K), (rgb1, d1, _) = load_frame(f0, self.size), load_frame(f1, self.size)
        for f, d in ((f0, d0), (f1, d1)):
            if not enough_depth(d):
                raise DataError(f"{f.depth}: depth at {float((d > 0).float().mean()):.1%} of the pixels, fewer than "
                                f"the {MIN_VALID_DEPTH:.0%} a pair ({f0.depth} and {f1.depth}) needs to register; "
                                f"fix the data or skip such pairs (--skip-invalid)")
        item = make_item((rgb0, rgb1), (d0, d1), K, (f0.pose, f1.pose),
                         f"{os.path.dirname(f0.color)}:{f0.number}->{f1.number}")
        if self.full_resolution:
            (rgb0, d0, K), (rgb1, d1, _) = load_frame(f0, None), load_frame(f1, None)
            item["full"] = {"rgb0": rgb0, "depth0": d0, "rgb1": rgb1, "depth1": d1,
                            "K": torch.tensor(K, dtype=torch.float32)}
        return item
