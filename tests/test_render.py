"""The differentiable point renderer (against the sorted-fragments oracle, bit for bit,
and without host synchronisations), the losses and UR&R's encoders."""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from torch._subclasses.fake_tensor import FakeTensorMode

from gave.geometry import project
from gave.losses import depth_loss, photometric_loss
from gave.render import MAX_ALPHA, render_points
from gave.urr import URREncoder
from tests.conftest import NO_CUDA

K = torch.tensor([[[100.0, 0.0, 16.0], [0.0, 100.0, 16.0], [0.0, 0.0, 1.0]]])


def _point_at(u, v, z):
    return torch.tensor([[(u - 16.0) * z / 100.0, (v - 16.0) * z / 100.0, z]])


def test_a_point_covers_the_pixels_within_two_pixels():
    pts = _point_at(10.5, 12.5, 2.0)[None]  # at the centre of pixel (10, 12)
    out, mask, depth = render_points(pts, torch.ones(1, 1, 1), K, 32, 32)
    ys, xs = torch.nonzero(mask[0, 0], as_tuple=True)
    d2 = (xs + 0.5 - 10.5) ** 2 + (ys + 0.5 - 12.5) ** 2
    assert mask.sum() == 13 and (d2 <= 4).all()  # the 13 pixel centres within radius 2
    torch.testing.assert_close(out[mask.expand_as(out)], torch.ones(13))
    torch.testing.assert_close(depth[mask], torch.full((13,), 2.0))


def test_only_the_sixteen_nearest_points_of_a_pixel_count():
    zs = torch.arange(1, 21, dtype=torch.float32)  # 20 points on one ray, nearest first
    pts = torch.cat([_point_at(8.5, 8.5, float(z)) for z in zs])[None]
    values = zs.reshape(1, 20, 1)
    out, mask, depth = render_points(pts, values, K, 32, 32)
    # Equal alphas at the pixel centre: the mean of the 16 nearest, not of all 20.
    torch.testing.assert_close(out[0, 0, 8, 8], zs[:16].mean())
    torch.testing.assert_close(depth[0, 0, 8, 8], zs[:16].mean())


def test_gradients_reach_positions_and_values():
    g = torch.Generator().manual_seed(0)
    pts = (torch.rand(1, 50, 3, generator=g) * torch.tensor([0.3, 0.3, 1.0]) +
           torch.tensor([-0.15, -0.15, 1.0])).requires_grad_()
    values = torch.rand(1, 50, 3, generator=g, requires_grad=True)
    out, mask, depth = render_points(pts, values, K, 32, 32)
    loss = photometric_loss(out, torch.zeros(1, 3, 32, 32), mask) + depth_loss(depth, torch.ones(1, 1, 32, 32), mask)
    loss.sum().backward()
    assert pts.grad.abs().sum() > 0 and values.grad.abs().sum() > 0


def test_losses_count_only_covered_pixels_with_depth():
    mask = torch.zeros(1, 1, 4, 4, dtype=torch.bool)
    mask[0, 0, :2] = True
    rendered, target = torch.ones(1, 3, 4, 4), torch.zeros(1, 3, 4, 4)
    torch.testing.assert_close(photometric_loss(rendered, target, mask), torch.tensor([1.0]))
    tdepth = torch.zeros(1, 1, 4, 4)
    tdepth[0, 0, 0] = 1.0  # only the first row has depth
    torch.testing.assert_close(depth_loss(torch.full((1, 1, 4, 4), 3.0), tdepth, mask), torch.tensor([2.0]))


def test_urr_encoders_shapes_and_shared_stages():
    rgb, depth = torch.rand(2, 3, 16, 16), torch.rand(2, 1, 16, 16)
    assert URREncoder()(rgb).shape == (2, 32, 16, 16)
    assert URREncoder(rgbd=True)(rgb, depth).shape == (2, 32, 16, 16)
    shared, separate = URREncoder(share_stages=True), URREncoder()
    assert sum(p.numel() for p in shared.parameters()) < sum(p.numel() for p in separate.parameters())


def sorted_fragments_oracle(points, values, K, H, W, radius=2.0, k=16):
    """The oracle: the renderer as it was before it kept every fragment (af89881..4ecdd42),
    the fragments that cover a pixel selected by boolean masks, grouped by two stable
    sorts (depth, then pixel) and ranked by unique_consecutive and repeat_interleave."""
    B, N, _ = points.shape
    C = values.shape[-1]
    uv, z = project(points, K)
    r = int(math.ceil(radius))
    offs = torch.arange(-r, r + 1, device=points.device)
    dy, dx = torch.meshgrid(offs, offs, indexing="ij")
    base = torch.floor(uv.detach()).long()
    px = base[..., 0, None] + dx.reshape(1, 1, -1)
    py = base[..., 1, None] + dy.reshape(1, 1, -1)
    d2 = (px + 0.5 - uv[..., 0, None]) ** 2 + (py + 0.5 - uv[..., 1, None]) ** 2
    ok = (z[..., None] > 1e-6) & (d2 <= radius**2) & (px >= 0) & (px < W) & (py >= 0) & (py < H)
    batch = torch.arange(B, device=points.device).reshape(B, 1, 1).expand_as(px)
    point = torch.arange(N, device=points.device).reshape(1, N, 1).expand_as(px)
    pixel = (batch * H + py) * W + px
    pixel, point_b, point_n, frag_d2 = pixel[ok], batch[ok], point[ok], d2[ok]
    depth = z[point_b, point_n]
    order = torch.argsort(depth.detach(), stable=True)
    order = order[torch.argsort(pixel[order], stable=True)]
    pixel, point_b, point_n, frag_d2, depth = (t[order] for t in (pixel, point_b, point_n, frag_d2, depth))
    _, counts = torch.unique_consecutive(pixel, return_counts=True)
    starts = torch.cumsum(counts, 0) - counts
    rank = torch.arange(pixel.numel(), device=pixel.device) - torch.repeat_interleave(starts, counts)
    keep = rank < k
    pixel, point_b, point_n, frag_d2, depth = (t[keep] for t in (pixel, point_b, point_n, frag_d2, depth))
    alpha = torch.exp(-frag_d2 / radius**2).clamp(0, MAX_ALPHA)
    frag = torch.cat([values[point_b, point_n], depth[:, None]], 1) * alpha[:, None]
    num = frag.new_zeros(B * H * W, C + 1).index_add(0, pixel, frag)
    den = alpha.new_zeros(B * H * W).index_add(0, pixel, alpha)
    out = (num / den.clamp_min(1e-8)[:, None]).reshape(B, H, W, C + 1).permute(0, 3, 1, 2)
    mask = (den > 0).reshape(B, 1, H, W)
    return out[:, :C], mask, out[:, C:]


@st.composite
def render_cases(draw):
    return dict(B=draw(st.integers(1, 2)), N=draw(st.integers(1, 40)), H=draw(st.integers(1, 9)),
                W=draw(st.integers(1, 9)), C=draw(st.integers(1, 3)), k=draw(st.integers(1, 5)),
                radius=draw(st.sampled_from([0.5, 1.0, 1.5, 2.0, 2.7])),
                dtype=draw(st.sampled_from([torch.float32, torch.float64])),
                nonfinite=draw(st.booleans()), seed=draw(st.integers(0, 2**31 - 1)))


def _render_inputs(B, N, H, W, C, dtype, nonfinite, seed):
    """Points crowded onto a few pixels (more than k a pixel), some behind the camera or
    off the image, depths drawn from a few values (ties), optionally NaN and inf entries."""
    g = torch.Generator().manual_seed(seed)
    u = torch.rand(B, N, generator=g, dtype=dtype) * (W + 6) - 3
    v = torch.rand(B, N, generator=g, dtype=dtype) * (H + 6) - 3
    z = torch.tensor([-1.0, 0.0, 1e-7, 0.5, 1.0, 1.0, 2.0, 3.5], dtype=dtype)[
        torch.randint(0, 8, (B, N), generator=g)]
    z = torch.where(torch.rand(B, N, generator=g) < 0.3, torch.rand(B, N, generator=g, dtype=dtype) * 3, z)
    f = 10.0
    points = torch.stack([(u - W / 2) * z / f, (v - H / 2) * z / f, z], -1)
    values = torch.randn(B, N, C, generator=g, dtype=dtype)
    if nonfinite:
        for t in (points, values):
            spots = torch.rand(t.shape, generator=g) < 0.05
            t[spots] = torch.tensor([float("nan"), float("inf"), -float("inf")], dtype=dtype)[
                torch.randint(0, 3, (int(spots.sum()),), generator=g)]
    K = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]], dtype=dtype).expand(B, 3, 3)
    grads = [torch.randn(B, n, H, W, generator=g, dtype=dtype) for n in (C, 1)]
    return points, values, K, grads


def _forward_backward(render, points, values, K, H, W, grads, **kwargs):
    points, values = points.clone().requires_grad_(), values.clone().requires_grad_()
    image, mask, depth = render(points, values, K, H, W, **kwargs)
    torch.autograd.backward([image, depth], grads)
    return image, mask, depth, points.grad, values.grad


@settings(max_examples=150, deadline=None)
@given(render_cases())
def test_the_renderer_gives_the_oracles_bits_and_its_gradients_to_rounding(case):
    """The same forward bits (NaN where the oracle has NaN); the gradients, summed in
    another order, within 2e-6 (float32) or 1e-13 (float64) of the largest gradient."""
    points, values, K, grads = _render_inputs(case["B"], case["N"], case["H"], case["W"], case["C"], case["dtype"],
                                              case["nonfinite"], case["seed"])
    kw = dict(radius=case["radius"], k=case["k"])
    got = _forward_backward(render_points, points, values, K, case["H"], case["W"], grads, **kw)
    want = _forward_backward(sorted_fragments_oracle, points, values, K, case["H"], case["W"], grads, **kw)
    for name, a, b in zip(("image", "mask", "depth"), got[:3], want[:3]):
        torch.testing.assert_close(a, b, rtol=0, atol=0, equal_nan=True, msg=lambda m: f"{name}: {m}")
    tol = 2e-6 if case["dtype"] == torch.float32 else 1e-13
    for name, a, b in zip(("points' gradient", "values' gradient"), got[3:], want[3:]):
        scale = b[b.isfinite()].abs().max().item() if b.isfinite().any() else 1.0
        torch.testing.assert_close(a, b, rtol=0, atol=tol * max(scale, 1.0), equal_nan=True,
                                   msg=lambda m: f"{name}: {m}")


def _fake_forward_backward(render):
    """Forward and backward on fake tensors: an op whose output shape depends on the data
    (nonzero, boolean indexing, unique) or a read of a value (.item()) raises there."""
    with FakeTensorMode() as mode:
        points = torch.rand(2, 50, 3, requires_grad=True)
        values = torch.rand(2, 50, 3, requires_grad=True)
        image, mask, depth = render(points, values, mode.from_tensor(K).expand(2, 3, 3), 32, 32)
        (image.sum() + depth.sum()).backward()
        return image.shape, points.grad.shape


@pytest.mark.parametrize("dtype", [torch.int32, torch.int64])
def test_both_ways_to_the_runs_first_positions_agree(dtype):
    from gave.render import _run_starts

    g = torch.Generator().manual_seed(3)
    for n, span in [(1, 1), (50, 3), (5000, 700), (5000, 1)]:
        keys = torch.sort(torch.randint(0, span, (n,), generator=g, dtype=dtype)).values
        position = torch.arange(n, dtype=dtype)
        want = torch.tensor([next(i for i in range(n) if keys[i] == keys[j]) for j in range(n)] if n <= 50 else
                            [int((keys < keys[j]).sum()) for j in range(n)], dtype=dtype)
        for search in (True, False):
            assert torch.equal(_run_starts(keys, position, search).to(dtype), want), (n, span, search)


def test_the_renderer_needs_no_value_of_the_data_forward_or_backward():
    assert _fake_forward_backward(render_points) == ((2, 3, 32, 32), (2, 50, 3))
    with pytest.raises(Exception, match="nonzero|dynamic|data-dependent"):  # the check can fail
        _fake_forward_backward(sorted_fragments_oracle)


def test_the_renderer_is_one_graph_under_torch_compile():
    explanation = torch._dynamo.explain(render_points)(torch.rand(2, 50, 3), torch.rand(2, 50, 3),
                                                       K.expand(2, 3, 3), 32, 32)
    assert (explanation.graph_count, explanation.graph_break_count) == (1, 0), explanation.break_reasons


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason=NO_CUDA)
def test_the_renderer_on_cuda_syncs_nothing_and_equals_the_cpu():
    """Projections an odd number of eighths of a pixel from pixel edges: the squared
    distances to pixel centres, (a^2 + b^2) / 64 with a, b odd, stay 1/32 from radius^2 = 4,
    so the devices' rounding of the projection moves no fragment across the radius."""
    g = torch.Generator().manual_seed(0)
    B, N, H, W, f = 2, 2000, 48, 40, 16.0
    u = torch.randint(-3, W + 3, (B, N), generator=g) + (2 * torch.randint(0, 4, (B, N), generator=g) + 1) / 8
    v = torch.randint(-3, H + 3, (B, N), generator=g) + (2 * torch.randint(0, 4, (B, N), generator=g) + 1) / 8
    z = torch.rand(B, N, generator=g) * 3 + 0.5
    points = torch.stack([(u - W / 2) * z / f, (v - H / 2) * z / f, z], -1)
    values = torch.randn(B, N, 3, generator=g)
    K_ = torch.tensor([[f, 0, W / 2], [0, f, H / 2], [0, 0, 1]]).expand(B, 3, 3)
    grads = [torch.randn(B, n, H, W, generator=g) for n in (3, 1)]
    want = _forward_backward(render_points, points, values, K_, H, W, grads)
    cuda = [t.cuda() for t in (points, values, K_)]
    cuda_grads = [t.cuda() for t in grads]  # (a copy from pageable memory waits: before the check)
    _forward_backward(render_points, *cuda, H, W, cuda_grads)  # the first call copies the offsets once
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        got = _forward_backward(render_points, *cuda, H, W, cuda_grads)
    finally:
        torch.cuda.set_sync_debug_mode(0)
    assert torch.equal(got[1].cpu(), want[1])
    # index_add adds with atomics on a GPU, in no fixed order: float32 rounding of the sums
    # (an H200 differed by 1.5e-5, 4.9e-5 relative), measured against each tensor's scale.
    for a, b in zip(got[:1] + got[2:], want[:1] + want[2:]):
        torch.testing.assert_close(a.cpu(), b, rtol=1e-4, atol=1e-4 * float(b.abs().max()))
