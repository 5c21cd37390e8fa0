"""The differentiable point renderer, the losses and UR&R's encoders."""

import torch

from gave.losses import depth_loss, photometric_loss
from gave.render import render_points
from gave.urr import URREncoder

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
