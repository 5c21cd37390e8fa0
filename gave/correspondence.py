"""Feature correspondences as UR&R forms them: mutual 2-nearest-neighbour search on
L2-normalised features, ratio-test weights, the best matches of each direction."""

import functools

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


def per_view_layout(device):
    """Whether searches on `device` take the per-view layout (CHUNK's comment): the CPU's."""
    return torch.device(device).type == "cpu"


def _tile(s, dim, tile):
    """Positions along dim of the TILE values in tile number `tile`, and those values; the
    short last tile repeats its last value."""
    M = s.shape[dim]
    offsets = torch.arange(TILE, device=s.device).view([TILE if d == dim else 1 for d in range(s.dim())])
    pos = (tile * TILE + offsets).clamp_max(M - 1)
    return pos, s.gather(dim, pos)


def _from_tiles(tile_max, tile_values, dim):
    """The largest and second largest along dim, from the maxima of the TILE-long tiles
    (tile_max) and tile_values(tiles) -> (positions, values) of the tiles numbered `tiles`
    (size 1 along dim): the maxima give the tile of the largest value; the runner-up lies in
    that tile (its values without the largest) or is another tile's maximum. Of equal
    values the lower position comes first (as torch.argmax picks). Returns the two
    positions and, for checks, each tile's values (the winner's, the runner-up's)."""
    win = tile_max.argmax(dim, keepdim=True)  # the first tile holding the largest value
    pos, vals = tile_values(win)
    first = pos.gather(dim, vals.argmax(dim, keepdim=True))
    rest = vals.masked_fill(pos == first, float("-inf"))
    runner_up = tile_max.scatter(dim, win, rest.amax(dim, keepdim=True)).argmax(dim, keepdim=True)
    pos2, vals2 = tile_values(runner_up)
    second = pos2.gather(dim, vals2.masked_fill(pos2 == first, float("-inf")).argmax(dim, keepdim=True))
    return first, second, (win, vals), (runner_up, vals2)


def top2(s, dim=-1):
    """Positions of the largest and the second largest of s along dim, in a new last
    dimension of 2 (dim itself removed); of equal values the lower position comes first."""
    dim = dim % s.dim()
    M = s.shape[dim]
    if M < 2:
        raise ValueError(f"top2: needs at least 2 values along dimension {dim}, got {M}")
    n = M // TILE
    tile_max = s.narrow(dim, 0, n * TILE).unflatten(dim, (n, TILE)).amax(dim + 1)
    if n * TILE < M:  # the last, shorter tile
        tile_max = torch.cat([tile_max, s.narrow(dim, n * TILE, M - n * TILE).amax(dim, keepdim=True)], dim)
    first, second, _, _ = _from_tiles(tile_max, lambda tiles: _tile(s, dim, tiles), dim)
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
    needs recomputed (_row_tiles). A row whose recomputed winner or runner-up tile has a
    maximum other than its recorded one, bit for bit, is searched over every column
    instead: the recorded maxima chose the tiles, so both must be what the recomputed
    values say (a GEMM that rounds a block and a tile differently fails this check)."""
    M = cols_t.shape[1]
    offsets = torch.arange(TILE)
    # The columns tile by tile (T, C, TILE), the short last one repeating its last column.
    col_tiles = cols_t[:, (torch.arange(tile_max.shape[1] * TILE)).clamp_max(M - 1)]
    col_tiles = col_tiles.unflatten(1, (-1, TILE)).transpose(0, 1).contiguous()

    def tile_values(tiles):
        return (tiles * TILE + offsets).clamp_max(M - 1), _row_tiles(rows, col_tiles, tiles[:, 0])

    first, second, (win, vals), (runner_up, vals2) = _from_tiles(tile_max, tile_values, 1)
    idx = torch.cat([first, second], 1)
    odd = ((vals.amax(1) != tile_max.gather(1, win)[:, 0])
           | (vals2.amax(1) != tile_max.gather(1, runner_up)[:, 0])).nonzero()[:, 0]
    if len(odd):
        idx[odd] = top2(torch.mm(rows[odd], cols_t), dim=1)
    return idx


@functools.lru_cache(maxsize=None)
def one_gemm_is_exact(dtype=torch.float32):
    """Whether this process's CPU GEMM gives search_both_per_view what it relies on, probed
    once: b @ a.T, transposed, equal to a @ b.T bit for bit, at a block's shape and at the
    tile recomputations' (8-row GEMMs of one TILE of columns). MKL does (tested here); a
    BLAS that does not gets two plain searches instead (correspondences)."""
    g = torch.Generator().manual_seed(0)
    a = F.normalize(torch.randn(3 * TILE + 5, 32, generator=g, dtype=dtype), dim=1)
    b = F.normalize(torch.randn(200, 32, generator=g, dtype=dtype), dim=1)
    block = torch.mm(b, a.t().contiguous())  # (b, a): search_both_per_view's layout
    if not torch.equal(block.t(), torch.mm(a, b.t().contiguous())):
        return False
    rows = b[:8]
    return all(torch.equal(torch.mm(rows, a[t * TILE:(t + 1) * TILE].t().contiguous()),
                           block[:8, t * TILE:(t + 1) * TILE]) for t in range(3))


def search_both_per_view(a, b, valid_a=None, valid_b=None, chunk=None):
    """search_per_view(a, b, valid_a, valid_b) and search_per_view(b, a, valid_b, valid_a)
    from one GEMM per block (b's features x a block of a's, `chunk` of them rounded to
    whole tiles): the block's top-2 along its columns gives a's matches; the maxima of its
    rows' TILE-column runs, kept across the blocks, give b's, with the two tiles each b
    feature needs computed again (_top2_of_rows).

    Exact, that is the two searches' matches, where the GEMM gives a.b and b.a, and a tile
    of a block computed alone, the same bits: then b's similarities here are those a
    search from b computes, and its tile maxima pick the tiles that search would.
    correspondences takes this path only where one_gemm_is_exact's probe says so;
    _top2_of_rows also checks, row by row, the two tiles it relies on."""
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


def knn2(query, ref, valid_query=None, valid_ref=None, chunk=None):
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
        if per_view_layout(query.device):  # the layouts of CHUNK's comment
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
    if per_view_layout(feat0.device) and one_gemm_is_exact(f0.dtype):  # both directions from one GEMM a block
        with torch.no_grad():
            idx01, idx10 = search_both_per_view(f0.detach(), f1.detach(), v0, v1)
        matches = ((chosen_similarities(f0, f1, idx01), idx01), (chosen_similarities(f1, f0, idx10), idx10))
    else:
        matches = (knn2(f0, f1, v0, v1), knn2(f1, f0, v1, v0))
    out = []
    for (sim, idx), (va, vb) in zip(matches, ((v0, v1), (v1, v0))):
        w = ratio_weight(sim) * va * vb.gather(1, idx[..., 0])
        w_top, q = w.topk(top, dim=1)
        out.append((q, idx[..., 0].gather(1, q), w_top))
    (q0, m0, w0), (q1, m1, w1) = out
    return torch.cat([q0, m1], 1), torch.cat([m0, q1], 1), torch.cat([w0, w1], 1)
