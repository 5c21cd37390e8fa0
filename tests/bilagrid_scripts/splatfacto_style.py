from nerfstudio.model_components.lib_bilagrid import BilateralGrid, color_correct, slice, total_variation_loss

# nerfstudio's splatfacto with use_bilateral_grid and color_corrected_metrics, its
# bilateral-grid part on a stand-in render: its linspace coordinates, the slice per camera,
# its tv_loss term, and the colour-corrected metric.
import torch


def _apply_bilateral_grid(bil_grids, rgb, cam_idx, H, W):
    grid_y, grid_x = torch.meshgrid(torch.linspace(0, 1.0, H), torch.linspace(0, 1.0, W), indexing="ij")
    grid_xy = torch.stack([grid_x, grid_y], dim=-1).unsqueeze(0)
    out = slice(bil_grids=bil_grids, rgb=rgb, xy=grid_xy, grid_idx=torch.tensor(cam_idx, dtype=torch.long))
    return out["rgb"]


def train(targets, steps=12):
    torch.manual_seed(0)
    n, H, W, _ = targets.shape
    bil_grids = BilateralGrid(num=n, grid_X=8, grid_Y=8, grid_W=4)
    render = torch.nn.Parameter(targets.mean(0, keepdim=True).expand(n, -1, -1, -1).clone())
    opt = torch.optim.Adam([{"params": list(bil_grids.parameters()), "lr": 2e-3}, {"params": [render], "lr": 1e-2}])
    losses = []
    for step in range(steps):
        cam_idx = (2 * step + 1) % n
        rgb = torch.clamp(render[cam_idx:cam_idx + 1], 0.0, 1.0)
        rgb = _apply_bilateral_grid(bil_grids, rgb, cam_idx, H, W)
        gt = targets[cam_idx:cam_idx + 1]
        loss = torch.abs(rgb - gt).mean() + 10 * total_variation_loss(bil_grids.grids)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    with torch.no_grad():  # its eval metric (the grid is applied in training only)
        predicted, gt = torch.clamp(render[0], 0.0, 1.0), targets[0]
        cc_rgb = color_correct(predicted, gt)
        cc_psnr = float(-10 * torch.log10(((cc_rgb - gt) ** 2).mean()))
    return losses, [cc_psnr], bil_grids
