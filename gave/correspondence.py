"""Feature correspondences as UR&R forms them: mutual 2-nearest-neighbour search on
L2-normalised features, ratio-test weights, the best matches of each direction."""

import torch
import torch.nn.functional as F

# The exact search computes the similarities of a block of queries to every reference in
# one GEMM, then their top-2 (top2). Two layouts, chosen by the device in knn2:
# - on a GPU, all views at once: blocks of CHUNK query rows (B x CHUNK x M);
# - on a CPU, one view at a time, over the queries and references with depth only, the
#   block transposed (references x queries: the GEMM runs about twice as fast in that
#   shape with C = 32) and as wide as keeps it in the caches (CPU_BLOCK_BYTES);
#   correspondences takes both directions from one GEMM per block (search_both_per_view).
CHUNK = 4096
CPU_BLOCK_BYTES = 8 << 20
# The top-2 pass: the maximum of each run of TILE values (one vectorised reduction over
# the block, the only pass that reads all of it), then a few TILE-long reads per query.
TILE = 64
# Invalid references of the batched search get this bias, below any cosine.
INVALID_BIAS = -4.0


def _tile(s, dim, tile):
    """Positions along dim of the TILE values in tile number `tile`, and those values; the
    short last tile repeats its last value."""
    M = s.shape[dim]
    offsets = torch.arange(TILE, device=s.device).view([TILE if d == dim else 1 for d in range(s.dim())])
    pos = (tile * TILE + offsets).clamp_max(M - 1)
    return pos, s.gather(dim, pos)


def top2(s, dim=-1):
    """Positions of the largest and the second largest of s along dim, in a new last
    dimension of 2 (dim itself removed); of equal values the lower position comes first
    (as torch.argmax picks).

    The maxima of the tiles give the tile of the largest value; the runner-up lies in
    that tile (its values without the largest) or is another tile's maximum."""
    dim = dim % s.dim()
    M = s.shape[dim]
    if M < 2:
        raise ValueError(f"top2: needs at least 2 values along dimension {dim}, got {M}")
    n = M // TILE
    tile_max = s.narrow(dim, 0, n * TILE).unflatten(dim, (n, TILE)).amax(dim + 1)
    if n * TILE < M:  # the last, shorter tile
        tile_max = torch.cat([tile_max, s.narrow(dim, n * TILE, M - n * TILE).amax(dim, keepdim=True)], dim)
    win = tile_max.argmax(dim, keepdim=True)  # the first tile holding the largest value
    pos, vals = _tile(s, dim, win)
    first = pos.gather(dim, vals.argmax(dim, keepdim=True))
    rest = vals.masked_fill(pos == first, float("-inf"))
    runner_up = tile_max.scatter(dim, win, rest.amax(dim, keepdim=True)).argmax(dim, keepdim=True)
    pos, vals = _tile(s, dim, runner_up)
    second = pos.gather(dim, vals.masked_fill(pos == first, float("-inf")).argmax(dim, keepdim=True))
    return torch.cat([first, second], dim).movedim(dim, -1)


def search_batched(query, ref, valid_ref=None, chunk=CHUNK):
    """Indices (B, N, 2) of knn2's matches for every query, all views at once, `chunk`
    query rows a GEMM; invalid references rank below every valid one."""
    bias = None if valid_ref is None else (~valid_ref[:, None, :]).to(query.dtype) * INVALID_BIAS
    ref_t = ref.transpose(1, 2)
    idxs = []
    for start in range(0, query.shape[1], chunk):
        s = torch.bmm(query[:, start:start + chunk], ref_t)  # (B, n, M)
        idxs.append(top2(s if bias is None else s.add_(bias)))
    return torch.cat(idxs, 1)


def _columns(query, refs):
    """Queries a block of search_per_view: CPU_BLOCK_BYTES of similarities, in whole
    multiples of 32 (MKL's GEMM ran widths such as 155 up to a third slower than 128)."""
    return max(32, CPU_BLOCK_BYTES // (query.element_size() * refs) // 32 * 32)


def search_per_view(query, ref, valid_query=None, valid_ref=None, chunk=None):
    """Indices (B, N, 2) of knn2's matches on a CPU, one view at a time, the queries and
    references outside valid_query / valid_ref left out of the GEMMs (a view with fewer
    than two valid references takes search_batched's ranking); `chunk` queries a GEMM
    (default: as many as CPU_BLOCK_BYTES holds). Unsearched queries get (0, 0)."""
    B, N = query.shape[:2]
    idx = torch.zeros(B, N, 2, dtype=torch.long, device=query.device)
    for b in range(B):
        queries = torch.arange(N) if valid_query is None else valid_query[b].nonzero().squeeze(1)
        refs = torch.arange(ref.shape[1]) if valid_ref is None else valid_ref[b].nonzero().squeeze(1)
        if len(refs) < 2:
            view_valid = None if valid_ref is None else valid_ref[b:b + 1]
            idx[b, queries] = search_batched(query[b:b + 1, queries], ref[b:b + 1], view_valid)[0]
            continue
        r = ref[b, refs]
        q_t = query[b, queries].t().contiguous()  # (C, n): a block is a slice of its columns
        width = chunk or _columns(query, len(refs))
        block = torch.empty(len(refs) * min(width, len(queries)), dtype=query.dtype)
        for start in range(0, len(queries), width):
            cols = q_t[:, start:start + width]
            s = torch.mm(r, cols, out=block[:len(refs) * cols.shape[1]].view(len(refs), -1))  # (refs, n)
            idx[b, queries[start:start + width]] = refs[top2(s, dim=0)]
    return idx


def _row_tiles(rows, col_tiles, tiles):
    """Similarities (n, TILE) of each row of rows (n, C) to the columns of its tile
    tiles[i] of col_tiles (T, C, TILE), by one GEMM per tile over the rows sorted by tile,
    at least 8 rows each (neighbours' rows fill up the rest: narrower GEMMs round some
    sums otherwise)."""
    n = rows.shape[0]
    order = torch.argsort(tiles, stable=True)
    by_tile = rows[order]
    values = torch.empty(n, TILE, dtype=rows.dtype)
    start = 0
    for t, count in enumerate(torch.bincount(tiles, minlength=len(col_tiles)).tolist()):
        if count == 0:
            continue
        first = max(0, min(start, n - (count + 7) // 8 * 8))
        out = torch.mm(by_tile[first:first + (count + 7) // 8 * 8], col_tiles[t])
        values[start:start + count] = out[start - first:start - first + count]
        start += count
    return values.index_copy_(0, order, values.clone())


def _top2_of_rows(rows, cols_t, tile_max):
    """top2 along dim 1 of rows @ cols_t from its tile maxima (n, tiles), the two tiles it
    needs recomputed (_row_tiles); rows whose recomputed maximum is not their tile maximum
    bit for bit are searched over every column instead."""
    M = cols_t.shape[1]
    offsets = torch.arange(TILE)
    # The columns tile by tile (T, C, TILE), the short last one repeating its last column.
    col_tiles = cols_t[:, (torch.arange(tile_max.shape[1] * TILE)).clamp_max(M - 1)]
    col_tiles = col_tiles.unflatten(1, (-1, TILE)).transpose(0, 1).contiguous()
    win = tile_max.argmax(1, keepdim=True)
    vals = _row_tiles(rows, col_tiles, win[:, 0])
    pos = (win * TILE + offsets).clamp_max(M - 1)
    first = pos.gather(1, vals.argmax(1, keepdim=True))
    rest = vals.masked_fill(pos == first, float("-inf"))
    runner_up = tile_max.scatter(1, win, rest.amax(1, keepdim=True)).argmax(1, keepdim=True)
    vals2 = _row_tiles(rows, col_tiles, runner_up[:, 0])
    pos2 = (runner_up * TILE + offsets).clamp_max(M - 1)
    second = pos2.gather(1, vals2.masked_fill(pos2 == first, float("-inf")).argmax(1, keepdim=True))
    idx = torch.cat([first, second], 1)
    odd = (vals.amax(1) != tile_max.gather(1, win)[:, 0]).nonzero()[:, 0]
    if len(odd):
        idx[odd] = top2(torch.mm(rows[odd], cols_t), dim=1)
    return idx


def search_both_per_view(a, b, valid_a=None, valid_b=None, chunk=None):
    """search_per_view(a, b, valid_a, valid_b) and search_per_view(b, a, valid_b, valid_a)
    from one GEMM per block (b's features x a block of a's, `chunk` of them rounded to
    whole tiles): the block's top-2 along its columns gives a's matches; the maxima of its
    rows' TILE-column runs, kept across the blocks, give b's, with the two tiles each b
    feature needs computed again (_top2_of_rows). The matches are the two searches'
    wherever the GEMM gives a.b and b.a the same bits (tests compare them)."""
    B, N = a.shape[:2]
    idx_ab = torch.zeros(B, N, 2, dtype=torch.long)
    idx_ba = torch.zeros(B, b.shape[1], 2, dtype=torch.long)
    for v in range(B):
        qa = torch.arange(N) if valid_a is None else valid_a[v].nonzero().squeeze(1)
        qb = torch.arange(b.shape[1]) if valid_b is None else valid_b[v].nonzero().squeeze(1)
        if len(qa) < 2 or len(qb) < 2:
            one = lambda x: None if x is None else x[v:v + 1]  # noqa: E731
            idx_ab[v] = search_per_view(a[v:v + 1], b[v:v + 1], one(valid_a), one(valid_b))[0]
            idx_ba[v] = search_per_view(b[v:v + 1], a[v:v + 1], one(valid_b), one(valid_a))[0]
            continue
        fb = b[v, qb]
        a_t = a[v, qa].t().contiguous()
        width = max(TILE, (chunk or _columns(a, len(qb))) // TILE * TILE)  # whole tiles a block
        block = torch.empty(len(qb) * min(width, len(qa)), dtype=a.dtype)
        tile_max = torch.empty(len(qb), -(-len(qa) // TILE), dtype=a.dtype)
        for start in range(0, len(qa), width):
            cols = a_t[:, start:start + width]
            s = torch.mm(fb, cols, out=block[:len(qb) * cols.shape[1]].view(len(qb), -1))  # (b, a block)
            idx_ab[v, qa[start:start + width]] = qb[top2(s, dim=0)]
            whole = cols.shape[1] // TILE * TILE
            t0 = start // TILE
            tile_max[:, t0:t0 + whole // TILE] = s[:, :whole].unflatten(1, (-1, TILE)).amax(2)
            if whole < cols.shape[1]:
                tile_max[:, t0 + whole // TILE] = s[:, whole:].amax(1)
        idx_ba[v, qb] = qa[_top2_of_rows(fb, a_t, tile_max)]
    return idx_ab, idx_ba


def knn2(query, ref, valid_ref=None, valid_query=None, chunk=None):
    """For each query feature (B, N, C) its two most similar reference features (B, M, C)
    by cosine similarity (inputs L2-normalised). Exact (of equal similarities the lower
    reference index first), in blocks of `chunk` queries (default: see CHUNK) so that
    128x128 views fit in memory; differentiable through the returned similarities.
    Returns (sim (B, N, 2), idx (B, N, 2)), best first. Invalid references never win
    (while two valid ones exist); queries outside valid_query are not searched: their
    matches are (0, 0)."""
    B, M = ref.shape[:2]
    with torch.no_grad():
        q, r = query.detach(), ref.detach()
        if query.device.type == "cpu":  # the layouts of CHUNK's comment
            idx = search_per_view(q, r, valid_query, valid_ref, chunk)
        else:
            idx = search_batched(q, r, valid_ref, chunk or CHUNK)
            if valid_query is not None:
                idx = idx.masked_fill(~valid_query[..., None], 0)
    return chosen_similarities(query, ref, idx), idx


def chosen_similarities(query, ref, idx):
    """The similarities (B, N, 2) of the queries to their matches idx, differentiably,
    from the chosen rows only."""
    B = ref.shape[0]
    picked = ref.gather(1, idx.reshape(B, -1, 1).expand(-1, -1, ref.shape[2])).reshape(*idx.shape, -1)
    return (query[:, :, None, :] * picked).sum(-1)


def ratio_weight(sim):
    """UR&R's weight 1 - d1^2/d2^2 with d^2 = 2(1 - c) for unit vectors: 1 - (1-c1)/(1-c2)."""
    return 1 - (1 - sim[..., 0]) / (1 - sim[..., 1]).clamp_min(1e-8)


def correspondences(feat0, feat1, valid0, valid1, top=200):
    """Matches between two views: features (B, C, H, W), valid (B, H, W) (has depth).

    Returns idx0 (B, 2*top), idx1 (B, 2*top) pixel indices into the flattened views and
    weights (B, 2*top): the `top` best of view 0 -> 1 then of view 1 -> 0. Pixels without
    depth have weight 0 (and are not searched)."""
    B, C = feat0.shape[:2]
    f0 = F.normalize(feat0.reshape(B, C, -1).transpose(1, 2), dim=-1)
    f1 = F.normalize(feat1.reshape(B, C, -1).transpose(1, 2), dim=-1)
    v0, v1 = valid0.reshape(B, -1), valid1.reshape(B, -1)
    if feat0.device.type == "cpu":  # both directions from one GEMM per block
        with torch.no_grad():
            idx01, idx10 = search_both_per_view(f0.detach(), f1.detach(), v0, v1)
        matches = ((chosen_similarities(f0, f1, idx01), idx01), (chosen_similarities(f1, f0, idx10), idx10))
    else:
        matches = (knn2(f0, f1, v1, v0), knn2(f1, f0, v0, v1))
    out = []
    for (sim, idx), (va, vb) in zip(matches, ((v0, v1), (v1, v0))):
        w = ratio_weight(sim) * va * vb.gather(1, idx[..., 0])
        w_top, q = w.topk(top, dim=1)
        out.append((q, idx[..., 0].gather(1, q), w_top))
    (q0, m0, w0), (q1, m1, w1) = out
    return torch.cat([q0, m1], 1), torch.cat([m0, q1], 1), torch.cat([w0, w1], 1)
