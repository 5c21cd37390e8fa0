"""Feature correspondences as UR&R forms them: mutual 2-nearest-neighbour search on
L2-normalised features, ratio-test weights, the best matches of each direction."""

import torch
import torch.nn.functional as F

CHUNK = 4096  # query rows per block of the exact search: (CHUNK x N) similarities at a time


def knn2(query, ref, valid_ref=None, chunk=CHUNK):
    """For each query feature (B, N, C) its two most similar reference features (B, M, C)
    by cosine similarity (inputs L2-normalised). Exact, in chunks of queries so that
    128x128 views fit in memory; differentiable through the returned similarities.
    Returns (sim (B, N, 2), idx (B, N, 2)), best first. Invalid references never win."""
    B, M = ref.shape[:2]
    idxs = []
    with torch.no_grad():
        # Invalid references get -4, below any cosine; the bias rides in the GEMM.
        bias = query.new_zeros(B, 1, M) if valid_ref is None else (~valid_ref[:, None, :]).to(query.dtype) * -4.0
        ref_t = ref.detach().transpose(1, 2)
        for start in range(0, query.shape[1], chunk):
            s = torch.baddbmm(bias, query[:, start:start + chunk].detach(), ref_t)  # (B, n, M)
            idxs.append(s.topk(2, dim=-1).indices)
    idx = torch.cat(idxs, 1)
    # The two similarities again, differentiably, from the chosen rows only.
    picked = ref.gather(1, idx.reshape(B, -1, 1).expand(-1, -1, ref.shape[2])).reshape(*idx.shape, -1)
    return (query[:, :, None, :] * picked).sum(-1), idx


def ratio_weight(sim):
    """UR&R's weight 1 - d1^2/d2^2 with d^2 = 2(1 - c) for unit vectors: 1 - (1-c1)/(1-c2)."""
    return 1 - (1 - sim[..., 0]) / (1 - sim[..., 1]).clamp_min(1e-8)


def correspondences(feat0, feat1, valid0, valid1, top=200):
    """Matches between two views: features (B, C, H, W), valid (B, H, W) (has depth).

    Returns idx0 (B, 2*top), idx1 (B, 2*top) pixel indices into the flattened views and
    weights (B, 2*top): the `top` best of view 0 -> 1 then of view 1 -> 0."""
    B, C = feat0.shape[:2]
    f0 = F.normalize(feat0.reshape(B, C, -1).transpose(1, 2), dim=-1)
    f1 = F.normalize(feat1.reshape(B, C, -1).transpose(1, 2), dim=-1)
    v0, v1 = valid0.reshape(B, -1), valid1.reshape(B, -1)
    out = []
    for fa, fb, va, vb in ((f0, f1, v0, v1), (f1, f0, v1, v0)):
        sim, idx = knn2(fa, fb, vb)
        w = ratio_weight(sim) * va * vb.gather(1, idx[..., 0])
        w_top, q = w.topk(top, dim=1)
        out.append((q, idx[..., 0].gather(1, q), w_top))
    (q0, m0, w0), (q1, m1, w1) = out
    return torch.cat([q0, m1], 1), torch.cat([m0, q1], 1), torch.cat([w0, w1], 1)
