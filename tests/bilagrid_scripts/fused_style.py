from fused_bilagrid import BilateralGrid, slice, total_variation_loss  # the line a user changes

# fused-bilagrid's README usage in splatfacto: slice(bil_grids, None, rgb, idx), its default xy.
import torch


def train(targets, steps=12):
    torch.manual_seed(0)
    n, H, W, _ = targets.shape
    bil_grids = BilateralGrid(n, 8, 8, 4)
    render = torch.nn.Parameter(targets.mean(0, keepdim=True).expand(n, -1, -1, -1).clone())
    opt = torch.optim.Adam([{"params": [bil_grids.grids], "lr": 2e-3}, {"params": [render], "lr": 1e-2}])
    losses = []
    for step in range(steps):
        idx = torch.tensor([[step % n]])
        rgb = render[step % n][None]
        out = slice(bil_grids, None, rgb, idx)["rgb"]
        loss = torch.abs(out - targets[step % n][None]).mean() + 10 * total_variation_loss(bil_grids.grids)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return losses, bil_grids
