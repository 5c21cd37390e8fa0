"""UR&R registration layers: correspondences, alignment, metrics."""

import math
import os

import pytest
import torch
import torch.nn.functional as F

from gave.alignment import correspondence_loss, randomized_procrustes, weighted_procrustes
from gave.checkpoint import load_model
from gave.config import DataConfig
from gave.correspondence import (CHUNK, TILE, _top2_of_rows, correspondences, knn2, ratio_weight, search_batched,
                                 search_both_per_view, search_per_view, top2)
from gave.data import build_dataset
from gave.geometry import backproject, compose, invert, project, transform
from gave.metrics import (chamfer, correspondence_accuracy, feature_match_recall, rotation_error,
                          summary, translation_error)


HERE = os.path.dirname(os.path.abspath(__file__))
# The committed 128x128 GAVE's features of held-out 7-Scenes pairs 0 and 20 at 40x40, as
# float16 (real_features(SEVEN_SCENES, COMMITTED_GAVE_128, 40, (0, 20))): so that CI,
# without the shared frames, checks the exact searches on real feature distributions.
FEATURES_FIXTURE = os.path.join(HERE, "fixtures", "gave_features_7scenes_40px.pt")


def real_features(root, checkpoint, size, pairs):
    """[f0, f1] (P, N, 32) L2-normalised features and [v0, v1] (P, N) depth masks of the
    held-out pairs `pairs` of the 7-Scenes frames at `size`."""
    data = build_dataset(DataConfig(dataset="3dmatch", root=root, frames="0.7:1", size=size))
    items = [data[i] for i in pairs]
    model = load_model(checkpoint).eval()
    with torch.no_grad():
        feats = [F.normalize(model.features(torch.stack([it[f"rgb{k}"] for it in items]),
                                            torch.stack([it[f"depth{k}"] for it in items])).flatten(2)
                             .transpose(1, 2), dim=-1) for k in (0, 1)]
    return feats, [torch.stack([(it[f"depth{k}"] > 0).flatten() for it in items]) for k in (0, 1)]


def _features(source, seven_scenes_path=None, checkpoint=None):
    if source == "fixture":
        saved = torch.load(FEATURES_FIXTURE, weights_only=True)
        return [F.normalize(f.float(), dim=-1) for f in saved["features"]], list(saved["valid"])
    return real_features(seven_scenes_path, checkpoint, 128, (0, 20, 40))


def random_pose(B, generator, angle=0.5, shift=0.5):
    axis = F.normalize(torch.randn(B, 3, generator=generator, dtype=torch.float64), dim=-1)
    theta = angle * torch.rand(B, 1, 1, generator=generator, dtype=torch.float64)
    Kx = torch.zeros(B, 3, 3, dtype=torch.float64)
    Kx[:, 0, 1], Kx[:, 0, 2], Kx[:, 1, 2] = -axis[:, 2], axis[:, 1], -axis[:, 0]
    Kx = Kx - Kx.transpose(1, 2)
    R = torch.eye(3, dtype=torch.float64) + theta.sin() * Kx + (1 - theta.cos()) * Kx @ Kx
    t = shift * torch.randn(B, 3, 1, generator=generator, dtype=torch.float64)
    return torch.cat([R, t], -1)


def brute_force_knn2(q, r, valid=None):
    """The oracle: every similarity (the same GEMM and bias as knn2), sorted stably, so
    that of equal similarities the lower reference index comes first."""
    bias = torch.zeros(r.shape[0], 1, r.shape[1]) if valid is None else (~valid[:, None]).float() * -4.0
    full = torch.baddbmm(bias, q, r.transpose(1, 2))
    return full.sort(dim=-1, descending=True, stable=True).indices[..., :2], full


# knn2's two layouts (it picks one by device), both run here on the CPU.
SEARCHES = {"per view": lambda q, r, valid, chunk: search_per_view(q, r, None, valid, chunk),
            "batched": lambda q, r, valid, chunk: search_batched(q, r, valid, chunk or CHUNK)}


@pytest.mark.parametrize("search", SEARCHES)
@pytest.mark.parametrize("M", [2, 3, 63, 64, 65, 200, 1000])
@pytest.mark.parametrize("chunk", [None, 1, 64])
def test_searches_match_brute_force_and_respect_validity(search, M, chunk):
    g = torch.Generator().manual_seed(M)
    q = F.normalize(torch.randn(2, 300, 8, generator=g), dim=-1)
    r = F.normalize(torch.randn(2, M, 8, generator=g), dim=-1)
    valid = torch.rand(2, M, generator=g) > 0.3
    valid[:, :2] = True
    idx = SEARCHES[search](q, r, valid, chunk)
    expected, full = brute_force_knn2(q, r, valid)
    assert torch.equal(idx, expected)
    # Without ties, the same indices as a top-k over every similarity (what knn2 used to take).
    assert torch.equal(idx, full.topk(2, dim=-1).indices)
    assert valid.gather(1, idx[..., 0]).all()


def test_knn2_returns_the_chosen_similarities_and_leaves_invalid_queries_unsearched():
    g = torch.Generator().manual_seed(3)
    q = F.normalize(torch.randn(2, 300, 8, generator=g), dim=-1)
    r = F.normalize(torch.randn(2, 200, 8, generator=g), dim=-1)
    valid_q, valid_r = torch.rand(2, 300, generator=g) > 0.2, torch.rand(2, 200, generator=g) > 0.3
    sim, idx = knn2(q, r, valid_q, valid_r)
    expected, full = brute_force_knn2(q, r, valid_r)
    assert torch.equal(idx[valid_q], expected[valid_q])
    assert (idx[~valid_q] == 0).all()
    torch.testing.assert_close(sim[valid_q], full.gather(-1, idx)[valid_q], rtol=0, atol=1e-6)


def test_a_view_with_fewer_than_two_valid_references_ranks_the_invalid_ones_below():
    g = torch.Generator().manual_seed(4)
    q = F.normalize(torch.randn(2, 50, 8, generator=g), dim=-1)
    r = F.normalize(torch.randn(2, 70, 8, generator=g), dim=-1)
    valid = torch.zeros(2, 70, dtype=torch.bool)
    valid[0, 17] = True  # view 0: one valid reference; view 1: none
    expected, _ = brute_force_knn2(q, r, valid)
    for search in SEARCHES.values():
        idx = search(q, r, valid, None)
        assert torch.equal(idx, expected)
        assert (idx[0, :, 0] == 17).all()


@pytest.mark.parametrize("search", SEARCHES)
@pytest.mark.parametrize("M", [2, 64, 130, 1000])
def test_searches_break_ties_by_the_lower_reference_index(search, M):
    """Equal similarities from repeated reference features, within one tile of the search
    and across tiles: the lower index is the best, the next equal one the runner-up."""
    g = torch.Generator().manual_seed(M)
    r = F.normalize(torch.randn(1, M, 4, generator=g), dim=-1)
    copies = torch.randint(M, (M // 2 + 1,), generator=g)
    r[0, torch.randperm(M, generator=g)[:len(copies)]] = r[0, copies]
    q = r[:, torch.randint(M, (200,), generator=g)]  # every query has an exact match, often two
    idx = SEARCHES[search](q, r, None, None)
    expected, full = brute_force_knn2(q, r)
    assert torch.equal(idx, expected)
    best = full.gather(-1, idx)
    assert (idx[..., 0] < idx[..., 1])[best[..., 0] == best[..., 1]].all()


@pytest.mark.parametrize("N, M", [(300, 2), (2, 300), (63, 65), (64, 64), (200, 1000), (1000, 129)])
@pytest.mark.parametrize("chunk", [None, 1, 64, 130])
@pytest.mark.parametrize("ties", [False, True])
def test_both_directions_from_one_gemm_match_brute_force(N, M, chunk, ties):
    """search_both_per_view's two directions against the oracle: validity on both sides
    (unsearched queries get (0, 0)), blocks of whole tiles and a short last one, repeated
    features (ties within and across tiles: the lower index first)."""
    g = torch.Generator().manual_seed(N + M)
    a = F.normalize(torch.randn(2, N, 4 if ties else 8, generator=g), dim=-1)
    b = F.normalize(torch.randn(2, M, a.shape[-1], generator=g), dim=-1)
    if ties:
        b[0] = b[0, torch.randint(M, (M,), generator=g)]
        a[0] = b[0, torch.randint(M, (N,), generator=g)]
    va, vb = torch.rand(2, N, generator=g) > 0.2, torch.rand(2, M, generator=g) > 0.2
    va[:, :2] = vb[:, :2] = True
    ab, ba = search_both_per_view(a, b, va, vb, chunk)
    for idx, q, r, vq, vr in ((ab, a, b, va, vb), (ba, b, a, vb, va)):
        expected, _ = brute_force_knn2(q, r, vr)
        assert torch.equal(idx[vq], expected[vq]) and (idx[~vq] == 0).all()


def test_both_directions_of_a_view_with_too_few_valid_pixels_are_the_single_searches():
    g = torch.Generator().manual_seed(9)
    a, b = F.normalize(torch.randn(2, 40, 8, generator=g), dim=-1), F.normalize(torch.randn(2, 70, 8, generator=g), dim=-1)
    va, vb = torch.ones(2, 40, dtype=torch.bool), torch.ones(2, 70, dtype=torch.bool)
    va[0], vb[1] = False, False
    va[0, 3] = True  # view 0: one valid pixel in a; view 1: none in b
    ab, ba = search_both_per_view(a, b, va, vb)
    assert torch.equal(ab, search_per_view(a, b, va, vb)) and torch.equal(ba, search_per_view(b, a, vb, va))


def test_rows_whose_tile_maximum_disagrees_are_searched_over_every_column():
    """The reverse direction trusts a recomputed tile only where its maximum is the tile
    maximum the blocks recorded, bit for bit: a row given a wrong maximum elsewhere is
    searched over all its columns and still gets the right matches."""
    g = torch.Generator().manual_seed(2)
    rows, cols_t = F.normalize(torch.randn(50, 8, generator=g), dim=-1), F.normalize(torch.randn(8, 300, generator=g), dim=0)
    s = rows @ cols_t
    tiles = -(-300 // TILE)
    tile_max = torch.stack([s[:, t * TILE:(t + 1) * TILE].amax(1) for t in range(tiles)], 1)
    tile_max[7, 2] = 5.0  # no similarity reaches 5: row 7's recomputed tile cannot agree
    expected = s.sort(dim=1, descending=True, stable=True).indices[:, :2]
    assert torch.equal(_top2_of_rows(rows, cols_t, tile_max), expected)


def test_a_row_whose_runner_up_tile_maximum_disagrees_is_searched_over_every_column():
    """The runner-up tile is checked as the winner's is: a recorded maximum above what the
    tile holds (between the row's best and second best) would pick that tile for the second
    neighbour; the check sends the row to the full search instead."""
    g = torch.Generator().manual_seed(4)
    rows, cols_t = F.normalize(torch.randn(40, 8, generator=g), dim=-1), F.normalize(torch.randn(8, 320, generator=g), dim=0)
    s = rows @ cols_t
    tiles = -(-320 // TILE)
    tile_max = torch.stack([s[:, t * TILE:(t + 1) * TILE].amax(1) for t in range(tiles)], 1)
    expected = s.sort(dim=1, descending=True, stable=True).indices[:, :2]
    row = 11
    best, second = s[row, expected[row, 0]], s[row, expected[row, 1]]
    other = next(t for t in range(tiles) if t not in (int(expected[row, 0]) // TILE, int(expected[row, 1]) // TILE))
    tile_max[row, other] = (best + second) / 2  # above its true maximum, below the best
    assert torch.equal(_top2_of_rows(rows, cols_t, tile_max), expected)


def test_the_one_gemm_search_is_taken_only_where_the_probe_allows_and_both_paths_agree(monkeypatch):
    import gave.correspondence as corr

    assert isinstance(corr.one_gemm_is_exact(), bool)
    g = torch.Generator().manual_seed(6)
    f0, f1 = torch.randn(2, 16, 12, 13, generator=g), torch.randn(2, 16, 12, 13, generator=g)
    v0, v1 = torch.rand(2, 12, 13, generator=g) > 0.2, torch.rand(2, 12, 13, generator=g) > 0.2
    taken = []
    monkeypatch.setattr(corr, "search_both_per_view", lambda *a: taken.append(1) or search_both_per_view(*a))
    monkeypatch.setattr(corr, "one_gemm_is_exact", lambda dtype=None: True)
    one = correspondences(f0, f1, v0, v1, top=20)
    assert taken == [1]
    monkeypatch.setattr(corr, "one_gemm_is_exact", lambda dtype=None: False)
    two = correspondences(f0, f1, v0, v1, top=20)
    assert taken == [1]  # not taken again: two plain searches
    for a, b in zip(one, two):
        assert torch.equal(a, b)


@pytest.mark.parametrize("shape", [(5, 300), (300, 5), (2, 129, 3), (2, 1000)])
def test_top2_along_any_dimension_matches_a_stable_sort(shape):
    g = torch.Generator().manual_seed(len(shape))
    s = torch.randint(0, 40, shape, generator=g).float()  # many ties
    for dim in range(len(shape)):
        if shape[dim] < 2:
            continue
        expected = s.sort(dim=dim, descending=True, stable=True).indices.narrow(dim, 0, 2).movedim(dim, -1)
        assert torch.equal(top2(s, dim), expected)


def test_top2_needs_two_values():
    with pytest.raises(ValueError, match="at least 2"):
        top2(torch.zeros(3, 1))


@pytest.fixture(params=["fixture", "shared frames at 128x128"])
def gave_features(request, committed_gave):
    """Real features: the committed 40x40 fixture (everywhere) and three pairs at 128x128
    (16k x 16k similarities each) where the shared frames are beside the clone."""
    if request.param == "fixture":
        return _features("fixture")
    return _features("shared", request.getfixturevalue("seven_scenes"), committed_gave)


def test_knn2_gives_a_full_top_k_s_matches_and_weights_on_real_features(gave_features):
    """The committed GAVE's features of real held-out pairs against a top-k over every
    similarity, as knn2 took them before its top-2 pass: the same matches, except where
    similarities are exactly equal (a top-k orders those as it happens to; knn2 puts the
    lower index first), and the same similarities and correspondence weights everywhere."""
    feats, valid = gave_features
    for q, r, v in ((feats[0], feats[1], valid[1]), (feats[1], feats[0], valid[0])):
        sim, idx = knn2(q, r, valid_ref=v)
        bias = (~v[:, None]).float() * -4.0
        full = torch.cat([torch.baddbmm(bias, q[:, i:i + 4096], r.transpose(1, 2)) for i in range(0, q.shape[1], 4096)], 1)
        old = full.topk(3, dim=-1)
        assert torch.equal(full.gather(-1, idx), old.values[..., :2])
        differ = (idx != old.indices[..., :2]).any(-1)
        tied = (old.values[..., 0] == old.values[..., 1]) | (old.values[..., 1] == old.values[..., 2])
        assert not (differ & ~tied).any() and differ.sum() <= 30
        old_sim = (q[:, :, None] * r.gather(1, old.indices[..., :2].reshape(*idx.shape[:2], 2, 1).flatten(1, 2)
                                            .expand(-1, -1, 32)).reshape(*idx.shape[:2], 2, 32)).sum(-1)
        # (at tied matches the two similarities, summed element by element, may differ)
        torch.testing.assert_close(ratio_weight(sim)[~differ], ratio_weight(old_sim)[~differ], rtol=0, atol=1e-6)
        torch.testing.assert_close(ratio_weight(sim), ratio_weight(old_sim), rtol=0, atol=1e-4)


@pytest.mark.parametrize("chunk", [None, 128])
def test_both_directions_from_one_gemm_are_the_single_searches_on_real_features(gave_features, chunk):
    """Every valid pixel's two matches, both ways, are those of two searches (chunk 128:
    many blocks a view, the tile maxima carried across them)."""
    feats, valid = gave_features
    ab, ba = search_both_per_view(feats[0], feats[1], valid[0], valid[1], chunk=chunk)
    assert torch.equal(ab, search_per_view(feats[0], feats[1], valid[0], valid[1]))
    assert torch.equal(ba, search_per_view(feats[1], feats[0], valid[1], valid[0]))


def test_the_feature_fixture_is_what_the_committed_gave_computes(seven_scenes, committed_gave):
    feats, valid = real_features(seven_scenes, committed_gave, 40, (0, 20))
    saved = torch.load(FEATURES_FIXTURE, weights_only=True)
    for a, b in zip(feats, saved["features"]):
        torch.testing.assert_close(a.half(), b, rtol=0, atol=2e-3)
    assert all(torch.equal(a, b) for a, b in zip(valid, saved["valid"]))


def test_ratio_weight_is_one_minus_squared_distance_ratio():
    sim = torch.tensor([[0.9, 0.5]])
    d1, d2 = 2 * (1 - 0.9), 2 * (1 - 0.5)
    torch.testing.assert_close(ratio_weight(sim), torch.tensor([1 - d1 / d2]))


def test_correspondences_take_the_best_of_each_direction_and_skip_holes():
    g = torch.Generator().manual_seed(1)
    f0 = torch.randn(1, 16, 12, 12, generator=g)
    f1 = f0 + 0.01 * torch.randn(1, 16, 12, 12, generator=g)  # the same scene, nearly
    valid0 = torch.ones(1, 12, 12, dtype=torch.bool)
    valid1 = valid0.clone()
    valid0[0, :3] = False
    i0, i1, w = correspondences(f0, f1, valid0, valid1, top=20)
    assert i0.shape == i1.shape == w.shape == (1, 40)
    assert (i0 == i1).float().mean() > 0.95  # identical features match themselves
    assert valid0.reshape(1, -1).gather(1, i0).all() or (w[~valid0.reshape(1, -1).gather(1, i0)] == 0).all()


def test_procrustes_recovers_a_pose_exactly_from_clean_matches():
    g = torch.Generator().manual_seed(2)
    Rt = random_pose(4, g)
    p = torch.randn(4, 50, 3, generator=g, dtype=torch.float64)
    q = transform(Rt, p)
    w = torch.rand(4, 50, generator=g, dtype=torch.float64) + 0.1
    torch.testing.assert_close(weighted_procrustes(p, q, w), Rt, rtol=1e-10, atol=1e-10)
    R = weighted_procrustes(p, q, w)[:, :, :3]
    torch.testing.assert_close(torch.det(R), torch.ones(4, dtype=torch.float64))


def test_randomized_procrustes_is_robust_to_outliers():
    g = torch.Generator().manual_seed(3)
    Rt = random_pose(2, g)
    p = torch.randn(2, 400, 3, generator=g, dtype=torch.float64)
    q = transform(Rt, p)
    q[:, :40] = torch.randn(2, 40, 3, generator=g, dtype=torch.float64) * 3  # 10% outliers
    w = torch.ones(2, 400, dtype=torch.float64)
    # 100 subsets of 20: some are outlier-free, and the scoring over all matches finds one.
    est = randomized_procrustes(p, q, w, subsets=100, size=20, generator=g)
    torch.testing.assert_close(est, Rt, rtol=1e-8, atol=1e-8)
    assert correspondence_loss(est, p[:, 40:], q[:, 40:], w[:, 40:]).max() < 1e-8
    # 30% outliers that the weights distrust, as the ratio test would.
    q[:, :120] = torch.randn(2, 120, 3, generator=g, dtype=torch.float64) * 3
    w[:, :120] = 0.01
    est = randomized_procrustes(p, q, w, subsets=10, size=80, generator=g)
    assert rotation_error(est[:, :, :3], Rt[:, :, :3]).max() < 1.0


def test_geometry_round_trip():
    g = torch.Generator().manual_seed(4)
    K = torch.tensor([[[50.0, 0, 16], [0, 50.0, 12], [0, 0, 1]]], dtype=torch.float64)
    depth = torch.rand(1, 1, 24, 32, generator=g, dtype=torch.float64) + 1
    pts = backproject(depth, K)
    uv, z = project(pts, K)
    xs = torch.arange(32, dtype=torch.float64) + 0.5
    torch.testing.assert_close(uv[0, :32, 0], xs)
    torch.testing.assert_close(z, depth.reshape(1, -1))
    depth[0, 0, 0, 0] = 0
    assert backproject(depth, K)[0, 0].abs().sum() == 0  # holes at the origin
    Rt = random_pose(1, g)
    torch.testing.assert_close(compose(Rt, invert(Rt)), torch.eye(3, 4, dtype=torch.float64)[None])


def test_pose_errors_on_hand_computed_cases():
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    R = torch.tensor([[[c, -s, 0], [s, c, 0], [0, 0, 1]]])
    torch.testing.assert_close(rotation_error(R, torch.eye(3)[None]), torch.tensor([30.0]), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(translation_error(torch.tensor([[0.03, 0.04, 0.0]]), torch.zeros(1, 3)),
                               torch.tensor([5.0]))
    out = summary(torch.tensor([1.0, 6.0, 50.0]), torch.tensor([4.0, 12.0, 30.0]))
    assert out["rotation_acc@5"] == pytest.approx(100 / 3) and out["rotation_median"] == 6.0
    assert out["translation_acc@25"] == pytest.approx(200 / 3)


def test_chamfer_is_zero_for_the_true_pose_and_grows_with_error():
    g = torch.Generator().manual_seed(5)
    p0 = torch.randn(1, 100, 3, generator=g)
    p1 = torch.randn(1, 100, 3, generator=g)
    Rt = torch.eye(3, 4)[None]
    assert chamfer(p0, p1, Rt, Rt).item() == 0
    shifted = Rt.clone()
    shifted[0, 0, 3] = 0.1
    assert chamfer(p0, p1, shifted, Rt).item() > 0


def test_correspondence_accuracy_and_feature_match_recall():
    K = torch.tensor([[[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]]])
    pts = torch.tensor([[[0.0, 0.0, 2.0], [0.1, 0.0, 2.0]]])
    Rt = torch.eye(3, 4)[None]
    exact = torch.tensor([[[50.0, 50.0], [55.0, 50.0]]])  # where the points project
    assert correspondence_accuracy(exact, pts, Rt, K) == {2.0: 100.0, 4.0: 100.0, 10.0: 100.0}
    off = torch.tensor([[[50.0, 50.0], [58.0, 54.0]]])  # the second match 5 px off
    assert correspondence_accuracy(off, pts, Rt, K) == {2.0: 50.0, 4.0: 50.0, 10.0: 100.0}
    p1 = pts.clone()
    p1[0, 1, 0] += 0.1  # 10 cm off: one inlier of two
    assert feature_match_recall(pts, p1, Rt) == 100.0
    assert feature_match_recall(pts, p1, Rt, inlier_ratio=0.6) == 0.0
