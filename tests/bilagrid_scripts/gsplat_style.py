from lib_bilagrid import BilateralGrid, slice, total_variation_loss  # the line a user changes

# gsplat's examples/simple_trainer.py with --post_processing bilateral_grid, its bilateral-grid
# part on a stand-in render (a learnt image per view): the pixel-centre coordinates, the slice,
# the TV term, Adam, and the checkpoint's "post_processing" state_dict saved and loaded.
import io

import torch
import torch.nn.functional as F


def train(targets, steps=12):
    torch.manual_seed(0)
    n, height, width, _ = targets.shape
    module = BilateralGrid(n, grid_X=8, grid_Y=8, grid_W=4)
    render = torch.nn.Parameter(targets.mean(0, keepdim=True).expand(n, -1, -1, -1).clone())
    optimizers = [torch.optim.Adam([module.grids], lr=2e-3 * 4, eps=1e-15), torch.optim.Adam([render], lr=1e-2)]
    losses = []
    for step in range(steps):
        frame_idcs = torch.tensor([step % n])
        colors = render[frame_idcs]
        pixel_y, pixel_x = torch.meshgrid(torch.arange(height) + 0.5, torch.arange(width) + 0.5, indexing="ij")
        pixel_coords = torch.stack([pixel_x, pixel_y], dim=-1)
        grid_xy = (pixel_coords / torch.tensor([width, height])).unsqueeze(0)
        colors = slice(module, grid_xy.expand(colors.shape[0], -1, -1, -1), colors, frame_idcs.unsqueeze(-1))["rgb"]
        loss = F.l1_loss(colors, targets[frame_idcs]) + 10 * total_variation_loss(module.grids)
        loss.backward()
        for opt in optimizers:
            opt.step()
            opt.zero_grad(set_to_none=True)
        losses.append(loss.item())
    buffer = io.BytesIO()
    torch.save({"step": steps, "post_processing": module.state_dict()}, buffer)
    buffer.seek(0)
    restored = BilateralGrid(n, grid_X=8, grid_Y=8, grid_W=4)
    restored.load_state_dict(torch.load(buffer, weights_only=True)["post_processing"])
    return losses, restored
