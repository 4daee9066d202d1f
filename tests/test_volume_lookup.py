import pytest
import torch
import torch.nn.functional as F
from conftest import assert_cuda_graphs_match_eager

import msdc_ext
from msdc_ext import reference

# (B, C, D, H, W, levels, radius, corr), edge shapes included: W < 2r + 1, H = 1, odd D at every level, D = 1 (level 1
# pooled to depth 0), one level, radius 0, a radius wider than the volume.
SHAPES = [
    (2, 3, 12, 3, 9, 2, 2, True),
    (1, 4, 7, 2, 4, 3, 3, True),  # D = 7, 3, 1: odd at every level; W = 4 < 2r + 1
    (2, 2, 1, 1, 6, 2, 1, True),  # D = 1: level 1 has depth 0; H = 1
    (3, 2, 10, 2, 5, 1, 0, False),  # one level, radius 0, no correlation
    (1, 1, 5, 2, 7, 2, 9, False),  # a radius wider than the volume
    (2, 3, 8, 2, 1, 2, 2, True),  # W = 1: correlation rows of width 1, then 0
]


def volume(shape, device, dtype=torch.float64, requires_grad=True):
    B, C, D, H, W, _, _, _ = shape
    return torch.randn(B, C, D, H, W, device=device, dtype=dtype, requires_grad=requires_grad)


def features(shape, device, dtype=torch.float64, requires_grad=True, channels=5):
    B, _, _, H, W, _, _, _ = shape
    return [torch.randn(B, channels, H, W, device=device, dtype=dtype, requires_grad=requires_grad) for _ in "lr"]


def disparities(shape, device, extent, dtype=torch.float64, requires_grad=True):
    """Sub-pixel disparities from -3 to extent + 3: inside the signals, at their ends and past them, none near an
    integer at any level (the lookup is not differentiable there)."""
    B, _, _, H, W, levels, _, _ = shape
    d = torch.rand(B, 1, H, W, device=device, dtype=dtype) * (extent + 6) - 3
    for level in range(levels):
        scaled = d / 2**level
        d = torch.where((scaled - scaled.round()).abs() < 1e-3, d + 0.25 * 2**level, d)
    return d.requires_grad_(requires_grad)


def inputs(shape, device, dtype=torch.float64):
    """(geometry pyramid, disparity, correlation pyramid, correlation disparity) and the leaves they come from."""
    levels, corr = shape[5], shape[7]
    geometry = volume(shape, device, dtype)
    disparity = disparities(shape, device, shape[2], dtype)
    leaves = [geometry, disparity]
    corr_pyramid, corr_disparity = [], None
    if corr:
        left, right = features(shape, device, dtype)
        corr_disparity = disparities(shape, device, shape[4], dtype)
        corr_pyramid = msdc_ext.corr_pyramid_1d(left, right, levels, scaled=False)
        leaves += [left, right, corr_disparity]
    return msdc_ext.volume_pyramid_1d(geometry, levels), disparity, corr_pyramid, corr_disparity, leaves


@pytest.mark.parametrize("shape", SHAPES)
def test_matches_grid_sample_forward_and_backward(device, shape):
    B, C, D, H, W, levels, radius, corr = shape
    pyramid, disparity, corr_pyramid, corr_disparity, leaves = inputs(shape, device)
    ours = msdc_ext.volume_pyramid_lookup(pyramid, disparity, radius, corr_pyramid=corr_pyramid,
                                          corr_disparity=corr_disparity)
    want = reference.volume_pyramid_lookup(pyramid, disparity, radius, corr_pyramid, corr_disparity)
    assert ours.shape == (B, levels * (C + corr) * (2 * radius + 1), H, W)
    torch.testing.assert_close(ours, want, rtol=0, atol=1e-12)
    grad = torch.randn_like(ours)
    expected = torch.autograd.grad(want, leaves, grad, retain_graph=True)
    for got, wanted in zip(torch.autograd.grad(ours, leaves, grad), expected):
        torch.testing.assert_close(got, wanted, rtol=0, atol=1e-10)


def test_the_pyramid_pools_along_the_disparities_as_igev():
    geometry = torch.randn(2, 3, 11, 4, 5, dtype=torch.float64)
    pyramid = msdc_ext.volume_pyramid_1d(geometry, 3)
    assert [tuple(level.shape) for level in pyramid] == [(2, 3, 11, 4, 5), (2, 3, 5, 4, 5), (2, 3, 2, 4, 5)]
    # IGEV: avg_pool2d([1, 2]) of the [B*H*W, C, 1, D] view
    view = geometry.permute(0, 3, 4, 1, 2).reshape(2 * 4 * 5, 3, 1, 11)
    for level in pyramid[1:]:
        view = F.avg_pool2d(view, [1, 2], stride=[1, 2])
        torch.testing.assert_close(level, view.reshape(2, 4, 5, 3, -1).permute(0, 3, 4, 1, 2))
    left, right = torch.randn(2, 6, 4, 7, dtype=torch.float64), torch.randn(2, 6, 4, 7, dtype=torch.float64)
    unscaled = msdc_ext.corr_pyramid_1d(left, right, 2, scaled=False)
    torch.testing.assert_close(unscaled[0], torch.einsum("bchx,bchu->bhxu", left, right))
    for level, scaled in zip(unscaled, msdc_ext.corr_pyramid_1d(left, right, 2)):
        torch.testing.assert_close(level, scaled * 6**0.5)


def test_positions_outside_the_volume_read_zero_and_nan_propagates(device):
    pyramid = [torch.randn(1, 2, 6, 1, 4, device=device, dtype=torch.float64)]
    disparity = torch.tensor([[[[100.0, -100.0, 1e30, float("nan")]]]], device=device, dtype=torch.float64)
    out = msdc_ext.volume_pyramid_lookup(pyramid, disparity, 2)
    assert torch.equal(out[..., :3], torch.zeros_like(out[..., :3])) and out[..., 3].isnan().all()
    # half a tap off either end (d = -0.5 and 5.5): half of the end value, every channel
    edges = torch.tensor([[[[-0.5, 5.5, 0, 0]]]], device=device, dtype=torch.float64)
    out = msdc_ext.volume_pyramid_lookup(pyramid, edges, 0)
    torch.testing.assert_close(out[0, :, 0, :2], torch.stack([pyramid[0][0, :, 0, 0, 0], pyramid[0][0, :, 5, 0, 1]],
                                                             dim=1) / 2)


def test_gradcheck(device):
    shape = (1, 2, 6, 2, 4, 2, 1, True)
    pyramid_of, corr_of = msdc_ext.volume_pyramid_1d, msdc_ext.corr_pyramid_1d
    _, _, _, _, leaves = inputs(shape, device)

    def lookup(geometry, disparity, left, right, corr_disparity):
        return msdc_ext.volume_pyramid_lookup(pyramid_of(geometry, 2), disparity, 1,
                                              corr_pyramid=corr_of(left, right, 2, scaled=False),
                                              corr_disparity=corr_disparity)

    assert torch.autograd.gradcheck(lookup, leaves)


def test_non_contiguous_inputs_and_float32(device):
    shape = (2, 3, 9, 4, 6, 2, 2, True)
    pyramid, disparity, corr_pyramid, corr_disparity, _ = inputs(shape, device, torch.float32)

    def strided(t):
        return t.detach().transpose(-1, -2).contiguous().transpose(-1, -2)

    args = ([strided(level) for level in pyramid], strided(disparity), 2, [strided(level) for level in corr_pyramid],
            strided(corr_disparity))
    assert not any(t.is_contiguous() for t in (*args[0], args[1], *args[3], args[4]))
    torch.testing.assert_close(msdc_ext.volume_pyramid_lookup(*args[:3], corr_pyramid=args[3], corr_disparity=args[4]),
                               reference.volume_pyramid_lookup(*args), rtol=1e-5, atol=1e-5)
    empty = [torch.randn(0, 2, 5, 2, 3, device=device, requires_grad=True)]
    out = msdc_ext.volume_pyramid_lookup(empty, torch.zeros(0, 1, 2, 3, device=device), 1)
    assert out.shape == (0, 6, 2, 3)
    assert torch.autograd.grad(out.sum(), empty)[0].shape == empty[0].shape


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_drop_in_for_igev(device, dtype):
    """The one-line swap of IGEV's class: same outputs and same gradients to the volume, both feature maps and the
    disparity, over IGEV's iterations (the disparity updated from each lookup)."""
    B, C, D, H, W, F_channels = 2, 8, 24, 6, 20, 16
    fmap1, fmap2 = (torch.randn(B, F_channels, H, W, device=device, dtype=dtype, requires_grad=True) for _ in "12")
    geo_volume = torch.randn(B, C, D, H, W, device=device, dtype=dtype, requires_grad=True)
    coords = torch.arange(W, device=device, dtype=dtype).reshape(1, 1, W, 1).repeat(B, H, 1, 1)
    start = disparities((B, C, D, H, W, 2, 4, True), device, D, dtype, requires_grad=False)
    update = torch.randn(1, 2 * (C + 1) * 9, 1, 1, device=device, dtype=torch.float32) * 0.01

    def run(block_class, fmap1, fmap2, geo_volume, disp):
        block = block_class(fmap1, fmap2, geo_volume, num_levels=2, radius=4)
        total = 0
        for _ in range(3):
            features = block(disp, coords)
            total = total + features.square().mean()
            disp = disp + (features * update).sum(1, keepdim=True).to(dtype)  # an iterative update of the disparity
        return total, features

    leaves = [fmap1, fmap2, geo_volume]
    disp_igev, disp_ours = start.clone().requires_grad_(True), start.clone().requires_grad_(True)
    want_loss, want_features = run(reference.CombinedGeoEncodingVolume, *leaves, disp_igev)
    got_loss, got_features = run(msdc_ext.CombinedGeoEncodingLookup, *leaves, disp_ours)
    assert got_features.dtype == want_features.dtype == torch.float32
    tolerance = {"rtol": 0, "atol": 1e-10} if dtype == torch.float64 else {"rtol": 1e-4, "atol": 1e-4}
    torch.testing.assert_close(got_features, want_features, **tolerance)
    want_grads = torch.autograd.grad(want_loss, [*leaves, disp_igev])
    for got, want in zip(torch.autograd.grad(got_loss, [*leaves, disp_ours]), want_grads):
        torch.testing.assert_close(got, want, **tolerance)


def test_the_class_makes_no_host_sync_and_compiles_whole(device):
    B, C, D, H, W = 1, 4, 16, 4, 12
    fmap1, fmap2 = (torch.randn(B, 8, H, W, device=device, requires_grad=True) for _ in "12")
    geo_volume = torch.randn(B, C, D, H, W, device=device, requires_grad=True)
    coords = torch.arange(W, device=device, dtype=torch.float32).reshape(1, 1, W, 1).repeat(B, H, 1, 1)
    disp = disparities((B, C, D, H, W, 2, 4, True), device, D, torch.float32, requires_grad=False)

    def lookups(fmap1, fmap2, geo_volume, disp):
        block = msdc_ext.CombinedGeoEncodingLookup(fmap1, fmap2, geo_volume, num_levels=2, radius=4)
        return block(disp, coords) + block(disp + 0.5, coords)

    compiled = torch.compile(lookups, fullgraph=True)
    args = (fmap1, fmap2, geo_volume, disp)
    if device.type == "cuda":  # any synchronizing call in the eager lookups raises
        torch.cuda.set_sync_debug_mode("error")
        try:
            eager_out = lookups(*args)
        finally:
            torch.cuda.set_sync_debug_mode("default")
    else:
        eager_out = lookups(*args)
    compiled_out = compiled(*args)
    torch.testing.assert_close(compiled_out, eager_out)
    grad = torch.randn_like(eager_out)
    for got, want in zip(torch.autograd.grad(compiled_out, args[:3], grad), torch.autograd.grad(eager_out, args[:3],
                                                                                               grad)):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


def test_opcheck(device):
    shape = (2, 3, 8, 2, 5, 2, 2, True)
    pyramid, disparity, corr_pyramid, corr_disparity, _ = inputs(shape, device, torch.float32)
    pyramid = [level.detach().requires_grad_(True) for level in pyramid]
    corr_pyramid = [level.detach().requires_grad_(True) for level in corr_pyramid]
    disparity, corr_disparity = disparity.detach(), corr_disparity.detach()
    ops = torch.ops.msdc_ext
    torch.library.opcheck(ops.volume_pyramid_lookup.default, (pyramid, disparity, 2, corr_pyramid, corr_disparity))
    torch.library.opcheck(ops.volume_pyramid_lookup.default, (pyramid, disparity, 2, [], None))
    grad = torch.randn(2, 2 * 4 * 5, 2, 5, device=device)
    detached, corr_detached = [level.detach() for level in pyramid], [level.detach() for level in corr_pyramid]
    torch.library.opcheck(ops._volume_pyramid_lookup_backward.default,
                          (grad, disparity, corr_disparity, [8, 0], [0, 2], 2))
    torch.library.opcheck(ops._volume_pyramid_lookup_disparity_backward.default,
                          (grad, detached, disparity, 2, corr_detached, corr_disparity))


def test_only_requested_gradients_are_computed(device):
    shape = (1, 2, 8, 2, 6, 2, 1, True)
    pyramid, disparity, corr_pyramid, corr_disparity, _ = inputs(shape, device)
    pyramid = [level.detach() for level in pyramid]
    corr_pyramid = [level.detach() for level in corr_pyramid]
    pyramid[1].requires_grad_(True)
    disparity, corr_disparity = disparity.detach(), corr_disparity.detach()
    out = msdc_ext.volume_pyramid_lookup(pyramid, disparity, 1, corr_pyramid=corr_pyramid,
                                         corr_disparity=corr_disparity)
    calls = []

    class Recorded(torch.utils._python_dispatch.TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            if func.namespace == "msdc_ext":
                calls.append((func.__name__.split(".")[0], args[3], args[4]))
            return func(*args, **(kwargs or {}))

    with Recorded():
        (grad,) = torch.autograd.grad(out.sum(), [pyramid[1]])
    # level 1's geometry gradient alone (the others get depth or width 0), and no disparity gradient
    assert calls == [("_volume_pyramid_lookup_backward", [0, 4], [0, 0])]
    exact = [level.detach().clone().requires_grad_(True) for level in pyramid]
    (want,) = torch.autograd.grad(
        reference.volume_pyramid_lookup(exact, disparity, 1, corr_pyramid, corr_disparity).sum(), [exact[1]])
    torch.testing.assert_close(grad, want, rtol=0, atol=1e-12)


def test_bad_inputs(device):
    shape = (1, 2, 6, 2, 5, 2, 1, True)
    pyramid, disparity, corr_pyramid, corr_disparity, _ = inputs(shape, device)
    pyramid = [level.detach() for level in pyramid]
    corr_pyramid = [level.detach() for level in corr_pyramid]
    disparity, corr_disparity = disparity.detach(), corr_disparity.detach()
    lookup = msdc_ext.volume_pyramid_lookup
    with pytest.raises(RuntimeError, match="pyramid must have 1 to 8 levels, got 0"):
        lookup([], disparity, 1)
    with pytest.raises(RuntimeError, match=r"radius must be an integer in \[0, 64\], got 65"):
        lookup(pyramid, disparity, 65)
    with pytest.raises(RuntimeError, match=r"pyramid\[0\] must be a 5-D tensor \[B, C, D, H, W\], got 4-D"):
        lookup([pyramid[0][0]], disparity, 1)
    with pytest.raises(RuntimeError, match=r"pyramid\[1\] must be \[1, 2, D_l, 2, 5\], got \[1, 1, 3, 2, 5\]"):
        lookup([pyramid[0], pyramid[1][:, :1]], disparity, 1)
    with pytest.raises(RuntimeError, match="pyramid's levels must share one dtype and device"):
        lookup([pyramid[0], pyramid[1].float()], disparity, 1)
    with pytest.raises(RuntimeError, match=r"disparity must be \[B, 1, H, W\] = \[1, 1, 2, 5\], got \[1, 1, 2, 4\]"):
        lookup(pyramid, disparity[..., :4], 1)
    with pytest.raises(RuntimeError, match="corr_pyramid must have pyramid's 2 levels, got 1"):
        lookup(pyramid, disparity, 1, corr_pyramid=corr_pyramid[:1], corr_disparity=corr_disparity)
    with pytest.raises(RuntimeError, match=r"corr_pyramid\[1\] must be \[1, 2, 5, W_l\], got \[1, 2, 4, 2\]"):
        lookup(pyramid, disparity, 1, corr_pyramid=[corr_pyramid[0], corr_pyramid[1][:, :, :4]],
               corr_disparity=corr_disparity)
    with pytest.raises(RuntimeError, match=r"corr_pyramid must have pyramid's dtype and device \(Double"):
        lookup(pyramid, disparity, 1, corr_pyramid=[level.float() for level in corr_pyramid],
               corr_disparity=corr_disparity)
    with pytest.raises(RuntimeError, match="corr_disparity must be given with a correlation pyramid"):
        lookup(pyramid, disparity, 1, corr_pyramid=corr_pyramid)
    with pytest.raises(RuntimeError, match="corr_disparity is given without a correlation pyramid"):
        lookup(pyramid, disparity, 1, corr_disparity=corr_disparity)
    with pytest.raises(TypeError, match="corr_disparity must be a floating-point tensor, got torch.int64"):
        lookup(pyramid, disparity, 1, corr_pyramid=corr_pyramid, corr_disparity=corr_disparity.long())
    with pytest.raises(TypeError, match="pyramid must be a list of Tensors, one per level, got Tensor"):
        lookup(pyramid[0], disparity, 1)
    with pytest.raises(TypeError, match="radius must be an int, got the bool True"):
        lookup(pyramid, disparity, True)
    with pytest.raises(ValueError, match=r"volume must be \[B, C, D, H, W\], got \(2, 6, 2, 5\)"):
        msdc_ext.volume_pyramid_1d(pyramid[0][0], 2)
    with pytest.raises(ValueError, match="levels must be a positive int, got 0"):
        msdc_ext.volume_pyramid_1d(pyramid[0], 0)
    fmap = torch.randn(1, 4, 2, 5, device=device, dtype=torch.float64)
    block = msdc_ext.CombinedGeoEncodingLookup(fmap, fmap, pyramid[0], num_levels=2, radius=1)
    with pytest.raises(ValueError, match=r"disp must be \[B, 1, H, W\] and coords \[B, H, W, 1\]"):
        block(disparity, disparity)
    coords = torch.zeros(1, 2, 4, 1, device=device, dtype=torch.float64)
    with pytest.raises(ValueError, match=r"with geo_volume's B = 1, H = 2 and W = 5, got \(1, 1, 2, 4\)"):
        block(disparity[..., :4], coords)


def test_geometry_block_checks_its_arguments_by_their_names(device):
    """The errors name CombinedGeoEncodingLookup's own arguments, not the pyramids it builds from them."""
    fmap = torch.randn(2, 4, 3, 5, device=device)
    geometry = torch.randn(2, 2, 6, 3, 5, device=device)
    block = msdc_ext.CombinedGeoEncodingLookup
    with pytest.raises(ValueError, match="num_levels must be an int from 1 to 8, got 9"):
        block(fmap, fmap, geometry, num_levels=9)
    with pytest.raises(ValueError, match="num_levels must be an int from 1 to 8, got 0"):
        block(fmap, fmap, geometry, num_levels=0)
    with pytest.raises(TypeError, match="num_levels must be an int, got 2.0"):
        block(fmap, fmap, geometry, num_levels=2.0)
    with pytest.raises(ValueError, match="radius must be an int from 0 to 64, got -1"):
        block(fmap, fmap, geometry, radius=-1)
    with pytest.raises(TypeError, match="radius must be an int, got True"):
        block(fmap, fmap, geometry, radius=True)
    with pytest.raises(ValueError, match=r"init_fmap1 and init_fmap2 must be .* got \(2, 4, 3, 5\) and \(2, 3, 3, 5\)"):
        block(fmap, fmap[:, :3], geometry)
    with pytest.raises(ValueError, match=r"geo_volume must be \[B, C, D, H, W\] with init_fmap1's B, H and W, got "
                                         r"\(1, 2, 6, 3, 5\) for init_fmap1 \(2, 4, 3, 5\)"):
        block(fmap, fmap, geometry[:1])
    with pytest.raises(ValueError, match=r"geo_volume must be .* got \(2, 6, 3, 5\)"):
        block(fmap, fmap, geometry[0])
    with pytest.raises(ValueError, match=r"geo_volume must be .* got \(2, 2, 6, 3, 4\)"):
        block(fmap, fmap, geometry[..., :4])
    with pytest.raises(ValueError, match=f"must be on one device, got meta, {fmap.device} and {geometry.device}"):
        block(fmap.to("meta"), fmap, geometry)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16, torch.float16])
@pytest.mark.parametrize("shape", [(2, 8, 48, 6, 46, 2, 4, True), (1, 16, 25, 5, 33, 3, 3, True),
                                   (2, 4, 12, 3, 17, 2, 0, False)])
def test_cuda_error_within_twice_pytorchs(dtype, shape):
    """As flash-attention tests: against float64 on the same `dtype` inputs, our error is at most twice PyTorch's
    (the grid_sample formulation in float32 on the `dtype` inputs, rounded to `dtype`, as IGEV samples), forward and
    backward (levels and both disparities), give or take a few float32 roundings of the largest value: a disparity's
    gradient sums levels * C * (2r + 1) terms in one float32 accumulator."""
    pyramid, disparity, corr_pyramid, corr_disparity, _ = inputs(shape, "cuda", torch.float64)
    data = [*(level.detach().to(dtype) for level in pyramid), *(level.detach().to(dtype) for level in corr_pyramid),
            disparity.detach().float(), *([corr_disparity.detach().float()] if shape[7] else [])]
    levels, radius = shape[5], shape[6]

    def lookup(tensors, precision):
        geometry, rest = tensors[:levels], tensors[levels:]
        corr = rest[:levels] if shape[7] else []
        d, d_corr = rest[len(corr)], (rest[len(corr) + 1] if shape[7] else None)
        if precision is None:
            return msdc_ext.volume_pyramid_lookup(geometry, d, radius, corr_pyramid=corr, corr_disparity=d_corr)
        return reference.volume_pyramid_lookup([t.to(precision) for t in geometry], d.to(precision), radius,
                                               [t.to(precision) for t in corr],
                                               None if d_corr is None else d_corr.to(precision))

    def leaves():
        return [t.clone().requires_grad_(True) for t in data]

    def error(a, b):
        return (a.double() - b).abs().max().item()

    def rounding(exact_values):
        return 1e-6 * max(1.0, exact_values.abs().max().item())

    ours_inputs, pytorch_inputs, exact_inputs = leaves(), leaves(), leaves()
    ours = lookup(ours_inputs, None)
    pytorch = lookup(pytorch_inputs, torch.float32).to(dtype)
    exact = lookup(exact_inputs, torch.float64)
    assert ours.dtype == dtype
    assert error(ours, exact) <= 2 * error(pytorch, exact) + rounding(exact)
    grad = torch.randn_like(exact)
    for got, theirs, want in zip(torch.autograd.grad(ours, ours_inputs, grad.to(dtype)),
                                 torch.autograd.grad(pytorch, pytorch_inputs, grad.to(dtype)),
                                 torch.autograd.grad(exact, exact_inputs, grad)):
        assert error(got, want) <= 2 * error(theirs, want) + rounding(want)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cpu_cuda_parity_float64_and_deterministic_backward():
    shape = (2, 8, 48, 5, 37, 2, 4, True)
    *_, leaves = inputs(shape, "cpu")
    cuda = [t.detach().cuda().requires_grad_(True) for t in leaves]

    def lookup(geometry, disparity, left, right, corr_disparity):
        return msdc_ext.volume_pyramid_lookup(msdc_ext.volume_pyramid_1d(geometry, 2), disparity, 4,
                                              corr_pyramid=msdc_ext.corr_pyramid_1d(left, right, 2, scaled=False),
                                              corr_disparity=corr_disparity)

    on_cpu, on_cuda = lookup(*leaves), lookup(*cuda)
    torch.testing.assert_close(on_cuda.cpu(), on_cpu, rtol=0, atol=1e-12)
    grad = torch.randn_like(on_cpu)
    cuda_grads = torch.autograd.grad(on_cuda, cuda, grad.cuda())
    for a, b in zip(torch.autograd.grad(on_cpu, leaves, grad), cuda_grads):
        torch.testing.assert_close(b.cpu(), a, rtol=0, atol=1e-10)
    again = torch.autograd.grad(lookup(*cuda), cuda, grad.cuda())
    assert all(torch.equal(a, b) for a, b in zip(cuda_grads, again))


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_graphs_reduce_overhead_match_eager():
    shape = (2, 4, 16, 5, 24, 2, 3, True)
    left, right = features(shape, "cuda", torch.float32)
    geometry = volume(shape, "cuda", torch.float32)
    disparity = disparities(shape, "cuda", 16, torch.float32, requires_grad=False)

    def lookup(left, right, geometry):
        block = msdc_ext.CombinedGeoEncodingLookup(left, right, geometry, num_levels=2, radius=3)
        coords = torch.arange(24, device="cuda", dtype=torch.float32).reshape(1, 1, 24, 1).expand(2, 5, 24, 1)
        return block(disparity, coords).square().mean(dim=1)

    assert_cuda_graphs_match_eager(lookup, left, right, geometry)
