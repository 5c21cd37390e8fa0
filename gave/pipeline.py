"""UR&R's registration step around a feature encoder: features of both views,
correspondences, randomized weighted Procrustes, each view rendered from the other's
points moved by the estimated pose, and the losses."""

import torch
from torch import nn

from .alignment import EVAL_SUBSETS, TRAIN_SUBSETS, correspondence_loss, randomized_procrustes
from .correspondence import correspondences
from .depth import preprocess_depth
from .geometry import backproject, invert, transform
from .losses import CORRESPONDENCE_WEIGHT, depth_loss, photometric_loss, pose_loss
from .render import render_points

# The randomized weighted Procrustes' subsets (count, size): those of training, and the
# paper's boost for evaluation (gave.evaluate --alignment).
ALIGNMENTS = {"train": TRAIN_SUBSETS, "boost": EVAL_SUBSETS}


def _gather(points, idx):
    return points.gather(1, idx[..., None].expand(*idx.shape, points.shape[-1]))


class Registration(nn.Module):
    """forward(rgb0, depth0, rgb1, depth1, K) -> dict with the pose Rt (B, 3, 4) that maps
    view-0 points into view 1, the matches and, when training, the losses.

    rgb in [-1, 1] (B, 3, H, W), depth in metres (B, 1, H, W) with 0 for holes, K (B, 3, 3).
    The encoder takes (rgb, preprocessed depth) and returns (B, C, H, W) features;
    features=(f0, f1), from self.features, gives them computed beforehand (evaluation
    encodes each frame once, gave.evaluate.ViewFeatures)."""

    def __init__(self, encoder, top=200, amp=False):
        super().__init__()
        self.encoder, self.top = encoder, top
        self.amp = amp  # bfloat16 autocast of the encoder (training's --amp, CUDA)

    def features(self, rgb, depth):
        return self._encode(rgb, preprocess_depth(depth, rgb))

    def _encode(self, rgb, preprocessed_depth):
        with torch.autocast(rgb.device.type, dtype=torch.bfloat16, enabled=self.amp):
            f = self.encoder(rgb, preprocessed_depth)
        return f.float()

    def forward(self, rgb0, depth0, rgb1, depth1, K, Rt_gt=None, supervised=False, alignment="train",
                generator=None, features=None):
        if features is None:
            # Both views' depth in one call (its rounds and checks once, the same bits as a
            # call a view); the encoder still sees one view a call, for BatchNorm's statistics.
            d0, d1 = preprocess_depth(torch.cat([depth0, depth1]), torch.cat([rgb0, rgb1])).chunk(2)
            features = self._encode(rgb0, d0), self._encode(rgb1, d1)
        f0, f1 = features
        p0, p1 = backproject(depth0, K), backproject(depth1, K)
        i0, i1, w = correspondences(f0, f1, depth0[:, 0] > 0, depth1[:, 0] > 0, self.top)
        P, Q = _gather(p0, i0), _gather(p1, i1)
        subsets, size = ALIGNMENTS[alignment]
        Rt = randomized_procrustes(P, Q, w, subsets, size, generator)
        out = {"Rt": Rt, "idx0": i0, "idx1": i1, "weights": w}
        if not self.training and Rt_gt is None:
            return out
        if supervised:
            if Rt_gt is None:
                raise ValueError("Registration: supervised=True needs Rt_gt")
            out["loss"] = pose_loss(Rt, Rt_gt).mean()
            return out
        H, W = rgb0.shape[2:]
        losses = {"correspondence": correspondence_loss(Rt, P, Q, w)}
        photo, geo = 0, 0
        for Rt_k, pts, rgb_src, rgb_dst, depth_dst in ((Rt, p0, rgb0, rgb1, depth1),
                                                       (invert(Rt), p1, rgb1, rgb0, depth0)):
            values = rgb_src.flatten(2).transpose(1, 2)
            image, mask, rdepth = render_points(transform(Rt_k, pts), values, K, H, W)
            photo = photo + photometric_loss(image, rgb_dst, mask)
            geo = geo + depth_loss(rdepth, depth_dst, mask)
        losses["photometric"], losses["depth"] = photo / 2, geo / 2
        out["losses"] = {k: v.mean() for k, v in losses.items()}
        out["loss"] = (out["losses"]["photometric"] + out["losses"]["depth"]
                       + CORRESPONDENCE_WEIGHT * out["losses"]["correspondence"])
        return out
