"""The rest of lib_bilagrid's names in bilateral_slice.bilagrid (color_correct,
bilateral_grid_tv_loss, BilateralGridCP4D, slice4d) against nerfstudio 1.1.5's file (gsplat's
examples/lib_bilagrid.py has the same formulas, without color_correct); the module's
edge cases (pickling, empty batches, autocast); fused-bilagrid's conventions in
bilateral_slice.fused_bilagrid against the formulas its README states; and three training
scripts in tests/bilagrid_scripts that run with only their import line changed."""

import copy
import importlib.util
import io
import math
import pickle
import sys
import types
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from bilateral_slice import bilagrid as bg
from bilateral_slice import fused_bilagrid as fb

from .test_bilagrid import BACKENDS, LIB, centres, formula, needs_lib, random_grids

SCRIPTS = Path(__file__).parent / "bilagrid_scripts"
# (tests/test_bilagrid.py puts a stand-in module for lib_bilagrid's import where tensorly is absent)
HAS_TENSORLY = (isinstance(sys.modules["tensorly"], types.ModuleType) if "tensorly" in sys.modules
                else importlib.util.find_spec("tensorly") is not None)
needs_tensorly = pytest.mark.skipif(not HAS_TENSORLY, reason="tensorly is not installed (pip install tensorly: "
                                    "BilateralGridCP4D's initial factors are its parafac, as lib_bilagrid's)")


def _targets(n=3, H=10, W=12, seed=0):
    """Views of one image with per-view exposure and tint shifts, some pixels clipped."""
    g = torch.Generator().manual_seed(seed)
    yy, xx = torch.meshgrid(torch.linspace(0, 1, H), torch.linspace(0, 1, W), indexing="ij")
    base = torch.stack([xx, yy, 0.5 + 0.4 * torch.sin(6 * xx * yy)], -1)
    gains = 0.6 + 0.8 * torch.rand(n, 1, 1, 3, generator=g)
    return (base * gains + 0.1 * torch.rand(n, 1, 1, 3, generator=g) - 0.05).clamp(0, 1)


# --- color_correct, bilateral_grid_tv_loss

@needs_lib
@pytest.mark.parametrize("channels", [1, 3, 4])
@pytest.mark.parametrize("iters", [1, 5])
def test_color_correct_as_lib_bilagrid(channels, iters):
    g = torch.Generator().manual_seed(channels)
    ref = torch.rand(2, 9, 11, channels, generator=g, dtype=torch.float64)
    img = (ref * 0.7 + 0.2 * ref ** 2 + 0.05 * torch.randn(ref.shape, generator=g, dtype=ref.dtype)).clamp(0, 1)
    img[0, :2] = 1.0  # clipped pixels
    want = LIB.color_correct(img, ref, num_iters=iters)
    got = bg.color_correct(img, ref, num_iters=iters)
    assert got.shape == img.shape
    torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(bg.color_correct(img.float(), ref.float(), iters, eps=0.02),
                               LIB.color_correct(img.float(), ref.float(), iters, eps=0.02), rtol=1e-4, atol=1e-4)


def test_color_correct_errors():
    with pytest.raises(ValueError, match="channels must match"):
        bg.color_correct(torch.rand(4, 3), torch.rand(4, 2))
    img = torch.rand(5, 5, 3)
    img[0, 0, 0] = math.inf
    with pytest.raises(ValueError, match="color_correct: the colour fit is not finite"):
        bg.color_correct(img, torch.rand(5, 5, 3))


@needs_lib
def test_bilateral_grid_tv_loss_as_lib_bilagrid():
    grids = [bg.BilateralGrid(2, 5, 4, 3), bg.BilateralGrid(1, 3, 3, 2)]
    with torch.no_grad():
        for i, m in enumerate(grids):
            m.grids.add_(torch.randn(m.grids.shape, generator=torch.Generator().manual_seed(i)))
    model = types.SimpleNamespace(bil_grids=torch.nn.ModuleList(grids))
    config = types.SimpleNamespace(bilgrid_tv_loss_mult=7.5)
    got, want = bg.bilateral_grid_tv_loss(model, config), LIB.bilateral_grid_tv_loss(model, config)
    torch.testing.assert_close(got, want)
    assert got > 0


# --- BilateralGridCP4D, slice4d

def _parafac_double(tensor, rank):
    """A stand-in for tensorly's parafac where tensorly is absent: any factors of the right shapes."""
    g = torch.Generator().manual_seed(rank)
    return None, [torch.randn(size, rank, generator=g) for size in tensor.shape]


@pytest.fixture
def cp4d_pair(monkeypatch):
    """lib_bilagrid's BilateralGridCP4D and ours with one random state (tensorly's parafac, or
    a stand-in for both where it is absent)."""
    if not HAS_TENSORLY:
        monkeypatch.setitem(sys.modules, "tensorly.decomposition", types.SimpleNamespace(parafac=_parafac_double))
        monkeypatch.setattr(sys.modules["bilateral_slice._bilagrid4d"], "_parafac",
                            lambda t, r: _parafac_double(t, r)[1])

    def make(**kwargs):
        theirs = LIB.BilateralGridCP4D(**kwargs)
        with torch.no_grad():
            g = torch.Generator().manual_seed(3)
            for p in theirs.parameters():
                p.add_(0.3 * torch.randn(p.shape, generator=g))
        ours = bg.BilateralGridCP4D(**kwargs)
        ours.load_state_dict(theirs.state_dict())
        return theirs, ours

    return make


@needs_lib
@pytest.mark.parametrize("learn_gray", [True, False])
@pytest.mark.parametrize("lead", [(40,), (3, 7), (2, 3, 5)])
def test_cp4d_and_slice4d_as_lib_bilagrid(cp4d_pair, learn_gray, lead):
    theirs, ours = cp4d_pair(grid_X=5, grid_Y=4, grid_Z=6, grid_W=3, rank=4, learn_gray=learn_gray,
                             gray_mlp_width=6, gray_mlp_depth=3, bound=1.5)
    assert list(ours.state_dict()) == list(theirs.state_dict())
    g = torch.Generator().manual_seed(len(lead))
    xyz = (torch.rand(*lead, 3, generator=g) * 4 - 2).requires_grad_()  # outside the bound too
    rgb = torch.rand(*lead, 3, generator=g).requires_grad_()
    x2, r2 = xyz.detach().clone().requires_grad_(), rgb.detach().clone().requires_grad_()
    want, got = LIB.slice4d(theirs, xyz, rgb), bg.slice4d(ours, x2, r2)
    for key in ("rgb", "rgb_affine_mats"):
        torch.testing.assert_close(got[key], want[key], rtol=1e-6, atol=1e-6)
    gout = torch.randn(want["rgb"].shape, generator=g)
    ((want["rgb"] * gout).sum() + theirs.tv_loss()).backward()
    ((got["rgb"] * gout).sum() + ours.tv_loss()).backward()
    torch.testing.assert_close(ours.tv_loss(), theirs.tv_loss())
    grads = dict(theirs.named_parameters())
    for name, p in ours.named_parameters():
        torch.testing.assert_close(p.grad, grads[name].grad, rtol=1e-5, atol=1e-5, msg=name)
    torch.testing.assert_close(x2.grad, xyz.grad, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(r2.grad, rgb.grad, rtol=1e-5, atol=1e-5)
    theirs.load_state_dict(ours.state_dict())  # both ways


@needs_lib
@needs_tensorly
@pytest.mark.parametrize("learn_gray", [True, False])
def test_cp4d_initial_state_as_lib_bilagrid(learn_gray):
    """The same seed gives lib_bilagrid's initial factors and guide MLP bit for bit, near the identity."""
    kwargs = dict(grid_X=6, grid_Y=5, grid_Z=4, grid_W=3, rank=3, learn_gray=learn_gray)
    torch.manual_seed(5)
    theirs = LIB.BilateralGridCP4D(**kwargs)
    torch.manual_seed(5)
    ours = bg.BilateralGridCP4D(**kwargs)
    want = theirs.state_dict()
    for name, value in ours.state_dict().items():
        assert torch.equal(value, want[name]), name
    mats = ours(torch.rand(50, 3) * 2 - 1, torch.rand(50, 3))
    torch.testing.assert_close(mats, torch.eye(4)[:3].expand(50, 3, 4), rtol=0, atol=1e-3)


def test_cp4d_without_tensorly_names_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "tensorly", None)
    with pytest.raises(ImportError, match="pip install tensorly"):
        bg.BilateralGridCP4D(4, 4, 4, 2, rank=2)


@needs_lib
def test_cp4d_copies_and_pickles(cp4d_pair):
    _, ours = cp4d_pair(grid_X=3, grid_Y=3, grid_Z=3, grid_W=2, rank=2, learn_gray=False)
    xyz, rgb = torch.rand(6, 3), torch.rand(6, 3)
    for clone in (copy.deepcopy(ours), pickle.loads(pickle.dumps(ours))):
        assert torch.equal(clone(xyz, rgb), ours(xyz, rgb))
        assert clone.rgb2gray.__self__ is clone


# --- the module's edge cases

def test_bilateral_grid_copies_and_pickles_with_its_state_dict_keys():
    m = bg.BilateralGrid(3, 4, 5, 2)
    with torch.no_grad():
        m.grids.add_(torch.randn(m.grids.shape, generator=torch.Generator().manual_seed(0)))
    assert list(m.state_dict()) == ["grids", "rgb2gray_weight"]
    xy, rgb, idx = torch.rand(2, 3, 4, 2), torch.rand(2, 3, 4, 3), torch.tensor([2, 0])
    for clone in (copy.deepcopy(m), pickle.loads(pickle.dumps(m))):
        assert torch.equal(clone(xy, rgb, idx), m(xy, rgb, idx))
        assert clone.grids is not m.grids
    buffer = io.BytesIO()
    torch.save(m, buffer)  # the whole module, as some trainers checkpoint it
    buffer.seek(0)
    assert torch.equal(torch.load(buffer, weights_only=False).grids, m.grids)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("shape", [(0, 4, 5), (2, 0, 5), (0, 7), (0,)])
def test_empty_batch_with_explicit_xy(backend, shape):
    grids = random_grids(2, 3, 3, 3).requires_grad_()
    rgb = torch.rand(*shape, 3, dtype=torch.float64, requires_grad=True)
    xy = torch.rand(*shape, 2, dtype=torch.float64, requires_grad=True)
    out = bg.slice(grids, xy, rgb, torch.zeros(shape[0], 1, dtype=torch.long), backend=backend)["rgb"]
    assert out.shape == rgb.shape
    (out.sum() + grids.sum()).backward()
    assert torch.equal(grids.grad, torch.ones_like(grids))


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("explicit", [False, True])
def test_slice_under_autocast_runs_in_float32(backend, explicit):
    """rgb from a layer inside torch.autocast (bfloat16), float32 grids: float32, as bilateral_slice_apply."""
    torch.manual_seed(0)
    grids = bg.BilateralGrid(2, 6, 5, 4)
    with torch.no_grad():
        grids.grids.add_(0.1 * torch.randn(grids.grids.shape))
    layer = torch.nn.Linear(3, 3)
    x, xy = torch.rand(2, 6, 7, 3), (torch.rand(2, 6, 7, 2) if explicit else None)
    with torch.autocast("cpu", torch.bfloat16):
        rgb = layer(x)
        assert rgb.dtype == torch.bfloat16
        out = bg.slice(grids, xy, rgb, torch.tensor([[1], [0]]), backend=backend)["rgb"]
    assert out.dtype == torch.float32
    want = bg.slice(grids, xy, rgb.float(), torch.tensor([[1], [0]]), backend=backend)["rgb"]
    assert torch.equal(out, want)
    out.sum().backward()
    assert grids.grids.grad is not None and layer.weight.grad is not None


# --- fused-bilagrid's conventions

def linspace_xy(B, H, W, dtype=torch.float32):
    """Its README's default xy: torch.linspace over [0, 1] on each axis (splatfacto's)."""
    gy, gx = torch.meshgrid(torch.linspace(0, 1.0, H, dtype=dtype), torch.linspace(0, 1.0, W, dtype=dtype),
                            indexing="ij")
    return torch.stack([gx, gy], -1).expand(B, H, W, 2)


@needs_lib
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("several", [False, True])
def test_fused_slice_default_xy_is_its_linspace(backend, several):
    theirs = LIB.BilateralGrid(4, 6, 5, 3)
    with torch.no_grad():
        theirs.grids.add_(0.2 * torch.randn(theirs.grids.shape, generator=torch.Generator().manual_seed(2)))
    ours = fb.BilateralGrid(4, 6, 5, 3)
    ours.load_state_dict({"grids": theirs.grids.detach()})
    assert list(ours.state_dict()) == ["grids"]
    rgb = torch.rand(3, 9, 13, 3, generator=torch.Generator().manual_seed(3))
    idx = torch.tensor([[3], [0], [2]]) if several else torch.tensor([[1], [1], [1]])
    r1, r2 = rgb.clone().requires_grad_(), rgb.clone().requires_grad_()
    want = LIB.slice(theirs, linspace_xy(3, 9, 13), r1, idx)["rgb"]
    got = fb.slice(ours, None, r2, idx, backend=backend)
    assert set(got) == {"rgb"}
    torch.testing.assert_close(got["rgb"], want, rtol=1e-5, atol=1e-5)
    gout = torch.randn(want.shape, generator=torch.Generator().manual_seed(4))
    (want * gout).sum().backward()
    (got["rgb"] * gout).sum().backward()
    torch.testing.assert_close(ours.grids.grad, theirs.grids.grad, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(r2.grad, r1.grad, rtol=1e-4, atol=1e-4)
    # not bilateral_slice.bilagrid's pixel centres
    assert not torch.allclose(got["rgb"], bg.slice(ours, None, rgb, idx)["rgb"], atol=1e-3)


def test_fused_sample_and_module_conventions():
    """fused_bilagrid_sample: grid n for rgb[n]; uniform, explicit and patched coordinates;
    compute_coords_grad; the module's forward returns colours of rgb's shape."""
    grids = random_grids(2, 3, 4, 5, torch.float64, seed=4)
    g = torch.Generator().manual_seed(5)
    rgb = torch.rand(2, 3, 4, 6, 3, generator=g, dtype=torch.float64)
    xy = linspace_xy(6, 4, 6, torch.float64).reshape(2, 3, 4, 6, 2)

    def want(xy):
        return formula(grids, xy.reshape(2, -1, 2), rgb.reshape(2, -1, 3), torch.arange(2)).reshape(rgb.shape)

    torch.testing.assert_close(fb.fused_bilagrid_sample(grids, None, rgb), want(xy), rtol=1e-12, atol=1e-12)
    coords = torch.rand(2, 3, 4, 6, 2, generator=g, dtype=torch.float64).requires_grad_()
    out = fb.fused_bilagrid_sample(grids, coords, rgb)
    torch.testing.assert_close(out, want(coords.detach()), rtol=1e-12, atol=1e-12)
    assert not out.requires_grad  # no coordinate gradient unless asked
    fb.fused_bilagrid_sample(grids, coords, rgb, compute_coords_grad=True).sum().backward()
    assert coords.grad is not None and coords.grad.abs().sum() > 0
    # patches of a 9 x 20 image at (x, y) offsets: (j + dx) / 19, (i + dy) / 8
    offsets = torch.tensor([[[0, 0], [5, 2], [14, 5]], [[3, 1], [0, 5], [7, 0]]])
    j, i = torch.arange(6, dtype=torch.float64), torch.arange(4, dtype=torch.float64)
    px = (j + offsets[..., 0, None, None]) / 19 + 0 * i[:, None]
    py = (i[:, None] + offsets[..., 1, None, None]) / 8 + 0 * j
    patched = fb.fused_bilagrid_sample(grids, None, rgb, actual_height=9, actual_width=20, patch_offsets=offsets)
    torch.testing.assert_close(patched, want(torch.stack([px, py], -1)), rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="go together"):
        fb.fused_bilagrid_sample(grids, None, rgb, actual_height=9)
    # the module: 4-D input with idx, xy None; 5-D input, all grids in order
    m = fb.BilateralGrid(2, 5, 4, 3).double()
    with torch.no_grad():
        m.grids.copy_(grids)
    img = rgb[:, 0]
    got = m(None, img, torch.tensor([1, 0]))
    flip = formula(grids, linspace_xy(2, 4, 6, torch.float64).reshape(2, -1, 2), img.reshape(2, -1, 3),
                   torch.tensor([1, 0])).reshape(img.shape)
    torch.testing.assert_close(got, flip, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(m(None, rgb), want(xy), rtol=1e-12, atol=1e-12)
    # one-pixel-wide images: linspace(0, 1, 1) = 0
    narrow = rgb[:, :, :1, :1]
    torch.testing.assert_close(fb.fused_bilagrid_sample(grids, None, narrow),
                               formula(grids, torch.zeros(2, 3, 2, dtype=torch.float64), narrow.reshape(2, -1, 3),
                                       torch.arange(2)).reshape(narrow.shape), rtol=1e-12, atol=1e-12)


@needs_lib
def test_fused_total_variation_loss_and_copy():
    x = torch.randn(3, 12, 4, 5, 6, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(fb.total_variation_loss(x), LIB.total_variation_loss(x))
    with pytest.raises(ValueError, match=r"x must be \(B, 12, L, H, W\)"):
        fb.total_variation_loss(torch.randn(2, 3, 4))
    m = fb.BilateralGrid(2, 3, 3, 2)
    assert torch.equal(m.grids, LIB.BilateralGrid(2, 3, 3, 2).grids)
    assert torch.equal(pickle.loads(pickle.dumps(m)).grids, m.grids)
    torch.testing.assert_close(m.tv_loss(), x.new_zeros(()))


# --- the scripts, with only the import line changed

def _run_script(name, import_line, modules):
    """Runs tests/bilagrid_scripts/<name>.py with its first line replaced, `modules` in sys.modules."""
    lines = (SCRIPTS / f"{name}.py").read_text().splitlines(keepends=True)
    source = import_line + "\n" + "".join(lines[1:])
    saved = {k: sys.modules.get(k) for k in modules}
    sys.modules.update(modules)
    try:
        namespace = {"__name__": f"bilagrid_script_{name}"}
        exec(compile(source, str(SCRIPTS / f"{name}.py"), "exec"), namespace)
        return namespace["train"](_targets())
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
            else:
                sys.modules[k] = v


def _first_line(name):
    return (SCRIPTS / f"{name}.py").read_text().splitlines()[0]


@needs_lib
def test_gsplat_style_script():
    theirs_losses, theirs = _run_script("gsplat_style", _first_line("gsplat_style"), {"lib_bilagrid": LIB})
    ours_losses, ours = _run_script(
        "gsplat_style", "from bilateral_slice.bilagrid import BilateralGrid, slice, total_variation_loss", {})
    assert isinstance(ours, bg.BilateralGrid) and isinstance(theirs, LIB.BilateralGrid)
    torch.testing.assert_close(torch.tensor(ours_losses), torch.tensor(theirs_losses), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(ours.grids, theirs.grids, rtol=1e-4, atol=1e-5)
    assert ours_losses[-1] < ours_losses[0]


@needs_lib
def test_splatfacto_style_script():
    nerfstudio_modules = {"nerfstudio.model_components.lib_bilagrid": LIB}
    theirs_losses, theirs_cc, theirs = _run_script("splatfacto_style", _first_line("splatfacto_style"),
                                                   nerfstudio_modules)
    ours_losses, ours_cc, ours = _run_script(
        "splatfacto_style",
        "from bilateral_slice.bilagrid import BilateralGrid, color_correct, slice, total_variation_loss", {})
    assert isinstance(ours, bg.BilateralGrid)
    torch.testing.assert_close(torch.tensor(ours_losses), torch.tensor(theirs_losses), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(torch.tensor(ours_cc), torch.tensor(theirs_cc), rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(ours.grids, theirs.grids, rtol=1e-4, atol=1e-5)


@needs_lib
def test_fused_style_script_as_its_readme_states():
    """fused-bilagrid's README: xy=None is splatfacto's linspace xy through lib_bilagrid."""
    readme = types.ModuleType("fused_bilagrid")
    readme.BilateralGrid, readme.total_variation_loss = LIB.BilateralGrid, LIB.total_variation_loss

    def readme_slice(bil_grids, xy, rgb, grid_idx):
        return LIB.slice(bil_grids, linspace_xy(rgb.shape[0], *rgb.shape[1:3]) if xy is None else xy, rgb, grid_idx)

    readme.slice = readme_slice
    theirs_losses, theirs = _run_script("fused_style", _first_line("fused_style"), {"fused_bilagrid": readme})
    ours_losses, ours = _run_script(
        "fused_style", "from bilateral_slice.fused_bilagrid import BilateralGrid, slice, total_variation_loss", {})
    assert isinstance(ours, fb.BilateralGrid)
    torch.testing.assert_close(torch.tensor(ours_losses), torch.tensor(theirs_losses), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(ours.grids, theirs.grids, rtol=1e-4, atol=1e-5)
