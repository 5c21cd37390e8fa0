"""The registration step end to end on a tiny synthetic pair."""

import torch

from gave import GAVEEncoder
from gave.geometry import backproject
from gave.metrics import rotation_error, translation_error
from gave.pipeline import Registration


def _pair(B=1, H=32, W=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    rgb = torch.rand(B, 3, H, W, generator=g) * 2 - 1
    depth = 1.5 + 0.5 * torch.rand(B, 1, H, W, generator=g)
    depth[:, :, :4, :4] = 0
    K = torch.tensor([[[40.0, 0, W / 2], [0, 40.0, H / 2], [0, 0, 1]]]).expand(B, 3, 3)
    return rgb, depth, K


def test_training_step_gives_finite_losses_and_gradients():
    torch.manual_seed(0)
    model = Registration(GAVEEncoder(), top=50).train()
    rgb, depth, K = _pair()
    out = model(rgb, depth, rgb, depth, K, generator=torch.Generator().manual_seed(1))
    assert set(out["losses"]) == {"photometric", "depth", "correspondence"}
    assert torch.isfinite(out["loss"])
    out["loss"].backward()
    grads = [p.grad for p in model.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


def test_identical_views_register_to_the_identity():
    torch.manual_seed(0)
    model = Registration(GAVEEncoder(), top=50).eval()
    rgb, depth, K = _pair(seed=2)
    with torch.no_grad():
        out = model(rgb, depth, rgb, depth, K, generator=torch.Generator().manual_seed(3))
    eye = torch.eye(3)[None]
    assert rotation_error(out["Rt"][:, :, :3], eye).max() < 1e-2
    assert translation_error(out["Rt"][:, :, 3], torch.zeros(1, 3)).max() < 1e-2
    pts = backproject(depth, K)
    assert out["idx0"].shape == (1, 100) and (pts.gather(1, out["idx0"][..., None].expand(1, 100, 3))[..., 2] > 0).all()


def test_supervised_step_uses_the_true_pose():
    torch.manual_seed(0)
    model = Registration(GAVEEncoder(), top=50).train()
    rgb, depth, K = _pair()

    def loss(Rt_gt):
        return model(rgb, depth, rgb, depth, K, Rt_gt=Rt_gt[None], supervised=True,
                     generator=torch.Generator().manual_seed(1))["loss"]

    eye = torch.eye(3, 4)
    moved = eye.clone()
    moved[:, 3] = torch.tensor([0.2, 0.0, 0.0])
    at_truth, elsewhere = loss(eye), loss(moved)
    at_truth.backward()
    # Identical views register near the identity: the loss is near zero at the true pose,
    # and a true pose 20 cm away costs more than a hundred times as much.
    assert torch.isfinite(at_truth) and elsewhere > 1e-3 and elsewhere > 100 * at_truth
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.parameters())
