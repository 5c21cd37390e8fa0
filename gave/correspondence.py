"""Feature correspondences as UR&R forms them: mutual 2-nearest-neighbour search on
L2-normalised features, ratio-test weights, the best matches of each direction."""

import torch
import torch.nn.functional as F

# The exact search takes a block of query rows at a time, its similarities to every
# reference (B x rows x M) in one GEMM. On a GPU 4096 rows a block; on a CPU as many rows
# as keep the block in the caches (CPU_BLOCK_BYTES), where the top-2 pass then reads it.
CHUNK = 4096
CPU_BLOCK_BYTES = 8 << 20
# The top-2 pass: the maximum of each run of TILE columns (one vectorised reduction over
# the block, the only pass that reads all of it), then a few TILE-wide reads per row.
TILE = 64


def _chunk_rows(query, M):
    if query.device.type != "cpu":
        return CHUNK
    return max(1, CPU_BLOCK_BYTES // (query.element_size() * query.shape[0] * M))


def _tile(s, tile, first=None):
    """Columns (..., TILE) of the tile numbered `tile` (..., 1) and its values, with the
    column `first` (..., 1) left out (-inf); the short last tile repeats its last column."""
    M = s.shape[-1]
    cols = (tile * TILE + torch.arange(TILE, device=s.device)).clamp_max(M - 1)
    vals = s.gather(-1, cols)
    return cols, vals if first is None else vals.masked_fill(cols == first, float("-inf"))


def top2(s):
    """Indices (..., 2) of the largest and the second largest of s (..., M) along its last
    dimension; of equal values the lower index comes first (as torch.argmax picks).

    The maxima of the tiles give the tile of the largest value; the runner-up lies in
    that tile (read again without the largest) or is another tile's maximum."""
    M = s.shape[-1]
    if M < 2:
        raise ValueError(f"top2: needs at least 2 values along the last dimension, got {M}")
    n = M // TILE
    tile_max = s[..., :n * TILE].unflatten(-1, (n, TILE)).amax(-1)
    if n * TILE < M:  # the last, shorter tile
        tile_max = torch.cat([tile_max, s[..., n * TILE:].amax(-1, keepdim=True)], -1)
    win = tile_max.argmax(-1, keepdim=True)  # the first tile holding the largest value
    cols, vals = _tile(s, win)
    first = cols.gather(-1, vals.argmax(-1, keepdim=True))
    _, rest = _tile(s, win, first)
    runner_up = tile_max.scatter(-1, win, rest.amax(-1, keepdim=True)).argmax(-1, keepdim=True)
    cols, vals = _tile(s, runner_up, first)
    return torch.cat([first, cols.gather(-1, vals.argmax(-1, keepdim=True))], -1)


def knn2(query, ref, valid_ref=None, chunk=None):
    """For each query feature (B, N, C) its two most similar reference features (B, M, C)
    by cosine similarity (inputs L2-normalised). Exact (of equal similarities the lower
    reference index first), in blocks of `chunk` queries (default: see CHUNK) so that
    128x128 views fit in memory; differentiable through the returned similarities.
    Returns (sim (B, N, 2), idx (B, N, 2)), best first. Invalid references never win."""
    B, M = ref.shape[:2]
    chunk = chunk or _chunk_rows(query, M)
    idxs = []
    with torch.no_grad():
        # Invalid references get -4, below any cosine.
        bias = None if valid_ref is None else (~valid_ref[:, None, :]).to(query.dtype) * -4.0
        ref_t = ref.detach().transpose(1, 2)
        for start in range(0, query.shape[1], chunk):
            s = torch.bmm(query[:, start:start + chunk].detach(), ref_t)  # (B, n, M)
            idxs.append(top2(s if bias is None else s.add_(bias)))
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
