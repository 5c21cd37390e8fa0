"""The GAVE encoder, its depth preprocessing and the released-checkpoint loader."""

import math
import sys
import types

import pytest
import torch
import torch.nn.functional as F

from gave import FUSIONS, GAVEEncoder, load_released_encoder, preprocess_depth
from gave.checkpoint import read_released
from gave.depth import CHECK_EVERY, SIGMA_GREY, WINDOW, _neighbours, _spatial_weights
from gave.encoder import MaxPool3x3


def _inputs(B=2, H=24, W=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    rgb = torch.rand(B, 3, H, W, generator=g) * 2 - 1
    depth = torch.rand(B, 1, H, W, generator=g) * 4
    depth[:, :, 3:6, 5:9] = 0  # a hole
    return rgb, preprocess_depth(depth, rgb)


@pytest.mark.parametrize("fusion", FUSIONS)
def test_every_fusion_gives_features_and_gradients(fusion):
    torch.manual_seed(0)
    model = GAVEEncoder(fusion=fusion)
    rgb, depth = _inputs()
    out = model(rgb, depth)
    assert out.shape == (2, 32, 24, 32) and torch.isfinite(out).all()
    out.square().mean().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, f"no gradient reaches {name}"


@pytest.mark.parametrize("n_grid, n_group, scales", [(2, 8, 1), (4, 32, 3), (3, 16, 2)])
def test_configurations_of_the_ablations(n_grid, n_group, scales):
    model = GAVEEncoder(n_grid=n_grid, n_group=n_group, scales=scales)
    assert model.dconv[6].out_channels == n_grid * 64 * 64 // n_group
    assert model(*_inputs(B=1)).shape == (1, 32, 24, 32)


def test_fused_llt_equals_materialised_slicing():
    torch.manual_seed(1)
    fused = GAVEEncoder(backend="auto").double().eval()
    materialised = GAVEEncoder(backend="reference").double().eval()
    materialised.load_state_dict(fused.state_dict())
    rgb, depth = (t.double() for t in _inputs())
    torch.testing.assert_close(fused(rgb, depth), materialised(rgb, depth), rtol=1e-10, atol=1e-10)


def test_bad_inputs_are_named():
    model = GAVEEncoder()
    rgb, depth = _inputs()
    with pytest.raises(ValueError, match="divisible by 8"):
        model(rgb[:, :, :20], depth[:, :, :20])
    with pytest.raises(ValueError, match="depth must be"):
        model(rgb, depth[:, :, :, :8])
    with pytest.raises(ValueError, match="fusion must be one of"):
        GAVEEncoder(fusion="sum")


def test_depth_without_holes_is_twice_sigmoid_minus_one():
    depth = torch.rand(1, 1, 9, 11) * 5 + 0.1
    rgb = torch.rand(1, 3, 9, 11) * 2 - 1
    torch.testing.assert_close(preprocess_depth(depth, rgb), 2 * torch.sigmoid(depth) - 1)


def test_all_hole_depth_terminates_with_holes_left_at_zero():
    out = preprocess_depth(torch.zeros(2, 1, 16, 16), torch.zeros(2, 3, 16, 16), max_iters=1000)
    assert torch.equal(out, -torch.ones(2, 1, 16, 16))


def test_a_hole_is_filled_by_the_joint_bilateral_formula():
    g = torch.Generator().manual_seed(2)
    depth = torch.rand(1, 1, 7, 7, generator=g) + 0.5
    depth[0, 0, 3, 3] = 0
    rgb = torch.rand(1, 3, 7, 7, generator=g) * 2 - 1
    out = preprocess_depth(depth, rgb)
    grey, s = rgb.mean(1)[0], torch.sigmoid(depth[0, 0])
    num = den = 0.0
    for dy in range(-2, 3):
        for dx in range(-2, 3):
            if dy == dx == 0:
                continue  # the hole itself has no valid value
            w = torch.exp(-torch.tensor(float(dy * dy + dx * dx)).sqrt() / 8) * torch.exp(
                -(grey[3 + dy, 3 + dx] - grey[3, 3]).abs() / 8)
            num, den = num + w * s[3 + dy, 3 + dx], den + w
    torch.testing.assert_close(out[0, 0, 3, 3], 2 * num / den - 1)
    mask = torch.ones(7, 7, dtype=torch.bool)
    mask[3, 3] = False
    torch.testing.assert_close(out[0, 0][mask], 2 * s[mask] - 1)


# --- the released checkpoint ------------------------------------------------------------

def _released_state(seed=0):
    """A state dict with the released code's key names and shapes (random values)."""
    g = torch.Generator().manual_seed(seed)
    model = GAVEEncoder()
    state = {}
    for name, t in model.state_dict().items():
        if t.is_floating_point():
            t = torch.randn(t.shape, generator=g) * 0.2
            if name.endswith("running_var"):
                t = t.abs() + 0.5
        state["module.encode." + name] = t
    # Modules the released code builds but never runs, and the rest of the model.
    for name in ("layer3.0.weight", "dlayer4.2.bias", "se1.fc.0.weight", "outconv2.conv.weight",
                 "depthencoder.conv1.weight"):
        state["module.encode." + name] = torch.randn(4, 4)
    state["module.decode.head.weight"] = torch.randn(3, 3)
    return state


def _direct_recomputation(sd, rgb, depth):
    """The released encoder's formulas, written out with the raw tensors."""
    p = lambda k: sd["module.encode." + k]  # noqa: E731

    def bn(x, k, affine=False):
        w, b = (p(k + "weight"), p(k + "bias")) if affine else (None, None)
        return F.batch_norm(x, p(k + "running_mean"), p(k + "running_var"), w, b, False, 0.0, 1e-5)

    def block(x, k, d):
        x = F.conv2d(x, p(k + "0.weight"), p(k + "0.bias"), padding=d, dilation=d)
        x = F.relu(bn(x, k + "1."))
        x = F.conv2d(x, p(k + "3.weight"), p(k + "3.bias"), padding=d, dilation=d)
        return F.max_pool2d(x, 3, stride=1, padding=1)

    H, W = rgb.shape[2:]
    guide = F.conv2d(F.relu(bn(F.conv2d(depth, p("gconv.0.weight"), p("gconv.0.bias"), padding=1),
                               "gconv.1.")), p("gconv.3.weight"), p("gconv.3.bias"), padding=1)
    guide = torch.sigmoid(guide)
    b = depth
    for i, k in ((0, 1), (3, 4)):
        b = F.relu(bn(F.conv2d(b, p(f"dconv.{i}.weight"), p(f"dconv.{i}.bias"), stride=2, padding=1),
                      f"dconv.{k}."))
    b = F.conv2d(b, p("dconv.6.weight"), p("dconv.6.bias"), stride=2, padding=1)
    v = F.relu(bn(F.conv2d(rgb, p("inconv.conv.weight"), padding=1), "inconv.bn.", affine=True))
    fused = 0
    for scale, d in ((1, 1), (2, 2)):
        v = block(v, f"layer{scale}.", d)
        b = F.conv2d(F.relu(bn(b, f"dlayer{scale}.0.")), p(f"dlayer{scale}.2.weight"),
                     p(f"dlayer{scale}.2.bias"))
        up = F.interpolate(torch.sigmoid(b), size=(H, W), mode="bilinear", align_corners=False)
        coef = sum(torch.relu(1 - (j - 3 * guide).abs()) * up[:, j * 256:(j + 1) * 256] for j in range(3))
        out = v.clone()
        for o in range(4):
            for grp in range(16):
                out[:, o * 16 + grp] += sum(coef[:, o * 64 + i * 16 + grp] * v[:, grp + 16 * i]
                                            for i in range(4))
        fused = fused + out
    x = F.conv2d(fused / 2, p("outconv.conv.weight"))
    return bn(x, "outconv.bn.", affine=True)


def test_released_checkpoint_loads_and_matches_the_formulas(tmp_path):
    # A yacs CfgNode pickled into "cfg", with yacs absent when loading.
    fake_yacs = types.ModuleType("yacs")
    fake_config = types.ModuleType("yacs.config")

    class CfgNode(dict):
        pass

    CfgNode.__module__, CfgNode.__qualname__ = "yacs.config", "CfgNode"
    fake_config.CfgNode = CfgNode
    sys.modules.update({"yacs": fake_yacs, "yacs.config": fake_config})
    try:
        cfg = CfgNode(MODEL=CfgNode(NAME="GAVE"))
        state = _released_state()
        path = tmp_path / "GAVE_3dmatch.pkl"
        torch.save({"model": state, "cfg": cfg}, path)
    finally:
        del sys.modules["yacs"], sys.modules["yacs.config"]
    assert read_released(str(path))["cfg"]["MODEL"]["NAME"] == "GAVE"
    encoder = load_released_encoder(str(path)).double().eval()
    rgb, depth = (t.double() for t in _inputs(B=1, H=16, W=24, seed=3))
    state64 = {k: v.double() if v.is_floating_point() else v for k, v in state.items()}
    with torch.no_grad():
        torch.testing.assert_close(encoder(rgb, depth), _direct_recomputation(state64, rgb, depth),
                                   rtol=1e-9, atol=1e-9)


def test_checkpoint_with_wrong_shapes_is_refused():
    state = _released_state()
    state["module.encode.dconv.6.weight"] = torch.randn(10, 256, 3, 3)
    from gave.checkpoint import CheckpointError

    with pytest.raises(CheckpointError, match="does not fit the GAVE encoder: size mismatch for dconv.6.weight"):
        load_released_encoder({"model": state})


def test_linear_cross_attention_matches_its_formula():
    from gave.encoder import LinearCrossAttention

    torch.manual_seed(4)
    att = LinearCrossAttention(8, heads=2).double()
    x, ctx = torch.randn(1, 8, 3, 4, dtype=torch.float64), torch.randn(1, 8, 2, 2, dtype=torch.float64)
    phi = lambda t: F.elu(t) + 1  # noqa: E731
    q, k, v = (conv(t).reshape(8, -1) for conv, t in ((att.q, x), (att.k, ctx), (att.v, ctx)))
    out = torch.zeros(8, 12, dtype=torch.float64)
    for h in range(2):
        rows = slice(4 * h, 4 * h + 4)
        for i in range(12):
            s = phi(q[rows, i]) @ phi(k[rows])  # similarity to each of the 4 tokens
            out[rows, i] = (v[rows] * s).sum(1) / s.sum()
    expected = x + att.o(out.reshape(1, 8, 3, 4))
    torch.testing.assert_close(att(x, ctx), expected)


@pytest.mark.parametrize("kwargs, name", [({"n_group": 0}, "n_group"), ({"n_group": -4}, "n_group"),
                                          ({"n_grid": 0}, "n_grid"), ({"n_grid": 2.5}, "n_grid")])
def test_bad_sizes_name_the_argument_and_its_range(kwargs, name):
    with pytest.raises(ValueError, match=f"GAVEEncoder: {name} must be a whole number >= 1"):
        GAVEEncoder(**kwargs)


def whole_image_preprocess_depth(depth, rgb, max_iters=None):
    """The oracle: the hole filling as its docstring states it, every round over the whole
    image (5x5 unfolds of the image, its mask and its grey values)."""
    B, _, H, W = depth.shape
    max_iters = math.ceil(max(H, W) / (WINDOW // 2)) + 1 if max_iters is None else max_iters
    valid = depth > 0
    s = torch.where(valid, torch.sigmoid(depth), torch.zeros_like(depth))
    m = valid.to(depth.dtype)
    grey = rgb.mean(1, keepdim=True)
    w = _spatial_weights(depth.device, depth.dtype) * torch.exp(
        -(_neighbours(grey) - grey.reshape(B, 1, H * W)).abs() / SIGMA_GREY)
    filled_before = None
    for it in range(max_iters):
        if it % CHECK_EVERY == 0:
            filled = m.sum()
            if bool(filled == m.numel()) or (filled_before is not None and bool(filled == filled_before)):
                break
            filled_before = filled
        num = (w * _neighbours(s)).sum(1).reshape(B, 1, H, W)
        den = (w * _neighbours(m)).sum(1).reshape(B, 1, H, W)
        new = (m == 0) & (den > 0)
        s = torch.where(new, num / den.clamp_min(torch.finfo(den.dtype).tiny), s)
        m = torch.where(new, torch.ones_like(m), m)
    return 2 * s - 1


@pytest.mark.parametrize("holes", [0.05, 0.3, 0.9, 0.995])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("max_iters", [None, 3])
def test_hole_filling_gives_the_bits_of_whole_image_rounds(holes, dtype, max_iters):
    """Random holes and large blank regions (some out of every valid pixel's reach), on
    images whose pixel count is a multiple of HOLE_BLOCK (as 128x128 and 480x640 are;
    elsewhere torch sums the whole image's last few pixels in another order)."""
    g = torch.Generator().manual_seed(int(holes * 1000))
    B, H, W = 3, 36, 48
    depth = (torch.rand(B, 1, H, W, generator=g, dtype=dtype) * 4 + 0.2)
    depth[torch.rand(B, 1, H, W, generator=g, dtype=dtype) < holes] = 0
    depth[0, :, :20, :30] = 0
    depth[2] = 0  # a view without depth: nothing can be filled
    rgb = torch.rand(B, 3, H, W, generator=g, dtype=dtype) * 2 - 1
    out = preprocess_depth(depth, rgb, max_iters)
    assert torch.equal(out, whole_image_preprocess_depth(depth, rgb, max_iters))


@pytest.mark.parametrize("shape", [(8, 64, 32, 32), (1, 1, 1, 1), (2, 3, 1, 7), (1, 2, 5, 1), (1, 4, 9, 6)])
def test_max_pool_3x3_gives_max_pool2d_s_values_and_gradient(shape):
    """The separable maxima of inference are max_pool2d's values bit for bit (ties, -inf
    and NaN included); with autograd the layer is max_pool2d, its gradient too."""
    g = torch.Generator().manual_seed(sum(shape))
    x = torch.randint(-3, 4, shape, generator=g).float()  # many equal neighbours
    x.view(-1)[::7] = float("-inf")
    x.view(-1)[::11] = float("nan")
    pool = MaxPool3x3()
    with torch.no_grad():
        expected = F.max_pool2d(x, 3, stride=1, padding=1)
        assert torch.equal(pool(x).isnan(), expected.isnan())
        assert torch.equal(pool(x).nan_to_num(), expected.nan_to_num())
    x = torch.randint(-3, 4, shape, generator=g).double().requires_grad_()  # ties: gradients differ by rule
    out = pool(x)
    torch.testing.assert_close(out, F.max_pool2d(x, 3, stride=1, padding=1), rtol=0, atol=0)
    torch.testing.assert_close(torch.autograd.grad(out.sum(), x)[0],
                               torch.autograd.grad(F.max_pool2d(x, 3, stride=1, padding=1).sum(), x)[0],
                               rtol=0, atol=0)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("H, W", [(36, 48), (13, 21)])
def test_a_batch_gives_each_image_the_bits_of_a_call_of_its_own(H, W, dtype):
    """Images that finish in different rounds (no holes, a few, most, none fillable), so
    that the batch runs rounds some of its images would have stopped before; image sizes
    whose pixel count is and is not a multiple of HOLE_BLOCK."""
    g = torch.Generator().manual_seed(H * W)
    B = 4
    depth = torch.rand(B, 1, H, W, generator=g, dtype=dtype) * 4 + 0.2
    for b, holes in enumerate((0.0, 0.1, 0.8)):
        depth[b][torch.rand(1, H, W, generator=g) < holes] = 0
    depth[2, :, : H // 2, : W // 2] = 0
    depth[3] = 0
    rgb = torch.rand(B, 3, H, W, generator=g, dtype=dtype) * 2 - 1
    batch = preprocess_depth(depth, rgb)
    for b in range(B):
        assert torch.equal(batch[b:b + 1], preprocess_depth(depth[b:b + 1], rgb[b:b + 1])), f"image {b}"
    halves = [preprocess_depth(depth[i:i + 2], rgb[i:i + 2]) for i in (0, 2)]
    assert torch.equal(batch, torch.cat(halves))


def test_the_registration_step_preprocesses_both_views_in_one_call(monkeypatch):
    import gave.pipeline
    from gave.pipeline import Registration

    calls = []
    real = gave.pipeline.preprocess_depth
    monkeypatch.setattr(gave.pipeline, "preprocess_depth", lambda d, r: calls.append(len(d)) or real(d, r))
    torch.manual_seed(0)
    model = Registration(GAVEEncoder(fusion="llt")).eval()
    g = torch.Generator().manual_seed(1)
    rgb = torch.rand(4, 3, 24, 24, generator=g) * 2 - 1
    depth = torch.rand(4, 1, 24, 24, generator=g) * 3 + 0.5
    depth[:, :, 4:9, 6:12] = 0
    K = torch.tensor([[[30.0, 0, 12], [0, 30.0, 12], [0, 0, 1]]]).expand(2, 3, 3)
    out = model(rgb[:2], depth[:2], rgb[2:], depth[2:], K, generator=torch.Generator().manual_seed(2))
    assert calls == [4]  # the two views of two pairs
    each = (model.features(rgb[:2], depth[:2]), model.features(rgb[2:], depth[2:]))
    again = model(rgb[:2], depth[:2], rgb[2:], depth[2:], K, generator=torch.Generator().manual_seed(2),
                  features=each)
    assert torch.equal(out["Rt"], again["Rt"])
