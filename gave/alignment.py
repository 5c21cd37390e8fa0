"""Differentiable alignment: weighted Procrustes and UR&R's randomized variant."""

import torch

TRAIN_SUBSETS = (10, 80)  # subsets, correspondences per subset
EVAL_SUBSETS = (100, 20)


def weighted_procrustes(p, q, w):
    """Rt (B, 3, 4) minimising sum_i w_i |R p_i + t - q_i|^2 over rotations (no
    reflections): weighted SVD in float64. p, q (..., N, 3), w (..., N) >= 0."""
    dtype = p.dtype
    p, q, w = p.double(), q.double(), w.double()
    w = w / w.sum(-1, keepdim=True).clamp_min(1e-12)
    pc = (w[..., None] * p).sum(-2, keepdim=True)
    qc = (w[..., None] * q).sum(-2, keepdim=True)
    cov = (p - pc).transpose(-1, -2) @ (w[..., None] * (q - qc))  # (..., 3, 3)
    U, _, Vh = torch.linalg.svd(cov)
    V = Vh.transpose(-1, -2)
    d = torch.det(V @ U.transpose(-1, -2))
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
    R = V @ D @ U.transpose(-1, -2)
    t = qc.transpose(-1, -2) - R @ pc.transpose(-1, -2)
    return torch.cat([R, t], -1).to(dtype)


def residuals(Rt, p, q):
    """|R p_i + t - q_i| (B, N) for Rt (B, 3, 4) or a batch of them (B, S, 3, 4)."""
    R, t = Rt[..., :3], Rt[..., 3]
    if Rt.dim() == 4:
        moved = torch.einsum("bsij,bnj->bsni", R, p) + t[:, :, None]
        return (moved - q[:, None]).norm(dim=-1)
    return (p @ R.transpose(1, 2) + t[:, None] - q).norm(dim=-1)


def randomized_procrustes(p, q, w, subsets=TRAIN_SUBSETS[0], size=TRAIN_SUBSETS[1], generator=None):
    """UR&R's alignment: Procrustes on `subsets` random subsets of `size` correspondences
    (drawn with replacement), keeping the one whose weighted residual over all
    correspondences is smallest. Returns Rt (B, 3, 4)."""
    B, N, _ = p.shape
    idx = torch.randint(N, (B, subsets, size), generator=generator).to(p.device)
    take = lambda x: x.gather(1, idx.reshape(B, -1, *([1] * (x.dim() - 2))).expand(  # noqa: E731
        B, subsets * size, *x.shape[2:])).reshape(B, subsets, size, *x.shape[2:])
    Rts = weighted_procrustes(take(p), take(q), take(w))  # (B, S, 3, 4)
    wn = w / w.sum(-1, keepdim=True).clamp_min(1e-12)
    score = (residuals(Rts, p, q) * wn[:, None]).sum(-1)  # (B, S)
    best = score.argmin(1)
    return Rts[torch.arange(B, device=p.device), best]


def correspondence_loss(Rt, p, q, w):
    """sum_i (w_i / sum w) |R p_i + t - q_i| (B,)."""
    wn = w / w.sum(-1, keepdim=True).clamp_min(1e-12)
    return (residuals(Rt, p, q) * wn).sum(-1)
